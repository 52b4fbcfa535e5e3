"""Sampling rules shared by the accelerated renderer and the twins: the t grid of samples, packed-sample
offsets and the optical-depth rule of kernels/composite.py. Plain torch, no Warp launch."""
from __future__ import annotations

import math

import torch

from .kernels.composite import TAU_MAX
from .rays import ray_aabb_intersect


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


def optical_depth_before(sigma, t_start, t_end, ray_indices, n_rays: int):
    """Optical depth in front of each packed sample (exclusive per ray) [S] and each ray's total [n_rays],
    float64, by the composite's tau rule."""
    tau = sanitize_optical_depth(sigma, t_end - t_start).double()
    csum = torch.cumsum(tau, 0)
    seg = torch.cat([csum.new_zeros(1), csum])[segment_offsets(ray_indices, n_rays)]  # [n_rays + 1]
    return torch.clamp(csum - tau - seg[:-1][ray_indices.long()], min=0.0), seg[1:] - seg[:-1]


def transmittance_before(sigma, t_start, t_end, ray_indices, n_rays: int) -> torch.Tensor:
    """Transmittance [S] in front of each packed sample (exclusive per ray), by the composite's tau rule."""
    return torch.exp(-optical_depth_before(sigma, t_start, t_end, ray_indices, n_rays)[0])


def contract_t_grid(step: float, t_lin: float, near: float, far: float, dtype=torch.float32, device="cpu"):
    """The t grid of contracted space (scene.space = contract) -> boundaries T [K + 1] in dtype.

    T(u) = u step for u step <= t_lin, t_lin exp(u step / t_lin - 1) beyond: constant steps up to t_lin,
    then steps growing in proportion to the distance (instant-ngp's cone stepping in closed form; T and its
    slope are continuous at t_lin). Sample k is [T(k), T(k + 1)]; the grid keeps the k whose midpoint
    0.5 (T(k) + T(k + 1)), in float64, lies in [near, far). One table serves the march, its twin and the
    dense reference, so all three sample the very same intervals."""
    if not (step > 0 and t_lin > 0 and 0 <= near < far and math.isfinite(far)):
        raise ValueError(f"contract t grid needs step, t_lin > 0 and 0 <= near < far < inf, got step={step}, "
                         f"t_lin={t_lin}, near={near}, far={far}")
    u_far = far / step if far <= t_lin else t_lin / step * (1.0 + math.log(far / t_lin))
    u = torch.arange(int(math.ceil(u_far)) + 3, dtype=torch.float64)
    t = u * step
    bounds = torch.where(t <= t_lin, t, t_lin * torch.exp(t / t_lin - 1.0))
    mid = 0.5 * (bounds[:-1] + bounds[1:])
    kept = ((mid >= near) & (mid < far)).nonzero().squeeze(1)
    if kept.numel() == 0:
        raise ValueError(f"contract t grid: no sample between near={near} and far={far} at step {step}")
    grid = bounds[int(kept[0]):int(kept[-1]) + 2].to(dtype)
    if not bool((grid[1:] > grid[:-1]).all()):
        raise ValueError(f"contract t grid: step {step} is too fine for {dtype} at distance {far}")
    return grid.to(device)


def contract_samples(rays_o: torch.Tensor, rays_d: torch.Tensor, t_grid: torch.Tensor):
    """Every ray's samples of the t grid [K + 1], packed (ray_indices [R*K], t_start, t_end), sorted by ray.
    Rays with a non-finite origin or direction, or a zero direction, get dead slots (t_start = t_end = 0),
    as the march gives them no sample."""
    n, k = rays_o.shape[0], t_grid.shape[0] - 1
    t_grid = t_grid.to(rays_o)
    ok = torch.isfinite(rays_o).all(-1) & torch.isfinite(rays_d).all(-1) & (rays_d.abs().amax(-1) > 0)
    t0 = torch.where(ok[:, None], t_grid[None, :-1], 0.0)
    t1 = torch.where(ok[:, None], t_grid[None, 1:], 0.0)
    ray_indices = torch.arange(n, device=rays_o.device).repeat_interleave(k)
    return ray_indices, t0.reshape(-1), t1.reshape(-1)
