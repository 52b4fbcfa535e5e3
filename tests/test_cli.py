"""The gridnerf command line: train -> eval -> render -> export round trip on the tiny config, exact
resume, Ctrl-C, and one test per kind of bad input (exit status, one-line message, RUN untouched)."""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from gridnerf import cli
from gridnerf.cli import parser as cli_parser
from gridnerf.checkpoint import load_checkpoint

from helpers import assert_error, decode_mp4, gridnerf, make_blender, snapshot, write_png as _write_png

REPO = Path(__file__).resolve().parents[1]
TINY = ["--config", "tiny", "--no-progress"]  # 120 steps, 32x32 images: a few seconds
METRIC_KEYS = {"psnr", "ssim", "per_view", "steps", "train_seconds", "device", "samples_per_ray",
               "occupied_fraction"}


pytestmark = pytest.mark.usefixtures("one_cli_thread")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    rc, out, err = gridnerf("train", *TINY, "--out", run)
    assert rc == 0, err
    assert "test PSNR" in out
    return run


def copy_run(run: Path, dest: Path) -> Path:
    shutil.copytree(run, dest)
    return dest


# --------------------------------------------------------------------------- round trip

@pytest.mark.slow
def test_demo_preset_trains_spheres_past_28_db_and_skipping_keeps_its_psnr(tmp_path):
    """Issue 2's end-to-end bar on the CPU: `gridnerf train --config demo` (the built-in `spheres` scene,
    48 train / 8 held-out views at 64x64, 400 steps) scores >= 28 dB test PSNR (37.6 in `make demo`).
    Then issue 3's proof at the default occupancy threshold, over the test set: the accelerated and dense
    renders >= 45 dB apart on average, and skipping costs at most 0.1 dB of mean PSNR against ground truth.
    The accelerated render may score higher: it leaves out the faint fog of skipped cells (+0.28 dB at the
    demo's 37.6 dB since its random background; within 0.1 dB either way at 34 dB before)."""
    rc, _, err = gridnerf("train", "--config", "demo", "--device", "cpu", "--no-progress", "--out", tmp_path / "demo",
                          "--set", "scene.test_resolution=64")  # the demo judges at 256: 16x the dense renders
    assert rc == 0, err
    m = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert m["steps"] == 400 and len(m["per_view"]) == 8
    assert m["psnr"] >= 28.0, m["psnr"]
    from gridnerf.cli.runs import load_run
    from gridnerf.rays import camera_rays
    from gridnerf.metrics import psnr
    from gridnerf.reference import render_rays_dense
    from gridnerf.rundir import RunDir

    trainer = load_run(RunDir(tmp_path / "demo"), "cpu")
    split, between, fast_gt, dense_gt = trainer.scene.test, [], [], []
    for i in range(len(split)):
        fast, _ = trainer.render_view(split, i)
        o, d = camera_rays(split.cameras.c2w[i], split.cameras.intrinsics[i], split.cameras.width,
                           split.cameras.height)
        with torch.no_grad():
            dense = render_rays_dense(trainer.field, o, d, trainer.aabb, trainer.eval_step_size,
                                      trainer.background).rgb.reshape(fast.shape)
        between.append(float(psnr(fast, dense)))
        fast_gt.append(float(psnr(fast, split.images[i])))
        dense_gt.append(float(psnr(dense, split.images[i])))
    assert np.mean(between) >= 45.0, between
    assert np.mean(fast_gt) >= np.mean(dense_gt) - 0.1, (fast_gt, dense_gt)


def test_train_writes_a_complete_run(tiny_run):
    for name in ("config.toml", "checkpoint.pt", "metrics.json", "train.log"):
        assert (tiny_run / name).is_file(), name
    assert not [p for p in tiny_run.iterdir() if p.name.startswith(".")]  # no temporaries left
    m = json.loads((tiny_run / "metrics.json").read_text())
    assert METRIC_KEYS <= set(m)
    assert m["steps"] == 120 and m["train_seconds"] > 0 and m["device"] == "cpu"
    assert 25.0 < m["psnr"] < 60.0 and 0.5 < m["ssim"] <= 1.0
    assert 0.0 < m["occupied_fraction"] <= 1.0 and m["samples_per_ray"] > 0
    assert len(m["per_view"]) == 2 and {"view", "psnr", "ssim"} <= set(m["per_view"][0])
    assert math.isclose(m["psnr"], np.mean([v["psnr"] for v in m["per_view"]]), rel_tol=1e-9)
    log = (tiny_run / "train.log").read_text()
    assert "step 20/120" in log and "eval test psnr" in log
    from gridnerf.configfile import read_config

    cfg = read_config(tiny_run / "config.toml")
    assert cfg.train.steps == 120 and cfg.scene.resolution == 32
    assert load_checkpoint(tiny_run / "checkpoint.pt")["global_step"] == 120


def test_eval_matches_metrics_of_train(tiny_run):
    before = json.loads((tiny_run / "metrics.json").read_text())
    rc, out, err = gridnerf("eval", tiny_run)
    assert rc == 0, err
    after = json.loads((tiny_run / "metrics.json").read_text())
    assert after["psnr"] == pytest.approx(before["psnr"], abs=1e-4)
    assert after["ssim"] == pytest.approx(before["ssim"], abs=1e-5)
    assert after["steps"] == before["steps"] and after["train_seconds"] == before["train_seconds"]
    assert "mean PSNR" in out and "test_001" in out


def test_eval_other_split_writes_its_own_file(tiny_run):
    rc, out, err = gridnerf("eval", tiny_run, "--split", "train", "--max-views", "2")
    assert rc == 0, err
    m = json.loads((tiny_run / "metrics_train.json").read_text())
    assert m["split"] == "train" and len(m["per_view"]) == 2


def test_render_split_pngs_and_video(tiny_run, tmp_path):
    import imageio.v3 as iio

    video = tmp_path / "test.mp4"
    rc, out, err = gridnerf("render", tiny_run, "--split", "test", "--video", video)
    assert rc == 0, err
    pngs = sorted((tiny_run / "renders").glob("test_*.png"))
    assert [p.name for p in pngs] == ["test_000.png", "test_001.png"]
    img = iio.imread(pngs[0])
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 1
    meta, frames = decode_mp4(video)
    assert len(frames) == 2 and frames[0].shape == (32, 32, 3)
    # the video shows the rendered image (lossy codec: loose)
    assert np.abs(frames[0].astype(float) - img.astype(float)).mean() < 20


def test_render_orbit(tiny_run):
    rc, out, err = gridnerf("render", tiny_run, "--orbit", "--frames", "3")
    assert rc == 0, err
    assert len(list((tiny_run / "renders" / "orbit").glob("orbit_*.png"))) == 3  # in their own folder
    meta, frames = decode_mp4(tiny_run / "renders" / "orbit.mp4")
    assert len(frames) == 3


def test_export_mesh_and_grid(tiny_run, tmp_path):
    from gridnerf.export import read_ply

    rc, out, err = gridnerf("export", tiny_run, "--mesh", tmp_path / "m.ply", "--grid", tmp_path / "g.vti",
                            "--resolution", "24")
    assert rc == 0, err
    mesh = read_ply(tmp_path / "m.ply")
    assert len(mesh.vertices) > 100 and len(mesh.faces) > 100
    assert mesh.faces.max() < len(mesh.vertices) and mesh.faces.min() >= 0
    assert np.isfinite(mesh.vertices).all() and (np.abs(mesh.vertices) <= 1.0 + 1e-5).all()
    # the tiny scene is a sphere of radius 0.5 at the origin: the surface should be near it
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert 0.3 < np.median(r) < 0.7
    assert mesh.colors is not None and mesh.colors.shape == (len(mesh.vertices), 3)

    pv = pytest.importorskip("pyvista")
    grid = pv.read(tmp_path / "g.vti")
    assert tuple(grid.dimensions) == (24, 24, 24)
    np.testing.assert_allclose(grid.origin, (-1, -1, -1), atol=1e-6)
    np.testing.assert_allclose(grid.spacing, (2 / 23,) * 3, rtol=1e-6)
    dens = np.asarray(grid.point_data["density"])
    occ = np.asarray(grid.point_data["occupancy"])
    assert dens.shape == (24 ** 3,) and occ.shape == (24 ** 3,) and set(np.unique(occ)) <= {0, 1}
    # point order: VTK's x-fastest; density at the centre is high, at a corner low
    vol = dens.reshape(24, 24, 24, order="F")
    assert vol[12, 12, 12] > vol[0, 0, 0]
    from gridnerf.export import sample_density
    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir

    tr = load_run(RunDir(tiny_run))
    ours = sample_density(tr.field, tr.aabb, 24).density
    np.testing.assert_allclose(vol, ours, rtol=1e-5, atol=1e-5)
    x = grid.points[np.argmax(dens)]
    np.testing.assert_allclose(x, tr.aabb[0].numpy() + np.array(np.unravel_index(np.argmax(vol), vol.shape)) * 2 / 23,
                               atol=1e-5)


def test_export_obj_and_default_paths(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    rc, out, err = gridnerf("export", run, "--mesh", tmp_path / "m.obj", "--resolution", "16")
    assert rc == 0, err
    lines = (tmp_path / "m.obj").read_text().splitlines()
    v = [ln for ln in lines if ln.startswith("v ")]
    f = [ln for ln in lines if ln.startswith("f ")]
    assert v and f
    idx = [int(tok.split("//")[0]) for ln in f for tok in ln.split()[1:]]
    assert min(idx) >= 1 and max(idx) <= len(v)
    rc, out, err = gridnerf("export", run, "--resolution", "16")
    assert rc == 0, err
    assert (run / "mesh.ply").is_file() and (run / "density.vti").is_file()


# --------------------------------------------------------------------------- resume and interrupt

def test_resume_matches_uninterrupted_run(tiny_run, tmp_path):
    run = tmp_path / "resumed"
    # periodic checkpoints and evaluations on the way must not change the result
    rc, out, err = gridnerf("train", *TINY, "--out", run, "--stop-at", "60", "--set", "train.eval_every=25",
                            "--set", "train.checkpoint_every=25")
    assert rc == 0, err
    assert "step 50 eval psnr" in (run / "train.log").read_text()
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 60
    rc, out, err = gridnerf("train", "--out", run, "--resume", "--no-progress")
    assert rc == 0, err
    a = load_checkpoint(tiny_run / "checkpoint.pt")
    b = load_checkpoint(run / "checkpoint.pt")
    assert a["global_step"] == b["global_step"] == 120
    for k, v in a["field"].items():
        torch.testing.assert_close(b["field"][k], v, rtol=1e-5, atol=1e-6, msg=k)
    ma = json.loads((tiny_run / "metrics.json").read_text())
    mb = json.loads((run / "metrics.json").read_text())
    assert mb["psnr"] == pytest.approx(ma["psnr"], abs=1e-3)
    log = (run / "train.log").read_text()
    assert "resume at step 60" in log


def test_resume_can_extend_steps_and_restating_the_run_is_fine(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    rc, out, err = gridnerf("train", *TINY, "--out", run, "--resume", "--steps", "124")
    assert rc == 0, err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 124
    from gridnerf.configfile import read_config

    assert read_config(run / "config.toml").train.steps == 124
    # --set alone applies to the run's own config: steering keys may change, the run itself may not
    rc, out, err = gridnerf("train", "--out", run, "--resume", "--no-progress", "--set", "train.steps=126",
                            "--set", "train.log_every=1")
    assert rc == 0, err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 126
    # how steps and renders execute may change too (a preset that turned them on must resume older runs)
    rc, out, err = gridnerf("train", "--out", run, "--resume", "--no-progress", "--set", "train.steps=128",
                            "--set", "train.cuda_graph=true", "--set", "render.mlp_dtype=bfloat16",
                            "--set", "render.round_samples=4")
    assert rc == 0, err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 128
    before = snapshot(run)
    assert_error(gridnerf("train", "--out", run, "--resume", "--set", "train.lr_mlp=0.01"),
                 "different run", "train.lr_mlp")
    assert snapshot(run) == before


def test_sigint_writes_checkpoint_and_exits_130(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "gridnerf", "train", "--config", "tiny", "--steps", "100000",
                             "--set", "train.log_every=2", "--set", "scene.n_train=4", "--no-progress", "--threads", "1",
                             "--out", str(run)], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            if (run / "train.log").exists() and "step 4/" in (run / "train.log").read_text():
                break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "interrupted at step" in err.strip().splitlines()[-1]
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["global_step"] >= 4
    assert "interrupted at step" in (run / "train.log").read_text()


# --------------------------------------------------------------------------- misc CLI behaviour

def test_no_arguments_prints_the_help(monkeypatch):
    monkeypatch.setattr("gridnerf.cli.train.cmd_train", lambda args: pytest.fail("a bare gridnerf trained"))
    rc, out, err = gridnerf()
    assert rc == 0 and out.startswith("usage: gridnerf") and "train" in out


def test_python_m_gridnerf_help():
    r = subprocess.run([sys.executable, "-m", "gridnerf", "--help"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0
    for cmd in ("train", "eval", "render", "export"):
        assert cmd in r.stdout


def test_usage_errors_are_one_line():
    assert_error(gridnerf("train", "--steps", "many"), "--steps", "invalid int value")
    assert_error(gridnerf("frobnicate"), "invalid choice")


def test_threads_option(tmp_path, monkeypatch):
    rc, out, err = gridnerf("--threads", "2", "train", "--steps", "0", "--out", tmp_path / "r")
    assert rc == 2 and torch.get_num_threads() == 2
    assert_error(gridnerf("train", "--threads", "0"), "--threads")
    monkeypatch.setenv("GRIDNERF_THREADS", "many")
    assert_error(gridnerf("train", "--out", tmp_path / "r"), "GRIDNERF_THREADS")
    monkeypatch.setenv("GRIDNERF_THREADS", "1")
    gridnerf("train", "--steps", "0", "--out", tmp_path / "r")
    assert torch.get_num_threads() == 1
    plugin_commands = [("bench", "--out", tmp_path / "b"), ("distill", tmp_path / "r"),
                       ("relight", tmp_path / "r", "--light", "dir:30,40"),
                       ("inspect", tmp_path / "r", "--what", "occupancy")]
    for args in plugin_commands:  # plugin commands take it after their name too
        assert_error(gridnerf(*args, "--threads", "0"), "--threads")


def test_debug_shows_traceback(tmp_path):
    rc, out, err = gridnerf("--debug", "train", "--data", tmp_path / "nope", "--out", tmp_path / "r")
    assert rc == 2 and "Traceback" in err and "gridnerf: error:" in err


def test_plugin_registration(monkeypatch):
    import types

    mod = types.ModuleType("gridnerf_fake_plugin")

    def register(sub):
        p = sub.add_parser("fake", help="a fake plugin")
        p.set_defaults(func=lambda args: 7)

    mod.register = register
    monkeypatch.setitem(sys.modules, "gridnerf_fake_plugin", mod)
    monkeypatch.setattr(cli_parser, "PLUGINS", cli_parser.PLUGINS + [("fake", "gridnerf_fake_plugin"),
                                                       ("ghost", "gridnerf_no_such_module")])
    assert gridnerf("fake")[0] == 7
    assert gridnerf("fake", "--debug")[0] == 7
    assert_error(gridnerf("ghost"), "invalid choice")


def test_plugin_that_fails_to_import_does_not_break_the_cli(tmp_path, monkeypatch):
    pkg = tmp_path / "gridnerf_bad_plugin.py"
    pkg.write_text("import gridnerf_missing_dependency_xyz\n\ndef register(sub):\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli_parser, "PLUGINS", cli_parser.PLUGINS + [("broken", "gridnerf_bad_plugin")])
    assert_error(gridnerf("broken", "x"), "'broken' is unavailable", "gridnerf_missing_dependency_xyz")
    assert gridnerf("--help")[0] == 0
    assert_error(gridnerf("train", "--steps", "0", "--out", tmp_path / "r"), "train.steps")


def test_shipped_plugins_are_registered():
    """Every PLUGINS module ships and registers its subcommands: a moved or renamed module would otherwise
    drop them silently (the CLI skips a module it cannot find)."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert cli_parser.PLUGINS
    for name, module in cli_parser.PLUGINS:
        assert importlib.util.find_spec(module) is not None, module
        assert hasattr(importlib.import_module(module), "register"), module
        for n in name.split():
            assert n in sub.choices, n


# --------------------------------------------------------------------------- bad input: data

@pytest.fixture
def bad_data(tmp_path):
    return make_blender(tmp_path / "data")


def _edit_json(path: Path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def _train_on(data: Path, out: Path):
    return gridnerf("train", "--config", "tiny", "--data", data, "--out", out, "--steps", "2", "--no-progress")


BAD_DATA = {
    "malformed_json": (lambda d: (d / "transforms_train.json").write_text('{"camera_angle_x": 0.69, "frames": [}'),
                       ["transforms_train.json", "malformed JSON"]),
    "truncated_json": (lambda d: (d / "transforms_test.json").write_text(
        (d / "transforms_test.json").read_text()[:60]), ["transforms_test.json", "malformed JSON"]),
    "missing_image": (lambda d: (d / "train" / "r_1.png").unlink(), ["r_1", "not found"]),
    "unreadable_image": (lambda d: (d / "train" / "r_2.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage"),
                         ["r_2.png", "cannot read image"]),
    "mixed_sizes": (lambda d: _write_png(d / "train" / "r_1.png", size=(9, 7)), ["r_1.png", "share one size"]),
    "non_finite_camera": (lambda d: _edit_json(d / "transforms_train.json",
                                               lambda m: m["frames"][1]["transform_matrix"][0].__setitem__(3, float("nan"))),
                          ["transforms_train.json", "frame 1", "non-finite"]),
    "singular_camera": (lambda d: _edit_json(d / "transforms_test.json",
                                             lambda m: m["frames"][0].__setitem__(
                                                 "transform_matrix", [[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1]])),
                        ["transforms_test.json", "frame 0", "singular"]),
    "empty_split": (lambda d: _edit_json(d / "transforms_test.json", lambda m: m.__setitem__("frames", [])),
                    ["transforms_test.json", "no frames"]),
}


def test_missing_data_folder(tmp_path):
    out = tmp_path / "run"
    line = assert_error(_train_on(tmp_path / "nope", out), "nope", "not found")
    assert "dataset folder" in line
    assert not out.exists()


@pytest.mark.parametrize("case", sorted(BAD_DATA))
def test_bad_dataset_is_refused_before_the_run_exists(case, bad_data, tmp_path):
    damage, needles = BAD_DATA[case]
    damage(bad_data)
    out = tmp_path / "run"
    assert_error(_train_on(bad_data, out), *needles)
    assert not out.exists()


def test_random_background_without_alpha_is_refused_before_the_run_exists(bad_data, tmp_path):
    out = tmp_path / "run"  # make_blender writes RGB frames: nothing to recomposite over a random colour
    result = gridnerf("train", "--config", "tiny", "--data", bad_data, "--out", out, "--steps", "2", "--no-progress",
                      "--set", "train.random_background=true")
    assert_error(result, "random_background", "alpha channel")
    assert not out.exists()


@pytest.fixture(scope="module")
def data_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("blender")
    data = make_blender(root / "data")
    run = root / "run"
    rc, out, err = _train_on(data, run)
    assert rc == 0, err
    return data, run


@pytest.mark.parametrize("case", ["missing_image", "malformed_json", "empty_split"])
def test_dataset_broken_after_training_leaves_run_intact(case, data_run):
    data, run = data_run
    backup = data.parent / "backup"
    shutil.copytree(data, backup)
    before = snapshot(run)
    try:
        damage, needles = BAD_DATA[case]
        damage(data)
        assert_error(gridnerf("eval", run), *needles)
        assert_error(gridnerf("train", "--out", run, "--resume", "--steps", "3", "--no-progress"), *needles)
        assert_error(gridnerf("render", run), *needles)
    finally:
        shutil.rmtree(data)
        shutil.move(backup, data)
    assert snapshot(run) == before


# --------------------------------------------------------------------------- bad input: config

def test_wrong_set_key(tmp_path):
    out = tmp_path / "run"
    assert_error(gridnerf("train", "--config", "tiny", "--set", "train.stpes=5", "--out", out),
                 "train.stpes", "did you mean 'train.steps'")
    assert_error(gridnerf("train", "--config", "tiny", "--set", "feild.resolution=5", "--out", out),
                 "feild.resolution", "did you mean 'field.resolution'")
    assert not out.exists()


def test_wrong_set_type(tmp_path):
    out = tmp_path / "run"
    assert_error(gridnerf("train", "--config", "tiny", "--set", "train.batch_rays=lots", "--out", out),
                 "train.batch_rays", "must be int", "lots")
    assert_error(gridnerf("train", "--config", "tiny", "--set", "occupancy.enabled=perhaps", "--out", out),
                 "occupancy.enabled", "must be bool")
    assert not out.exists()


def test_negative_steps(tmp_path):
    out = tmp_path / "run"
    assert_error(gridnerf("train", "--config", "tiny", "--steps", "-5", "--out", out), "train.steps", "> 0", "-5")
    assert not out.exists()


def test_zero_resolution(tmp_path):
    out = tmp_path / "run"
    assert_error(gridnerf("train", "--config", "tiny", "--set", "field.resolution=0", "--out", out),
                 "field.resolution", ">= 2")
    assert_error(gridnerf("train", "--config", "tiny", "--set", "scene.resolution=0", "--out", out),
                 "scene.resolution", ">= 2")
    assert not out.exists()


def test_unknown_key_in_config_file(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('parent = "tiny"\n[train]\nbatch_ray = 64\n')
    assert_error(gridnerf("train", "--config", p, "--out", tmp_path / "run"),
                 "mine.toml", "train.batch_ray", "did you mean 'train.batch_rays'")
    assert not (tmp_path / "run").exists()


def test_missing_preset(tmp_path):
    assert_error(gridnerf("train", "--config", "tinyy", "--out", tmp_path / "run"), "tinyy", "not found", "tiny")


def test_bad_builtin_scene(tmp_path):
    assert_error(gridnerf("train", "--scene", "spheer", "--out", tmp_path / "run"), "spheer", "spheres")


def test_cuda_when_absent(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA is present")
    assert_error(gridnerf("train", "--config", "tiny", "--device", "cuda", "--out", tmp_path / "run"),
                 "train.device", "CUDA")
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- bad input: checkpoints and runs

@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "missing"])
def test_corrupt_checkpoint(damage, tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    ck = run / "checkpoint.pt"
    data = ck.read_bytes()
    if damage == "truncate":
        ck.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        ck.write_bytes(os.urandom(len(data)))
    elif damage == "empty":
        ck.write_bytes(b"")
    else:
        ck.unlink()
    before = snapshot(run)
    assert_error(gridnerf("eval", run), "checkpoint.pt")
    assert_error(gridnerf("render", run), "checkpoint.pt")
    assert_error(gridnerf("export", run, "--mesh", tmp_path / "m.ply"), "checkpoint.pt")
    if damage != "missing":  # a run without a checkpoint resumes from scratch, by design
        assert_error(gridnerf("train", "--out", run, "--resume", "--no-progress"), "checkpoint.pt")
    assert snapshot(run) == before
    assert not (tmp_path / "m.ply").exists()


def test_run_dir_with_a_different_run(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    before = snapshot(run)
    line = assert_error(gridnerf("train", *TINY, "--set", "train.lr_grid=0.07", "--out", run),
                        str(run), "different run", "train.lr_grid")
    assert "0.07" in line
    assert_error(gridnerf("train", *TINY, "--set", "train.lr_grid=0.07", "--out", run, "--resume"),
                 "different run", "train.lr_grid")
    assert_error(gridnerf("train", "--config", "default", "--out", run), "different run")
    assert snapshot(run) == before


def test_run_dir_with_the_same_run_needs_resume(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    before = snapshot(run)
    assert_error(gridnerf("train", *TINY, "--out", run), "already holds this run", "--resume")
    assert snapshot(run) == before


def test_run_dir_not_a_run(tmp_path):
    folder = tmp_path / "stuff"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    assert_error(gridnerf("train", *TINY, "--out", folder), "stuff", "not empty")
    assert (folder / "notes.txt").read_text() == "keep me" and len(list(folder.iterdir())) == 1
    (tmp_path / "afile").write_text("x")
    assert_error(gridnerf("train", *TINY, "--out", tmp_path / "afile"), "afile", "not a directory")
    assert_error(gridnerf("eval", folder), "stuff", "not a gridnerf run")
    assert_error(gridnerf("eval", tmp_path / "nothing"), "nothing", "not found")


def test_damaged_run_config(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    (run / "config.toml").write_text("[train\n")
    before = snapshot(run)
    assert_error(gridnerf("eval", run), "config.toml", "malformed TOML")
    assert_error(gridnerf("train", "--out", run, "--resume"), "config.toml")
    assert snapshot(run) == before


def test_bad_render_and_export_arguments(tiny_run, tmp_path):
    before = snapshot(tiny_run)
    assert_error(gridnerf("render", tiny_run, "--orbit", "--frames", "0"), "--frames")
    assert_error(gridnerf("render", tiny_run, "--split", "val"), "val")
    assert_error(gridnerf("export", tiny_run, "--mesh", tmp_path / "m.stl"), "m.stl", ".ply")
    assert_error(gridnerf("export", tiny_run, "--mesh", tmp_path / "m.ply", "--level", "1e9"), "level")
    assert_error(gridnerf("export", tiny_run, "--grid", tmp_path / "g.vti", "--resolution", "1"), "--resolution")
    assert snapshot(tiny_run) == before
