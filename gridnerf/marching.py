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
              with_resume: bool = False, segments: int = 1):
        """ops.march (its signature and results)."""
        return march(rays_o, rays_d, aabb, bitfield, levels, step, capacity, k_from, limit, with_resume, segments)

    def counts(self, rays_o, rays_d, aabb, bitfield, levels, step: float) -> torch.Tensor:
        """ops.march_counts: samples [R] int32 a rendering march gives each ray."""
        return march_counts(rays_o, rays_d, aabb, bitfield, levels, step)

    @staticmethod
    def points(o: torch.Tensor, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Sample points [N, 3] of origins, directions [N, 3] at distances t [N]."""
        return o + t[:, None] * d

    @staticmethod
    def step_growth(x: torch.Tensor, aabb: torch.Tensor, resolution) -> torch.Tensor | None:
        """How much longer than the base step a sample in the cell around grid point x [N, 3] (of a grid of
        `resolution` (X, Y, Z) cells over aabb [2, 3]) can be, [N]; None: never (the box's steps are all one
        length)."""
        return None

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
              with_resume: bool = False, segments: int = 1):
        """ops.march_contract (one thread a ray: `segments` is the box march's only)."""
        grid = self.space.t_grid(step, rays_o.dtype, rays_o.device)
        return march_contract(rays_o, rays_d, grid, aabb, bitfield, levels, capacity, k_from, limit, with_resume)

    def counts(self, rays_o, rays_d, aabb, bitfield, levels, step: float) -> torch.Tensor:
        grid = self.space.t_grid(step, rays_o.dtype, rays_o.device)
        return march_contract_counts(rays_o, rays_d, grid, aabb, bitfield, levels)

    def points(self, o, d, t):
        return self.space.points(o, d, t)

    def step_growth(self, x: torch.Tensor, aabb: torch.Tensor, resolution) -> torch.Tensor:
        """Past t_lin a step is base * t / t_lin. A cell whose outer L-inf norm in contracted space is s > 1
        holds world points of L-inf norm up to M = 1 / (2 - s), so at most sqrt(3) M + 1 from a camera in
        the unit ball (the auto radius puts them there): its samples are up to max(1, min(far, that) / t_lin)
        base steps long."""
        extent = aabb[1] - aabb[0]
        cell = torch.stack([extent[i] / r for i, r in enumerate(resolution)]).amax()  # a device scalar: no sync
        s = (x.abs().amax(-1) + cell).clamp(max=2.0 - 1e-6)
        reach = torch.where(s > 1.0, 3.0 ** 0.5 / (2.0 - s), 3.0 ** 0.5 * s) + 1.0
        return (reach.clamp(max=self.space.far) / self.space.t_lin).clamp(min=1.0)

    def dense_samples(self, rays_o, rays_d, box, step: float) -> torch.Tensor:
        return torch.tensor(float(rays_o.shape[0] * self.space.samples_per_ray(step)), device=rays_o.device)
