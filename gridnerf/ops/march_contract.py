"""The march through contracted space (kernels/march_contract.py): scene.space = contract."""
from __future__ import annotations

import torch

from ..kernels import march_contract as kernels
from .launch import alloc_output, launch
from .march import count_and_write


def _head(rays_o, rays_d, t_grid, aabb, bitfield, levels, k_from, limit):
    dt, dev = rays_o.dtype, rays_o.device
    none = torch.empty(0, dtype=torch.int32, device=dev)
    return [rays_o.contiguous(), rays_d.to(dt).contiguous(), t_grid.to(dt).contiguous(), aabb.to(dt).contiguous(),
            bitfield.contiguous(), levels, levels.shape[0], none if k_from is None else k_from.int().contiguous(),
            int(limit)], none


def march_contract(rays_o, rays_d, t_grid, aabb, bitfield, levels, capacity: int | None = None,
                   k_from: torch.Tensor | None = None, limit: int = 0, with_resume: bool = False):
    """Skipping march in contracted space (one Warp thread per ray, count then write pass).

    rays_o, rays_d: [R, 3] normalised origins and unit directions (float32 or float64); t_grid: [K + 1]
    sample boundaries (gridnerf.sampling.contract_t_grid); aabb: [2, 3] the grid box in contracted space;
    bitfield, levels: the occupancy grid's (ops.level_table). Sample j is [t_grid[j], t_grid[j + 1]], taken
    where contract(o + mid d) lies in an occupied cell; sorted by ray.
    Returns (ray_indices [S] int32, t_start [S], t_end [S], demand [] int64[, resume [R] int32]), with the
    capacity / rounds conventions of ops.march (k_from and resume count samples j of the t grid).
    """
    head, _ = _head(rays_o, rays_d, t_grid, aabb, bitfield, levels, k_from, limit)
    return count_and_write(kernels.march_contract_count, kernels.march_contract_write, head, rays_o, capacity,
                           with_resume)


def march_contract_counts(rays_o, rays_d, t_grid, aabb, bitfield, levels) -> torch.Tensor:
    """How many samples `march_contract` gives each ray -> counts [R] int32 (the count pass, no host sync)."""
    n, dev = rays_o.shape[0], rays_o.device
    head, none = _head(rays_o, rays_d, t_grid, aabb, bitfield, levels, None, 0)
    counts = alloc_output((n,), rays_o, torch.int32)
    if n:
        launch(kernels.march_contract_count, n, head, [counts, none], dev)
    return counts
