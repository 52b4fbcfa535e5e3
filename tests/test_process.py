"""`gridnerf process IMAGES --out DIR`: the Umeyama alignment on a known similarity; the command's stages,
outputs and failures through a stand-in colmap (a script that records its arguments and copies prepared
models); and the real colmap on fern's images_16 (slow): poses against poses_bounds.npy, then a short training."""
from __future__ import annotations

import json
import os
import shutil
import stat
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gridnerf.data import load_dataset
from gridnerf.data.colmap import read_images, write_images
from gridnerf.data.process import aligned_residuals, umeyama
from helpers import assert_error, gridnerf, snapshot
from test_captures import colmap_capture

pytestmark = pytest.mark.usefixtures("one_cli_thread")
REPO = Path(__file__).resolve().parents[1]
FERN = next((p for p in (REPO.parent / "shared/data/fern", Path("/work/shared/data/fern")) if p.is_dir()),
            REPO.parent / "shared/data/fern")

FAKE = """#!{python}
import json, os, shutil, sys
stage, opts = sys.argv[1], dict(zip(sys.argv[2::2], sys.argv[3::2]))
with open(os.environ["FAKE_COLMAP_CALLS"], "a") as f:
    f.write(json.dumps([stage, opts]) + "\\n")
if stage == "help":
    print("COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo (Commit Unknown on Unknown without CUDA)")
elif stage == os.environ.get("FAKE_COLMAP_FAIL"):
    print("Reading images ...\\nE1222 03:14:15 database.cc:42] something broke")
    sys.exit(3)
elif stage == "feature_extractor":
    open(opts["--database_path"], "wb").write(b"features")
elif stage == "mapper" and os.environ.get("FAKE_COLMAP_MODELS"):
    shutil.copytree(os.environ["FAKE_COLMAP_MODELS"], opts["--output_path"], dirs_exist_ok=True)
"""


# ----------------------------------------------------------------------------------------------- alignment


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3)) * [3.0, 1.0, 0.2]  # flat, like a forward-facing capture's cameras
    rot = Rotation.from_rotvec([0.4, -1.1, 2.3]).as_matrix()
    dst = 2.7 * src @ rot.T + [1.0, -4.0, 0.5]
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(2.7, rel=1e-12) and np.allclose(r, rot, atol=1e-12) and np.allclose(t, [1, -4, 0.5])
    noisy = dst + rng.normal(size=dst.shape) * 0.01
    res, (s, r, _) = aligned_residuals(src, noisy)
    assert abs(s - 2.7) < 0.01 and np.degrees(Rotation.from_matrix(r @ rot.T).magnitude()) < 0.5
    assert 0.005 < np.sqrt((res ** 2).mean()) < 0.02  # the noise, not more (3 sigma 0.017 a point)
    # a mirror image is not a rotation: the best proper rotation leaves a residual, det stays +1
    res, (_, r, _) = aligned_residuals(src, dst * [1, 1, -1])
    assert np.linalg.det(r) == pytest.approx(1.0) and res.max() > 0.1
    assert umeyama(src, dst, with_scale=False)[0] == 1.0
    with pytest.raises(ValueError):
        umeyama(np.ones((4, 3)), dst[:4])


# ----------------------------------------------------------------------------------------------- stand-in colmap


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """(the stand-in colmap's path, a function returning its calls [(stage, options)]), with its models: a
    capture of 9 views as sparse/1 and the first 3 of them as sparse/0 (the mapper's smaller model)."""
    cap = colmap_capture(tmp_path / "cap")
    models = tmp_path / "models"
    shutil.copytree(cap / "sparse/0", models / "1")
    images = read_images(cap / "sparse/0/images.bin")
    shutil.copytree(cap / "sparse/0", models / "0")
    write_images(models / "0/images.bin", {k: images[k] for k in list(images)[:3]})
    exe = tmp_path / "bin/colmap"
    exe.parent.mkdir()
    exe.write_text(FAKE.format(python=sys.executable))
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    calls = tmp_path / "calls.jsonl"
    monkeypatch.setenv("FAKE_COLMAP_CALLS", str(calls))
    monkeypatch.setenv("FAKE_COLMAP_MODELS", str(models))
    monkeypatch.setenv("PATH", f"{exe.parent}{os.pathsep}{os.environ['PATH']}")
    return exe, lambda: [json.loads(ln) for ln in calls.read_text().splitlines()] if calls.exists() else []


def test_process_runs_the_stages_and_keeps_the_largest_model(tmp_path, fake):
    _, calls = fake
    images, out = tmp_path / "cap/images", tmp_path / "new/run"
    rc, stdout, err = gridnerf("process", images, "--out", out, "--camera-model", "SIMPLE_RADIAL",
                               "--max-image-size", "640", "--threads", "2")
    assert rc == 0, err
    lines = stdout.splitlines()
    assert [ln.split(":")[0] for ln in lines[:3]] == ["[1/3] colmap feature_extractor", "[2/3] colmap exhaustive_matcher",
                                                      "[3/3] colmap mapper"]
    assert lines[3].startswith("registered 9 of 9 photos in ") and "kept the largest of 2 models" in lines[3]
    assert lines[4].startswith(f"wrote {out / 'transforms.json'}: 9 views, 1 camera (OPENCV 12x9), 200 points")
    stages = [c for c in calls() if c[0] != "help"]
    assert [s for s, _ in stages] == ["feature_extractor", "exhaustive_matcher", "mapper"]
    ext = stages[0][1]
    assert ext["--image_path"] == str(images.resolve()) and ext["--ImageReader.camera_model"] == "SIMPLE_RADIAL"
    assert (ext["--ImageReader.single_camera"], ext["--SiftExtraction.use_gpu"]) == ("1", "0")
    assert (ext["--SiftExtraction.max_image_size"], ext["--SiftExtraction.num_threads"]) == ("640", "2")
    assert stages[1][1]["--SiftMatching.use_gpu"] == "0" and stages[2][1]["--Mapper.num_threads"] == "2"
    assert all(c[1]["--database_path"].endswith("/colmap/database.db") for c in stages)
    # the largest model is sparse/0 now, the smaller one sparse/1; logs and the database stay
    assert len(read_images(out / "colmap/sparse/0/images.bin")) == 9
    assert len(read_images(out / "colmap/sparse/1/images.bin")) == 3
    assert {p.name for p in (out / "colmap").iterdir()} == {"database.db", "sparse", "feature_extractor.log",
                                                            "exhaustive_matcher.log", "mapper.log"}
    assert (out / "colmap/mapper.log").read_text().startswith("$ ")
    assert os.readlink(out / "images") == "../../cap/images" and (out.stat().st_mode & 0o777) == 0o755
    assert not [p for p in (tmp_path / "new").iterdir() if p.name != "run"]  # no work folder left
    # the file loads as the COLMAP folder does (cameras, images, box)
    from test_import_colmap import assert_same_scene

    assert_same_scene(load_dataset(out), load_dataset(tmp_path / "cap"))


def test_process_into_the_folder_holding_the_photos(tmp_path, fake):
    """IMAGES inside DIR: no link, nothing of DIR replaced but colmap/ and transforms.json (with --force)."""
    cap = tmp_path / "cap"
    (cap / "sparse").rename(tmp_path / "old-sparse")  # the capture folder as a user has it: photos only
    rc, out, err = gridnerf("process", cap / "images", "--out", cap, "--matcher", "sequential")
    assert rc == 0, err
    meta = json.loads((cap / "transforms.json").read_text())
    assert meta["frames"][0]["file_path"] == "images/img_00.png" and not (cap / "images").is_symlink()
    photos = snapshot(cap / "images")
    assert_error(gridnerf("process", cap / "images", "--out", cap), "already holds colmap and transforms.json",
                 "--force")
    (cap / "colmap/mine.txt").write_text("the earlier run's")
    rc, _, err = gridnerf("process", cap / "images", "--out", cap, "--force")
    assert rc == 0, err
    assert snapshot(cap / "images") == photos and not (cap / "colmap/mine.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bin", "calls.jsonl", "cap", "models", "old-sparse"]


@pytest.mark.parametrize("stage", ["feature_extractor", "exhaustive_matcher", "mapper", "no model"])
def test_colmap_failure_keeps_its_log_and_no_out(tmp_path, fake, monkeypatch, stage):
    if stage == "no model":
        monkeypatch.delenv("FAKE_COLMAP_MODELS")
    else:
        monkeypatch.setenv("FAKE_COLMAP_FAIL", stage)
    out = tmp_path / "run"
    failed = tmp_path / "run.colmap-failed"
    log = failed / ("mapper.log" if stage == "no model" else f"{stage}.log")
    why = "reconstructed no model" if stage == "no model" else "exit status 3; its last lines: Reading images ... | E1222"
    line = assert_error(gridnerf("process", tmp_path / "cap/images", "--out", out),
                        f"colmap {'mapper' if stage == 'no model' else stage} failed", why, f"its log: {log}")
    assert "something broke" in line or stage == "no model"
    assert not out.exists() and log.is_file() and log.read_text().startswith("$ ")
    assert all(p.suffix == ".log" for p in failed.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bin", "calls.jsonl", "cap", "models", "run.colmap-failed"]


def test_without_colmap_one_line_says_how_to_install(tmp_path, fake, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    out = tmp_path / "run"
    assert_error(gridnerf("process", tmp_path / "cap/images", "--out", out), "colmap", "apt-get install colmap",
                 "conda-forge", "--colmap PATH")
    assert_error(gridnerf("process", tmp_path / "cap/images", "--out", out, "--colmap", tmp_path / "nope"),
                 "not an executable file")
    assert_error(gridnerf("process", tmp_path / "models", "--out", out), "holds 0 photographs")
    assert not out.exists() and fake[1]() == []
    rc, _, err = gridnerf("process", tmp_path / "cap/images", "--out", out, "--colmap", fake[0])
    assert rc == 0, err
    inside = tmp_path / "cap/images/run"
    assert_error(gridnerf("process", tmp_path / "cap/images", "--out", inside, "--colmap", fake[0]), "inside IMAGES")
    assert_error(gridnerf("process", tmp_path / "cap/images", "--out", tmp_path / "x", "--max-image-size", "3"),
                 "--max-image-size")
    assert not inside.exists() and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------------------------- fern


@pytest.mark.slow
def test_fern_poses_and_a_short_training(tmp_path):
    """colmap on fern's 20 images_16 photos (252x189, exhaustive matching, OPENCV, 2 threads; 10-23 s): all 20
    register; after a similarity (Umeyama) the camera centres match poses_bounds.npy's to 0.9-1.2 % RMS of
    the diagonal of their bounding box (10.76) in 28 runs (4 of them SIMPLE_RADIAL, 2 on one thread) and
    2.3 % in a 29th (asserted 3 %: COLMAP's self-calibrated focal length of this forward-facing capture
    varies run to run, 193-216 px, and moves the centres); the orientations relative to each other (every
    pair's R_i^T R_j) agree to 0.6-1.6 degrees (asserted 3), and through the centres' rotation to 1.8-4.9
    degrees (asserted 10: that rotation is poorly determined by near-planar centres; poses_bounds.npy came
    from the full-size photos); 100 CPU steps of the llff preset cut down as in test_captures' fern run, in
    NDC on the imported depth_bounds, reach 17.6-17.7 dB on the 3 held-out views
    (asserted 16; a linear box gets 19.8-19.9 this early; on fern's own poses NDC is ahead by 300 steps)."""
    if shutil.which("colmap") is None:
        pytest.skip("the colmap program is not installed (apt-get install colmap)")
    if not (FERN / "images_16").is_dir() or not (FERN / "poses_bounds.npy").is_file():
        pytest.skip(f"fern (images_16, poses_bounds.npy) not found at {FERN}")
    from gridnerf.data.llff import read_poses_bounds

    start = time.perf_counter()
    out = tmp_path / "fern"
    rc, stdout, err = gridnerf("process", FERN / "images_16", "--out", out, "--threads", "2")
    assert rc == 0, err
    colmap_seconds = time.perf_counter() - start
    meta = json.loads((out / "transforms.json").read_text())
    names = sorted(p.name for p in (FERN / "images_16").iterdir() if p.suffix == ".png")
    index = [names.index(Path(f["file_path"]).name) for f in meta["frames"]]
    assert len(index) >= 18, stdout  # all 20 registered in every run so far
    c2w = np.array([f["transform_matrix"] for f in meta["frames"]])
    llff, _, _ = read_poses_bounds(FERN / "poses_bounds.npy")
    llff = llff[index]
    res, (_, rot, _) = aligned_residuals(c2w[:, :3, 3], llff[:, :3, 3])
    extent = float(np.linalg.norm(np.ptp(llff[:, :3, 3], axis=0)))
    rms = float(np.sqrt((res ** 2).mean()))
    turn = Rotation.from_matrix(np.einsum("ij,njk->nik", rot, c2w[:, :3, :3]) @ llff[:, :3, :3].transpose(0, 2, 1))
    degrees = float(np.degrees(turn.magnitude()).max())
    relative = np.einsum("nmij,nmkj->nmik", np.einsum("nji,mjk->nmik", c2w[:, :3, :3], c2w[:, :3, :3]),
                         np.einsum("nji,mjk->nmik", llff[:, :3, :3], llff[:, :3, :3]))
    relative_degrees = float(np.degrees(Rotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude()).max())

    train_start = time.perf_counter()
    short = ["scene.downscale=1", "train.steps=100", "train.batch_rays=1024", "field.resolution=48",
             "field.initial_resolution=0", "field.upsample_steps=[]", "occupancy.resolution=48",
             "render.step_divisions=96", "render.train_step_divisions=64"]
    rc, _, err = gridnerf("train", "--config", "llff", "--data", out, "--out", tmp_path / "run", "--device", "cpu",
                          "--no-progress", "--threads", "2", *[a for s in short for a in ("--set", s)])
    assert rc == 0, err
    psnr = json.loads((tmp_path / "run/metrics.json").read_text())["psnr"]
    print(f"fern images_16 through colmap: {len(index)}/20 registered in {colmap_seconds:.0f} s; centres RMS "
          f"{rms:.4f} = {100 * rms / extent:.2f} % of the extent {extent:.2f}, orientations within {degrees:.2f} deg "
          f"({relative_degrees:.2f} relative); 100 steps: {psnr:.2f} dB in {time.perf_counter() - train_start:.0f} s")
    assert rms <= 0.03 * extent and relative_degrees < 3.0 and degrees < 10.0
    # in NDC (the llff preset) on the imported depth_bounds: 17.7 dB on 2026-12-25 (17.4 from fern's own
    # poses_bounds.npy with these settings; 13.5 when one stray point set the near plane)
    assert 'space = "ndc"' in (tmp_path / "run/config.toml").read_text()
    assert psnr >= 16.0
