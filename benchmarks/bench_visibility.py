"""Visibility head vs brute-force marching: accuracy, throughput and relit-image agreement.

    python benchmarks/bench_visibility.py                               # CPU-sized: the analytic 'spheres' scene
    python benchmarks/bench_visibility.py --run RUN --pairs 1000000     # a run of `gridnerf train` (GPU: lego_400)
    python benchmarks/bench_visibility.py --run RUN --pairs 2000 --views 1 --steps 50   # CPU smoke

With --run, the head is RUN/visibility.pt when there is one (from `gridnerf distill` or joint training,
`--head auto`), else one distilled here for --steps (`--head fresh` forces that; `--head PATH` loads a
file). The targets are a march of the run's density grid ([visibility] grid_resolution, else the
field's resolution, unless --grid-resolution), with empty-cell skipping.

Reports mean |V - V_true| and median |D - D_true| (also in voxels) on held-out (x, w) pairs near surfaces
(x from camera-ray termination points, w uniform), head queries/s vs marches/s on that same batch (best
of --repeat, device synchronised around each timed call), and the PSNR of test views relit with the
head against the same views relit by marching. Two marches: of the baked density grid the targets come
from (a few MB of floats, cheap), and of the field itself (its density network at every sample, with the
run's occupancy skipping), the brute force a head query stands in for; the errors of the head and of the
grid against the field march are reported too. Prints one JSON line; --out FILE.json writes it too.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _timed(fn, dev, repeat=3):
    """Best wall time of `repeat` calls of fn() after one warm-up call, synchronised around each."""
    fn()
    _sync(dev)
    best = math.inf
    for _ in range(repeat):
        _sync(dev)
        t = time.perf_counter()
        fn()
        _sync(dev)
        best = min(best, time.perf_counter() - t)
    return best


def _distill(head, grid, surf, steps, batch, dev, seed):
    """`steps` distillation steps of head against grid on surface rays surf = (o, d, depth, opacity)."""
    from gridnerf.visibility import Distiller

    dist = Distiller(head, grid=grid, batch=batch, uniform_fraction=0.25, refresh_every=0,
                     generator=torch.Generator(device=dev).manual_seed(seed))
    gen = torch.Generator(device=dev).manual_seed(seed + 1)
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, surf[0].shape[0], (batch,), device=dev, generator=gen)
        dist.step(tuple(r[idx] for r in surf))
    _sync(dev)
    return time.perf_counter() - t0


class _DensityOnly:
    """The field seen by a visibility march: query() returns its density and a dummy colour (the
    colour MLP would be wasted on a shadow ray)."""

    def __init__(self, field):
        self.field = field

    def __getattr__(self, name):
        return getattr(self.field, name)

    def query(self, x, d):
        sigma = self.field.density(x)
        return sigma, sigma.new_zeros(sigma.shape[0], 3)

    def color(self, geo, d):  # render_rays' decoded path (a VoxelField): no colour MLP either
        return geo.new_zeros(geo.shape[0], 3)


def field_march(field, aabb, step, estimator, chunk):
    """A visibility function (x, w) -> (V, D) that marches the field itself from x along w (its density at
    every sample, the occupancy grid's skipping and early stop when there is one): the brute force
    a head query replaces. D is render_rays' unnormalised expected depth, V = 1 - opacity."""
    from gridnerf.render import render_rays

    density_only = _DensityOnly(field)

    def fn(x, w):
        out = render_rays(density_only, x, w, aabb, step, None, estimator, chunk=chunk)
        return 1.0 - out.opacity, out.depth
    return fn


def _run_setup(args, dev):
    """A trained run: (field, aabb, step, estimator, grid, views, rays (o, d), background, normal_h, head,
    head_source, vc)."""
    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir
    from gridnerf.visibility import MarchGrid, load_head

    run = RunDir(args.run)
    trainer = load_run(run, str(dev))
    field = trainer.field.eval()
    vc = trainer.cfg.visibility
    res = args.grid_resolution or vc.grid_resolution or None
    grid = MarchGrid.from_field(field, res, aabb=trainer.aabb)  # the head's box (a fitted field's is smaller)
    cams = trainer.scene.test.cameras
    views = [(cams.c2w[i].to(dev), cams.intrinsics[i].to(dev), cams.width, cams.height)
             for i in range(min(args.views, len(cams)))]
    o, d = trainer.sample_batch(args.rays)[:2]
    head, source = None, "fresh"
    path = Path(args.run) / "visibility.pt" if args.head == "auto" else (None if args.head == "fresh"
                                                                       else Path(args.head))
    if path is not None and (path.is_file() or args.head != "auto"):
        head, source = load_head(path, trainer.aabb, dev).eval(), str(path)
    return (field, trainer.aabb, trainer.eval_step_size, trainer.estimator, grid, views, (o, d),
            trainer.background, float(field.voxel_size().max()), head, source, vc)


def _analytic_setup(args, dev):
    from gridnerf.scenes.analytic import analytic_field, fibonacci_sphere, look_at
    from gridnerf.rays import camera_rays
    from gridnerf.visibility import MarchGrid

    field = analytic_field("spheres")
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=dev)
    grid = MarchGrid.from_density_fn(field.density, aabb, args.grid_resolution or 64)
    res = args.image
    focal = 0.5 * res / math.tan(math.radians(22.5))
    c2w = look_at(fibonacci_sphere(8, 3.2)).float().to(dev)
    intr = torch.tensor([focal, focal, res / 2, res / 2], device=dev)
    views = [(c2w[k], intr, res, res) for k in range(args.views)]
    rays = [camera_rays(c2w[k], intr, res, res) for k in range(8)]
    o, d = torch.cat([r[0] for r in rays]), torch.cat([r[1] for r in rays])
    return (field, aabb, 2.0 / 128, None, grid, views, (o, d), torch.ones(3, device=dev), 2 * grid.step,
            None, "fresh", None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="a run directory of `gridnerf train` (default: the analytic spheres scene)")
    ap.add_argument("--head", default="auto", metavar="auto|fresh|PATH",
                    help="with --run: RUN/visibility.pt if present (auto), distil one here (fresh), or a file")
    ap.add_argument("--steps", type=int, default=600, help="distillation steps of a fresh head")
    ap.add_argument("--batch", type=int, default=4096, help="(x, w) pairs per distillation step")
    ap.add_argument("--pairs", type=int, default=20000, help="held-out (x, w) pairs (issue: 10^6 on GPU)")
    ap.add_argument("--rays", type=int, default=1 << 16, help="camera rays the surface points come from (--run)")
    ap.add_argument("--grid-resolution", type=int, default=0,
                    help="density grid to march (0: run's [visibility] / field's; analytic: 64)")
    ap.add_argument("--head-resolution", type=int, default=24, help="latent grid of a fresh head (analytic)")
    ap.add_argument("--image", type=int, default=48, help="relit image size (analytic scene)")
    ap.add_argument("--views", type=int, default=2, help="relit test views")
    ap.add_argument("--repeat", type=int, default=3, help="timed repeats (best is reported)")
    ap.add_argument("--chunk", type=int, default=1 << 18, help="head queries per forward call")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--out", metavar="FILE.json", help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.steps < 0 or args.batch < 1 or args.views < 0 or args.repeat < 1:
        ap.error("--pairs, --batch and --repeat must be >= 1; --steps and --views >= 0")
    from gridnerf.metrics import psnr
    from gridnerf.relight import directional_light, head_visibility, march_visibility, relight_view
    from gridnerf.render import render_rays
    from gridnerf.train import resolve_device
    from gridnerf.visibility import VisibilityHead, evaluate_head, head_from_config
    from gridnerf.cli.visibility import held_out_pairs

    dev = resolve_device(args.device)
    setup = _run_setup if args.run else _analytic_setup
    field, aabb, step, estimator, grid, views, (o, d), background, h, head, source, vc = setup(args, dev)
    with torch.no_grad():
        out = render_rays(field, o, d, aabb, step, None, estimator, chunk=1 << 15)
    surf = (o, d, out.depth, out.opacity)

    distill_s, steps = None, 0
    if head is None:
        torch.manual_seed(0)
        head = (head_from_config(vc, aabb) if vc is not None else
                VisibilityHead(aabb, resolution=args.head_resolution)).to(dev)
        distill_s, steps = _distill(head, grid, surf, args.steps, args.batch, dev, seed=1), args.steps
        head.eval()

    held = torch.Generator(device=dev).manual_seed(99)
    x, w = held_out_pairs(grid, surf, args.pairs, 2.0 * grid.step, held)
    stats = evaluate_head(head, grid, x, w)
    query = head_visibility(head, args.chunk)
    with torch.no_grad():
        t_head = _timed(lambda: query(x, w), dev, args.repeat)
        t_march = _timed(lambda: grid.march(x, w), dev, args.repeat)
        t_march_noskip = _timed(lambda: grid.march(x, w, skip=False), dev, args.repeat)
        samples = grid.march(x, w, return_samples=True)[2]
        by_field = field_march(field, aabb, step, estimator, args.chunk)
        t_field = _timed(lambda: by_field(x, w), dev, args.repeat)
        v_f, d_f = by_field(x, w)
        v_g, d_g = grid.march(x, w)
        v_h, d_h = query(x, w)
    light = directional_light(45.0, 30.0)
    kw = dict(normal_h=h, bias=2 * h, ambient=0.15, background=background, estimator=estimator,
              density_fn=field.density)
    scores = []
    for c2w_i, intr_i, wd, ht in views:
        a = relight_view(field, c2w_i, intr_i, wd, ht, aabb, step, light, march_visibility(grid), **kw)
        b = relight_view(field, c2w_i, intr_i, wd, ht, aabb, step, light, head_visibility(head), **kw)
        scores.append(float(psnr(b, a)))
    result = {
        "scene": args.run or "spheres (analytic)", "device": str(dev),
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
        "torch_threads": torch.get_num_threads() if dev.type == "cpu" else None,
        "head": source, "head_resolution": list(head.resolution),
        "pairs": stats["n"], "mean_abs_v": stats["mean_abs_v"], "median_abs_d": stats["median_abs_d"],
        "median_abs_d_voxels": stats["median_abs_d_voxels"], "voxel": stats["voxel"],
        "grid_resolution": list(grid.density.shape), "march_step": grid.step,
        "march_samples_per_pair": float(samples.double().mean()),
        "head_seconds": t_head, "march_seconds": t_march, "march_noskip_seconds": t_march_noskip,
        "head_queries_per_s": x.shape[0] / t_head, "march_per_s": x.shape[0] / t_march,
        "march_noskip_per_s": x.shape[0] / t_march_noskip, "speedup": t_march / t_head,
        # the brute force the head replaces: marching the field's density (not its baked grid)
        "field_march_seconds": t_field, "field_march_per_s": x.shape[0] / t_field,
        "speedup_vs_field_march": t_field / t_head,
        "grid_vs_field_mean_abs_v": float((v_g - v_f).abs().mean()),
        "head_vs_field_mean_abs_v": float((v_h - v_f).abs().mean()),
        "head_vs_field_median_abs_d_voxels": float((d_h - d_f).abs().median()) / stats["voxel"],
        "relit_psnr_head_vs_march": scores,
        "relit_psnr_head_vs_march_mean": sum(scores) / len(scores) if scores else None,
        "distill_steps": steps, "distill_seconds": distill_s,
    }
    line = json.dumps(result)
    print(line)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(line + "\n")
    return result


if __name__ == "__main__":
    main()
