"""A field's density sampled on a vertex lattice (stop-gradient), and the conservative cell occupancy of
such a grid: the snapshots the visibility head marches and the viewers draw."""
from __future__ import annotations

import torch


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
def occupancy_from_density(density: torch.Tensor, cells, step: float, threshold: float = 1e-3) -> torch.Tensor:
    """A conservative cell occupancy [Ox, Oy, Oz] (uint8) from a vertex density grid: a cell is occupied
    when the max of the density over the vertices of the cells it overlaps, times step, exceeds threshold.
    Trilinear interpolation never exceeds the vertex max, so skipping a cell marked empty loses at most
    threshold of optical depth per sample there."""
    if isinstance(cells, int):
        cells = (cells,) * 3
    d = density[None, None].float()
    # Max over each cell's 8 vertices, then resample to the requested cell count (max pooling ratio).
    vmax = torch.nn.functional.max_pool3d(d, kernel_size=2, stride=1)  # [1,1,X-1,Y-1,Z-1] per vertex cell
    out = torch.nn.functional.adaptive_max_pool3d(vmax, tuple(cells))
    # adaptive pooling windows may not cover partial overlaps: dilate by one cell to stay conservative.
    out = torch.nn.functional.max_pool3d(out, kernel_size=3, stride=1, padding=1)
    return (out[0, 0] * step > threshold).to(torch.uint8)
