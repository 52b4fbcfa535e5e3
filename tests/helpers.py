"""Plain helpers shared by the CLI tests (`from helpers import gridnerf`: pytest puts tests/ on sys.path)."""
from __future__ import annotations

import hashlib
import io
import json
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np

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
    from gridnerf.data.procedural import fibonacci_sphere, look_at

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
