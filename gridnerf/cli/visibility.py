"""`gridnerf distill RUN` (post-hoc visibility head) and `gridnerf relight RUN --light ...`, and the
end-of-training save of a jointly distilled head (`save_joint_head`, called by `gridnerf train`).

Both commands find the head at RUN/visibility.pt (visibility.save_head / load_head); its accuracy
against a march of the run's density grid goes to RUN/visibility.json.
"""
from __future__ import annotations

import dataclasses
import time

from ..rundir import VISIBILITY_HEAD
from .report import created, hold
from .runs import check_finite, finite_float

STATS_FILE = "visibility.json"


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
    p.add_argument("--visibility", choices=("head", "march"), default="head",
                   help="shadows from RUN/visibility.pt (head) or by marching the density grid (march)")
    p.add_argument("--intensity", type=finite_float, default=1.0)
    p.add_argument("--ambient", type=finite_float, default=0.1)
    p.add_argument("--env-samples", type=int, default=64, metavar="K")
    p.add_argument("--indirect", type=int, default=0, metavar="K", help="one-bounce indirect with K directions")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--max-views", type=int, default=0, metavar="N")
    p.add_argument("--orbit-light", type=int, default=0, metavar="N",
                   help="N frames of a directional light circling at the light's polar angle (mp4)")
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_relight)


def _at_least(name: str, value, low) -> None:
    from ..errors import ConfigError

    if value < low:
        raise ConfigError(f"{name} must be >= {low}, not {value}")


def _box_only(trainer, command: str) -> None:
    """Visibility and relighting march a linear box: a run in NDC or contracted space is refused."""
    from ..errors import GridNerfError

    if trainer.space.name != "box":
        raise GridNerfError(f"gridnerf {command} needs a run with scene.space = 'box'; this one's is "
                            f"{trainer.space.name!r}")


def surface_rays(trainer, n: int):
    """n random training rays rendered with no background: (o, d [n, 3], depth, opacity [n])."""
    import torch

    from ..render import render_rays

    o, d = trainer.sample_batch(n)[:2]
    with torch.no_grad():
        out = render_rays(trainer.field, o, d, trainer.aabb, trainer.eval_step_size, None, trainer.estimator,
                          chunk=trainer.cfg.render.chunk)
    return o, d, out.depth, out.opacity


def held_out_pairs(grid, rays, pairs: int, jitter: float, generator):
    """`pairs` (x, w) [pairs, 3]: x near the surfaces seen by `rays` (o, d, depth, opacity), clamped to the
    grid's box, w uniform on the sphere; all randomness from `generator`."""
    import torch

    from ..visibility import points_from_rays, sample_directions

    x = points_from_rays(*rays, pairs, jitter, generator)
    x = torch.minimum(torch.maximum(x, grid.aabb[0]), grid.aabb[1])
    return x, sample_directions(x.shape[0], x.device, generator)


def held_out_stats(head, grid, rays, pairs: int, jitter: float, generator) -> dict:
    """evaluate_head on held_out_pairs(grid, rays, pairs, jitter, generator)."""
    from ..visibility import evaluate_head

    return evaluate_head(head, grid, *held_out_pairs(grid, rays, pairs, jitter, generator))


def _summary(stats: dict, seconds: float | None, path) -> str:
    took = f" ({seconds:.1f} s)" if seconds is not None else ""
    return (f"visibility head: mean |dV| {stats['mean_abs_v']:.4f}, median |dD| {stats['median_abs_d_voxels']:.3f} "
            f"voxels on {stats['n']} held-out pairs{took} -> {path}")


def cmd_distill(args) -> int:
    import torch

    from ..resources import check_march_grid
    from ..rundir import RunDir
    from ..visibility import SEED_OFFSET, Distiller, MarchGrid, save_head, seeded_head
    from .runs import load_run

    _at_least("--steps", args.steps, 1)
    _at_least("--batch", args.batch, 0)
    _at_least("--eval-pairs", args.eval_pairs, 1)
    if args.grid_resolution:
        _at_least("--grid-resolution", args.grid_resolution, 2)
    run = RunDir(args.run)
    trainer = load_run(run, args.device, allow_non_finite=getattr(args, "allow_non_finite", False))
    _box_only(trainer, "distill")
    vc = trainer.cfg.visibility
    if args.batch:
        vc = dataclasses.replace(vc, batch=args.batch)
    if args.grid_resolution:
        vc = dataclasses.replace(vc, grid_resolution=args.grid_resolution)
    check_march_grid("--grid-resolution", vc.grid_resolution or max(trainer.field.resolution),
                     max(vc.batch, args.eval_pairs), trainer.device)
    hold(run.lock())  # distill writes into RUN: one writer at a time (a training run holds it too)
    field = trainer.field.eval()
    dev = trainer.device
    seed = trainer.cfg.train.seed + SEED_OFFSET
    t0 = time.perf_counter()
    grid = MarchGrid.from_field(field, vc.grid_resolution or None, aabb=trainer.aabb)  # the head's box
    head = seeded_head(vc, trainer.aabb, seed)
    gen = torch.Generator(device=dev).manual_seed(seed + 1)
    dist = Distiller(head, grid=grid, lr=vc.lr, lr_grid=vc.lr_grid, batch=vc.batch,
                     uniform_fraction=vc.uniform_fraction, refresh_every=0,
                     generator=torch.Generator(device=dev).manual_seed(seed))
    rays = surface_rays(trainer, 1 << 16)
    for i in range(args.steps):
        idx = torch.randint(0, rays[0].shape[0], (vc.batch,), device=dev, generator=gen)
        loss = dist.step(tuple(r[idx] for r in rays))
        if (i + 1) % 500 == 0 and i + 1 < args.steps:
            print(f"distill {i + 1}/{args.steps} loss {float(loss):.3e}", flush=True)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    seconds = time.perf_counter() - t0
    stats = held_out_stats(head, grid, surface_rays(trainer, 1 << 15), args.eval_pairs, dist.jitter, gen)
    stats.update(steps=args.steps, distill_seconds=seconds, source="distill", final_loss=float(loss),
                 non_finite_steps=int(dist.non_finite))
    check_finite(f"{run.path}: distilled head", {"its held-out |dV|": stats["mean_abs_v"],
                                                 "its final loss": stats["final_loss"]})
    save_head(head, vc, run.path / VISIBILITY_HEAD, stats)
    run.write_json(STATS_FILE, stats)
    print(_summary(stats, seconds, run.path / VISIBILITY_HEAD))
    return 0


def save_joint_head(trainer, run, pairs: int = 1 << 15, n_rays: int = 1 << 14) -> str | None:
    """End of `gridnerf train` with [visibility] enabled: write the jointly distilled head to RUN/visibility.pt
    (where `gridnerf relight` looks) and its error against a march of the final density grid on `pairs`
    held-out pairs to RUN/visibility.json. Returns a one-line summary (None when joint distillation is
    off). The Trainer's generator is left as it was."""
    import torch

    from ..visibility import SEED_OFFSET, MarchGrid, save_head

    jd = getattr(trainer, "visibility", None)
    if jd is None:
        return None
    vc = jd.cfg
    if jd.steps == 0:
        note = (f"visibility head not trained (warm-up {vc.warmup_steps} steps, trained to step "
                f"{trainer.global_step}); no {VISIBILITY_HEAD} written (run `gridnerf distill {run.path}`)")
        run.log(note)
        return note
    grid = MarchGrid.from_field(trainer.field, vc.grid_resolution or None, aabb=trainer.aabb)  # the head's box
    g_state = trainer.generator.get_state()
    try:
        rays = surface_rays(trainer, n_rays)
    finally:
        trainer.generator.set_state(g_state)
    gen = torch.Generator(device=trainer.device).manual_seed(trainer.cfg.train.seed + SEED_OFFSET + 2)
    stats = held_out_stats(jd.head, grid, rays, pairs, 2.0 * grid.step, gen)
    stats.update(steps=jd.steps, source="joint", trained_to_step=int(trainer.global_step),
                 non_finite_steps=int(jd.distiller.non_finite))
    save_head(jd.head, vc, run.path / VISIBILITY_HEAD, stats)
    run.write_json(STATS_FILE, stats)
    line = _summary(stats, None, run.path / VISIBILITY_HEAD).replace("visibility head:",
                                                                f"visibility head ({jd.steps} joint steps):")
    run.log(line)
    return line


def cmd_relight(args) -> int:
    import imageio.v3 as iio
    import numpy as np
    import torch

    from ..errors import GridNerfError
    from ..files import atomic_write_bytes
    from ..relight import head_visibility, light_orbit, march_visibility, parse_light, relight_view
    from ..resources import check_frame_count, check_frames
    from ..rundir import RunDir
    from ..visibility import MarchGrid, load_head
    from .runs import load_run, write_video

    for name, value, low in (("--intensity", args.intensity, 0.0), ("--ambient", args.ambient, 0.0),
                             ("--env-samples", args.env_samples, 1), ("--indirect", args.indirect, 0),
                             ("--max-views", args.max_views, 0), ("--orbit-light", args.orbit_light, 0),
                             ("--fps", args.fps, 1)):
        _at_least(name, value, low)
    if args.orbit_light:
        check_frame_count("--orbit-light", args.orbit_light)
    # bad input first, before the (slower) run is loaded
    light = parse_light(args.light, args.intensity, args.env_samples)
    if args.orbit_light and light.kind != "dir":
        raise GridNerfError(f"--orbit-light needs a dir:THETA,PHI light, not {args.light!r}")
    run = RunDir(args.run)
    run.require_run()
    head_path = run.path / VISIBILITY_HEAD
    if args.visibility == "head" and not head_path.is_file():
        raise GridNerfError(f"{head_path}: no visibility head: run `gridnerf distill {run.path}` (or train "
                            f"with [visibility] enabled = true), or relight with --visibility march")
    trainer = load_run(run, args.device, training_views=args.split == "train",
                       allow_non_finite=getattr(args, "allow_non_finite", False))
    _box_only(trainer, "relight")
    field = trainer.field.eval()
    if args.visibility == "head":
        vis = head_visibility(load_head(head_path, trainer.aabb, trainer.device).eval())
    else:
        vis = march_visibility(MarchGrid.from_field(field, trainer.cfg.visibility.grid_resolution or None))
    split = getattr(trainer.scene, args.split, None)
    if split is None or len(split) == 0:
        raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{args.split}' split")
    h = float(field.voxel_size().max())
    gen = torch.Generator(device=trainer.device).manual_seed(trainer.cfg.train.seed)  # indirect directions
    kw = dict(normal_h=h, bias=2.0 * h, ambient=args.ambient, background=trainer.background,
              estimator=trainer.estimator, indirect_samples=args.indirect, chunk=trainer.cfg.render.chunk,
              generator=gen)
    out_dir = run.renders / "relight"
    cams = split.cameras
    if args.orbit_light:
        check_frames("--orbit-light", args.orbit_light, cams.width, cams.height)
    made = created()  # removed again if this command fails
    made.mkdir(run.renders)
    hold(run.lock_renders())  # one writer of RUN/renders at a time (render holds it too)
    made.mkdir(out_dir)
    dev = trainer.device

    def render(i, lt):
        img = relight_view(field, cams.c2w[i].to(dev), cams.intrinsics[i].to(dev), cams.width, cams.height,
                           trainer.aabb, trainer.eval_step_size, lt, vis, **kw)
        check_finite(f"{run.path}: relit {args.split} view {i}", {"the image": img})
        return (img.cpu().numpy() * 255 + 0.5).astype(np.uint8)

    def write_png(name, img):
        atomic_write_bytes(made.file(out_dir / f"{name}.png"), iio.imwrite("<bytes>", img, extension=".png"))

    if args.orbit_light:
        theta = float(torch.rad2deg(torch.arccos(light.direction[2].clamp(-1, 1))))
        frames = []
        for k, lt in enumerate(light_orbit(theta, args.orbit_light, args.intensity)):
            frames.append(render(0, lt))
            write_png(f"light_orbit_{k:03d}", frames[-1])
        video = out_dir / "light_orbit.mp4"
        made.keep()  # the frames are written: a failing mp4 leaves them (its message points to them)
        write_video(video, frames, args.fps, frames_dir=out_dir)
        print(f"relit view 0 of {args.split} under {len(frames)} light directions ({args.visibility} visibility) "
              f"-> {out_dir}/light_orbit_*.png, {video}")
        return 0
    n = len(split) if not args.max_views else min(args.max_views, len(split))
    from .runs import view_bar

    bar = view_bar(n, f"relight {args.split}")
    try:
        for i in range(n):
            # numbered as `gridnerf render` numbers its views: dataset names are paths ("./test/r_0")
            write_png(f"{args.split}_{i:03d}", render(i, light))
            bar.update(1)
    finally:
        bar.close()  # before any error line: it must start a line of its own
    print(f"relit {n} {args.split} views under {args.light} ({args.visibility} visibility) -> {out_dir}")
    return 0


__all__ = ["register", "cmd_distill", "cmd_relight", "save_joint_head", "surface_rays", "held_out_pairs",
           "held_out_stats"]
