"""Checkpoints: everything a Trainer needs to continue bit-for-bit, saved atomically and loaded with
torch.load(weights_only=True) (a checkpoint from a stranger cannot run code).

Contents (a plain dict of tensors, numbers, strings, lists and dicts):
  format, version, field (state_dict), grid_resolution, optimizer (state_dict), global_step,
  train_seconds, generator (the Trainer's torch.Generator state), torch_rng (CPU RNG state),
  cuda_rng (list, when CUDA is initialised), estimator (state_dict or None), config (resolved TOML),
  visibility (with [visibility] enabled: the jointly distilled head, its optimiser, density snapshot and
  generator, JointDistillation.state_dict()).
"""
from __future__ import annotations

import io
import math
import warnings
from pathlib import Path

import torch
from torch import nn

from .errors import CheckpointError
from .files import atomic_write, atomic_write_bytes

FORMAT = "gridnerf-checkpoint"
VERSION = 1
REQUIRED = ("format", "version", "field", "grid_resolution", "optimizer", "global_step", "train_seconds",
            "generator", "torch_rng", "config")


# --------------------------------------------------------------------------- save

def trainer_state(trainer, train_seconds: float | None = None) -> dict:
    """The checkpoint dict of a Trainer (reads its public attributes; nothing is copied to disk here)."""
    from .configfile import dumps

    field = trainer.field
    state = {
        "format": FORMAT,
        "version": VERSION,
        "field": _to_cpu(dict(field.state_dict())),
        "grid_resolution": [int(r) for r in field.resolution],  # the lattice (a multires table is [S, F])
        "optimizer": _to_cpu(trainer.optimizer.state_dict()),
        "global_step": int(trainer.global_step),
        "train_seconds": float(trainer.train_seconds if train_seconds is None else train_seconds),
        "generator": trainer.generator.get_state().cpu(),
        "torch_rng": torch.get_rng_state(),
        "config": dumps(trainer.cfg),
        "estimator": None,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda_rng"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    est = getattr(trainer, "estimator", None)
    if est is not None and hasattr(est, "state_dict"):
        state["estimator"] = _to_cpu(est.state_dict())
        gens = getattr(est, "_generators", None)  # not (yet) part of its state_dict
        if isinstance(gens, dict) and gens:
            state["estimator_generators"] = {str(k): g.get_state().cpu() for k, g in gens.items()}
    budget = getattr(trainer, "budget", None)
    if budget is not None:
        state["budget"] = _budget_state(budget)
    vis = getattr(trainer, "visibility", None)
    if vis is not None:
        state["visibility"] = _to_cpu(vis.state_dict())
    return state


def _to_cpu(obj):
    if torch.is_tensor(obj):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def _budget_state(budget) -> dict:
    """The adaptive ray count of a SampleBudget: its state_dict() when it has one, else its plain number
    attributes and the last recorded (not yet used) sample demand."""
    if hasattr(budget, "state_dict"):
        return _to_cpu(budget.state_dict())
    event = getattr(budget, "_event", None)
    if event is not None:
        event.synchronize()
    host = getattr(budget, "_host", None)
    attrs = {k: v for k, v in vars(budget).items() if isinstance(v, (bool, int, float)) and not k.startswith("__")}
    return {"attrs": attrs, "demand": int(host.reshape(-1)[0]) if host is not None else -1}


def _load_budget(budget, st: dict) -> None:
    if hasattr(budget, "load_state_dict"):
        budget.load_state_dict(st)
        return
    for k, v in st["attrs"].items():
        setattr(budget, k, v)
    if getattr(budget, "_pending_rays", 0) and st["demand"] >= 0:
        # Use the recorded demand now, as the next step's plan would; record() then rebuilds its buffers.
        budget._host, budget._event = torch.full((1,), int(st["demand"]), dtype=torch.int64), None
        plan = getattr(budget, "plan", None) or getattr(budget, "n_rays", None)
        if plan is not None:
            plan()
    budget._host = budget._event = None
    budget._pending_rays = 0


def save_checkpoint(trainer, path: Path, train_seconds: float | None = None) -> Path:
    """Write the trainer's checkpoint to path atomically; returns path."""
    state = trainer_state(trainer, train_seconds)
    # Serialise in memory first: torch.save straight into a file on a full disk fails with a RuntimeError
    # from its zip writer, while a plain write reports ENOSPC as the OSError the CLI turns into one line.
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(Path(path), buffer.getbuffer())
    return Path(path)


# --------------------------------------------------------------------------- load

def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    # torch's weights_only refusals are long essays; the first sentence says it.
    for stop in (". ", " Please", " WeightsUnpickler"):
        i = text.find(stop)
        if 0 < i < len(text) - 1:
            text = text[:i]
            break
    return (text[:200] or type(e).__name__)


def load_checkpoint(path: Path, map_location="cpu", allow_non_finite: bool = False) -> dict:
    """The checkpoint dict at path; anything missing, truncated, corrupt or foreign -> CheckpointError, and
    so is one holding NaN/inf in a tensor (a diverged run) unless allow_non_finite."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty checkpoint file (truncated)")
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": the refusal below says enough
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for damaged or foreign files
        kind = type(e).__name__
        if isinstance(e, (EOFError,)) or "ZipArchive" in str(e) or "central directory" in str(e) \
                or "failed finding" in str(e):
            raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({_one_line(e)})") from None
        if "Weights only load failed" in str(e) or "weights_only" in str(e):
            raise CheckpointError(f"{path}: refused: the file holds objects other than tensors and plain "
                                  f"data (not a gridnerf checkpoint)") from None
        raise CheckpointError(f"{path}: not a readable checkpoint ({kind}: {_one_line(e)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a gridnerf checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {state.get('version')!r} is not supported "
                              f"(expected {VERSION})")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    res = state["grid_resolution"]
    if not (isinstance(res, (list, tuple)) and len(res) == 3 and all(isinstance(r, int) and r >= 2 for r in res)):
        raise CheckpointError(f"{path}: bad grid_resolution {res!r}")
    if not isinstance(state["field"], dict) or not state["field"]:
        raise CheckpointError(f"{path}: checkpoint has no field")
    if "grid" not in state["field"] and _method_name(state) != "nerf":  # only NeRF's field has no grid
        raise CheckpointError(f"{path}: checkpoint has no field grid")
    _check_counters(state, path)
    bad = None if allow_non_finite else _non_finite(state)
    if bad is not None:
        raise CheckpointError(f"{path}: holds NaN/inf values ({bad}; a diverged run?): refused (pass "
                              f"--allow-non-finite to load it anyway)")
    return state


MAX_STEP = 1 << 53


def _check_counters(state: dict, path: Path) -> None:
    """global_step a whole number in 0..MAX_STEP, train_seconds a finite number >= 0."""
    step, secs = state["global_step"], state["train_seconds"]
    if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step <= MAX_STEP:
        raise CheckpointError(f"{path}: global_step {step!r} is not a step count (a whole number in 0..2^53)")
    if isinstance(secs, bool) or not isinstance(secs, (int, float)) or not math.isfinite(secs) or secs < 0:
        raise CheckpointError(f"{path}: train_seconds {secs!r} is not a duration (a finite number of seconds >= 0)")


def _non_finite(obj, where: str = "") -> str | None:
    """The dotted key of the first floating-point tensor holding NaN/inf in a checkpoint dict, else None."""
    if torch.is_tensor(obj):
        return (where or "tensor") if obj.is_floating_point() and not bool(torch.isfinite(obj).all()) else None
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        bad = _non_finite(v, f"{where}.{k}" if where else str(k))
        if bad is not None:
            return bad
    return None


def _method_name(state: dict) -> str:
    """The stored config's method.name ("grid" when it names none or cannot be read)."""
    from .configfile import tomllib

    try:
        return str(tomllib.loads(str(state["config"])).get("method", {}).get("name", "grid"))
    except (tomllib.TOMLDecodeError, AttributeError):
        return "grid"


def checkpoint_config(state: dict, path: Path):
    """The Config stored in a checkpoint."""
    from .configfile import loads
    from .errors import ConfigError

    try:
        return loads(state["config"], f"{path} (stored config)")
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def _check_grid_shape(trainer, state: dict, path) -> None:
    """A dense grid must have the shape the config's resolution schedule gives at the checkpoint's step
    (upsampling happens at the start of a schedule step; a fitted box keeps that resolution along its
    longest side): an 8^3 grid under a config of 16^3 is refused."""
    grid = state["field"].get("grid")
    schedule = getattr(trainer, "resolution_schedule", None)
    if grid is None or grid.dim() != 4 or not schedule:
        return
    res = schedule[0][1]
    for s, r in schedule:
        if s < state["global_step"]:
            res = r
    shape = tuple(grid.shape[:3])
    fitted = bool(getattr(trainer.field, "fitted", False))
    if (max(shape) != res) if fitted else (shape != (res,) * 3):
        raise CheckpointError(f"{path}: holds a {'x'.join(map(str, shape))} grid, but its config's field resolution "
                              f"at step {state['global_step']} is {res} (a checkpoint of another run?)")


def restore_trainer(trainer, state: dict, path: Path | str = "checkpoint", rng: bool = True) -> None:
    """Load a checkpoint dict into a freshly built Trainer of the same config: field (grid resized to the
    saved resolution), optimizer state (same param order), step, time, estimator and, with rng, the RNG
    states (needed to continue training exactly; evaluation does not use them)."""
    field = trainer.field
    dev = trainer.device
    try:
        grid = state["field"].get("grid")  # None: a field without a grid (method.name = "nerf")
        if grid is not None and grid.dim() == 4 and tuple(grid.shape[:3]) != tuple(state["grid_resolution"]):
            raise CheckpointError(f"{path}: grid shape {tuple(grid.shape)} does not match grid_resolution "
                                  f"{state['grid_resolution']}")
        if grid is not None and tuple(grid.shape) != tuple(field.grid.shape):
            # coarse-to-fine: the grid Parameter changes shape; replace it, then re-point the optimizer.
            field.grid = nn.Parameter(torch.empty(grid.shape, dtype=field.grid.dtype, device=dev))
        field.load_state_dict(state["field"])
        _check_grid_shape(trainer, state, path)
        groups = trainer.optimizer.param_groups
        for g in groups:
            if g.get("name") == "grid":
                g["params"] = [field.grid]
        trainer.optimizer.load_state_dict(state["optimizer"])
        est = getattr(trainer, "estimator", None)
        if est is not None and state.get("estimator") is not None:
            est.load_state_dict(state["estimator"])
        elif est is not None and state.get("estimator") is None:
            raise CheckpointError(f"{path}: the config uses an occupancy estimator but the checkpoint has none")
        budget = getattr(trainer, "budget", None)
        if budget is not None and state.get("budget") is not None:
            _load_budget(budget, state["budget"])
        vis = getattr(trainer, "visibility", None)
        if vis is not None and state.get("visibility") is not None:
            vis.load_state_dict(state["visibility"])
        elif vis is not None and rng:  # resuming would restart the head silently; eval/render need no head
            raise CheckpointError(f"{path}: the config distills a visibility head but the checkpoint has none")
    except CheckpointError:
        raise
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
        raise CheckpointError(f"{path}: does not fit this config ({_one_line(e)})") from None
    trainer.global_step = int(state["global_step"])
    trainer.train_seconds = float(state["train_seconds"])
    trainer.settle_param_groups()  # the loaded groups as this trainer steps them, at this step's lr
    if not rng:
        return
    try:
        trainer.generator.set_state(state["generator"].cpu())
        torch.set_rng_state(state["torch_rng"].cpu())
        if state.get("cuda_rng") and torch.cuda.is_available():
            n = min(len(state["cuda_rng"]), torch.cuda.device_count())
            for i in range(n):
                torch.cuda.set_rng_state(state["cuda_rng"][i].cpu(), i)
        vis = getattr(trainer, "visibility", None)
        if vis is not None and (state.get("visibility") or {}).get("generator") is not None:
            vis.generator.set_state(state["visibility"]["generator"].cpu())
        gens = state.get("estimator_generators")
        est = getattr(trainer, "estimator", None)
        if gens and est is not None and hasattr(est, "_generator"):
            here = next(iter(est.buffers())).device
            for key, g_state in gens.items():
                if key == str(here):  # a generator of another device type cannot take this state
                    est._generator(here).set_state(g_state.cpu())
    except (RuntimeError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{path}: cannot restore the RNG state (saved on another device type?): "
                              f"{_one_line(e)}") from None
