"""`gridnerf distill RUN` (post-hoc visibility head) and `gridnerf relight RUN --light ...`."""
from __future__ import annotations

import dataclasses
import time


def register(sub) -> None:
    p = sub.add_parser("distill", help="distill a visibility head from a run's density -> RUN/visibility.pt")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=0, help="(x, w) pairs per step (default: [visibility] batch)")
    p.add_argument("--grid-resolution", type=int, default=0, metavar="N",
                   help="density vertex grid to march (default: the field's resolution)")
    p.add_argument("--eval-pairs", type=int, default=100_000, metavar="N")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_distill)

    p = sub.add_parser("relight", help="render a run under a new light -> RUN/renders/relight/*.png [+ mp4]")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--light", required=True, metavar="SPEC", help="dir:THETA,PHI | point:X,Y,Z | env:FILE.hdr|png")
    p.add_argument("--visibility", choices=("head", "march"), default="head")
    p.add_argument("--intensity", type=float, default=1.0)
    p.add_argument("--ambient", type=float, default=0.1)
    p.add_argument("--env-samples", type=int, default=64, metavar="K")
    p.add_argument("--indirect", type=int, default=0, metavar="K", help="one-bounce indirect with K directions")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--max-views", type=int, default=0, metavar="N")
    p.add_argument("--orbit-light", type=int, default=0, metavar="N",
                   help="N frames of a directional light circling at the light's polar angle (mp4)")
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_relight)


def _surface_rays(trainer, n: int):
    """n random training rays rendered with no background: (o, d, depth, opacity)."""
    import torch

    from .render import render_rays

    o, d, _ = trainer.sample_batch(n)
    with torch.no_grad():
        out = render_rays(trainer.field, o, d, trainer.aabb, trainer.eval_step_size, None, trainer.estimator,
                          chunk=trainer.cfg.render.chunk)
    return o, d, out.depth, out.opacity


def cmd_distill(args) -> int:
    import torch

    from .cli import load_run
    from .rundir import RunDir
    from .visibility import (Distiller, MarchGrid, evaluate_head, head_from_config, points_from_rays,
                             sample_directions, save_head)

    run = RunDir(args.run)
    trainer = load_run(run, args.device)
    vc = trainer.cfg.visibility
    if args.batch:
        vc = dataclasses.replace(vc, batch=args.batch)
    if args.grid_resolution:
        vc = dataclasses.replace(vc, grid_resolution=args.grid_resolution)
    field = trainer.field.eval()
    t0 = time.perf_counter()
    grid = MarchGrid.from_field(field, vc.grid_resolution or None)
    head = head_from_config(vc, trainer.aabb).to(trainer.device)
    dist = Distiller(head, grid=grid, lr=vc.lr, lr_grid=vc.lr_grid, batch=vc.batch,
                     uniform_fraction=vc.uniform_fraction, refresh_every=0)
    rays = _surface_rays(trainer, 1 << 16)
    gen = torch.Generator(device=trainer.device).manual_seed(trainer.cfg.train.seed + 7)
    for i in range(args.steps):
        idx = torch.randint(0, rays[0].shape[0], (vc.batch,), device=trainer.device, generator=gen)
        loss = dist.step(tuple(r[idx] for r in rays))
        if (i + 1) % 500 == 0:
            print(f"distill {i + 1}/{args.steps} loss {float(loss):.3e}", flush=True)
    seconds = time.perf_counter() - t0
    held = _surface_rays(trainer, 1 << 15)
    x = points_from_rays(*held, args.eval_pairs, dist.jitter, gen)
    x = torch.minimum(torch.maximum(x, grid.aabb[0]), grid.aabb[1])
    w = sample_directions(x.shape[0], x.device, gen)
    stats = evaluate_head(head, grid, x, w)
    stats.update(steps=args.steps, distill_seconds=seconds)
    save_head(head, vc, run.path / "visibility.pt", stats)
    run.write_json("visibility.json", stats)
    print(f"visibility head: mean |dV| {stats['mean_abs_v']:.4f}, median |dD| {stats['median_abs_d_voxels']:.3f} "
          f"voxels ({seconds:.1f} s) -> {run.path / 'visibility.pt'}")
    return 0


def cmd_relight(args) -> int:
    import imageio.v3 as iio
    import numpy as np
    import torch

    from .checkpoint import atomic_write_bytes
    from .cli import load_run, write_video
    from .errors import GridNerfError
    from .relight import (head_visibility, light_orbit, march_visibility, parse_light, relight_view)
    from .rundir import RunDir
    from .visibility import MarchGrid, load_head

    run = RunDir(args.run)
    trainer = load_run(run, args.device)
    field = trainer.field.eval()
    light = parse_light(args.light, args.intensity, args.env_samples)
    grid = None
    if args.visibility == "march" or args.indirect:
        grid = MarchGrid.from_field(field)
    if args.visibility == "head":
        vis = head_visibility(load_head(run.path / "visibility.pt", trainer.aabb, trainer.device).eval())
    else:
        vis = march_visibility(grid)
    split = getattr(trainer.scene, args.split, None)
    if split is None or len(split) == 0:
        raise GridNerfError(f"the scene has no '{args.split}' split")
    h = float(field.voxel_size().max())
    kw = dict(normal_h=h, bias=2.0 * h, ambient=args.ambient, background=trainer.background,
              estimator=trainer.estimator, indirect_samples=args.indirect, chunk=trainer.cfg.render.chunk)
    out_dir = run.renders / "relight"
    out_dir.mkdir(parents=True, exist_ok=True)
    cams = split.cameras
    dev = trainer.device

    def render(i, lt):
        img = relight_view(field, cams.c2w[i].to(dev), cams.intrinsics[i].to(dev), cams.width, cams.height,
                           trainer.aabb, trainer.eval_step_size, lt, vis, **kw)
        return (img.cpu().numpy() * 255 + 0.5).astype(np.uint8)

    if args.orbit_light:
        if light.kind != "dir":
            raise GridNerfError("--orbit-light needs a dir:THETA,PHI light")
        theta = float(torch.rad2deg(torch.arccos(light.direction[2].clamp(-1, 1))))
        frames = [render(0, lt) for lt in light_orbit(theta, args.orbit_light, args.intensity)]
        for k, f in enumerate(frames):
            atomic_write_bytes(out_dir / f"orbit_{k:03d}.png", iio.imwrite("<bytes>", f, extension=".png"))
        write_video(out_dir / "light_orbit.mp4", frames, args.fps)
        print(f"wrote {len(frames)} frames and {out_dir / 'light_orbit.mp4'}")
        return 0
    n = len(split) if not args.max_views else min(args.max_views, len(split))
    for i in range(n):
        name = split.names[i] if split.names else f"{i:03d}"
        atomic_write_bytes(out_dir / f"{name}.png", iio.imwrite("<bytes>", render(i, light), extension=".png"))
    print(f"wrote {n} relit views to {out_dir}")
    return 0


__all__ = ["register", "cmd_distill", "cmd_relight"]
