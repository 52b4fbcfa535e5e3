"""`gridnerf train`: a new run, or more steps of one (--resume); Ctrl-C writes a checkpoint and exits 130.
With --nproc N (or under torchrun) the ranks train together (gridnerf.cli.ranks, gridnerf.distributed)."""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from pathlib import Path

from ..errors import ConfigError, GridNerfError
from .report import EXIT_INTERRUPTED, PROG
from .runs import check_device, device_label, quiet_warp, with_overrides


def register(sub, common) -> None:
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


class _Interrupted(Exception):
    """Raised at a step boundary after SIGINT: the trainer's state is consistent."""


def _default_out(args) -> Path:
    stem = Path(str(args.config)).stem if args.config else "default"
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def _control_overrides(args) -> list[str]:
    sets = []
    if getattr(args, "steps", None) is not None:
        sets.append(f"train.steps={args.steps}")
    if getattr(args, "max_seconds", None) is not None:
        sets.append(f"train.max_seconds={args.max_seconds}")
    if getattr(args, "device", None) is not None:
        sets.append(f"train.device={args.device}")
    return sets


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


def cmd_train(args) -> int:
    from ..checkpoint import checkpoint_config, load_checkpoint, restore_trainer, save_checkpoint
    from ..configfile import config_diff, resolve_config
    from ..errors import CheckpointError
    from ..progress import Progress
    from ..rundir import RUN_CONTROL_KEYS, RunDir
    from ..scenes.source import source_config
    from .ranks import launch_train, wants_launch

    if args.stop_at is not None and args.stop_at <= 0:
        raise ConfigError(f"--stop-at must be > 0, not {args.stop_at}")
    if args.nproc is not None and args.nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, not {args.nproc}")
    if wants_launch(args):  # --nproc N > 1: spawn N ranks that each come back here
        return launch_train(args)
    from ..distributed.session import join_session

    session = join_session()  # None unless this process is a rank (torchrun or --nproc)
    if session is not None and session.rank != 0:
        quiet_warp()
        return session.follow()  # ranks > 0 train in lockstep with rank 0 and write nothing
    run = RunDir(args.out or _default_out(args))
    extra = source_config(args.data, args.scene)
    control = _control_overrides(args)
    if args.resume and run.holds_run():
        try:
            base = run.read_config()
        except ConfigError as e:
            raise GridNerfError(f"{e} (cannot resume)") from None
        # A restated run (--config/--data/--scene) must be the same one; --set alone applies to the
        # run's own config and may change only the keys that steer it (RUN_CONTROL_KEYS).
        restated = resolve_config(args.config, args.set, extra) if (args.config or extra) else \
            with_overrides(base, args.set)
        diff = config_diff(base, restated, ignore=RUN_CONTROL_KEYS)
        if diff:
            raise GridNerfError(f"{run.path}: already holds a different run ({diff[0]}); choose another --out")
        cfg = with_overrides(restated, control)
    else:
        cfg = resolve_config(args.config, list(args.set) + control, extra)
    plan = run.plan_train(cfg, args.resume)
    check_device(cfg.train.device)

    state = None
    if plan == "resume":
        state = load_checkpoint(run.checkpoint_path, map_location="cpu")
        diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
        if diff:
            raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than "
                                  f"{run.config_path} ({diff[0]})")

    quiet_warp()
    import torch

    from ..train import Trainer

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
            f"(schedule {tc.steps} steps) on {device_label(trainer.device)}"
            f"{f' ({torch.get_num_threads()} CPU threads)' if trainer.device.type == 'cpu' else ''}; "
            f"scene {cfg.scene.source}")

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
    from .render import evaluate_split
    from .visibility import save_joint_head

    m = evaluate_split(trainer, run, "test")
    run.log(f"eval test psnr {m['psnr']:.3f} ssim {m['ssim']:.4f} samples/ray {m['samples_per_ray']:.1f} "
            f"({m['eval_seconds']:.1f} s)")
    print(f"step {m['steps']}/{tc.steps}: test PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} "
          f"({m['n_views']} views), train {m['train_seconds']:.1f} s on {m['device']} -> {run.path}")
    note = save_joint_head(trainer, run)  # [visibility] enabled: RUN/visibility.pt for `gridnerf relight`
    if note:
        print(note)
    return 0
