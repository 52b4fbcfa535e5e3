"""How an occupancy grid marches the space it lives in (OccupancyGrid's `marcher`): the linear box's
march (`BoxMarch`, ops.march, sample points o + t d) or contracted space's (`ContractMarch`,
ops.march_contract on the t grid of a gridnerf.contraction.Contraction, points contract(o + t d))."""
from __future__ import annotations

import torch

from .ops import march, march_contract, march_contract_counts, march_counts
from .rays import ray_aabb_intersect


class BoxMarch:
    """The linear box: samples [k step, (k + 1) step] in occupied cells of the grid box."""

    space = None  # render_rays' `space` for this marcher

    def march(self, rays_o, rays_d, aabb, bitfield, levels, step: float, capacity=None, k_from=None, limit: int = 0,
              with_resume: bool = False):
        """ops.march (its signature and results)."""
        return march(rays_o, rays_d, aabb, bitfield, levels, step, capacity, k_from, limit, with_resume)

    def counts(self, rays_o, rays_d, aabb, bitfield, levels, step: float) -> torch.Tensor:
        """ops.march_counts: samples [R] int32 a rendering march gives each ray."""
        return march_counts(rays_o, rays_d, aabb, bitfield, levels, step)

    @staticmethod
    def points(o: torch.Tensor, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Sample points [N, 3] of origins, directions [N, 3] at distances t [N]."""
        return o + t[:, None] * d

    @staticmethod
    def dense_samples(rays_o, rays_d, box, step: float) -> torch.Tensor:
        """The dense samples the rays have in the box (a device sum; the rendering statistics)."""
        near, far = ray_aabb_intersect(rays_o, rays_d, box.to(rays_o))
        return torch.where(far > near, torch.ceil(far / step - 0.5) - torch.ceil(near / step - 0.5), 0.0).sum()


class ContractMarch(BoxMarch):
    """Contracted space: every ray's samples of the contraction's t grid, in occupied cells of contract(o + t d)."""

    def __init__(self, space):
        self.space = space  # a gridnerf.contraction.Contraction

    def march(self, rays_o, rays_d, aabb, bitfield, levels, step: float, capacity=None, k_from=None, limit: int = 0,
              with_resume: bool = False):
        grid = self.space.t_grid(step, rays_o.dtype, rays_o.device)
        return march_contract(rays_o, rays_d, grid, aabb, bitfield, levels, capacity, k_from, limit, with_resume)

    def counts(self, rays_o, rays_d, aabb, bitfield, levels, step: float) -> torch.Tensor:
        grid = self.space.t_grid(step, rays_o.dtype, rays_o.device)
        return march_contract_counts(rays_o, rays_d, grid, aabb, bitfield, levels)

    def points(self, o, d, t):
        return self.space.points(o, d, t)

    def dense_samples(self, rays_o, rays_d, box, step: float) -> torch.Tensor:
        return torch.tensor(float(rays_o.shape[0] * self.space.samples_per_ray(step)), device=rays_o.device)
