"""`gridnerf train`: a new run, or more steps of one (--resume); Ctrl-C writes a checkpoint and exits 130.
With --nproc N (or under torchrun) the ranks train together (gridnerf.cli.ranks, gridnerf.distributed)."""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from pathlib import Path

from ..errors import ConfigError, DivergedError, GridNerfError
from .report import EXIT_INTERRUPTED, PROG, hold, note_run_log
from .runs import check_device, device_label, quiet_warp, with_overrides
from .view import add_server_args, start_training_viewer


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
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (without --out: the latest run in runs/ "
                        "of this preset and data)")
    p.add_argument("--stop-at", type=int, metavar="STEP",
                   help="pause at this global step (the schedule still spans --steps); continue with --resume")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--eval-views", type=int, default=0, metavar="N",
                   help="score the first N test views at the end (default 0: all of them)")
    p.add_argument("--no-eval", action="store_true",
                   help="no evaluation at the end (metrics.json records 0 views; score later with `gridnerf eval`)")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="data-parallel processes on this host: gloo on CPU, one GPU each with nccl "
                        "(gridnerf.distributed; under torchrun the ranks come from its environment)")
    p.add_argument("--viewer", action="store_true",
                   help="serve the live web viewer while training (as `gridnerf view`; rendering takes at most "
                        "~10%% of the training time and never changes what is trained)")
    add_server_args(p, "--viewer's port (default 7007; the next free one if taken)")
    p.set_defaults(func=cmd_train)


class _Interrupted(Exception):
    """Raised at a step boundary after SIGINT: the trainer's state is consistent."""


def _default_out(args) -> Path:
    stem = Path(str(args.config)).stem if args.config else "default"
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def latest_run(preset, sets: list[str], extra: dict | None, root: Path = Path("runs")) -> Path:
    """For `train --resume` without --out: the most recently written run under root whose config is the one
    these options resolve to (the keys in RUN_CONTROL_KEYS may differ). None there: GridNerfError naming
    the runs that are."""
    from ..configfile import config_diff, resolve_config
    from ..rundir import RUN_CONTROL_KEYS, RunDir

    want = resolve_config(preset, sets, extra)
    found = []
    for folder in sorted(root.glob("*/")) if root.is_dir() else []:
        run = RunDir(folder)
        if not run.holds_run():
            continue
        try:
            cfg = run.read_config()
        except GridNerfError:
            continue
        stamp = max(p.stat().st_mtime for p in (run.config_path, run.checkpoint_path) if p.exists())
        found.append((stamp, folder, cfg))
    matches = [(stamp, folder) for stamp, folder, cfg in found if not config_diff(cfg, want, ignore=RUN_CONTROL_KEYS)]
    if matches:
        return max(matches)[1]
    what = f"--config {preset or 'default'}" + (f" on {want.scene.source}" if want.scene.source else "")
    if not found:
        raise GridNerfError(f"--resume without --out: {root}/ holds no runs to resume ({what}); "
                            f"pass --out RUN, or leave out --resume to start one")
    listed = ", ".join(f"{folder} ({cfg.scene.source})" for _, folder, cfg in sorted(found, reverse=True)[:8])
    more = f" and {len(found) - 8} more" if len(found) > 8 else ""
    raise GridNerfError(f"--resume without --out: no run in {root}/ is a {what} run; runs there: {listed}{more}; "
                        f"pass --out RUN")


def warn_cpu_size(cfg, preset) -> None:
    """On a CPU, a config sized for a GPU gets one warning line: the expected time a step and memory."""
    import torch

    from ..footprint import cpu_warning
    from ..train import resolve_device

    if resolve_device(cfg.train.device).type == "cpu":
        line = cpu_warning(cfg, torch.get_num_threads(), Path(str(preset)).stem if preset else None)
        if line:
            print(f"{PROG}: warning: {line}", file=sys.stderr)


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


def _take(run, cfg, resume: bool, plan: str) -> None:
    """Lock RUN for this process (report.hold: until the command ends), check under the lock that RUN is
    still what was planned (another writer may have finished meanwhile), then create it."""
    hold(run.lock())
    if run.plan_train(cfg, resume) != plan:
        raise GridNerfError(f"{run.path}: another process wrote a checkpoint here while this one was starting; "
                            f"run the command again")
    run.create(cfg)
    note_run_log(run.log_path)


@contextlib.contextmanager
def _on_divergence(run, kept: dict):
    """A DivergedError from training: logged, RUN/metrics.json marked `diverged`, and re-raised naming the
    checkpoint that was kept (kept['step']: the step of the one on disk, None if there is none)."""
    try:
        yield
    except DivergedError as e:
        step = kept["step"]
        keep = (f"the last finite checkpoint {run.checkpoint_path} (step {step}) is kept" if step is not None
                else "no checkpoint was written")
        run.log(f"diverged: {e}")
        run.mark_diverged(e.step, str(e), step)
        raise DivergedError(f"{e}; {keep}; {run.metrics_path} marks the run diverged", e.step) from None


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
    if args.eval_views < 0:
        raise ConfigError(f"--eval-views must be >= 0 (0 = all), not {args.eval_views}")
    if args.nproc is not None and args.nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, not {args.nproc}")
    if wants_launch(args):  # --nproc N > 1: spawn N ranks that each come back here
        return launch_train(args)
    from ..distributed.session import join_session

    session = join_session()  # None unless this process is a rank (torchrun or --nproc)
    if session is not None and session.rank != 0:
        quiet_warp()
        return session.follow()  # ranks > 0 train in lockstep with rank 0 and write nothing
    extra = source_config(args.data, args.scene)
    if args.resume and not args.out:
        args.out = str(latest_run(args.config, args.set, extra))
    run = RunDir(args.out or _default_out(args))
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
        state = load_checkpoint(run.checkpoint_path, map_location="cpu",
                                allow_non_finite=getattr(args, "allow_non_finite", False))
        diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
        if diff:
            raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than "
                                  f"{run.config_path} ({diff[0]})")

    warn_cpu_size(cfg, args.config)
    quiet_warp()
    import torch

    from ..resources import check_training
    from ..train import Trainer, resolve_device

    check_training(cfg, resolve_device(cfg.train.device))  # memory the config asks for, before any is taken
    # loads and checks the data: a bad dataset stops here, before RUN is touched
    trainer = (Trainer if session is None else session.trainer)(cfg)
    if state is not None:
        restore_trainer(trainer, state, run.checkpoint_path, rng=True)
    elif args.resume:
        print(f"{PROG}: nothing to resume in {run.path}; starting a new run", file=sys.stderr)
    _take(run, cfg, args.resume, plan)  # RUN's lock, held to the end: a second writer stops here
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
    kept = {"step": state["global_step"] if state is not None else None}  # the checkpoint on disk

    def on_step(tr):
        if tc.checkpoint_every and tr.global_step % tc.checkpoint_every == 0 and tr.global_step < target:
            tr.check_health()  # raises once diverged: a diverged state is never saved
            if tr.finite_now:
                save_checkpoint(tr, run.checkpoint_path, train_seconds=secs0 + time.perf_counter() - t_start)
                kept["step"] = tr.global_step
        if tc.eval_every and tr.global_step % tc.eval_every == 0 and tr.global_step < target:
            r = tr.evaluate("test", max_views=4, with_ssim=False)
            run.log(f"step {tr.global_step} eval psnr {r.psnr:.3f} (first {len(r.per_view)} test views)")
            progress.bar.write(f"step {tr.global_step}: test PSNR {r.psnr:.2f} dB ({len(r.per_view)} views)")
        if viewer is not None:
            viewer.on_step(tr, progress)  # lends the device for a render turn at this step boundary, if due

    viewer = start_training_viewer(args, trainer, run)  # --viewer: serves until the training loop ends
    progress = Progress(trainer, target, tc.log_every, log=run.log, enable=not args.no_progress,
                        check=check, on_step=on_step)
    interrupted = False
    with _sigint_flag(flag), _on_divergence(run, kept):
        try:
            if trainer.global_step < target:
                trainer.train(steps=target, max_seconds=tc.max_seconds or None, callback=progress)
        except _Interrupted:
            interrupted = True
            trainer.train_seconds = secs0 + (time.perf_counter() - t_start)
        finally:
            progress.close()
            if viewer is not None:
                run.log(viewer.close())
        trainer.check_health(final=True)  # raises once diverged: the checkpoint on disk stays as it was
    save_checkpoint(trainer, run.checkpoint_path)
    if interrupted:
        run.log(f"interrupted at step {trainer.global_step}; checkpoint written")
        print(f"{PROG}: interrupted at step {trainer.global_step}/{tc.steps}; checkpoint written to "
              f"{run.checkpoint_path} (continue with: {PROG} train --out {run.path} --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    run.log(f"trained to step {trainer.global_step} in {trainer.train_seconds:.2f} s; checkpoint written")
    graph = trainer.step_graph.summary() if trainer.step_graph is not None else None
    run.log(f"cuda graph: {graph}" if graph else f"cuda graph: none ({trainer.step_graph_reason})")
    from .render import evaluate_split, skipped_evaluation
    from .visibility import save_joint_head

    if args.no_eval:
        m = skipped_evaluation(trainer, run)
        print(f"step {m['steps']}/{tc.steps}: not evaluated (--no-eval; later: {PROG} eval {run.path}), train "
              f"{m['train_seconds']:.1f} s on {m['device']} -> {run.path}")
    else:
        m = evaluate_split(trainer, run, "test", args.eval_views, progress=not args.no_progress)
        run.log(f"eval test psnr {m['psnr']:.3f} ssim {m['ssim']:.4f} samples/ray {m['samples_per_ray']:.1f} "
                f"({m['n_views']} of {m['views_total']} views, {m['eval_seconds']:.1f} s)")
        views = f"{m['n_views']}" + (f" of {m['views_total']}" if m["n_views"] < m["views_total"] else "")
        print(f"step {m['steps']}/{tc.steps}: test PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} "
              f"({views} views), train {m['train_seconds']:.1f} s on {m['device']} -> {run.path}")
    note = save_joint_head(trainer, run)  # [visibility] enabled: RUN/visibility.pt for `gridnerf relight`
    if note:
        print(note)
    return 0
