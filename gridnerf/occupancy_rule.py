"""The one occupancy rule: when a place counts as occupied, for the occupancy grid, `gridnerf export`'s
occupancy array, `gridnerf inspect` and the baked grids of `density_grid`.

A cell is occupied when one marching step of length `step` (world units) through it is more opaque than
`threshold`:

    1 - exp(-sigma * step) > threshold   <=>   sigma > density_threshold(threshold, step) = -log1p(-threshold) / step

sigma is a density (1 / world unit); `threshold` is an opacity in [0, 1) (`occupancy.threshold`, default
DEFAULT_THRESHOLD), so a skipped step loses at most that much opacity. The occupancy grid additionally
lowers the density threshold to the mean density (instant-ngp); see gridnerf.occupancy.
"""
from __future__ import annotations

import math

import torch

from .errors import ConfigError

DEFAULT_THRESHOLD = 0.01  # opacity of one marching step (config occupancy.threshold's default)


def density_threshold(threshold: float, step: float) -> float:
    """The density above which a step of length `step` is more opaque than `threshold`:
    -log1p(-threshold) / step. ConfigError for a threshold outside [0, 1) or a step <= 0."""
    threshold, step = float(threshold), float(step)
    if not 0.0 <= threshold < 1.0:
        raise ConfigError(f"occupancy threshold {threshold:g}: must be an opacity in [0, 1)")
    if not (math.isfinite(step) and step > 0.0):
        raise ConfigError(f"occupancy step {step:g}: must be a positive length")
    return -math.log1p(-threshold) / step


def occupied(density, step: float, threshold: float):
    """Bool mask of the same shape (torch tensor or numpy array in, the same kind out): density > the
    rule's density threshold. NaN counts as empty."""
    return density > density_threshold(threshold, step)


def cell_max_density(vertex_density: torch.Tensor, cells) -> torch.Tensor:
    """A conservative density per cell [Ox, Oy, Oz] from a vertex grid [X, Y, Z] (vertex i at
    lo + i / (X - 1) * (hi - lo)) cut into `cells` (int or triple) cells over the same box: the max over
    the vertices of every vertex cell that the cell overlaps, widened by one cell on each side (adaptive
    pooling windows may miss a partial overlap). Trilinear interpolation never exceeds its vertices' max."""
    if isinstance(cells, int):
        cells = (cells,) * 3
    d = vertex_density[None, None].float()
    vmax = torch.nn.functional.max_pool3d(d, kernel_size=2, stride=1)  # [1, 1, X-1, Y-1, Z-1]
    out = torch.nn.functional.adaptive_max_pool3d(vmax, tuple(int(c) for c in cells))
    return torch.nn.functional.max_pool3d(out, kernel_size=3, stride=1, padding=1)[0, 0]


def cell_occupied(vertex_density: torch.Tensor, cells, step: float, threshold: float) -> torch.Tensor:
    """Bool cell occupancy [Ox, Oy, Oz] of a vertex density grid by the rule, conservatively: a cell is
    occupied when cell_max_density is above density_threshold(threshold, step), so a cell marked empty
    holds no point where a step is more opaque than `threshold`."""
    return occupied(cell_max_density(vertex_density, cells), step, threshold)
