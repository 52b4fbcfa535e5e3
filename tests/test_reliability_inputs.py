"""Issue 18, inputs: non-finite flags (item 3), cameras (4), every dataset file (5), resources bounded
before anything is allocated or written (6), messages a user can act on (8), decompression bombs and
`--nproc 2` (9). Each bad input: exit 2, one line naming the input and what is allowed, nothing written."""
from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import pytest

from gridnerf.data import load_dataset
from gridnerf.errors import ConfigError, DataError

from helpers import assert_error, gridnerf, make_blender, snapshot

pytestmark = pytest.mark.usefixtures("one_cli_thread")

TINY = ["--config", "tiny", "--no-progress"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    rc, out, err = gridnerf("train", *TINY, "--set", "scene.n_train=4", "--steps", "10", "--out", run)
    assert rc == 0, err
    return run


@pytest.fixture
def run(tiny_run, tmp_path):
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


def finishes(fn, seconds: float = 30.0):
    """fn() in a thread that must end within `seconds` (nothing may block); its exception or result."""
    box = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            box["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"{fn} blocked for {seconds} s"
    return box.get("error", box.get("result"))


# --------------------------------------------------------------------------- item 3: non-finite flags

@pytest.mark.parametrize("argv,needle", [
    (["render", "RUN", "--orbit", "--elevation", "nan"], "--elevation"),
    (["render", "RUN", "--orbit", "--elevation", "inf"], "--elevation"),
    (["relight", "RUN", "--light", "dir:45,30", "--intensity", "nan"], "--intensity"),
    (["relight", "RUN", "--light", "dir:45,30", "--intensity", "inf"], "--intensity"),
    (["relight", "RUN", "--light", "dir:45,30", "--ambient", "nan"], "--ambient"),
    (["relight", "RUN", "--light", "dir:nan,30"], "finite numbers"),
    (["relight", "RUN", "--light", "point:0,inf,0"], "finite numbers"),
    (["export", "RUN", "--level", "nan"], "--level"),
    (["train", *TINY, "--max-seconds", "nan"], "train.max_seconds"),
    (["train", *TINY, "--set", "train.lr_grid=nan"], "'train.lr_grid' must be finite"),
    (["train", *TINY, "--set", "train.lr_mlp=inf"], "'train.lr_mlp' must be finite"),
    (["train", *TINY, "--set", "field.init_scale=-inf"], "'field.init_scale' must be finite"),
    (["train", *TINY, "--set", "occupancy.threshold=nan"], "'occupancy.threshold' must be finite"),
    (["train", *TINY, "--set", "visibility.probe_spacing=nan"], "'visibility.probe_spacing' must be finite"),
])
def test_non_finite_flags_are_refused_up_front(run, argv, needle):
    before = snapshot(run)
    argv = [run if a == "RUN" else a for a in argv] + (["--out", run.parent / "new"] if argv[0] == "train" else [])
    assert_error(gridnerf(*argv), needle)
    assert snapshot(run) == before and not (run.parent / "new").exists()


# --------------------------------------------------------------------------- item 4: cameras

def _edit_json(root: Path, split: str, edit) -> Path:
    path = root / f"transforms_{split}.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    return path


def _frame(i, key, value):
    def edit(meta):
        meta["frames"][i][key] = value(meta["frames"][i][key]) if callable(value) else value
    return edit


def _scale(k):
    return lambda m: [[k * v if c < 3 and r < 3 else v for c, v in enumerate(row)] for r, row in enumerate(m)]


def _shear(m):
    m = [list(r) for r in m]
    m[0][1] += 0.2
    return m


@pytest.mark.parametrize("edit,needle", [
    (_frame(1, "transform_matrix", lambda m: [[1e300, *r[1:]] if i == 0 else r for i, r in enumerate(m)]),
     "beyond float32's range"),
    (_frame(1, "transform_matrix", _scale(2.0)), "not orthonormal"),
    (_frame(1, "transform_matrix", _shear), "tolerance 0.001"),
    (lambda meta: meta.update(camera_angle_x=0.0), "'camera_angle_x' must be a finite positive number"),
    (lambda meta: meta.update(camera_angle_x=-0.5), "'camera_angle_x' must be a finite positive number"),
    (lambda meta: meta.update(camera_angle_x=1e-300), "intrinsics fx=inf"),
])
def test_blender_cameras_are_checked_in_every_split(tmp_path, edit, needle):
    root = make_blender(tmp_path / "scene")
    path = _edit_json(root, "test", edit)
    with pytest.raises(DataError) as e:
        load_dataset(root)
    assert str(e.value).startswith(f"{path}:") and needle in str(e.value), str(e.value)
    if "transform_matrix" in needle or "orthonormal" in needle or "float32" in needle or "tolerance" in needle:
        assert "frame 1 (./test/r_1)" in str(e.value)


def _nerfstudio(root: Path) -> Path:
    """The tiny Blender scene's frames as one instant-ngp transforms.json (fl_x, w, h per file)."""
    frames = []
    for split in ("train", "test"):
        frames += json.loads((root / f"transforms_{split}.json").read_text())["frames"]
    meta = {"fl_x": 10.0, "fl_y": 10.0, "w": 8, "h": 8, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    for split in ("train", "test"):
        (root / f"transforms_{split}.json").unlink()
    return root / "transforms.json"


@pytest.mark.parametrize("key,value,needle", [
    ("fl_x", 0.0, "'fl_x' must be a finite positive number"),
    ("fl_x", -5.0, "'fl_x' must be a finite positive number"),
    ("fl_x", 1e300, "float32: below"),
    ("fl_y", 1e-300, "intrinsics"),
    ("w", 0, "'w' must be a finite positive number"),
    ("h", -8, "'h' must be a finite positive number"),
])
def test_nerfstudio_intrinsics_are_checked(tmp_path, key, value, needle):
    path = _nerfstudio(make_blender(tmp_path / "scene"))
    meta = json.loads(path.read_text())
    meta[key] = value
    path.write_text(json.dumps(meta))
    with pytest.raises(DataError) as e:
        load_dataset(path.parent)
    assert str(e.value).startswith(f"{path}:") and needle in str(e.value), str(e.value)


def test_bad_camera_is_exit_2_from_the_cli(tmp_path):
    root = make_blender(tmp_path / "scene")
    _edit_json(root, "test", _frame(0, "transform_matrix", _scale(3.0)))
    out = tmp_path / "run"
    assert_error(gridnerf("train", *TINY, "--data", root, "--out", out), "transforms_test.json", "not orthonormal")
    assert not out.exists()


# --------------------------------------------------------------------------- item 5: every dataset file

def _symlink_dev_zero(p: Path):
    p.unlink(missing_ok=True)
    p.symlink_to("/dev/zero")


def _fifo(p: Path):
    p.unlink(missing_ok=True)
    os.mkfifo(p)


def _directory(p: Path):
    p.unlink(missing_ok=True)
    p.mkdir()


def _huge(p: Path):
    with open(p, "ab") as f:  # sparse: 300 MB that take no disk and are never read
        f.truncate(300 << 20)


FILES = {"/dev/zero": (_symlink_dev_zero, "is a character device, not a regular file"),
         "fifo": (_fifo, "is a FIFO (named pipe), not a regular file"),
         "directory": (_directory, "is a directory, not a regular file"),
         "huge": (_huge, "over the 256 MB limit")}


@pytest.mark.parametrize("split", ["test", "val"])
@pytest.mark.parametrize("kind", sorted(FILES))
def test_every_transforms_file_is_checked_and_nothing_blocks(tmp_path, split, kind):
    root = make_blender(tmp_path / "scene")
    path = root / f"transforms_{split}.json"
    if split == "val":
        shutil.copy(root / "transforms_test.json", path)
    make, needle = FILES[kind]
    make(path)
    error = finishes(lambda: load_dataset(root))
    assert isinstance(error, DataError), error
    assert str(error).startswith(f"{path}:") and needle in str(error), str(error)
    if kind == "huge":
        assert "256 MB" in str(error)


@pytest.mark.parametrize("kind", ["/dev/zero", "fifo"])
def test_image_that_is_not_a_regular_file(tmp_path, kind):
    root = make_blender(tmp_path / "scene")
    img = root / "test" / "r_1.png"
    FILES[kind][0](img)
    error = finishes(lambda: load_dataset(root))
    assert isinstance(error, DataError) and str(error).startswith(f"{img}:") and "not a regular file" in str(error)


def test_poses_bounds_and_config_fifos_do_not_block(tmp_path):
    scene = tmp_path / "llff"
    scene.mkdir()
    os.mkfifo(scene / "poses_bounds.npy")
    from gridnerf.data.llff import read_poses_bounds

    error = finishes(lambda: read_poses_bounds(scene / "poses_bounds.npy"))
    assert isinstance(error, DataError) and "FIFO" in str(error), error
    toml = tmp_path / "preset.toml"
    os.mkfifo(toml)
    from gridnerf.configfile import read_config

    error = finishes(lambda: read_config(toml))
    assert isinstance(error, ConfigError), error


# --------------------------------------------------------------------------- item 6: resources

GB = 1 << 30


@pytest.fixture
def sixteen_gb(monkeypatch):
    """Every device has 16 GB free, whatever this machine has: the limits do not depend on it."""
    import gridnerf.resources as res

    monkeypatch.setattr(res, "free_bytes", lambda device: 16 * GB)


@pytest.mark.parametrize("sets,needle", [
    (["field.resolution=4096"], "'field.resolution' = 4096 needs about"),
    (["train.batch_rays=2000000000"], "'train.batch_rays' = 2000000000 needs about"),
    (["occupancy.enabled=false", "train.batch_rays=10000000"], "'train.batch_rays' = 10000000"),
    (["visibility.enabled=true", "visibility.resolution=2048"], "'visibility.resolution' = 2048"),
])
def test_training_memory_is_bounded_before_allocating(tmp_path, sixteen_gb, sets, needle):
    out = tmp_path / "a" / "run"
    line = assert_error(gridnerf("train", *TINY, *[x for s in sets for x in ("--set", s)], "--out", out), needle,
                        "of free memory on cpu", "fits")
    assert "16.0 GB" in line or "17.2 GB" in line
    assert not (tmp_path / "a").exists()  # nothing made


def test_largest_fitting_value_is_named(sixteen_gb):
    from gridnerf.configfile import resolve_config
    from gridnerf.resources import check_training, training_needs

    cfg = resolve_config("tiny", ["field.resolution=4096"])
    with pytest.raises(ConfigError) as e:
        check_training(cfg, "cpu")
    best = int(str(e.value).rsplit("at most ", 1)[1].split()[0])
    fits = lambda r: sum(n.nbytes for n in training_needs(resolve_config("tiny", [f"field.resolution={r}"])))
    assert fits(best) <= 16 * GB < fits(best + 1)
    check_training(resolve_config("tiny"), "cpu")  # the preset itself fits
    check_training(resolve_config("default"), "cpu")


@pytest.mark.parametrize("key,value,rule", [
    ("visibility.batch", 0, ">= 1"), ("visibility.layers", -1, ">= 0"), ("visibility.every", 0, ">= 1"),
    ("visibility.resolution", 1, ">= 2"), ("visibility.uniform_fraction", 1.5, "in [0, 1]"),
    ("train.log_every", 0, ">= 1"), ("occupancy.update_every", 0, ">= 1"),
])
def test_config_ranges(tmp_path, key, value, rule):
    out = tmp_path / "run"
    assert_error(gridnerf("train", *TINY, "--set", f"{key}={value}", "--out", out), f"'{key}' must be {rule}")
    assert not out.exists()


@pytest.mark.parametrize("argv,needle", [
    (["export", "RUN", "--resolution", "100000"], "'--resolution' = 100000 needs about"),
    (["render", "RUN", "--orbit", "--frames", "10000000"], "--frames 10000000: at most 100000 frames"),
    (["render", "RUN", "--orbit", "--frames", "99000"], "'--frames' = 99000 needs about"),
    (["relight", "RUN", "--light", "dir:45,30", "--visibility", "march", "--orbit-light", "10000000"],
     "--orbit-light 10000000: at most"),
    (["eval", "RUN", "--threads", "100000"], "--threads 100000: this machine has"),
    (["distill", "RUN", "--grid-resolution", "100000"], "'--grid-resolution' = 100000 needs about"),
    (["distill", "RUN", "--batch", "1000000000"], "'--batch' = 1000000000 needs about"),
])
def test_command_sizes_are_bounded_before_allocating(run, sixteen_gb, monkeypatch, argv, needle):
    import gridnerf.resources as res

    if "99000" in argv:  # within the frame cap: refused by its memory (99000 frames of 32x32 -> 16 GB free)
        monkeypatch.setattr(res, "free_bytes", lambda device: 100 << 20)
    before = snapshot(run)
    assert_error(gridnerf(*[run if a == "RUN" else a for a in argv]), needle)
    assert snapshot(run) == before and not (run / "renders").exists()


# --------------------------------------------------------------------------- item 8: messages

def test_full_disk_names_the_file_and_the_bytes_not_the_temporary_file(tmp_path, monkeypatch):
    from gridnerf.files import atomic_write_bytes

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    target = tmp_path / "checkpoint.pt"
    with pytest.raises(OSError) as e:
        atomic_write_bytes(target, b"x" * 12345)
    assert e.value.filename == str(target)
    assert "No space left on device (writing 12,345 bytes;" in e.value.strerror and "bytes free there" in e.value.strerror
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone


def test_full_disk_from_the_cli_is_one_line_without_temporary_names(tiny_run):
    from test_reliability import _train_on_full_disk, tmpfs

    with tmpfs("4m") as disk:
        run, before, result = _train_on_full_disk(tiny_run, disk)
        line = assert_error(result, f"{run / 'checkpoint.pt'}: No space left on device (writing ", "bytes free there")
        assert ".tmp" not in line


@pytest.mark.parametrize("content,needle", [
    (b"", "empty file (0 bytes"),
    (b"this is not a png at all", "cannot read image"),
    (b"\x89PNG\r\n\x1a\n" + b"\0" * 40, "cannot read image"),
])
def test_unreadable_or_empty_png_names_the_file_and_what_was_expected(tmp_path, content, needle):
    root = make_blender(tmp_path / "scene")
    img = root / "train" / "r_2.png"
    img.write_bytes(content)
    out = tmp_path / "run"
    line = assert_error(gridnerf("train", *TINY, "--data", root, "--out", out), f"{img}: ", needle,
                        "expected a PNG, JPEG or EXR image")
    assert "frame 2 of transforms_train.json" in line
    assert not out.exists()


# --------------------------------------------------------------------------- item 9: bombs, --nproc 2

def _png(path: Path, width: int, height: int) -> Path:
    """A valid 1-bit grayscale PNG of width x height, all black: a few KB that decode to width * height
    pixels (as float32 RGB, 12 bytes each)."""
    row = b"\0" + b"\0" * ((width + 7) // 8)
    comp = zlib.compressobj(9)
    data = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()

    def chunk(kind, payload):
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b""))
    return path


def test_decompression_bomb_is_refused_by_its_pixel_count(tmp_path):
    from gridnerf.data.blender import MAX_PIXELS

    root = make_blender(tmp_path / "scene")
    img = _png(root / "train" / "r_0.png", 13_000, 13_000)  # 169 M pixels: 2.0 GB as float32 RGB
    assert img.stat().st_size < 64_000
    error = finishes(lambda: load_dataset(root), 10)
    assert isinstance(error, DataError) and str(error).startswith(f"{img}:"), error
    assert "13000x13000" in str(error) and f"{MAX_PIXELS:,}" in str(error) and "decompression bomb" in str(error)


def test_environment_map_bombs_are_refused(tmp_path):
    from gridnerf.errors import GridNerfError
    from gridnerf.relight.lights import load_env_map

    png = _png(tmp_path / "env.png", 13_000, 13_000)
    with pytest.raises(GridNerfError, match="decompression bomb"):
        load_env_map(png)
    hdr = tmp_path / "env.hdr"
    hdr.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 100000 +X 100000\n" + b"\0" * 64)
    with pytest.raises(GridNerfError, match="100000x100000 = 10,000,000,000 pixels"):
        load_env_map(hdr)


@pytest.mark.slow
def test_nproc_2_leaves_no_leaked_semaphores(tmp_path):
    env = dict(os.environ, GRIDNERF_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "gridnerf", "train", *TINY, "--nproc", "2", "--steps", "4",
                        "--out", str(tmp_path / "run")], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "leaked semaphore" not in r.stderr and "resource_tracker" not in r.stderr, r.stderr
