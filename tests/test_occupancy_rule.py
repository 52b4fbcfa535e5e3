"""One occupancy rule (gridnerf.occupancy_rule) behind the occupancy grid, `gridnerf export`'s occupancy
array, `gridnerf inspect` (with and without an occupancy grid) and density_grid's baked cells.

The densities tell the candidate rules apart at step = tau = 0.01: 0.5 passes sigma * step > 1e-3 but not
0.01; 1.0025 passes sigma * step > 0.01 (linear) but not 1 - exp(-sigma * step) > 0.01 (the rule, sigma >
1.00503); 1.02 passes every rule, 0.05 none. So a path on any other rule gets a different occupied set.
"""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gridnerf import export as ex
from gridnerf import ops
from gridnerf.config import Config
from gridnerf.config_rules import validate
from gridnerf.density_grid import occupancy_from_density
from gridnerf.errors import ConfigError
from gridnerf.occupancy import OccupancyGrid
from gridnerf.occupancy_rule import (DEFAULT_THRESHOLD, cell_max_density, cell_occupied, density_threshold,
                                     occupied)

STEP, TAU = 0.01, 0.01
VALUES = (0.05, 0.5, 1.0025, 1.02)
EXPECTED = (False, False, False, True)
AABB = torch.tensor([[-1.0, -0.5, -1.0], [1.0, 1.5, 0.5]])


def test_the_rule_and_its_units():
    assert density_threshold(TAU, STEP) == pytest.approx(-math.log1p(-TAU) / STEP, rel=1e-15)
    sigma = np.array(VALUES)
    for d in (sigma, sigma.astype(np.float32)):
        np.testing.assert_array_equal(occupied(d, STEP, TAU), EXPECTED)
        np.testing.assert_array_equal(occupied(d, STEP, TAU), 1 - np.exp(-sigma * STEP) > TAU)
    for dt in (torch.float32, torch.float64):
        assert occupied(torch.tensor(VALUES, dtype=dt), STEP, TAU).tolist() == list(EXPECTED)
    assert not occupied(np.array([np.nan]), STEP, TAU).any() and density_threshold(0.0, STEP) == 0.0
    for tau, step in ((1.0, STEP), (-0.1, STEP), (TAU, 0.0), (TAU, math.inf)):
        with pytest.raises(ConfigError, match="occupancy"):
            density_threshold(tau, step)
    assert Config().occupancy.threshold == DEFAULT_THRESHOLD
    cfg = Config()
    cfg.occupancy.threshold = 1.0
    with pytest.raises(ConfigError, match=r"occupancy\.threshold.*\[0, 1\)"):
        validate(cfg)


def _cell_values(res, seed=0):
    """[res^3] float32: every VALUE in random cells, and half the cells dense (so the mean is far above the
    rule's cap and the grid's threshold is the rule's)."""
    g = torch.Generator().manual_seed(seed)
    n = res ** 3
    v = torch.tensor(VALUES)[torch.randint(len(VALUES), (n,), generator=g)]
    dense = torch.randperm(n, generator=g)[: n // 2]
    v[dense] = 100.0 + torch.rand(n // 2, generator=g)
    return v.reshape(res, res, res)


def test_occupancy_grid_uses_the_rule(device):
    cfg = Config().occupancy
    cfg.resolution, cfg.levels, cfg.warmup_steps, cfg.threshold = 8, 2, 0, TAU
    with ops.poisoned_outputs():
        est = OccupancyGrid.from_config(cfg, AABB.to(device), STEP)
        est.density = _cell_values(8).to(device)
        est.rebuild(0)
        got = est.occupied(0).cpu()
    assert float(est.threshold) == pytest.approx(density_threshold(TAU, STEP), rel=1e-6)
    want = occupied(est.density.cpu(), STEP, TAU)
    assert torch.equal(got, want)
    assert 0 < int((got & (est.density.cpu() < 50)).sum())  # some 1.02 cells, and none of the others
    assert torch.equal(torch.from_numpy(ex.occupancy_from_density(est.density.cpu().numpy(), STEP, TAU)).bool(), got)


def test_export_uses_the_rule():
    d = _cell_values(6, seed=1).numpy()
    occ = ex.occupancy_from_density(d, STEP, TAU)
    assert occ.dtype == np.uint8 and occ.shape == d.shape
    np.testing.assert_array_equal(occ.astype(bool), occupied(d, STEP, TAU))
    np.testing.assert_array_equal(ex.occupancy_from_density(np.array(VALUES, np.float32), STEP, TAU), EXPECTED)


class _Uniform:
    """A field of constant density over its box."""

    def __init__(self, sigma, aabb):
        self.sigma, self.aabb, self.resolution = sigma, aabb, (9, 9, 9)

    def density(self, x):
        return torch.full(x.shape[:1], self.sigma)


def test_inspect_without_a_grid_uses_the_rule_of_the_run():
    """inspect's occupancy of a run without an occupancy grid: the run's threshold at its evaluation step
    (the step its grid and `gridnerf export` use, not the training step)."""
    from gridnerf.viz.views import View

    cfg = Config()
    cfg.occupancy.threshold, cfg.occupancy.resolution = TAU, 4
    for sigma, want in zip(VALUES, EXPECTED):
        notes = []
        run = SimpleNamespace(field=_Uniform(sigma, AABB), aabb=AABB, cfg=cfg, estimator=None,
                              eval_step_size=STEP, train_step_size=0.5 * STEP)
        levels, est = View(run, 1 << 20, None, notes.append).occupancy_levels()
        occ = levels[0].occupied.values
        assert est is None and occ.shape == (4, 4, 4) and occ.dtype == bool
        assert occ.all() if want else not occ.any(), sigma
        assert f"density > {density_threshold(TAU, STEP):.3g}" in notes[0]


def test_inspect_with_a_grid_shows_its_cells(device):
    from gridnerf.viz.views import View

    cfg = Config()
    cfg.occupancy.resolution, cfg.occupancy.levels, cfg.occupancy.warmup_steps, cfg.occupancy.threshold = 8, 1, 0, TAU
    est = OccupancyGrid.from_config(cfg.occupancy, AABB.to(device), STEP)
    est.density = _cell_values(8, seed=2).to(device)
    est.rebuild(0)
    run = SimpleNamespace(field=_Uniform(1.0, AABB), aabb=AABB, cfg=cfg, estimator=est, eval_step_size=STEP)
    levels, got = View(run, 1 << 20, None, lambda s: None).occupancy_levels()
    assert got is est
    np.testing.assert_array_equal(levels[0].occupied.values, occupied(est.density.cpu().numpy(), STEP, TAU))


def test_baked_cells_use_the_rule():
    """density_grid.occupancy_from_density (MarchGrid's cells, inspect's fallback): the rule on the max of
    the vertices around a cell, and the config default when no threshold is passed."""
    for sigma, want in zip(VALUES, EXPECTED):
        vert = torch.full((9, 9, 9), sigma)
        assert occupancy_from_density(vert, 4, STEP, TAU).bool().all() == want
        assert occupancy_from_density(vert, 4, STEP).bool().all() == want  # default threshold = 0.01
        assert cell_occupied(vert, 4, STEP, TAU).all() == want
    # conservative: one dense vertex marks every cell whose vertices (widened by a cell) include it
    vert = torch.full((17, 17, 17), 0.05)
    vert[8, 8, 8] = 1.02  # a vertex of cells 3 and 4 of 8 on each axis
    occ = occupancy_from_density(vert, 8, STEP, TAU).bool()
    assert torch.equal(occ, cell_max_density(vert, 8) > density_threshold(TAU, STEP))
    assert int(occ.sum()) == 4 ** 3 and occ[2:6, 2:6, 2:6].all()
