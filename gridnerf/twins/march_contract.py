"""Twin of kernels/march_contract.py (`gridnerf.ops.march_contract`): by brute force, every sample of the
contract t grid (sampling.contract_samples), kept where the level-0 cell of contract(o + mid d) is occupied."""
from __future__ import annotations

import torch

from ..contraction import contract
from ..sampling import contract_samples
from .occupancy import cell_of_points_torch, unpack_bits_torch


def march_contract_torch(rays_o, rays_d, t_grid, aabb, bitfield, levels, capacity: int | None = None,
                         k_from: torch.Tensor | None = None, limit: int = 0, with_resume: bool = False):
    """Twin of `ops.march_contract`: all K samples of every ray tested (level 0 only; the coarser levels
    only let the kernel skip); rounds by selecting from them (j >= k_from[r], the first `limit` a ray,
    resume = the next one's j). Returns (ray_indices [S] int32, t_start, t_end [S], demand [] int64
    [, resume [R] int32])."""
    rx, ry, rz = (int(v) for v in levels[0, :3].tolist())
    n, k = rays_o.shape[0], t_grid.shape[0] - 1
    rays_d = rays_d.to(rays_o)
    ray_idx, t0, t1 = contract_samples(rays_o, rays_d, t_grid)
    j = torch.arange(k, device=rays_o.device).repeat(n)
    mid = 0.5 * (t0 + t1)
    c = contract(rays_o[ray_idx] + mid[:, None] * rays_d[ray_idx])
    live = t1 > t0
    cells = cell_of_points_torch(torch.where(live[:, None], c, 0.0), aabb.to(rays_o), (rx, ry, rz))
    occ = unpack_bits_torch(bitfield, rx * ry * rz)
    keep = live & occ[(cells[:, 0] * ry + cells[:, 1]) * rz + cells[:, 2]]
    if k_from is not None:
        keep &= j >= k_from.long().to(j.device)[ray_idx]
    ray_idx, t0, t1, j = ray_idx[keep].int(), t0[keep], t1[keep], j[keep]
    resume = torch.full((n,), -1, dtype=torch.int32, device=rays_o.device)
    if limit > 0:
        first = torch.searchsorted(ray_idx.contiguous(), torch.arange(n, device=ray_idx.device, dtype=ray_idx.dtype))
        rank = torch.arange(ray_idx.shape[0], device=ray_idx.device) - first[ray_idx.long()]
        nxt = rank == limit
        resume[ray_idx[nxt].long()] = j[nxt].int()
        take = rank < limit
        ray_idx, t0, t1 = ray_idx[take], t0[take], t1[take]
    demand = torch.tensor(ray_idx.shape[0], dtype=torch.int64, device=rays_o.device)
    if capacity is not None:
        s, pad = min(ray_idx.shape[0], capacity), max(0, capacity - ray_idx.shape[0])
        ray_idx = torch.cat([ray_idx[:s], ray_idx.new_full((pad,), n)])
        t0, t1 = torch.cat([t0[:s], t0.new_zeros(pad)]), torch.cat([t1[:s], t1.new_zeros(pad)])
    return (ray_idx, t0, t1, demand, resume) if with_resume else (ray_idx, t0, t1, demand)
