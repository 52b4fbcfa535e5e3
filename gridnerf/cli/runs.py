"""What the commands share: a trained run loaded back (`load_run`), mp4 writing, the process set-up
(torch threads, Warp's log level) and config overrides. Heavy imports stay inside the functions."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ..errors import ConfigError, GridNerfError


def quiet_warp() -> None:
    """Keep Warp's greeting and module-load lines off the terminal (they would break the progress bar)."""
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def set_threads(n: int | None) -> None:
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
    if sc.source not in SCENES:
        return None
    from ..scenes import load_scene

    return load_scene(sc.source, background=sc.background, resolution=sc.resolution, n_train=1,
                      n_test=sc.n_test, seed=cfg.train.seed)


def load_run(run, device: str | None = None, training_views: bool = True):
    """A Trainer rebuilt from RUN/config.toml with RUN/checkpoint.pt loaded (for eval/render/export).
    training_views=False lets a built-in scene skip rendering its training views (trainer.scene.train
    then holds a single view: do not train or sample training rays from such a Trainer)."""
    from ..checkpoint import checkpoint_config, load_checkpoint, restore_trainer
    from ..configfile import config_diff
    from ..errors import CheckpointError
    from ..rundir import RUN_CONTROL_KEYS
    from ..train import Trainer, resolve_device

    run.require_run()
    cfg = run.read_config()
    if device:
        cfg = with_overrides(cfg, [f"train.device={device}"])
    check_device(cfg.train.device)
    state = load_checkpoint(run.checkpoint_path, map_location=resolve_device(cfg.train.device))
    diff = config_diff(checkpoint_config(state, run.checkpoint_path), cfg, ignore=RUN_CONTROL_KEYS)
    if diff:
        raise CheckpointError(f"{run.checkpoint_path}: belongs to a different run than {run.config_path} ({diff[0]})")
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
        msg = " ".join(str(e).split())[:160] or type(e).__name__
        raise GridNerfError(f"{path}: ffmpeg could not write the mp4 ({msg}){kept}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
