"""Run directories: RUN/{config.toml, checkpoint.pt, metrics.json, renders/, train.log}.

Scheme: the caller validates everything (config, data, device) first and only then calls
`RunDir.create`, so bad input never leaves a folder behind. Every file is written atomically (tmp file
in the same folder + rename). A folder that already holds a run is never reused for a new run: with
--resume it must hold the same run (the keys in RUN_CONTROL_KEYS may differ), without --resume it is
refused. A folder that is not empty and holds no run is refused as well.

One writer at a time: a command that writes into RUN (train, distill) holds RUN/.lock, one that writes
into RUN/renders (render, relight) holds RUN/renders/.lock (files.DirLock, for the life of the command);
a second writer is refused with the holder's pid. Folders a command made for its lock are removed again
when it fails to get it.
"""
from __future__ import annotations

import itertools
import json
import math
import os
import time
from pathlib import Path

from .config import Config
from .configfile import config_diff, read_config, save_config
from .files import LOCK_NAME, DirLock, LockHeld, atomic_write_bytes
from .errors import ConfigError, GridNerfError

CONFIG = "config.toml"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.json"
LOG = "train.log"
RENDERS = "renders"
VISIBILITY_HEAD = "visibility.pt"  # the distilled NeRV head (gridnerf distill, joint training)

# Keys that steer a run without changing what it is: a resumed run may change them (how a step or a render
# executes: a CUDA graph, the rendering MLPs' precision, rendering rounds, as the chunk and the device).
RUN_CONTROL_KEYS = ("train.steps", "train.max_seconds", "train.device", "train.log_every", "train.eval_every",
                    "train.checkpoint_every", "render.chunk", "render.chunk_samples", "render.mlp_dtype",
                    "render.round_samples", "train.cuda_graph", "occupancy.march_segments")


class RunDir:
    def __init__(self, path):
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS

    @property
    def log_path(self) -> Path:
        return self.path / LOG

    @property
    def renders(self) -> Path:
        return self.path / RENDERS

    def __str__(self) -> str:
        return str(self.path)

    # ------------------------------------------------------------------ state

    def holds_run(self) -> bool:
        return self.config_path.is_file()

    def has_checkpoint(self) -> bool:
        return self.checkpoint_path.is_file()

    def read_config(self) -> Config:
        return read_config(self.config_path)

    def require_run(self) -> "RunDir":
        """For eval/render/export: the folder must hold a config and a checkpoint."""
        if not self.path.exists():
            raise GridNerfError(f"{self.path}: run directory not found")
        if not self.path.is_dir():
            raise GridNerfError(f"{self.path}: not a directory")
        if not self.holds_run():
            raise GridNerfError(f"{self.path}: not a gridnerf run directory (no {CONFIG})")
        return self

    def plan_train(self, cfg: Config, resume: bool) -> str:
        """'new' or 'resume' for `train --out self [--resume]` with resolved config cfg; refuses (raises)
        when the folder cannot take this run. Creates nothing."""
        p = self.path
        if p.exists() and not p.is_dir():
            raise GridNerfError(f"{p}: exists and is not a directory; choose another --out")
        if not p.exists() or not any(c.name != LOCK_NAME for c in p.iterdir()):
            return "new"
        self._refuse_if_being_written()
        if not self.holds_run():
            raise GridNerfError(f"{p}: not empty and not a gridnerf run (no {CONFIG}); choose another --out")
        try:
            old = self.read_config()
        except ConfigError as e:
            raise GridNerfError(f"{e} (the run directory's config is damaged; choose another --out)") from None
        diff = config_diff(old, cfg, ignore=RUN_CONTROL_KEYS if resume else ())
        if diff:
            more = f" and {len(diff) - 1} more" if len(diff) > 1 else ""
            raise GridNerfError(f"{p}: already holds a different run ({diff[0]}{more}); choose another --out")
        if not resume:
            raise GridNerfError(f"{p}: already holds this run; pass --resume to continue it or choose another --out")
        return "resume" if self.has_checkpoint() else "new"

    def _refuse_if_being_written(self) -> None:
        """GridNerfError 'RUN is being written by pid N (started ...)' when another live process holds RUN's
        lock: that, not what the folder holds so far, is why a second writer must stop (a run being made
        looks complete or half-made depending on the moment)."""
        held = DirLock(self.path).holder()
        if held is not None and held[0] != os.getpid():
            raise GridNerfError(str(LockHeld(self.path, *held)))

    # ------------------------------------------------------------------ writing

    def lock(self) -> DirLock:
        """Take RUN's write lock (the folder and its parents are made first when missing, and removed
        again if the lock cannot be had). GridNerfError 'RUN is being written by pid N (started ...)'
        when a live process holds it; the returned lock's `stale` is set when a dead one's was taken over."""
        return _lock_folder(self.path)

    def lock_renders(self) -> DirLock:
        """Take RUN/renders' write lock (render, relight), as lock() does for RUN."""
        return _lock_folder(self.renders)

    def create(self, cfg: Config) -> "RunDir":
        """Make the folder (parents too) and write the resolved config. Call after all validation."""
        self.path.mkdir(parents=True, exist_ok=True)
        save_config(cfg, self.config_path)
        return self

    def update_config(self, cfg: Config) -> None:
        save_config(cfg, self.config_path)

    def log(self, line: str) -> None:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(f"{stamp} {line}\n")

    def write_json(self, name: str, data: dict) -> Path:
        path = self.path / name
        atomic_write_bytes(path, (json.dumps(_finite(data), indent=2) + "\n").encode("utf-8"))
        return path

    def mark_diverged(self, step: int, cause: str, checkpoint_step: int | None) -> Path:
        """RUN/metrics.json with `diverged` set (its earlier content kept: it describes the checkpoint
        that was kept, if any): {"diverged": {"step", "cause", "checkpoint_step"}}."""
        try:
            old = self.read_metrics() if self.metrics_path.is_file() else {}
        except GridNerfError:
            old = {}
        old = old if isinstance(old, dict) else {}
        old["diverged"] = {"step": int(step), "cause": cause, "checkpoint_step": checkpoint_step}
        return self.write_json(METRICS, old)

    def read_metrics(self) -> dict:
        try:
            return json.loads(self.metrics_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise GridNerfError(f"{self.metrics_path}: not found") from None
        except (OSError, json.JSONDecodeError) as e:
            raise GridNerfError(f"{self.metrics_path}: unreadable ({e})") from None


def _lock_folder(folder: Path) -> DirLock:
    made = list(itertools.takewhile(lambda p: not p.exists(), [folder, *folder.parents]))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        return DirLock(folder).acquire()
    except (LockHeld, OSError) as e:
        for p in made:  # only what this call made, innermost first; never a folder that was there
            try:
                p.rmdir()
            except OSError:
                break
        if isinstance(e, LockHeld):
            raise GridNerfError(str(e)) from None
        raise OSError(e.errno, e.strerror, str(folder)) from None  # names the folder, not its lock file


def _finite(obj):
    """JSON has no NaN/inf: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
