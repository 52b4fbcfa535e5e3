"""Issue 23, items 2 and 5: rendering in chunks of bounded samples (march_counts, plan_chunks, the
memory of evaluating a 400x400 view), what a config costs on a CPU (the warning for a GPU-sized preset),
and the isosurface level chosen from a run's own density."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from helpers import gridnerf, make_blender

pytestmark = pytest.mark.usefixtures("one_cli_thread")


@pytest.fixture(scope="module")
def young():
    """The tiny preset after 24 steps: its occupancy grid still marks the whole box (warm-up)."""
    from gridnerf.cli.runs import quiet_warp
    from gridnerf.configfile import resolve_config
    from gridnerf.train import Trainer

    quiet_warp()
    trainer = Trainer(resolve_config("tiny", ["train.device=cpu", "render.step_divisions=64"]))
    trainer.train(steps=24)
    return trainer


# --------------------------------------------------------------------------- chunks of bounded samples

def test_march_counts_are_the_marchs_own(device):
    """OccupancyGrid.sample_counts (ops.march_counts) gives each ray the number of samples ops.march writes
    for it: random rays through an occupancy grid of two levels filled from a patchy density."""
    from gridnerf.occupancy import OccupancyGrid
    from gridnerf.ops import march, poisoned_outputs

    gen = torch.Generator().manual_seed(3)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=device)
    est = OccupancyGrid(aabb, resolution=8, levels=2, step=0.05, warmup_steps=0).to(device)
    est.update(0, lambda x: 50.0 * (torch.sin(4 * x).prod(-1) > 0.05).float())
    assert 0.05 < est.occupied_fraction() < 0.95
    o = (torch.rand(500, 3, generator=gen) * 2 - 1) * 3
    d = torch.nn.functional.normalize(torch.rand(500, 3, generator=gen) * 2 - 1 - 0.5 * o, dim=-1)
    o, d = o.to(device), d.to(device)
    with poisoned_outputs(), torch.no_grad():
        counts = est.sample_counts(o, d, 0.05)
        idx, _, _, demand = march(o, d, est.aabb, est.bitfield, est.levels, 0.05)
    assert counts.dtype == torch.int32 and int(counts.sum()) == int(demand) > 100
    torch.testing.assert_close(counts.long().cpu(), torch.bincount(idx.long().cpu(), minlength=500))


def test_plan_chunks_bound_rays_and_samples(young):
    """Every range holds at most max_rays rays and max_samples + one ray's samples; together they cover
    the rays in order. Rendering through the plan gives the same pixels as rendering at once."""
    from gridnerf.render import plan_chunks, render_rays
    from gridnerf.distortion import view_rays
    from gridnerf.rays import unit_directions

    tr = young
    o, d = view_rays(tr.scene.test.cameras, 0, tr.device)
    d = unit_directions(d)
    counts = tr.estimator.sample_counts(o, d, tr.eval_step_size).long()
    assert int(counts.sum()) > 4 * 1000 and int(counts.max()) < 1000  # several chunks' worth
    spans = plan_chunks(o, d, tr.aabb, tr.eval_step_size, tr.estimator, max_rays=300, max_samples=1000)
    assert spans[0][0] == 0 and spans[-1][1] == o.shape[0]
    assert all(a < b for a, b in spans) and all(b == a2 for (_, b), (a2, _) in zip(spans[:-1], spans[1:]))
    assert len(spans) >= math.ceil(int(counts.sum()) / (1000 + int(counts.max())))
    for a, b in spans:
        assert b - a <= 300 and int(counts[a:b].sum()) <= 1000 + int(counts.max())
    args = (tr.field, o, d, tr.aabb, tr.eval_step_size, tr.background, tr.estimator)
    with torch.no_grad():
        whole = render_rays(*args, chunk=1 << 20)
        planned = render_rays(*args, chunk=300, chunk_samples=1000)
    torch.testing.assert_close(planned.rgb, whole.rgb, atol=1e-6, rtol=0)
    torch.testing.assert_close(planned.samples_per_ray, whole.samples_per_ray)


MEMORY_PROBE = r"""
import json, resource, sys, torch
from gridnerf.cli.runs import quiet_warp
from gridnerf.configfile import resolve_config
from gridnerf.data.types import Cameras, Split
from gridnerf.rays import unit_directions
from gridnerf.distortion import view_rays
from gridnerf.train import Trainer
torch.set_num_threads(1)
quiet_warp()
tr = Trainer(resolve_config("tiny", ["train.device=cpu", "render.step_divisions=48", "render.chunk=1000000",
                                     "render.chunk_samples=" + sys.argv[1]]))
cams = tr.scene.test.cameras
k = 400 / cams.width  # the tiny scene's test camera at 400x400: an untrained field, the whole box marched
big = Split(torch.rand(1, 400, 400, 3), Cameras(cams.c2w[:1], cams.intrinsics[:1] * k, 400, 400), ["v"])
tr.evaluate("test", max_views=1)  # kernels loaded, allocator warm
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tr.scene.test = big
result = tr.evaluate("test")
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
o, d = view_rays(big.cameras, 0, tr.device)
marched = int(tr.estimator.sample_counts(o, unit_directions(d), tr.eval_step_size).sum())
print(json.dumps({"grown_mb": grown / 1024, "marched": marched, "views": len(result.per_view)}))
"""

BOUND_MB = 400  # RSS growth allowed while evaluating a 400x400 view with 2^17-sample chunks


@pytest.mark.slow
def test_evaluating_a_400x400_view_stays_within_the_chunk_bound():
    """Peak RSS (ru_maxrss, in a fresh process) grows by < BOUND_MB while evaluating a 400x400 view of an
    untrained field, with render.chunk large enough for the whole view and render.chunk_samples = 2^17:
    the chunk of samples bounds the memory. At ~0.55 KB a marched sample (measured on this preset), the
    view's marched samples at once would need several times the bound (asserted: the test can fail)."""
    r = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(1 << 17)], capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["views"] == 1
    assert m["marched"] * 550 / 2 ** 20 > 3 * BOUND_MB, m  # all at once: > 1.2 GB
    assert m["grown_mb"] < BOUND_MB, m


# --------------------------------------------------------------------------- what a config costs on a CPU

def test_footprint_of_the_presets():
    """The dense GPU preset (lego_dense, `lego` when measured) on one CPU thread: ~28 s a step and ~9.8 GB
    measured (module docstring); the estimate is within 2x. lego_cpu, default, demo and tiny get no warning;
    lego_dense and lego (the hash grid) do."""
    from gridnerf.configfile import resolve_config
    from gridnerf.footprint import cpu_warning, estimate

    src = {"scene": {"source": "/tmp"}}
    dense = resolve_config("lego_dense", [], src)
    fp = estimate(dense, threads=1)
    assert 14 < fp.seconds_per_step < 56 and 5 < fp.memory_bytes / 2 ** 30 < 20
    for name in ("lego_dense", "lego"):
        line = cpu_warning(resolve_config(name, [], src), 2, name, memory=16 * 2 ** 30)
        assert "sized for a GPU" in line and "s a step" in line and "GB of memory" in line and "lego_cpu" in line
        assert "this machine has 16 GB" in line
    for name in ("lego_cpu", "default", "demo", "tiny"):
        cfg = resolve_config(name, [], src if name.startswith("lego") else None)
        assert cpu_warning(cfg, 2, name, memory=16 * 2 ** 30) is None, name
    assert estimate(resolve_config("lego_cpu", [], src), 1).seconds_per_step < 2


def test_train_on_cpu_with_the_gpu_preset_warns_before_loading(tmp_path, monkeypatch):
    """`train --config lego --device cpu` prints the warning (time a step, memory) before the trainer is
    built; lego_cpu does not."""
    from gridnerf.errors import GridNerfError

    data = make_blender(tmp_path / "data")

    def stop():  # cmd_train's next step after the warning: Warp, then the trainer
        raise GridNerfError("stopped before training")

    monkeypatch.setattr("gridnerf.cli.train.quiet_warp", stop)
    rc, out, err = gridnerf("train", "--config", "lego", "--data", data, "--device", "cpu", "--out", tmp_path / "r")
    assert rc == 2 and "stopped before training" in err
    warning = [ln for ln in err.splitlines() if ln.startswith("gridnerf: warning:")]
    assert len(warning) == 1 and "'lego' is sized for a GPU" in warning[0] and "s a step" in warning[0]
    assert "GB of memory" in warning[0] and not (tmp_path / "r").exists()
    rc, out, err = gridnerf("train", "--config", "lego_cpu", "--data", data, "--device", "cpu", "--out",
                            tmp_path / "r")
    assert rc == 2 and "warning" not in err


# --------------------------------------------------------------------------- isosurface level

def _ball(r=48, radius=0.5, sigma=40.0):
    from gridnerf.export import DensityGrid

    x = np.linspace(-1, 1, r)
    dist = np.sqrt(sum(a ** 2 for a in np.meshgrid(x, x, x, indexing="ij")))
    dens = (sigma / (1 + np.exp((dist - radius) / 0.03))).astype(np.float32)  # a soft-edged ball
    return DensityGrid(dens, np.full(3, -1.0), np.full(3, 2 / (r - 1)))


@pytest.mark.parametrize("sigma", [4.0, 40.0, 400.0])
def test_surface_level_follows_the_density_scale(sigma):
    """A ball of radius 0.5 (soft edge 0.03) at any density scale: the level scales with it, and its mesh
    sits on the ball: between the density's half-way radius (0.5) and where rays turn half opaque (0.5 +
    0.03 ln(0.03 sigma / ln 2): 0.586 at sigma = 400), up to a lattice step."""
    from gridnerf.export import marching_cubes, small_mesh_warning, surface_level

    grid = _ball(sigma=sigma)
    level, how = surface_level(grid)
    assert 0.02 * sigma < level <= 0.5 * sigma and "half opaque" in how
    mesh = marching_cubes(grid, level)
    half_opaque = 0.5 + 0.03 * max(0.0, math.log(0.03 * sigma / math.log(2)))
    assert 0.5 - 0.04 < np.median(np.linalg.norm(mesh.vertices, axis=1)) < half_opaque + 0.04
    assert small_mesh_warning(mesh, grid, level) is None


def test_a_tiny_mesh_gets_a_warning_and_an_empty_field_half_its_peak():
    from gridnerf.export import DensityGrid, marching_cubes, small_mesh_warning, surface_level

    grid = _ball(r=64, radius=0.04)
    mesh = marching_cubes(grid, surface_level(grid)[0])
    line = small_mesh_warning(mesh, grid, 1.0)
    assert line is not None and f"only {len(mesh.vertices)} vertices" in line and "--level" in line
    fog = DensityGrid(np.linspace(0.01, 0.02, 8 ** 3, dtype=np.float32).reshape(8, 8, 8), np.zeros(3), np.ones(3) / 7)
    level, how = surface_level(fog)
    assert level == pytest.approx(0.015) and "half the density's peak" in how and "no ray" in how


def test_export_and_inspect_use_one_level(young, tmp_path):
    """`export` reports the level it chose; inspect's View chooses the same one, and its isosurface view
    renders where the old default (ln 2 / voxel, above this young field's peak) had nothing to show."""
    pytest.importorskip("pyvista")
    from gridnerf.checkpoint import save_checkpoint
    from gridnerf.export import default_lattice, sample_density, surface_level
    from gridnerf.rundir import RunDir
    from gridnerf.viz.command import inspect
    from gridnerf.viz.views import View

    run = RunDir(tmp_path / "run").create(young.cfg)
    save_checkpoint(young, run.checkpoint_path)
    rc, out, err = gridnerf("export", run.path, "--mesh", tmp_path / "m.ply")
    assert rc == 0, err
    grid = sample_density(young.field, *default_lattice(young.field, young.aabb))
    level = surface_level(grid)[0]
    assert f"isosurface at density {level:.3g}" in err and f"level {level:.3g}" in out
    assert float(grid.density.max()) < math.log(2) / float(young.field.voxel_size().max())
    assert View(young, 1 << 20, None, lambda s: None, None).threshold(None, say=False) == pytest.approx(level)
    notes = []
    res = inspect(young, "isosurface", screenshot=tmp_path / "iso.png", window_size=(160, 120), log=notes.append)
    assert res.screenshot.is_file() and any(f"isosurface at density {level:.3g}" in n for n in notes)
