"""Plain helpers shared by the tests (`from helpers import gridnerf`: pytest puts tests/ on sys.path)."""
from __future__ import annotations

import hashlib
import io
import json
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from gridnerf import cli


def load_benchmark(name: str):
    """benchmarks/NAME.py imported as a module (the folder is not a package)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def train_tiny(run: Path, steps: int) -> Path:
    """`gridnerf train --config tiny` for `steps` steps on the CPU into run (asserted to succeed)."""
    rc, _, err = gridnerf("train", "--config", "tiny", "--steps", str(steps), "--no-progress", "--device", "cpu",
                          "--out", str(run))
    assert rc == 0, err
    return run


def gridnerf(*args):
    """Run the CLI in-process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = cli.main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def snapshot(folder: Path) -> dict:
    """{relative path: sha256} of every file under folder (empty when it does not exist)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_error(result, *needles, code=2):
    """Exit status `code`, no traceback, and one `gridnerf: error:` line naming every needle."""
    rc, out, err = result
    assert rc == code, (rc, out, err)
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("gridnerf: error:")]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def write_png(path: Path, size=(8, 8), seed=0):
    """A random RGB PNG of size (width, height) at path (folders created)."""
    import imageio.v3 as iio

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def make_blender(root: Path, n_train=3, n_test=2) -> Path:
    """A tiny NeRF-Synthetic (Blender) dataset of random 8x8 images under root; frame paths like ./test/r_0."""
    from gridnerf.scenes.analytic import fibonacci_sphere, look_at

    for split, n in (("train", n_train), ("test", n_test)):
        c2w = look_at(fibonacci_sphere(n, 4.0, 0.3 if split == "test" else 0.0)).tolist()
        frames = []
        for i in range(n):
            write_png(root / split / f"r_{i}.png", seed=i + (100 if split == "test" else 0))
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w[i]})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    return root


def decode_mp4(path: Path):
    """(metadata, [H, W, 3] uint8 frames) of an mp4, decoded by imageio-ffmpeg."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = gen.__next__()
    return meta, [np.frombuffer(f, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for f in gen]


@contextmanager
def cuda_syncs_raise(enabled: bool = True):
    """Inside: a CUDA host synchronisation raises (torch's sync debug mode "error"); a no-op when not
    enabled (a CPU device). The mode is set back to "default" however the block ends."""
    if enabled:
        torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        if enabled:
            torch.cuda.set_sync_debug_mode("default")


class HostSyncGuard(TorchFunctionMode):
    """Refuse the tensor operations that read device values on the host (a CPU stand-in for
    torch.cuda.set_sync_debug_mode): item, tolist, bool/int/float/index, nonzero, numpy, boolean masks,
    and tensors built from host data (torch.tensor & co.: on CUDA a pageable host-to-device copy, which
    waits for the stream). With a list `found`, each refusal is appended to it ("host sync: ...") and the
    operation runs instead of raising."""

    REFUSED = {torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.__bool__, torch.Tensor.__int__,
               torch.Tensor.__float__, torch.Tensor.__index__, torch.Tensor.nonzero, torch.nonzero,
               torch.Tensor.numpy, torch.masked_select, torch.Tensor.masked_select,
               torch.tensor, torch.as_tensor, torch.Tensor.new_tensor}

    def __init__(self, found: list | None = None):
        super().__init__()
        self.found = found

    def __torch_function__(self, func, types, args=(), kwargs=None):
        why = None
        if func in self.REFUSED:
            why = f"host sync: {func.__name__}"
        elif func is torch.Tensor.__setitem__ and isinstance(args[2], (int, float, bool)):
            why = "host sync: a Python number written into a tensor (a host-to-device copy)"
        elif func is torch.Tensor.__getitem__:
            index = args[1] if isinstance(args[1], tuple) else (args[1],)
            if any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in index):
                why = "host sync: boolean mask indexing"
        if why is not None:
            if self.found is None:
                raise AssertionError(why)
            self.found.append(why)
        return func(*args, **(kwargs or {}))


def cpu_synchronising_calls(fn, device) -> list[str]:
    """gridnerf.bench.synchronising_calls for the CPU: run fn() under HostSyncGuard and return what it
    refused, in order."""
    found = []
    with HostSyncGuard(found):
        fn()
    return found


def tiny_config(**overrides):
    """A 20^3 field, 256 rays a step, no occupancy grid, on the CPU. Overrides: `section__key=value`, or a
    bare `key=value` for a [train] key."""
    from gridnerf.config import Config

    cfg = Config()
    cfg.field.resolution = 20
    cfg.render.step_divisions = 64
    cfg.train.batch_rays = 256
    cfg.train.device = "cpu"
    cfg.occupancy.enabled = False
    for key, value in overrides.items():
        section, name = key.split("__") if "__" in key else ("train", key)
        setattr(getattr(cfg, section), name, value)
    return cfg
