"""The `gridnerf` command line: train | eval | render | export (+ subcommands plugged in by other modules).

Every user error (GridNerfError, or an OSError about a file) becomes one line on stderr,
`gridnerf: error: <message>`, and exit status 2; --debug adds the traceback. An interrupted training
run (Ctrl-C) writes a checkpoint and exits 130.

Adding a subcommand: put `register(subparsers)` in its module (it calls `subparsers.add_parser(...)` and
`set_defaults(func=handler)`, handler(args) -> int; keep heavy imports inside the handler) and list
(name, module) in PLUGINS. Modules that do not exist (yet) or have no `register` are skipped.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import math
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from .errors import ConfigError, GridNerfError

PROG = "gridnerf"

# Subcommands living in other modules: (the names they add, module with register(subparsers)).
PLUGINS: list[tuple[str, str]] = [
    ("bench", "gridnerf.bench"),
    ("inspect", "gridnerf.viz.cli"),
    ("distill relight", "gridnerf.visibility_cli"),
]

EXIT_ERROR = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`gridnerf: error: ...`) and exit 2, like our own errors."""

    def error(self, message):
        self.exit(EXIT_ERROR, f"{PROG}: error: {self.prog.split(' ', 1)[-1] + ': ' if ' ' in self.prog else ''}"
                              f"{message} (see '{self.prog} --help')\n")


class _Interrupted(Exception):
    """Raised at a step boundary after SIGINT: the trainer's state is consistent."""


# --------------------------------------------------------------------------- helpers

def _quiet_warp():
    """Keep Warp's greeting and module-load lines off the terminal (they would break the progress bar)."""
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def _check_device(name: str) -> None:
    import torch

    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r} but this torch has no CUDA device (use --device cpu)")
    if name.startswith("cuda:") and int(name[5:]) >= torch.cuda.device_count():
        raise ConfigError(f"train.device = {name!r} but there are only {torch.cuda.device_count()} CUDA devices")


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def _device_label(device) -> str:
    import torch

    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


def _control_overrides(args) -> list[str]:
    sets = []
    if getattr(args, "steps", None) is not None:
        sets.append(f"train.steps={args.steps}")
    if getattr(args, "max_seconds", None) is not None:
        sets.append(f"train.max_seconds={args.max_seconds}")
    if getattr(args, "device", None) is not None:
        sets.append(f"train.device={args.device}")
    return sets


def _with_overrides(cfg, sets: list[str]):
    from .configfile import apply_overrides, config_from_dict, config_to_dict

    return config_from_dict(apply_overrides(config_to_dict(cfg), sets)) if sets else cfg


def _scene_extra(args) -> dict:
    from .scenes import SCENES

    if args.data and args.scene:
        raise ConfigError("give --data or --scene, not both")
    if args.scene:
        if args.scene not in SCENES:
            import difflib

            close = difflib.get_close_matches(args.scene, SCENES, n=1, cutoff=0.0)
            raise ConfigError(f"--scene {args.scene!r}: not a built-in scene"
                              f"{f' (did you mean {close[0]!r}?)' if close else ''}; built-in: {', '.join(SCENES)}")
        return {"scene": {"source": args.scene}}
    if args.data:
        p = Path(args.data).expanduser()
        if not p.exists():
            raise GridNerfError(f"{p}: dataset folder not found")
        return {"scene": {"source": str(p.resolve())}}
    return {}


def _metrics(trainer, result, split: str) -> dict:
    est = getattr(trainer, "estimator", None)
    occ = 1.0
    if est is not None and hasattr(est, "occupied_fraction"):
        occ = float(est.occupied_fraction())
    return {
        "psnr": result.psnr,
        "ssim": result.ssim,
        "per_view": result.per_view,
        "steps": int(trainer.global_step),
        "train_seconds": float(trainer.train_seconds),
        "device": _device_label(trainer.device),
        "samples_per_ray": result.samples_per_ray,
        "occupied_fraction": occ,
        "split": split,
        "n_views": len(result.per_view),
        "eval_seconds": result.seconds,
        "grid_resolution": list(trainer.field.resolution),
    }


def _evaluate(trainer, run, split: str = "test", max_views: int = 0) -> dict:
    scene_split = getattr(trainer.scene, split, None)
    if scene_split is None or len(scene_split) == 0:
        raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{split}' split")
    result = trainer.evaluate(split, max_views=max_views)
    metrics = _metrics(trainer, result, split)
    run.write_json("metrics.json" if split == "test" else f"metrics_{split}.json", metrics)
    return metrics


def _scene_without_training_views(cfg):
    """For eval/render/export of a built-in scene: the same test (and val) views, but one training view
    instead of all of them (rendering a built-in scene's views is the slow part of loading it; its test
    cameras do not depend on how many training views there are). None for datasets on disk."""
    from .scenes import SCENES

    sc = cfg.scene
    if sc.source not in SCENES:
        return None
    from .scenes import load_scene

    return load_scene(sc.source, background=sc.background, resolution=sc.resolution, n_train=1,
                      n_test=sc.n_test, seed=cfg.train.seed)


def load_run(run, device: str | None = None, training_views: bool = True):
    """A Trainer rebuilt from RUN/config.toml with RUN/checkpoint.pt loaded (for eval/render/export).
    training_views=False lets a built-in scene skip rendering its training views (trainer.scene.train
    then holds a single view: do not train or sample training rays from such a Trainer)."""
    from .checkpoint import checkpoint_config, load_checkpoint, restore_trainer
    from .configfile import config_diff
    from .errors import CheckpointError
    from .rundir import RUN_CONTROL_KEYS
    from .train import Trainer

    run.require_run()
    cfg = run.read_config()
    if device:
        cfg = _with_overrides(cfg, [f"train.device={device}"])
    _check_device(cfg.train.device)
    from .train import resolve_device

    state = load_checkpoint(run.checkpoint_path, map_location=resolve_device(cfg.train.device))
    diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
    if diff:
        raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than {run.config_path} ({diff[0]})")
    _quiet_warp()
    trainer = Trainer(cfg, scene=None if training_views else _scene_without_training_views(cfg))
    restore_trainer(trainer, state, run.checkpoint_path, rng=False)
    return trainer


# --------------------------------------------------------------------------- train

def _default_out(args) -> Path:
    stem = Path(str(args.config)).stem if args.config else "default"
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_train(args) -> int:
    from .checkpoint import checkpoint_config, load_checkpoint, restore_trainer, save_checkpoint
    from .configfile import config_diff, resolve_config
    from .errors import CheckpointError
    from .progress import Progress
    from .rundir import RUN_CONTROL_KEYS, RunDir

    if args.stop_at is not None and args.stop_at <= 0:
        raise ConfigError(f"--stop-at must be > 0, not {args.stop_at}")
    if args.nproc is not None and args.nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, not {args.nproc}")
    from . import distributed

    if distributed.wants_launch(args):  # --nproc N > 1: spawn N ranks that each come back here
        return distributed.launch_cli(args)
    session = distributed.cli_session()  # None unless this process is a rank (torchrun or --nproc)
    if session is not None and session.rank != 0:
        return session.follow()  # ranks > 0 train in lockstep with rank 0 and write nothing
    run = RunDir(args.out or _default_out(args))
    extra = _scene_extra(args)
    control = _control_overrides(args)
    if args.resume and run.holds_run():
        try:
            base = run.read_config()
        except ConfigError as e:
            raise GridNerfError(f"{e} (cannot resume)") from None
        # A restated run (--config/--data/--scene) must be the same one; --set alone applies to the
        # run's own config and may change only the keys that steer it (RUN_CONTROL_KEYS).
        restated = resolve_config(args.config, args.set, extra) if (args.config or extra) else \
            _with_overrides(base, args.set)
        diff = config_diff(base, restated, ignore=RUN_CONTROL_KEYS)
        if diff:
            raise GridNerfError(f"{run.path}: already holds a different run ({diff[0]}); choose another --out")
        cfg = _with_overrides(restated, control)
    else:
        cfg = resolve_config(args.config, list(args.set) + control, extra)
    plan = run.plan_train(cfg, args.resume)
    _check_device(cfg.train.device)

    state = None
    if plan == "resume":
        state = load_checkpoint(run.checkpoint_path, map_location="cpu")
        diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
        if diff:
            raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than "
                                  f"{run.config_path} ({diff[0]})")

    _quiet_warp()
    from .train import Trainer

    # loads and checks the data: a bad dataset stops here, before RUN is touched
    trainer = (Trainer if session is None else session.trainer)(cfg)
    if state is not None:
        restore_trainer(trainer, state, run.checkpoint_path, rng=True)
    elif args.resume:
        print(f"{PROG}: nothing to resume in {run.path}; starting a new run", file=sys.stderr)
    run.create(cfg)
    tc = cfg.train
    target = tc.steps if args.stop_at is None else min(tc.steps, args.stop_at)
    run.log(f"{'resume' if state is not None else 'start'} at step {trainer.global_step} -> {target} "
            f"(schedule {tc.steps} steps) on {_device_label(trainer.device)}"
            f"{f' ({_torch_threads()} CPU threads)' if trainer.device.type == 'cpu' else ''}; scene {cfg.scene.source}")

    flag = {"sigint": False}

    def check():
        if flag["sigint"]:
            raise _Interrupted

    t_start = time.perf_counter()
    secs0 = trainer.train_seconds

    def on_step(tr):
        if tc.checkpoint_every and tr.global_step % tc.checkpoint_every == 0 and tr.global_step < target:
            save_checkpoint(tr, run.checkpoint_path, train_seconds=secs0 + time.perf_counter() - t_start)
        if tc.eval_every and tr.global_step % tc.eval_every == 0 and tr.global_step < target:
            r = tr.evaluate("test", max_views=4, with_ssim=False)
            run.log(f"step {tr.global_step} eval psnr {r.psnr:.3f} (first {len(r.per_view)} test views)")
            progress.bar.write(f"step {tr.global_step}: test PSNR {r.psnr:.2f} dB ({len(r.per_view)} views)")

    progress = Progress(trainer, target, tc.log_every, log=run.log, enable=not args.no_progress,
                        check=check, on_step=on_step)
    interrupted = False
    with _sigint_flag(flag):
        try:
            if trainer.global_step < target:
                trainer.train(steps=target, max_seconds=tc.max_seconds or None, callback=progress)
        except _Interrupted:
            interrupted = True
            trainer.train_seconds = secs0 + (time.perf_counter() - t_start)
        finally:
            progress.close()
    save_checkpoint(trainer, run.checkpoint_path)
    if interrupted:
        run.log(f"interrupted at step {trainer.global_step}; checkpoint written")
        print(f"{PROG}: interrupted at step {trainer.global_step}/{tc.steps}; checkpoint written to "
              f"{run.checkpoint_path} (continue with: {PROG} train --out {run.path} --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    run.log(f"trained to step {trainer.global_step} in {trainer.train_seconds:.2f} s; checkpoint written")
    graph = trainer.step_graph.summary() if trainer.step_graph is not None else None
    run.log(f"cuda graph: {graph}" if graph else f"cuda graph: none ({trainer.step_graph_reason})")
    m = _evaluate(trainer, run, "test")
    run.log(f"eval test psnr {m['psnr']:.3f} ssim {m['ssim']:.4f} samples/ray {m['samples_per_ray']:.1f} "
            f"({m['eval_seconds']:.1f} s)")
    print(f"step {m['steps']}/{tc.steps}: test PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} "
          f"({m['n_views']} views), train {m['train_seconds']:.1f} s on {m['device']} -> {run.path}")
    from .visibility_cli import save_joint_head

    note = save_joint_head(trainer, run)  # [visibility] enabled: RUN/visibility.pt for `gridnerf relight`
    if note:
        print(note)
    return 0


@contextlib.contextmanager
def _sigint_flag(flag: dict):
    """First Ctrl-C sets flag['sigint'] (training stops at the next step boundary); a second one
    raises KeyboardInterrupt at once. Only in the main thread (signal handlers live there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if flag["sigint"]:
            raise KeyboardInterrupt
        flag["sigint"] = True

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


# --------------------------------------------------------------------------- eval / render / export

def cmd_eval(args) -> int:
    from .rundir import RunDir

    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train")
    m = _evaluate(trainer, run, args.split, args.max_views)
    for v in m["per_view"]:
        print(f"{v['view']}: PSNR {v['psnr']:.2f} dB, SSIM {v['ssim']:.4f}")
    name = "metrics.json" if args.split == "test" else f"metrics_{args.split}.json"
    print(f"{args.split}: mean PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} over {m['n_views']} views "
          f"(step {m['steps']}) -> {run.path / name}")
    return 0


def orbit_cameras(split, aabb, frames: int, elevation_deg: float | None = None):
    """Cameras on a circle around the box centre (+Z up): radius and elevation of the split's cameras."""
    import torch

    from .scenes.analytic import look_at
    from .data.types import Cameras

    cams = split.cameras
    centre = (0.5 * (aabb[0] + aabb[1])).double().cpu()
    pos = cams.c2w[:, :3, 3].double().cpu() - centre
    radius = float(pos.norm(dim=-1).mean())
    if elevation_deg is None:
        elev = float(torch.asin((pos[:, 2] / pos.norm(dim=-1)).clamp(-1, 1)).mean())
        elev = min(max(elev, math.radians(10.0)), math.radians(60.0))
    else:
        elev = math.radians(elevation_deg)
    az = torch.arange(frames, dtype=torch.float64) * (2 * math.pi / frames)
    p = torch.stack([radius * math.cos(elev) * torch.cos(az), radius * math.cos(elev) * torch.sin(az),
                     torch.full_like(az, radius * math.sin(elev))], -1)
    c2w = look_at(p)
    c2w[:, :3, 3] += centre
    intr = cams.intrinsics[:1].repeat(frames, 1)
    return Cameras(c2w.float(), intr, cams.width, cams.height)


def write_video(path: Path, frames: list, fps: int, frames_dir=None) -> None:
    """H.264 mp4 via imageio-ffmpeg (frames: [H, W, 3] uint8), written atomically; odd sizes are padded.
    A missing or failing ffmpeg is one GridNerfError line (naming frames_dir, where the PNGs are, if given)."""
    import numpy as np

    path = Path(path)
    kept = f"; the {len(frames)} frames are in {frames_dir} as PNGs" if frames_dir is not None else ""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise GridNerfError(f"{path}: cannot write the mp4: imageio-ffmpeg is not installed (pip install "
                            f"imageio-ffmpeg){kept}") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        writer = imageio_ffmpeg.write_frames(str(tmp), (pw, ph), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                             macro_block_size=1, quality=8, ffmpeg_log_level="error")
        writer.send(None)
        for f in frames:
            if (ph, pw) != (h, w):
                f = np.pad(f, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
            writer.send(np.ascontiguousarray(f))
        writer.close()
        os.replace(tmp, path)
    except (RuntimeError, BrokenPipeError) as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        msg = " ".join(str(e).split())[:160] or type(e).__name__
        raise GridNerfError(f"{path}: ffmpeg could not write the mp4 ({msg}){kept}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def cmd_render(args) -> int:
    import imageio.v3 as iio
    import numpy as np

    from .files import atomic_write_bytes
    from .data.types import Split
    from .rundir import RunDir

    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, not {args.frames}")
    if args.fps < 1:
        raise ConfigError(f"--fps must be >= 1, not {args.fps}")
    if args.video and Path(args.video).suffix.lower() not in (".mp4", ".mov", ".mkv"):
        raise ConfigError(f"--video {args.video}: expected an .mp4 file")
    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train" and not args.orbit)
    if args.orbit:
        base = trainer.scene.test if len(trainer.scene.test) else trainer.scene.train
        cams = orbit_cameras(base, trainer.aabb, args.frames or 60, args.elevation)
        import torch

        split = Split(torch.zeros(len(cams), 0, 0, 3), cams, [f"orbit_{i:03d}" for i in range(len(cams))])
        prefix = "orbit"
    else:
        split = getattr(trainer.scene, args.split, None)
        if split is None or len(split) == 0:
            raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{args.split}' split")
        prefix = args.split
    n = len(split) if not args.max_views else min(args.max_views, len(split))
    run.renders.mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        img, _ = trainer.render_view(split, i)
        u8 = (img.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        frames.append(u8)
        atomic_write_bytes(run.renders / f"{prefix}_{i:03d}.png", iio.imwrite("<bytes>", u8, extension=".png"))
    video = Path(args.video) if args.video else (run.renders / "orbit.mp4" if args.orbit else None)
    if video is not None:
        write_video(video, frames, args.fps, frames_dir=run.renders)
    print(f"rendered {n} {prefix} views -> {run.renders}" + (f", video {video}" if video else ""))
    return 0


def cmd_export(args) -> int:
    from . import export as ex
    from .rundir import RunDir

    for p, kinds in ((args.mesh, (".ply", ".obj")), (args.grid, (".vti",))):
        if p is not None and Path(p).suffix.lower() not in kinds:
            raise ConfigError(f"{p}: expected a {' or '.join(kinds)} file")
    if args.resolution is not None and args.resolution < 2:
        raise ConfigError(f"--resolution must be >= 2, not {args.resolution}")
    run = RunDir(args.run)
    mesh_path = Path(args.mesh) if args.mesh else None
    grid_path = Path(args.grid) if args.grid else None
    if mesh_path is None and grid_path is None:
        mesh_path, grid_path = run.path / "mesh.ply", run.path / "density.vti"
    trainer = load_run(run, args.device, training_views=False)
    field = trainer.field
    grid = ex.sample_density(field, *ex.default_lattice(field, trainer.aabb, args.resolution))
    voxel = float(field.voxel_size().max())
    level = args.level
    if level is None:
        level = math.log(2.0) / voxel  # a segment one voxel long is half opaque
        peak = float(grid.density.max())
        if peak <= level:
            print(f"{PROG}: note: density peaks at {peak:.3g}, below the default level {level:.3g} "
                  f"(ln 2 / voxel); using half the peak (set --level to choose)", file=sys.stderr)
            level = 0.5 * peak
    msg = []
    if mesh_path is not None:
        mesh = ex.marching_cubes(grid, level)
        ex.color_vertices(field, mesh, trainer.device)
        mesh_path.parent.mkdir(parents=True, exist_ok=True)
        ex.write_mesh(mesh, mesh_path)
        msg.append(f"mesh {mesh_path} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, level {level:.3g})")
    if grid_path is not None:
        occ = ex.occupancy_from_density(grid.density, trainer.eval_step_size, trainer.cfg.occupancy.threshold)
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        ex.write_vti(grid_path, grid, {"density": grid.density, "occupancy": occ})
        msg.append(f"grid {grid_path} ({'x'.join(map(str, grid.density.shape))})")
    print("exported " + "; ".join(msg))
    return 0


# --------------------------------------------------------------------------- parser

def _add_train(sub, common):
    p = sub.add_parser("train", parents=[common], help="train a field (default: the built-in scene)",
                       description="Train a radiance field. With no arguments: the default preset on its "
                                   "built-in scene, into runs/default-<time>.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="PATH", help="dataset folder (Blender or instant-ngp/nerfstudio transforms)")
    src.add_argument("--scene", metavar="NAME", help="built-in procedural scene (spheres, sphere)")
    p.add_argument("--config", metavar="PRESET", help="preset name (configs/NAME.toml) or TOML path (default: default)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override a config key, e.g. --set train.batch_rays=2048 (repeatable)")
    p.add_argument("--out", metavar="RUN", help="run directory (default: runs/<preset>-<time>)")
    p.add_argument("--steps", type=int, metavar="N", help="total training steps (train.steps)")
    p.add_argument("--max-seconds", type=float, metavar="S", help="wall-clock budget of this call (train.max_seconds)")
    p.add_argument("--device", metavar="DEV", help="cpu | cuda | cuda:N | auto (train.device)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--stop-at", type=int, metavar="STEP",
                   help="pause at this global step (the schedule still spans --steps); continue with --resume")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="data-parallel processes on this host: gloo on CPU, one GPU each with nccl "
                        "(gridnerf.distributed; under torchrun the ranks come from its environment)")
    p.set_defaults(func=cmd_train)


def _add_eval(sub, common):
    p = sub.add_parser("eval", parents=[common], help="PSNR / SSIM of a run on a split -> RUN/metrics.json")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_eval)


def _add_render(sub, common):
    p = sub.add_parser("render", parents=[common], help="render views of a run -> RUN/renders/*.png [+ mp4]")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--orbit", action="store_true", help="an orbit around the scene instead of a split")
    p.add_argument("--frames", type=int, metavar="N", help="orbit frames (default 60)")
    p.add_argument("--elevation", type=float, metavar="DEG", help="orbit elevation (default: the cameras')")
    p.add_argument("--video", metavar="OUT.mp4", help="also write an mp4 (orbit default: RUN/renders/orbit.mp4)")
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_render)


def _add_export(sub, common):
    p = sub.add_parser("export", parents=[common], help="marching-cubes mesh (.ply/.obj) and density grid (.vti)")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--mesh", metavar="OUT.ply|OUT.obj")
    p.add_argument("--grid", metavar="OUT.vti", help="VTK ImageData with density and occupancy (ParaView)")
    p.add_argument("--resolution", type=int, metavar="N", help="samples per axis (default: the field's grid)")
    p.add_argument("--level", type=float, help="density iso-level (default: ln 2 / voxel size)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_export)


BUILTIN = [_add_train, _add_eval, _add_render, _add_export]


def _register_plugins(sub, common):
    """Each PLUGINS module that exists and has register(subparsers) adds its subcommands. A module that
    fails to import gets stub subcommands that report why (one line), so the rest of the CLI still works."""
    for names, module in PLUGINS:
        if all(n in sub.choices for n in names.split()):
            continue
        mod = sys.modules.get(module)
        if mod is None:
            try:
                if importlib.util.find_spec(module) is None:
                    continue
                mod = importlib.import_module(module)
            except ModuleNotFoundError as e:
                if e.name and (module == e.name or module.startswith(e.name + ".")):
                    continue  # the plugin itself is not there (yet)
                _stub(sub, names, module, e)
                continue
            except Exception as e:  # a plugin's bug or missing extra must not take the CLI down
                _stub(sub, names, module, e)
                continue
        register = getattr(mod, "register", None)
        if register is None:
            continue
        register(sub)
        for p in sub.choices.values():  # plugins take the common options after their command too
            for action in common._actions:  # what parents=[common] does
                if not any(o in p._option_string_actions for o in action.option_strings):
                    p._add_action(action)


def _stub(sub, names: str, module: str, error: Exception):
    reason = f"{type(error).__name__}: {_one_line(error)}"

    def unavailable(args):
        raise GridNerfError(f"'{args.command}' is unavailable: {module} failed to import ({reason})")

    for name in names.split():
        if name not in sub.choices:
            p = sub.add_parser(name, help=f"(unavailable: {reason})", add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=unavailable)


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks on errors")
    common.add_argument("--threads", type=int, metavar="N", default=argparse.SUPPRESS,
                        help="CPU threads for torch (default: $GRIDNERF_THREADS, else the idle cores)")
    parser = _Parser(prog=PROG, description="Voxel-grid NeRF with Warp kernels.")
    parser.add_argument("--debug", action="store_true", default=False, help="show tracebacks on errors")
    parser.add_argument("--threads", type=int, metavar="N", default=None,
                        help="CPU threads for torch (default: $GRIDNERF_THREADS, else the idle cores)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in BUILTIN:
        add(sub, common)
    _register_plugins(sub, common)
    return parser


def _set_threads(n: int | None) -> None:
    """torch intra-op threads: --threads, else $GRIDNERF_THREADS, else torch's default less the cores other
    processes keep busy (1-minute load average), at least 1. Oversubscribed OpenMP threads spin: on a busy
    2-core machine two threads made a training step 10-20x slower than one (the tensors are small)."""
    if n is None:
        env = os.environ.get("GRIDNERF_THREADS", "").strip()
        if env:
            try:
                n = int(env)
            except ValueError:
                raise ConfigError(f"GRIDNERF_THREADS must be an integer, not {env!r}") from None
    if n is not None and n < 1:
        raise ConfigError(f"--threads must be >= 1, not {n}")
    import torch

    if n is None:
        default = torch.get_num_threads()
        try:
            busy = os.getloadavg()[0]
        except (OSError, AttributeError):
            return
        n = max(1, min(default, int(round((os.cpu_count() or default) - busy))))
    torch.set_num_threads(n)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_ERROR)
        if args.command is None:  # no subcommand: train the default preset (top-level options kept)
            try:
                args = parser.parse_args(argv + ["train"])
            except SystemExit as e:
                return e.code if isinstance(e.code, int) else EXIT_ERROR
        debug = debug or getattr(args, "debug", False)
        _set_threads(getattr(args, "threads", None))
        return int(args.func(args) or 0)
    except GridNerfError as e:
        if debug:
            traceback.print_exc()
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:
        if debug:
            traceback.print_exc()
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"{PROG}: error: {where}{_one_line(e.strerror or e)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # a bug, not bad input: still one line unless --debug
        if debug:
            traceback.print_exc()
        print(f"{PROG}: internal error: {type(e).__name__}: {_one_line(e)[:300]} (rerun with --debug for "
              f"the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
