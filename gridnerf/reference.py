"""Plain-PyTorch ground truth: a twin of every Warp kernel (same signature) and the dense renderer.

Nothing here skips space or terminates early; everything works in float32 and float64. Tests compare
each accelerated path against these functions.
"""
from __future__ import annotations

import math

import torch

from .data.rays import ray_aabb_intersect
from .kernels.composite import TAU_MAX
from .types import RenderOutput


def segment_offsets(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Start offset of each ray's run in sorted packed samples: [n_rays + 1] int64 (no host sync)."""
    targets = torch.arange(n_rays + 1, device=ray_indices.device, dtype=ray_indices.dtype)
    return torch.searchsorted(ray_indices.contiguous(), targets)


def sanitize_optical_depth(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """sigma * delta with the rule of kernels/composite.py: NaN or negative counts as 0, above TAU_MAX is
    clamped, and the gradient flows only where 0 <= tau <= TAU_MAX."""
    tau = sigma * delta
    valid = (tau >= 0) & (tau <= TAU_MAX)
    return torch.where(valid, tau, torch.where(tau > TAU_MAX, torch.full_like(tau, TAU_MAX), torch.zeros_like(tau)))


def composite_torch(sigma, rgb, t_start, t_end, ray_indices, n_rays, background=None):
    """Twin of `gridnerf.composite`: packed samples sorted by ray -> (rgb [R,3], opacity [R], depth [R]).

    sigma, t_start, t_end: [S]; rgb: [S, 3]; ray_indices: [S] int (non-decreasing);
    background: None, [3] or [R, 3]. Depth is the weighted mean of sample midpoints (not normalised).
    """
    ray_indices = ray_indices.long()
    tau = sanitize_optical_depth(sigma, t_end - t_start)
    # Exclusive optical depth per ray: a global cumsum minus the ray's start value, in float64 so the
    # subtraction keeps float32 accuracy however many rays precede this one.
    tau64 = tau.double()
    csum = torch.cumsum(tau64, 0)
    offsets = segment_offsets(ray_indices, n_rays)
    start_value = torch.cat([csum.new_zeros(1), csum])[offsets[:-1]]
    tau_before = torch.clamp((csum - tau64) - start_value[ray_indices], min=0.0).to(tau.dtype)
    trans = torch.exp(-tau_before)
    weights = trans * (-torch.expm1(-tau))
    out_rgb = torch.zeros(n_rays, 3, dtype=rgb.dtype, device=rgb.device)
    out_rgb = out_rgb.index_add(0, ray_indices, weights[:, None] * rgb)
    tau_total = torch.zeros(n_rays, dtype=torch.float64, device=tau.device).index_add(0, ray_indices, tau64)
    opacity = -torch.expm1(-tau_total.to(tau.dtype))  # 1 - T_final, as the kernel computes it
    mid = 0.5 * (t_start + t_end)
    depth = torch.zeros(n_rays, dtype=tau.dtype, device=tau.device).index_add(0, ray_indices, weights * mid)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background.to(out_rgb.dtype).expand(n_rays, 3)
    return out_rgb, opacity, depth


def trilinear_torch(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Twin of `gridnerf.ops.trilinear`: grid [X, Y, Z, F], coords [N, 3] in voxel units
    (0 .. X-1 along x, clamped into the grid) -> features [N, F]."""
    res = torch.tensor(grid.shape[:3], device=coords.device, dtype=coords.dtype)
    c = torch.minimum(torch.clamp(coords, min=0.0), res - 1)
    base = torch.minimum(torch.floor(c), torch.clamp(res - 2, min=0)).long()
    frac = c - base.to(c.dtype)
    out = 0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ix = torch.clamp(base[:, 0] + dx, max=grid.shape[0] - 1)
                iy = torch.clamp(base[:, 1] + dy, max=grid.shape[1] - 1)
                iz = torch.clamp(base[:, 2] + dz, max=grid.shape[2] - 1)
                wx = frac[:, 0] if dx else 1 - frac[:, 0]
                wy = frac[:, 1] if dy else 1 - frac[:, 1]
                wz = frac[:, 2] if dz else 1 - frac[:, 2]
                out = out + (wx * wy * wz)[:, None] * grid[ix, iy, iz]
    return out


def uniform_samples(rays_o, rays_d, aabb, step: float):
    """Dense fixed-step samples across the box: packed (ray_indices, t_start, t_end), sorted by ray.

    Every ray gets the same number of slots, ceil(box diagonal / step); slots past the ray's exit get
    zero length so they contribute nothing. Shapes: [R*K].
    """
    near, far = ray_aabb_intersect(rays_o, rays_d, aabb)
    diag = float(torch.linalg.norm(aabb[1] - aabb[0]))
    k = max(1, math.ceil(diag / step))
    n = rays_o.shape[0]
    steps = torch.arange(k, device=rays_o.device, dtype=rays_o.dtype)
    t0 = near[:, None] + steps[None, :] * step
    t1 = t0 + step
    t0 = torch.minimum(t0, far[:, None])
    t1 = torch.minimum(t1, far[:, None])
    ray_indices = torch.arange(n, device=rays_o.device).repeat_interleave(k)
    return ray_indices, t0.reshape(-1), t1.reshape(-1)


def render_rays_dense(field, rays_o, rays_d, aabb, step: float, background=None, chunk: int = 1 << 16):
    """The oracle renderer: march every ray across the whole box at a fixed step, no skipping.

    field: anything with query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3]);
    rays_o, rays_d: [R, 3] (d unit length); aabb: [2, 3]; background: None, [3] or [R, 3].
    Runs in the dtype of rays_o (float64 for the strictest checks).
    """
    outs = []
    for s in range(0, rays_o.shape[0], chunk):
        o, d = rays_o[s:s + chunk], rays_d[s:s + chunk]
        ray_idx, t0, t1 = uniform_samples(o, d, aabb.to(o), step)
        mid = 0.5 * (t0 + t1)
        x = o[ray_idx] + mid[:, None] * d[ray_idx]
        sigma, rgb = field.query(x, d[ray_idx])
        bg = None
        if background is not None:
            bg = background if background.dim() == 1 else background[s:s + chunk]
        c, a, dep = composite_torch(sigma.to(o.dtype), rgb.to(o.dtype), t0, t1, ray_idx, o.shape[0], bg)
        live = (t1 > t0).to(o.dtype)
        spr = torch.zeros(o.shape[0], dtype=o.dtype, device=o.device).index_add(0, ray_idx, live)
        outs.append(RenderOutput(c, a, dep, spr))
    return RenderOutput.cat(outs)
