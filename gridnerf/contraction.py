"""scene.space = "contract": mip-NeRF 360's contraction of unbounded space into the cube [-2, 2]^3, and the
sampling of contracted rays (plain torch, any float dtype, no host sync but the t grid's one-time build).

Points are in normalised units, x = (x_world - center) / radius (gridnerf.spaces). The contraction uses the
L-infinity norm m = max |x_i| (nerfstudio's choice for nerfacto): contract(x) = x for m <= 1, else
(2 - 1/m) x / m, so the contracted set is the cube [-2, 2]^3 and a cubic grid over it has no cell that
no point reaches (the L2 ball would leave the cube's corners, 48% of its volume, unused).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .sampling import contract_samples, contract_t_grid

CONTRACTED_BOX = ((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))  # the grid box of contracted space


def contract(x: torch.Tensor) -> torch.Tensor:
    """Points [N, 3] -> contracted points [N, 3] in (-2, 2)^3. The arithmetic (m, then (2 - 1/m) / m, then
    x times it) is the one kernels/march_contract.py uses, so both give the same bits."""
    m = x.abs().amax(-1, keepdim=True)
    s = (2.0 - 1.0 / m) / m
    return torch.where(m <= 1.0, x, x * s)


def uncontract(c: torch.Tensor) -> torch.Tensor:
    """Contracted points [N, 3] (L-infinity norm < 2) -> points [N, 3], the inverse of `contract`:
    m = 1 / (2 - s) for s = max |c_i| > 1."""
    s = c.abs().amax(-1, keepdim=True)
    m = 1.0 / (2.0 - s)
    return torch.where(s <= 1.0, c, c * (m / s))


def lipschitz_inf(m: torch.Tensor) -> torch.Tensor:
    """The contraction's local Lipschitz bound (L-infinity to L-infinity) at points of norm m: 1 inside the
    unit cube, (4m - 3) / m^2 outside (at most 4/3, at m = 1.5): the row sums of its Jacobian
    h I + h'(m) x e_k^T, h = (2m - 1) / m^2. What the march's exact skipping relies on (tested)."""
    return torch.where(m <= 1.0, torch.ones_like(m), (4.0 * m - 3.0) / (m * m))


@dataclass
class Contraction:
    """The sampling of contracted space, shared by the march, the twin and the dense reference.

    Sample k of every ray covers [T(k), T(k+1)] of its normalised distance t (sampling.contract_t_grid):
    T(u) = u step up to t_lin, t_lin exp(u step / t_lin - 1) beyond, kept while its midpoint lies in
    [near, far). The field and the occupancy grid see contract(o + t d)."""

    t_lin: float
    near: float = 0.05
    far: float = 1000.0
    _grids: dict = field(default_factory=dict, repr=False, compare=False)

    def t_grid(self, step: float, dtype=torch.float32, device="cpu") -> torch.Tensor:
        """[K + 1] boundaries T of the K samples of every ray (built once per step, dtype and device)."""
        key = (float(step), dtype, str(torch.device(device)))
        if key not in self._grids:
            self._grids[key] = contract_t_grid(step, self.t_lin, self.near, self.far, dtype, device)
        return self._grids[key]

    def samples(self, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float):
        """Every ray's K samples, packed (ray_indices [R*K], t_start, t_end); see sampling.contract_samples."""
        return contract_samples(rays_o, rays_d, self.t_grid(step, rays_o.dtype, rays_o.device))

    def samples_per_ray(self, step: float) -> int:
        """K: the samples of a whole ray (before skipping)."""
        return self.t_grid(step).shape[0] - 1

    @staticmethod
    def points(o: torch.Tensor, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Contracted sample points [N, 3] of origins, directions [N, 3] at distances t [N]."""
        return contract(o + t[:, None] * d)
