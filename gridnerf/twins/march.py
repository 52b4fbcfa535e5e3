"""Twin of kernels/march.py (`gridnerf.ops.march`): the brute-force traversal, every dense sample of
`sampling.uniform_samples` on the grid box, kept where the level-0 cell of its midpoint is occupied."""
from __future__ import annotations

import torch

from ..sampling import uniform_samples
from .occupancy import cell_of_points_torch, unpack_bits_torch


def march_torch(rays_o, rays_d, aabb, bitfield, levels, step: float, capacity: int | None = None,
                k_from: torch.Tensor | None = None, limit: int = 0, with_resume: bool = False):
    """Twin of `ops.march` by brute force: all dense samples on the grid box, kept where the cell of
    the midpoint is occupied (level 0 only; the coarser levels are an acceleration and change nothing);
    rounds by selecting from them (k >= k_from[r], the first `limit` a ray, resume = the next one's k).
    Returns (ray_indices [S] int32, t_start, t_end [S], demand [] int64[, resume [R] int32])."""
    rx, ry, rz = (int(v) for v in levels[0, :3].tolist())
    aabb = aabb.to(rays_o)
    ray_idx, t0, t1 = uniform_samples(rays_o, rays_d, aabb, step)
    mid = 0.5 * (t0 + t1)
    x = rays_o[ray_idx] + mid[:, None] * rays_d[ray_idx].to(rays_o)
    c = cell_of_points_torch(x, aabb, (rx, ry, rz))
    occ = unpack_bits_torch(bitfield, rx * ry * rz)
    live = t1 > t0  # dead slots may sit at t = inf (rays missing the box): never index with them
    keep = live & occ[torch.where(live, (c[:, 0] * ry + c[:, 1]) * rz + c[:, 2], 0)]
    ray_idx, t0, t1 = ray_idx[keep].int(), t0[keep], t1[keep]
    k = torch.round(t0 / step).long() if k_from is not None or limit > 0 else None
    return rounds_and_buffer(ray_idx, t0, t1, k, rays_o.shape[0], capacity, k_from, limit, with_resume)


def rounds_and_buffer(ray_idx, t0, t1, k, n: int, capacity: int | None, k_from, limit: int, with_resume: bool):
    """The twins' common tail: of the kept samples (ray_idx [S] int32 sorted, t0, t1 [S], k [S] their index
    along the ray), those with k >= k_from[r] and the first `limit` a ray (resume [n]: the next one's k, -1
    when none), then the buffer of `capacity` slots (dummy ray n, t = 0) -> ops.march's results."""
    resume = torch.full((n,), -1, dtype=torch.int32, device=t0.device)
    if k_from is not None:
        after = k >= k_from.long().to(k.device)[ray_idx.long()]
        ray_idx, t0, t1, k = ray_idx[after], t0[after], t1[after], k[after]
    if limit > 0:
        rays = torch.arange(n, device=ray_idx.device, dtype=ray_idx.dtype)
        first = torch.searchsorted(ray_idx.contiguous(), rays)
        rank = torch.arange(ray_idx.shape[0], device=ray_idx.device) - first[ray_idx.long()]
        nxt = rank == limit
        resume[ray_idx[nxt].long()] = k[nxt].int()
        take = rank < limit
        ray_idx, t0, t1 = ray_idx[take], t0[take], t1[take]
    demand = torch.tensor(ray_idx.shape[0], dtype=torch.int64, device=t0.device)
    if capacity is not None:
        s, pad = min(ray_idx.shape[0], capacity), max(0, capacity - ray_idx.shape[0])
        ray_idx = torch.cat([ray_idx[:s], ray_idx.new_full((pad,), n)])
        t0, t1 = torch.cat([t0[:s], t0.new_zeros(pad)]), torch.cat([t1[:s], t1.new_zeros(pad)])
    return (ray_idx, t0, t1, demand, resume) if with_resume else (ray_idx, t0, t1, demand)
