"""Torch wrappers of kernels/visibility.py (no autograd: visibility targets are stop-gradient) and the
density grid they march."""
from __future__ import annotations

import torch

from .kernels import visibility as visibility_kernels
from .ops import _alloc, launch


def visibility_march(density: torch.Tensor, aabb: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
                     step: float, occupancy: torch.Tensor | None = None, eps: float = 1e-4,
                     t_max: torch.Tensor | None = None, return_samples: bool = False):
    """March a density vertex grid from points x along unit directions w (Warp kernel, one thread each).

    density: [X, Y, Z] over aabb [2, 3] (float32 or float64; the dtype of x rules); x, w: [N, 3];
    occupancy: None or [Ox, Oy, Oz] cells over aabb (bool / uint8, 0 = empty, skipped);
    eps: stop once the transmittance falls below it (0 = never); t_max: None or [N] per-ray limit.
    Returns V [N] (transmittance to the box exit or t_max) and D [N] = sum T_i alpha_i t_i (expected
    termination depth, not normalised by 1 - V), plus the samples evaluated [N] int32 if asked.
    Runs under no_grad semantics: nothing here carries a gradient.
    """
    dt = x.dtype
    dev = x.device
    n = x.shape[0]
    with torch.no_grad():
        dens = density.detach().to(device=dev, dtype=dt).contiguous()
        a = aabb.detach().to(device=dev, dtype=dt).reshape(-1)
        # fill_ with numbers, not torch.tensor([...], device=...): that is a host-to-device copy, which
        # synchronises the stream (the march runs in every distillation step)
        params = torch.empty(8, dtype=dt, device=dev)
        params[:6].copy_(a)
        params[6:7].fill_(float(step))
        params[7:8].fill_(float(eps))
        if occupancy is None:
            occ = torch.zeros((1, 1, 1), dtype=torch.uint8, device=dev)
            use = 0
        else:
            occ = occupancy.detach().to(device=dev, dtype=torch.uint8).contiguous()
            use = 1
        if t_max is None:
            tm = torch.full((n,), float("inf"), dtype=dt, device=dev)
        else:
            tm = t_max.detach().to(device=dev, dtype=dt).contiguous()
        vis = _alloc((n,), x)
        depth = _alloc((n,), x)
        samples = _alloc((n,), x, dtype=torch.int32)
        if n > 0:
            launch(visibility_kernels.visibility_march, n,
                   [dens, occ, use, params, x.detach().contiguous(), w.detach().to(dt).contiguous(), tm],
                   [vis, depth, samples], dev)
    if return_samples:
        return vis, depth, samples
    return vis, depth


def vertex_points(aabb: torch.Tensor, res) -> torch.Tensor:
    """The vertex lattice [X, Y, Z, 3] over aabb that the kernels use: vertex i of axis a sits at
    lo + i / (res - 1) * (hi - lo)."""
    axes = [torch.linspace(float(aabb[0, k]), float(aabb[1, k]), res[k], device=aabb.device) for k in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


@torch.no_grad()
def density_grid(field, resolution=None, chunk: int = 1 << 18) -> torch.Tensor:
    """Sample field.density on a vertex grid over field.aabb: [X, Y, Z] (stop-gradient, float32).

    resolution: an int, a triple, or None for the field's own grid resolution. The lattice matches the
    kernel's: vertex i of axis a sits at lo + i / (res - 1) * (hi - lo).
    """
    aabb = field.aabb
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
