"""`gridnerf distill` and `gridnerf relight` end to end on the tiny preset (CPU, in-process like
tests/test_cli.py): train -> distill -> relight under directional, point and environment lights, march
shadows, a light orbit video, joint distillation during `gridnerf train`, and one-line errors."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import assert_error, decode_mp4, gridnerf, make_blender, snapshot

TINY = ["--config", "tiny", "--no-progress"]
DISTILL = ["--steps", "40", "--batch", "512", "--eval-pairs", "2000"]


pytestmark = pytest.mark.usefixtures("one_cli_thread")


def read_png(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    """A tiny run with no visibility head."""
    run = tmp_path_factory.mktemp("runs") / "tiny"
    rc, out, err = gridnerf("train", *TINY, "--out", run)
    assert rc == 0, err
    assert not (run / "visibility.pt").exists() and "visibility head" not in out
    return run


@pytest.fixture(scope="module")
def distilled(plain_run, tmp_path_factory):
    """plain_run + `gridnerf distill`: (run, stdout of distill)."""
    run = tmp_path_factory.mktemp("runs") / "distilled"
    shutil.copytree(plain_run, run)
    rc, out, err = gridnerf("distill", run, *DISTILL)
    assert rc == 0, err
    return run, out


@pytest.fixture
def run(distilled, tmp_path):
    """A private copy of the distilled run (relight writes into RUN/renders)."""
    dest = tmp_path / "run"
    shutil.copytree(distilled[0], dest)
    return dest


def relit(run: Path) -> dict:
    return {p.name: read_png(p) for p in sorted((run / "renders" / "relight").glob("*.png"))}


# --------------------------------------------------------------------------- distill

def test_distill_writes_the_head_and_prints_its_metrics(distilled):
    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir
    from gridnerf.visibility import load_head

    run, out = distilled
    assert "mean |dV|" in out and "voxels" in out and str(run / "visibility.pt") in out
    stats = json.loads((run / "visibility.json").read_text())
    assert stats["source"] == "distill" and stats["steps"] == 40 and stats["n"] == 2000
    assert 0 <= stats["mean_abs_v"] < 0.3 and 0 <= stats["median_abs_d_voxels"] < 3.0, stats
    assert f"{stats['mean_abs_v']:.4f}" in out
    tr = load_run(RunDir(run), training_views=False)
    head = load_head(run / "visibility.pt", tr.aabb)
    v, d = head(torch.zeros(4, 3), torch.nn.functional.normalize(torch.randn(4, 3), dim=-1))
    assert v.shape == (4,) and torch.isfinite(d).all()


# --------------------------------------------------------------------------- relight

def test_relight_directional_with_head_and_march(run):
    rc, out, err = gridnerf("relight", run, "--light", "dir:45,30")
    assert rc == 0, err
    assert "relit 2 test views" in out and "head visibility" in out
    head = relit(run)
    assert sorted(head) == ["test_000.png", "test_001.png"]
    img = head["test_000.png"]
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 5
    rc, out, err = gridnerf("relight", run, "--light", "dir:45,30", "--visibility", "march")
    assert rc == 0, err
    march = relit(run)
    mse = np.mean((march["test_000.png"].astype(float) - img.astype(float)) ** 2)
    assert 10 * np.log10(255.0 ** 2 / max(mse, 1e-9)) > 25.0  # the head shades like the march
    rc, out, err = gridnerf("relight", run, "--light", "dir:135,210", "--max-views", "1")
    assert rc == 0, err
    other = relit(run)["test_000.png"]
    assert np.abs(other.astype(float) - img.astype(float)).mean() > 2.0  # the light moved the shading


def test_relight_point_and_environment_lights(run, tmp_path):
    import imageio.v3 as iio

    rc, out, err = gridnerf("relight", run, "--light", "point:0,0,2", "--intensity", "4", "--max-views", "1")
    assert rc == 0, err
    point = relit(run)["test_000.png"]
    assert point.shape == (32, 32, 3) and point.std() > 5
    sky = np.zeros((8, 16, 3), dtype=np.uint8)
    sky[:4] = (255, 230, 200)  # a bright upper hemisphere
    iio.imwrite(tmp_path / "sky.png", sky)
    rc, out, err = gridnerf("relight", run, "--light", f"env:{tmp_path / 'sky.png'}", "--env-samples", "16",
                            "--max-views", "1")
    assert rc == 0, err
    env = relit(run)["test_000.png"]
    assert env.shape == (32, 32, 3) and env.std() > 5
    assert np.abs(env.astype(float) - point.astype(float)).mean() > 1.0


def test_relight_orbit_light_writes_frames_and_mp4(run):
    pytest.importorskip("imageio_ffmpeg")
    rc, out, err = gridnerf("relight", run, "--light", "dir:60,0", "--orbit-light", "4", "--fps", "4")
    assert rc == 0, err
    video = run / "renders" / "relight" / "light_orbit.mp4"
    assert str(video) in out
    frames = relit(run)
    assert sorted(frames) == [f"light_orbit_{k:03d}.png" for k in range(4)]
    assert np.abs(frames["light_orbit_000.png"].astype(float) - frames["light_orbit_002.png"]).mean() > 1.0
    meta, decoded = decode_mp4(video)
    assert len(decoded) == 4 and decoded[0].shape == (32, 32, 3)
    assert np.abs(decoded[0].astype(float) - frames["light_orbit_000.png"]).mean() < 20  # lossy codec


def test_orbit_light_without_ffmpeg_says_so_in_one_line(run, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # `import imageio_ffmpeg` raises ImportError
    line = assert_error(gridnerf("relight", run, "--light", "dir:60,0", "--orbit-light", "2"),
                        "imageio-ffmpeg", "light_orbit.mp4", "PNG")
    assert "internal error" not in line
    assert sorted(relit(run)) == ["light_orbit_000.png", "light_orbit_001.png"]
    assert not (run / "renders" / "relight" / "light_orbit.mp4").exists()


# --------------------------------------------------------------------------- joint distillation in train

def test_train_with_joint_distillation_saves_the_head_for_relight(tmp_path):
    from gridnerf.checkpoint import load_checkpoint

    run = tmp_path / "joint"
    rc, out, err = gridnerf("train", *TINY, "--out", run, "--set", "visibility.enabled=true",
                            "--set", "visibility.warmup_steps=60", "--set", "visibility.batch=512")
    assert rc == 0, err
    assert "visibility head (60 joint steps)" in out and "test PSNR" in out
    stats = json.loads((run / "visibility.json").read_text())
    assert stats["source"] == "joint" and stats["steps"] == 60 and stats["trained_to_step"] == 120
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["visibility"]["distiller"]["steps"] == 60
    assert "visibility head (60 joint steps)" in (run / "train.log").read_text()
    rc, out, err = gridnerf("relight", run, "--light", "dir:45,30", "--max-views", "1")
    assert rc == 0, err
    assert (run / "renders" / "relight" / "test_000.png").is_file()


def test_train_with_joint_distillation_never_past_warmup_writes_no_head(tmp_path):
    run = tmp_path / "short"
    rc, out, err = gridnerf("train", *TINY, "--out", run, "--steps", "20", "--set", "visibility.enabled=true",
                            "--set", "visibility.warmup_steps=500")
    assert rc == 0, err
    assert "visibility head not trained" in out and "gridnerf distill" in out
    assert not (run / "visibility.pt").exists()


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("args,needles", [
    (["--light", "foo"], ["--light 'foo'", "dir:THETA,PHI"]),
    (["--light", "dir:45"], ["dir:45", "2 finite numbers"]),
    (["--light", "point:1,2"], ["point:1,2", "3 finite numbers"]),
    (["--light", "env:/no/such/sky.png"], ["/no/such/sky.png", "not found"]),
    (["--light", "point:0,0,2", "--orbit-light", "3"], ["--orbit-light", "dir:THETA,PHI"]),
    (["--light", "dir:45,30", "--max-views", "-1"], ["--max-views"]),
    (["--light", "dir:45,30", "--env-samples", "0"], ["--env-samples"]),
    (["--light", "dir:45,30", "--visibility", "sun"], ["--visibility", "sun"]),
    ([], ["--light"]),
], ids=["unknown-kind", "dir-one-number", "point-two-numbers", "env-missing", "orbit-point", "max-views",
        "env-samples", "visibility-choice", "no-light"])
def test_bad_relight_input_is_one_line(distilled, args, needles):
    run = distilled[0]
    before = snapshot(run)
    assert_error(gridnerf("relight", run, *args), *needles)
    assert snapshot(run) == before


def test_env_map_that_is_not_an_image(distilled, tmp_path):
    bad = tmp_path / "sky.png"
    bad.write_text("not a png")
    assert_error(gridnerf("relight", distilled[0], "--light", f"env:{bad}"), str(bad), "environment map")


def test_missing_run(tmp_path):
    assert_error(gridnerf("relight", tmp_path / "nope", "--light", "dir:45,30"), "nope", "not found")
    assert_error(gridnerf("distill", tmp_path / "nope", "--steps", "2"), "nope", "not found")


def test_relight_before_distill_names_the_fix(plain_run):
    before = snapshot(plain_run)
    assert_error(gridnerf("relight", plain_run, "--light", "dir:45,30"), "visibility.pt", "gridnerf distill",
                 "--visibility march")
    assert snapshot(plain_run) == before


def test_relight_with_a_damaged_head(run):
    (run / "visibility.pt").write_bytes(b"garbage")
    assert_error(gridnerf("relight", run, "--light", "dir:45,30"), "visibility.pt", "not a readable visibility head")


@pytest.mark.parametrize("args,needle", [(["--steps", "0"], "--steps"), (["--batch", "-3"], "--batch"),
                                         (["--eval-pairs", "0"], "--eval-pairs"),
                                         (["--grid-resolution", "1"], "--grid-resolution")])
def test_bad_distill_arguments(plain_run, args, needle):
    before = snapshot(plain_run)
    assert_error(gridnerf("distill", plain_run, *args), needle)
    assert snapshot(plain_run) == before


def test_relight_a_dataset_run_numbers_its_views(tmp_path):
    """A Blender dataset's view names are paths ("./test/r_0"): relight numbers its PNGs as render does."""
    data = make_blender(tmp_path / "data", n_train=3, n_test=2)
    run = tmp_path / "run"
    rc, _, err = gridnerf("train", "--config", "tiny", "--data", data, "--out", run, "--steps", "4", "--no-progress")
    assert rc == 0, err
    rc, _, err = gridnerf("distill", run, "--steps", "3", "--batch", "256", "--eval-pairs", "500")
    assert rc == 0, err
    rc, out, err = gridnerf("relight", run, "--light", "dir:40,20")
    assert rc == 0, err
    assert sorted(relit(run)) == ["test_000.png", "test_001.png"]
