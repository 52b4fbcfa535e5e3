"""Visibility head vs brute-force marching: accuracy, throughput and relit-image agreement.

    python benchmarks/bench_visibility.py                       # CPU-sized: the analytic 'spheres' scene
    python benchmarks/bench_visibility.py --run runs/lego_400   # a trained run (GPU: lego_400)

Reports mean |V - V_true| and median |D - D_true| (also in voxels) on held-out (x, w) pairs near surfaces
(x from camera-ray termination points, w uniform), head queries/s vs marches/s on the same batch, and the
PSNR of images relit with the head against the same images relit by marching. Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import torch


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _timed(fn, dev, repeat=3):
    fn()
    _sync(dev)
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        _sync(dev)
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", help="a trained run directory (default: the analytic spheres scene)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--pairs", type=int, default=20000, help="held-out (x, w) pairs (issue: 10^6 on GPU)")
    ap.add_argument("--grid-resolution", type=int, default=64)
    ap.add_argument("--head-resolution", type=int, default=24)
    ap.add_argument("--image", type=int, default=48, help="relit image size (analytic scene)")
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--device", default="auto")
    args = ap.parse_args(argv)

    import gridnerf.data  # noqa: F401
    from gridnerf.data.procedural import analytic_field, fibonacci_sphere, look_at
    from gridnerf.data.rays import camera_rays
    from gridnerf.metrics import psnr
    from gridnerf.relight import directional_light, head_visibility, march_visibility, relight_view
    from gridnerf.render import render_rays
    from gridnerf.visibility import (Distiller, MarchGrid, VisibilityHead, evaluate_head, points_from_rays,
                                     sample_directions)

    dev = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                       ("cpu" if args.device == "auto" else args.device))
    estimator = None
    if args.run:
        from gridnerf.cli import load_run
        from gridnerf.rundir import RunDir

        trainer = load_run(RunDir(args.run), str(dev))
        field = trainer.field.eval()
        aabb, step, estimator = trainer.aabb, trainer.eval_step_size, trainer.estimator
        grid = MarchGrid.from_field(field, args.grid_resolution or None)
        cams = trainer.scene.test.cameras
        views = [(cams.c2w[i].to(dev), cams.intrinsics[i].to(dev), cams.width, cams.height)
                 for i in range(min(args.views, len(cams)))]
        o, d, _ = trainer.sample_batch(1 << 16)
        density_fn = field.density
        h = float(field.voxel_size().max())
    else:
        field = analytic_field("spheres")
        aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=dev)
        step = 2.0 / 128
        grid = MarchGrid.from_density_fn(field.density, aabb, args.grid_resolution)
        res = args.image
        focal = 0.5 * res / math.tan(math.radians(22.5))
        c2w = look_at(fibonacci_sphere(8, 3.2)).float().to(dev)
        intr = torch.tensor([focal, focal, res / 2, res / 2], device=dev)
        views = [(c2w[k], intr, res, res) for k in range(args.views)]
        rays = [camera_rays(c2w[k], intr, res, res) for k in range(8)]
        o, d = torch.cat([r[0] for r in rays]), torch.cat([r[1] for r in rays])
        density_fn = field.density
        h = 2 * grid.step
    with torch.no_grad():
        out = render_rays(field, o, d, aabb, step, None, estimator, chunk=1 << 15)
    surf = (o, d, out.depth, out.opacity)

    torch.manual_seed(0)
    head = VisibilityHead(aabb, resolution=args.head_resolution).to(dev)
    dist = Distiller(head, grid=grid, batch=args.batch, uniform_fraction=0.25, refresh_every=0)
    gen = torch.Generator(device=dev).manual_seed(1)
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        idx = torch.randint(0, o.shape[0], (args.batch,), device=dev, generator=gen)
        dist.step(tuple(r[idx] for r in surf))
    _sync(dev)
    distill_s = time.perf_counter() - t0

    held = torch.Generator(device=dev).manual_seed(99)
    x = points_from_rays(*surf, args.pairs, dist.jitter, held)
    x = torch.minimum(torch.maximum(x, grid.aabb[0]), grid.aabb[1])
    w = sample_directions(x.shape[0], dev, held)
    stats = evaluate_head(head, grid, x, w)
    with torch.no_grad():
        t_head = _timed(lambda: head(x, w), dev)
        t_march = _timed(lambda: grid.march(x, w), dev)
        t_march_noskip = _timed(lambda: grid.march(x, w, skip=False), dev)
    light = directional_light(45.0, 30.0)
    kw = dict(normal_h=h, bias=2 * h, ambient=0.15, background=torch.ones(3, device=dev), estimator=estimator,
              density_fn=density_fn)
    scores = []
    for c2w_i, intr_i, wd, ht in views:
        a = relight_view(field, c2w_i, intr_i, wd, ht, aabb, step, light, march_visibility(grid), **kw)
        b = relight_view(field, c2w_i, intr_i, wd, ht, aabb, step, light, head_visibility(head), **kw)
        scores.append(float(psnr(b, a)))
    result = {
        "scene": args.run or "spheres (analytic)", "device": str(dev),
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
        "pairs": stats["n"], "mean_abs_v": stats["mean_abs_v"], "median_abs_d": stats["median_abs_d"],
        "median_abs_d_voxels": stats["median_abs_d_voxels"], "grid_resolution": list(grid.density.shape),
        "head_queries_per_s": x.shape[0] / t_head, "march_per_s": x.shape[0] / t_march,
        "march_noskip_per_s": x.shape[0] / t_march_noskip, "speedup": t_march / t_head,
        "relit_psnr_head_vs_march": scores, "distill_steps": args.steps, "distill_seconds": distill_s,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
