"""A field's density sampled on a vertex lattice (stop-gradient), and the conservative cell occupancy of
such a grid: the snapshots the visibility head marches and the viewers draw."""
from __future__ import annotations

import torch

from .occupancy_rule import DEFAULT_THRESHOLD, cell_occupied


def vertex_points(aabb: torch.Tensor, res) -> torch.Tensor:
    """The vertex lattice [X, Y, Z, 3] over aabb that the kernels use: vertex i of axis a sits at
    lo + i / (res - 1) * (hi - lo)."""
    axes = [torch.linspace(float(aabb[0, k]), float(aabb[1, k]), res[k], device=aabb.device) for k in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


@torch.no_grad()
def density_grid(field, resolution=None, chunk: int = 1 << 18, aabb: torch.Tensor | None = None) -> torch.Tensor:
    """Sample field.density on a vertex grid over aabb [2, 3] (default field.aabb): [X, Y, Z]
    (stop-gradient, float32).

    resolution: an int, a triple, or None for the field's own grid resolution. The lattice matches the
    kernel's: vertex i of axis a sits at lo + i / (res - 1) * (hi - lo).
    """
    aabb = field.aabb if aabb is None else aabb
    if resolution is None:
        res = tuple(field.resolution)
    elif isinstance(resolution, int):
        res = (resolution,) * 3
    else:
        res = tuple(int(r) for r in resolution)
    pts = vertex_points(aabb, res).reshape(-1, 3)
    out = torch.cat([field.density(pts[s:s + chunk]).float() for s in range(0, pts.shape[0], chunk)])
    return out.reshape(res)


@torch.no_grad()
def occupancy_from_density(density: torch.Tensor, cells, step: float,
                           threshold: float = DEFAULT_THRESHOLD) -> torch.Tensor:
    """A conservative cell occupancy [Ox, Oy, Oz] (uint8) from a vertex density grid [X, Y, Z], by the
    occupancy rule (gridnerf.occupancy_rule.cell_occupied): a cell is occupied when a step of length `step`
    through the densest vertex around it is more opaque than `threshold` (an opacity; callers pass their
    config's). Trilinear interpolation never exceeds the vertex max, so skipping a cell marked empty loses at
    most `threshold` of opacity per step there."""
    return cell_occupied(density, cells, step, threshold).to(torch.uint8)
