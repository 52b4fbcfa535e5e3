"""Issue 23, items 1, 3, 4 and 6: safe bare commands, resuming the latest run, evaluation the user
controls (--eval-views, --no-eval, progress), outputs people can read (file modes, comparisons, depth and
opacity, sizes, the orbit's folder, relit backgrounds) and less noise (Warp's driver notice, bench's
panels, near-miss suggestions, `gridnerf config`)."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from helpers import assert_error, gridnerf

pytestmark = pytest.mark.usefixtures("one_cli_thread")

TINY = ["--config", "tiny", "--no-progress", "--device", "cpu"]


@pytest.fixture
def umask():
    """Set the process umask for a test (restored after)."""
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run (60 steps, both test views scored) written under umask 022."""
    path = tmp_path_factory.mktemp("first_hour") / "tiny"
    old = os.umask(0o022)
    try:
        rc, out, err = gridnerf("train", *TINY, "--steps", "60", "--out", path)
    finally:
        os.umask(old)
    assert rc == 0, err
    return path


def _read(path):
    import imageio.v3 as iio

    return iio.imread(path)


# --------------------------------------------------------------------------- 1. bare commands

def test_bare_gridnerf_prints_help_and_trains_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("gridnerf.cli.train.cmd_train", lambda args: pytest.fail("a bare gridnerf trained"))
    rc, out, err = gridnerf()
    assert rc == 0 and out.startswith("usage: gridnerf") and "train" in out and "config" in out
    assert not (tmp_path / "runs").exists()


def test_version(capsys):
    from importlib.metadata import version

    rc, out, err = gridnerf("--version")
    assert rc == 0 and out.strip() == f"gridnerf {version('gridnerf')}"


def test_resume_without_out_continues_the_latest_run_of_that_preset(tmp_path, monkeypatch):
    """`train --resume` without --out: the newest run under runs/ of the same preset and data is continued
    (one of another config is not); none to resume -> exit 2 naming the runs there."""
    monkeypatch.chdir(tmp_path)
    assert_error(gridnerf("train", *TINY, "--resume"), "--resume without --out", "holds no runs")
    for name, extra in (("runs/other", ["--set", "train.lr_mlp=0.001"]), ("runs/old", []), ("runs/new", [])):
        rc, out, err = gridnerf("train", *TINY, "--steps", "8", "--no-eval", "--out", name, *extra)
        assert rc == 0, err
    os.utime(tmp_path / "runs/old/checkpoint.pt", (1, 1))  # older than runs/new
    rc, out, err = gridnerf("train", *TINY, "--steps", "12", "--no-eval", "--resume")
    assert rc == 0, err
    assert "runs/new" in out and "step 12/12" in out
    assert json.loads((tmp_path / "runs/new/metrics.json").read_text())["steps"] == 12
    assert json.loads((tmp_path / "runs/old/metrics.json").read_text())["steps"] == 8
    line = assert_error(gridnerf("train", *TINY, "--set", "field.hidden=8", "--resume"), "no run in runs/")
    assert "runs/new" in line and "runs/other" in line and "--out RUN" in line


# --------------------------------------------------------------------------- 3. evaluation

def test_eval_views_no_eval_and_the_progress_bar(run, tmp_path):
    rc, out, err = gridnerf("train", "--config", "tiny", "--device", "cpu", "--steps", "10", "--eval-views", "1",
                            "--out", tmp_path / "a")
    assert rc == 0, err
    m = json.loads((tmp_path / "a/metrics.json").read_text())
    assert m["n_views"] == 1 and m["views_total"] == 2 and len(m["per_view"]) == 1 and m["psnr"] > 5
    assert "(1 of 2 views)" in out and "eval test" in err and "view" in err  # the bar, on stderr
    rc, out, err = gridnerf("train", *TINY, "--steps", "10", "--no-eval", "--out", tmp_path / "b")
    assert rc == 0, err
    m = json.loads((tmp_path / "b/metrics.json").read_text())
    assert m["n_views"] == 0 and m["views_total"] == 2 and m["psnr"] is None and m["steps"] == 10
    assert "not evaluated" in out and "eval test" not in err
    rc, out, err = gridnerf("eval", run, "--max-views", "1")
    assert rc == 0 and "eval test" in err and json.loads((run / "metrics.json").read_text())["n_views"] == 1
    assert_error(gridnerf("train", *TINY, "--eval-views", "-1", "--out", tmp_path / "c"), "--eval-views")


# --------------------------------------------------------------------------- 4. outputs people can read

def _modes(folder: Path) -> dict:
    return {str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*") if p.is_file()}


def test_every_output_is_0644_under_umask_022(run, tmp_path, umask):
    """config.toml, metrics.json, checkpoint.pt, train.log, PNGs (views, depth, opacity, comparisons, orbit,
    relit), the mp4, meshes and the .vti: -rw-r--r-- under umask 022; -rw-r----- under 027."""
    for args in (("eval", run, "--compare", "--no-progress"),
                 ("render", run, "--output", "rgb,depth,opacity", "--compare", "--no-progress"),
                 ("render", run, "--orbit", "--frames", "2", "--no-progress"),
                 ("export", run, "--mesh", tmp_path / "m.obj", "--grid", tmp_path / "g.vti"),
                 ("export", run),
                 ("relight", run, "--light", "dir:45,30", "--visibility", "march", "--max-views", "1")):
        rc, out, err = gridnerf(*args)
        assert rc == 0, (args, err)
    modes = _modes(run) | _modes(tmp_path)
    kinds = {Path(p).suffix for p in modes}
    assert {".toml", ".json", ".pt", ".log", ".png", ".mp4", ".ply", ".obj", ".vti"} <= kinds, kinds
    assert {p: oct(m) for p, m in modes.items() if m != 0o644} == {}
    umask(0o027)
    rc, out, err = gridnerf("eval", run, "--max-views", "1", "--compare", "--no-progress")
    assert rc == 0, err
    assert stat.S_IMODE((run / "metrics.json").stat().st_mode) == 0o640
    assert stat.S_IMODE((run / "renders/compare/test_000.png").stat().st_mode) == 0o640


def test_compare_images_are_labelled_side_by_side(run):
    """eval --compare: RUN/renders/compare/test_NNN.png = a label strip over truth | prediction | 4x error,
    each 32-pixel view enlarged 5x (>= 160 wide); the first panel is the ground truth itself."""
    from gridnerf.cli.runs import load_run
    from gridnerf.images import to_u8
    from gridnerf.rundir import RunDir

    rc, out, err = gridnerf("eval", run, "--compare", "--no-progress")
    assert rc == 0, err
    img = _read(run / "renders/compare/test_001.png")
    assert img.shape == (22 + 160, 3 * 160, 3)
    truth = to_u8(load_run(RunDir(run), training_views=False).scene.test.images[1])
    np.testing.assert_array_equal(img[22::5, :160:5][:32], truth)
    strip = img[:22]
    assert (strip == 255).mean() > 0.7 and strip.min() < 60  # white with dark text
    err_panel = img[22:, 320:].astype(int)
    assert err_panel.mean() < 60 < err_panel.max()  # mostly dark, where the prediction misses: bright


def test_render_depth_opacity_sizes_and_the_orbit_folder(run):
    rc, out, err = gridnerf("render", run, "--output", "rgb,depth,opacity", "--resolution", "48", "--compare",
                            "--no-progress")
    assert rc == 0, err
    r = run / "renders"
    assert _read(r / "test_000.png").shape == (48, 48, 3) and _read(r / "test_000_opacity.png").shape == (48, 48, 3)
    depth = _read(r / "test_000_depth.png")
    assert depth.shape == (48, 48 + 70, 3)
    opacity = _read(r / "test_000_opacity.png")[..., 0].astype(int)
    assert opacity[24, 24] > 150 and opacity[0, 0] < 20  # the sphere (half-trained) dense, its corners clear
    assert (depth[0, 0] == 0).all() and len(np.unique(depth[12:36, 12:36].reshape(-1, 3), axis=0)) > 5
    legend = depth[4:44, 48 + 4:48 + 16]
    assert len(np.unique(legend.reshape(-1, 3), axis=0)) > 10  # the colour bar
    assert _read(r / "compare/test_000.png").shape == (22 + 48 * 4, 3 * 48 * 4, 3)
    rc, out, err = gridnerf("render", run, "--downscale", "2", "--max-views", "1", "--no-progress")
    assert rc == 0 and _read(r / "test_000.png").shape == (16, 16, 3) and "16x16" in out
    rc, out, err = gridnerf("render", run, "--orbit", "--frames", "3", "--no-progress")
    assert rc == 0, err
    assert sorted(p.name for p in (r / "orbit").iterdir()) == ["orbit_000.png", "orbit_001.png", "orbit_002.png"]
    assert (r / "orbit.mp4").is_file() and not list(r.glob("orbit_*.png"))
    assert_error(gridnerf("render", run, "--output", "rgb,normals"), "--output", "depth")
    assert_error(gridnerf("render", run, "--resolution", "big"), "--resolution")
    assert_error(gridnerf("render", run, "--orbit", "--compare"), "--compare")


def test_relit_images_use_the_runs_background(run):
    rc, out, err = gridnerf("relight", run, "--light", "dir:45,30", "--visibility", "march", "--max-views", "1")
    assert rc == 0, err
    img = _read(run / "renders/relight/test_000.png")
    assert (img[0, 0] == 255).all() and (img[-1, -1] == 255).all()  # the tiny scene's white, not black
    assert img[16, 16].max() < 250


def test_demo_test_views_are_256_pixels():
    """The demo trains on 64x64 views and is judged on 256x256 ones of the same cameras' field of view."""
    from gridnerf.configfile import resolve_config
    from gridnerf.scenes import make_procedural_scene

    assert resolve_config("demo").scene.test_resolution == 256
    s = make_procedural_scene("sphere", resolution=8, n_train=1, n_test=1, test_resolution=16)
    assert s.train.images.shape == (1, 8, 8, 3) and s.test.images.shape == (1, 16, 16, 3)
    fx8, fx16 = float(s.train.cameras.intrinsics[0, 0]), float(s.test.cameras.intrinsics[0, 0])
    assert fx16 == pytest.approx(2 * fx8)


# --------------------------------------------------------------------------- 6. noise

def test_no_warp_driver_notice_on_the_cpu():
    """The CLI's Warp set-up drops Warp's native 'no CUDA driver' notice (a CPU-only machine prints it from
    C at init); a kernel still runs on the CPU."""
    code = ("from gridnerf.cli.runs import quiet_warp; quiet_warp(); import torch; from gridnerf.ops import composite;"
            "print(composite(torch.ones(2), torch.ones(2, 3), torch.zeros(2), torch.ones(2),"
            " torch.zeros(2, dtype=torch.int32), 1)[0].sum().item())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Could not find or load the NVIDIA CUDA driver" not in r.stderr and float(r.stdout) > 0


def test_bench_plot_draws_only_panels_with_data(tmp_path):
    from gridnerf.bench import plot

    render = {"accelerated": {"seconds": 0.5, "psnr": 30.0}, "dense": {"seconds": 5.0, "psnr": 30.1}}
    curves = {"time_to_psnr": {"skipping": [{"seconds": 1.0, "psnr": 20.0}, {"seconds": 2.0, "psnr": 25.0}]}}
    widths = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels found" included
        for name, bench in (("render", render), ("curves", curves), ("both", {**render, **curves})):
            plot(bench, tmp_path / f"{name}.png")
            widths[name] = _read(tmp_path / f"{name}.png").shape[1]
    assert widths["render"] == widths["curves"] and widths["both"] == 2 * widths["render"]


def test_set_suggests_only_close_keys(tmp_path):
    line = assert_error(gridnerf("train", "--set", "foo.bar=1", "--out", tmp_path / "r"), "unknown key 'foo.bar'")
    assert "did you mean" not in line and "gridnerf config --list" in line
    assert_error(gridnerf("train", "--set", "train.bath_rays=1", "--out", tmp_path / "r"),
                 "did you mean 'train.batch_rays'")


def test_config_list_names_every_key_with_type_default_and_meaning():
    from gridnerf.configfile import valid_keys

    rc, out, err = gridnerf("config", "--list")
    assert rc == 0, err
    rows = {line.split()[0]: line.split(None, 3) for line in out.splitlines()}
    assert list(rows) == valid_keys()
    assert all(len(r) == 4 and len(r[3]) > 8 for r in rows.values()), [k for k, r in rows.items() if len(r) < 4]
    assert rows["train.batch_rays"][1:3] == ["int", "4096"] and rows["field.upsample_steps"][1] == "list[int]"
    assert rows["render.chunk_samples"][3].startswith("marched samples per evaluation chunk")


def test_config_preset_is_the_resolved_preset():
    import tomllib

    from gridnerf.configfile import config_to_dict, resolve_config

    rc, out, err = gridnerf("config", "tiny", "--set", "train.steps=7")
    assert rc == 0, err
    assert out.startswith("# tiny: ") and tomllib.loads(out) == config_to_dict(resolve_config("tiny", ["train.steps=7"]))
    rc, out, err = gridnerf("config", "lego_cpu")
    assert rc == 0, err
    got = tomllib.loads(out)
    assert got["scene"]["source"] == "" and got["field"]["resolution"] == 96 and got["field"]["upsample_steps"] == []
    assert got["train"]["cuda_graph"] is True  # inherited from lego through `parent`
    assert_error(gridnerf("config", "lego", "--list"), "--list")
