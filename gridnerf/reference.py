"""Plain-PyTorch ground truth: a twin of every Warp kernel (same signature) and the dense renderer.

Nothing here skips space or terminates early; everything works in float32 and float64. Tests compare
each accelerated path against these functions.
"""
from __future__ import annotations

import math

import torch

from .data.rays import ray_aabb_intersect, unit_directions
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
    # Exclusive optical depth per ray, summed within each ray on a padded [rays, longest ray] layout so
    # no ray's accuracy depends on what precedes it in the batch (the twin may sync; it is the oracle).
    offsets = segment_offsets(ray_indices, n_rays)
    pos = torch.arange(tau.shape[0], device=tau.device) - offsets[:-1][ray_indices]
    longest = int((offsets[1:] - offsets[:-1]).max()) if n_rays > 0 and tau.shape[0] > 0 else 0
    tau64 = tau.double()  # float64 sums: the twin must be at least as exact as the compensated kernel
    padded = tau64.new_zeros(n_rays, longest + 1).index_put((ray_indices, pos + 1), tau64)
    tau_before = torch.cumsum(padded, 1)[ray_indices, pos].to(tau.dtype)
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
    (0 .. X-1 along x, clamped into the grid; NaN reads as 0) -> features [N, F]."""
    res = torch.tensor(grid.shape[:3], device=coords.device, dtype=coords.dtype)
    # NaN coordinates read the grid's low face, as the kernel's min/max clamp does.
    c = torch.minimum(torch.clamp(torch.nan_to_num(coords, nan=0.0), min=0.0), res - 1)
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

    Samples lie on one grid of t shared by every box, [k * step, (k + 1) * step] for each k whose midpoint
    falls in the ray's box interval [near, far): the rule of the occupancy march (kernels/march.py), whose
    samples are therefore a subset of these, bit for bit. Every ray gets the same number of slots,
    ceil(longest interval / step) + 3 (one host sync); slots outside the interval get t_start = t_end = 0,
    so they contribute nothing. Shapes: [R*K].
    """
    near, far = ray_aabb_intersect(rays_o, rays_d, aabb)
    longest = float((far - near).max()) if rays_o.shape[0] else 0.0
    k = max(1, math.ceil(longest / step)) + 3
    n = rays_o.shape[0]
    first = torch.clamp(torch.ceil(near / step - 0.5) - 1, min=0.0)
    idx = first[:, None] + torch.arange(k, device=rays_o.device, dtype=rays_o.dtype)[None, :]
    t0 = idx * step
    t1 = (idx + 1) * step
    mid = 0.5 * (t0 + t1)
    live = (mid >= near[:, None]) & (mid < far[:, None])
    # Dead slots sit at t = 0: a ray missing the box far away may have near = far = inf.
    t0 = torch.where(live, t0, 0.0)
    t1 = torch.where(live, t1, 0.0)
    ray_indices = torch.arange(n, device=rays_o.device).repeat_interleave(k)
    return ray_indices, t0.reshape(-1), t1.reshape(-1)


def live_samples(ray_indices: torch.Tensor, t_start: torch.Tensor, t_end: torch.Tensor):
    """uniform_samples' samples without its dead slots (t_start == t_end): the same render (a dead slot adds
    exactly nothing), with the field queried only inside the box. Every ray has the longest ray's slot
    count, so on a 400x400 lego view about 45% of the slots are dead. One host sync (the count)."""
    kept = (t_end > t_start).nonzero().squeeze(1)
    return ray_indices[kept], t_start[kept], t_end[kept]


def render_rays_dense(field, rays_o, rays_d, aabb, step: float, background=None, chunk: int = 1 << 16,
                      max_samples: int = 1 << 22):
    """The oracle renderer: march every ray across the whole box at a fixed step, no skipping.

    field: anything with query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3]);
    rays_o, rays_d: [R, 3] (d normalised here, as render_rays does); aabb: [2, 3]; background: None,
    [3] or [R, 3]. Runs in the dtype of rays_o (float64 for the strictest checks).
    Chunks hold at most `chunk` rays and about `max_samples` sample slots (a 400x400 view of a
    1024-step box is ~10^8 samples: its field query would not fit in GPU memory at once); the
    samples lie on one t grid, so the chunking does not change the result.
    """
    rays_d = unit_directions(rays_d)
    if rays_o.shape[0]:
        near, far = ray_aabb_intersect(rays_o, rays_d, aabb.to(rays_o))
        slots = max(1, math.ceil(float((far - near).max()) / step)) + 3  # as uniform_samples counts them
        chunk = max(1, min(chunk, max_samples // slots))
    outs = []
    for s in range(0, rays_o.shape[0], chunk):
        o, d = rays_o[s:s + chunk], rays_d[s:s + chunk]
        ray_idx, t0, t1 = live_samples(*uniform_samples(o, d, aabb.to(o), step))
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
from .twins_visibility import *  # noqa: F401,F403,E402
from .twins_occupancy import *  # noqa: F401,F403,E402
from .encoding import sh_encode_torch  # noqa: F401,E402  (the SH kernel's twin)
from .grid_adam import masked_adam_torch  # noqa: F401,E402  (the masked Adam kernel's twin)
