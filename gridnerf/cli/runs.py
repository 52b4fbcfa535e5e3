"""What the commands share: a trained run loaded back (`load_run`), mp4 writing, the process set-up
(torch threads, Warp's log level) and config overrides. Heavy imports stay inside the functions."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ..errors import ConfigError, GridNerfError


DRIVER_NOTICE = "Could not find or load the NVIDIA CUDA driver"


def quiet_warp() -> None:
    """Keep Warp's greeting and module-load lines off the terminal (they would break the progress bar), and
    initialise it without its native notice that a machine has no CUDA driver: the device is then the CPU
    anyway (check_device refuses CUDA without one). Warp's other native output is passed on."""
    import sys
    import tempfile

    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    if getattr(quiet_warp, "done", False):
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)  # the notice comes from C (fprintf), below sys.stderr
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode("utf-8", errors="replace")
    quiet_warp.done = True
    kept = [line for line in text.splitlines(keepends=True) if DRIVER_NOTICE not in line]
    if kept:
        sys.stderr.write("".join(kept))


def set_threads(n: int | None) -> None:
    """torch intra-op threads: --threads, else $GRIDNERF_THREADS, else torch's default less the cores other
    processes keep busy (1-minute load average), at least 1. Oversubscribed OpenMP threads spin: on a busy
    2-core machine two threads made a training step 10-20x slower than one (the tensors are small)."""
    name = "--threads"
    if n is None:
        env = os.environ.get("GRIDNERF_THREADS", "").strip()
        if env:
            name = "GRIDNERF_THREADS"
            try:
                n = int(env)
            except ValueError:
                raise ConfigError(f"GRIDNERF_THREADS must be an integer, not {env!r}") from None
    if n is not None and n < 1:
        raise ConfigError(f"{name} must be >= 1, not {n}")
    cores = os.cpu_count() or 1
    if n is not None and n > cores:  # before torch makes a pool of that many threads
        raise ConfigError(f"{name} {n}: this machine has {cores} CPU cores; choose 1 .. {cores}")
    import torch

    if n is None:
        default = torch.get_num_threads()
        try:
            busy = os.getloadavg()[0]
        except (OSError, AttributeError):
            return
        n = max(1, min(default, int(round((os.cpu_count() or default) - busy))))
    torch.set_num_threads(n)


def finite_float(text: str) -> float:
    """argparse type: a finite number (nan, inf and -inf are refused with the flag's name)."""
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, not {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, not {text!r}")
    return value


def check_finite(what: str, values: dict) -> None:
    """GridNerfError when a result (a metric, an image) is NaN/inf: never reported as a success. values:
    {name: float or tensor}; what names the result (e.g. 'RUN: test view r_3')."""
    import math

    import torch

    for name, v in values.items():
        if torch.is_tensor(v):
            ok = bool(torch.isfinite(v).all())
        elif hasattr(v, "dtype"):  # a numpy array
            import numpy as np

            ok = bool(np.isfinite(v).all())
        else:
            ok = v is None or math.isfinite(v)
        if not ok:
            raise GridNerfError(f"{what}: {name} is NaN/inf, not a result (the run's field is broken: a diverged "
                                f"or damaged checkpoint?); nothing was written for it")


def view_bar(total: int, what: str, enable: bool = True):
    """A tqdm bar over `total` views on stderr (`what`: its label, e.g. 'eval test'); .update(1) a view."""
    import sys

    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=what, unit="view", disable=not enable or total == 0, file=sys.stderr,
                leave=tty, mininterval=0.1 if tty else 2.0, dynamic_ncols=tty, ncols=None if tty else 100)


def check_device(name: str) -> None:
    """A config's train.device that this torch cannot run on is a ConfigError."""
    import torch

    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r} but this torch has no CUDA device (use --device cpu)")
    if name.startswith("cuda:") and int(name[5:]) >= torch.cuda.device_count():
        raise ConfigError(f"train.device = {name!r} but there are only {torch.cuda.device_count()} CUDA devices")


def device_label(device) -> str:
    """'cuda:0 (NVIDIA H100 ...)' or 'cpu'."""
    import torch

    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


def with_overrides(cfg, sets: list[str]):
    """cfg with `--set KEY=VALUE` overrides applied (cfg itself when there are none)."""
    from ..configfile import apply_overrides, config_from_dict, config_to_dict

    return config_from_dict(apply_overrides(config_to_dict(cfg), sets)) if sets else cfg


def _scene_without_training_views(cfg):
    """For eval/render/export of a built-in scene: the same test (and val) views, but one training view
    instead of all of them (rendering a built-in scene's views is the slow part of loading it; its test
    cameras do not depend on how many training views there are). None for datasets on disk."""
    from ..scenes import SCENES

    sc = cfg.scene
    if sc.source not in SCENES or sc.space != "box":  # other spaces are fitted to the training cameras
        return None
    from ..scenes import load_scene

    return load_scene(sc.source, background=sc.background, resolution=sc.resolution, n_train=1,
                      n_test=sc.n_test, seed=cfg.train.seed, test_resolution=sc.test_resolution)


def load_run(run, device: str | None = None, training_views: bool = True, allow_non_finite: bool = False):
    """A Trainer rebuilt from RUN/config.toml with RUN/checkpoint.pt loaded (for eval/render/export).
    training_views=False lets a built-in scene skip rendering its training views (trainer.scene.train
    then holds a single view: do not train or sample training rays from such a Trainer). A checkpoint
    holding NaN/inf is refused unless allow_non_finite (--allow-non-finite). An internal fault from here
    on logs its traceback to RUN/train.log."""
    from ..checkpoint import checkpoint_config, load_checkpoint, restore_trainer
    from ..configfile import config_diff
    from ..errors import CheckpointError
    from ..resources import check_training
    from ..rundir import RUN_CONTROL_KEYS
    from ..train import Trainer, resolve_device
    from .report import note_run_log

    run.require_run()
    note_run_log(run.log_path)
    cfg = run.read_config()
    if device:
        cfg = with_overrides(cfg, [f"train.device={device}"])
    check_device(cfg.train.device)
    state = load_checkpoint(run.checkpoint_path, map_location=resolve_device(cfg.train.device),
                            allow_non_finite=allow_non_finite)
    diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
    if diff:
        raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than {run.config_path} ({diff[0]})")
    check_training(cfg, resolve_device(cfg.train.device))  # a config.toml edited beyond the memory there is
    quiet_warp()
    trainer = Trainer(cfg, scene=None if training_views else _scene_without_training_views(cfg))
    restore_trainer(trainer, state, run.checkpoint_path, rng=False)
    return trainer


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
        msg = " ".join(str(e).replace(str(tmp), str(path)).split())[:160] or type(e).__name__
        raise GridNerfError(f"{path}: ffmpeg could not write the mp4 ({msg}){kept}") from None
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None:  # about the mp4, never its temporary file
            raise OSError(e.errno, f"{e.strerror}{kept}", str(path)) from None
        raise
