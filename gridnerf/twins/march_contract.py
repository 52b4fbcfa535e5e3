"""Twin of kernels/march_contract.py (`gridnerf.ops.march_contract`): by brute force, every sample of the
contract t grid (sampling.contract_samples), kept where the level-0 cell of contract(o + mid d) is occupied."""
from __future__ import annotations

import torch

from ..contraction import contract
from ..sampling import contract_samples
from .march import rounds_and_buffer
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
    ray_idx, t0, t1, j = ray_idx[keep].int(), t0[keep], t1[keep], j[keep]
    return rounds_and_buffer(ray_idx, t0, t1, j, n, capacity, k_from, limit, with_resume)
