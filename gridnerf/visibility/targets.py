"""Where the head is trained and what against: sample points (near camera-ray surfaces, in occupied
cells) and directions, and the stop-gradient density snapshot (MarchGrid) whose march gives the targets."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..density_grid import density_grid, occupancy_from_density
from ..ops import visibility_march

# The occupancy rule's threshold (gridnerf/occupancy_rule.py: 1 - exp(-sigma step) > this) for the cells the
# visibility targets march: 10x below occupancy.threshold, because a skipped cell biases every target that
# crosses it, where the renderer's skipped cell only loses a faint sample of one pixel.
TARGET_THRESHOLD = 1e-3


def sample_directions(n: int, device, generator: torch.Generator | None = None, dtype=torch.float32):
    """n unit vectors uniform on the sphere [n, 3]."""
    v = torch.randn(n, 3, device=device, generator=generator, dtype=dtype)
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-12)


def _safe_probs(p: torch.Tensor) -> torch.Tensor:
    """Non-negative finite float copy of p (NaN/inf -> 0): torch.multinomial on CUDA fails with a
    device-side assert (a dead context) on a NaN or negative entry, e.g. after a non-finite step."""
    return torch.nan_to_num(p.detach().float(), nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)


def points_from_weights(positions: torch.Tensor, weights: torch.Tensor, n: int, jitter: float = 0.0,
                        generator: torch.Generator | None = None, return_index: bool = False):
    """n points drawn from packed camera-ray samples [S, 3] with probability ~ their weights [S]
    (no host sync), plus a Gaussian jitter of std `jitter`; with return_index also the drawn rows [n]."""
    probs = _safe_probs(weights) + 1e-12
    idx = torch.multinomial(probs, n, replacement=True, generator=generator)
    p = positions.detach()[idx]
    if jitter > 0:
        p = p + jitter * torch.randn(p.shape, device=p.device, generator=generator, dtype=p.dtype)
    return (p, idx) if return_index else p


def points_from_rays(rays_o: torch.Tensor, rays_d: torch.Tensor, depth: torch.Tensor, opacity: torch.Tensor,
                     n: int, jitter: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """n points near the surfaces seen by camera rays: the expected termination point o + d D / alpha of
    rays chosen with probability ~ alpha (their total weight), jittered along the ray by N(0, jitter)."""
    a = _safe_probs(opacity)
    idx = torch.multinomial(a + 1e-12, n, replacement=True, generator=generator)
    t = depth.detach()[idx] / a[idx].clamp(min=1e-6)
    if jitter > 0:
        t = t + jitter * torch.randn(t.shape, device=t.device, generator=generator, dtype=t.dtype)
    return rays_o.detach()[idx] + t[:, None] * rays_d.detach()[idx]


def points_in_occupied(occupancy: torch.Tensor, aabb: torch.Tensor, n: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """n points uniform in the occupied cells of a cell grid [Ox, Oy, Oz] over aabb (no host sync; an
    all-empty grid falls back to uniform in the box)."""
    q = occupancy.shape
    dev = occupancy.device
    probs = (occupancy.reshape(-1) != 0).float() + 1e-12
    cell = torch.multinomial(probs, n, replacement=True, generator=generator)
    u = torch.rand(n, 3, device=dev, generator=generator)
    # fractions of the box per axis, with python-number divisors (no host-to-device copy)
    frac = torch.stack([(cell // (q[1] * q[2]) + u[:, 0]) / q[0], ((cell // q[2]) % q[1] + u[:, 1]) / q[1],
                        (cell % q[2] + u[:, 2]) / q[2]], -1)
    lo, hi = aabb[0].to(dev).float(), aabb[1].to(dev).float()
    return lo + frac * (hi - lo)


@dataclass
class MarchGrid:
    """A stop-gradient snapshot of the field's density for the target march."""

    density: torch.Tensor           # [X, Y, Z] vertex grid over aabb
    occupancy: torch.Tensor         # [Ox, Oy, Oz] uint8 cells
    aabb: torch.Tensor              # [2, 3]
    step: float
    eps: float = 1e-4

    @staticmethod
    def from_field(field, resolution=None, occ_resolution: int | None = None, step: float | None = None,
                   eps: float = 1e-4, threshold: float = TARGET_THRESHOLD, aabb: torch.Tensor | None = None) -> "MarchGrid":
        """Bake field.density over aabb (default the field's box; a head's probe needs the head's box,
        which a fitted field (field.fit_box) no longer shares)."""
        aabb = (field.aabb if aabb is None else aabb).detach().float().clone()  # not the field's own tensor
        dens = density_grid(field, resolution, aabb=aabb.to(field.aabb.device))
        if step is None:
            voxel = float(((aabb[1] - aabb[0]) / (torch.tensor(dens.shape, device=aabb.device) - 1)).min())
            step = 0.5 * voxel
        cells = occ_resolution or max(1, (dens.shape[0] - 1) // 2)
        return MarchGrid(dens, occupancy_from_density(dens, cells, step, threshold=threshold), aabb, step, eps)

    @staticmethod
    def from_density_fn(density_fn, aabb: torch.Tensor, resolution: int, step: float | None = None,
                        eps: float = 1e-4, threshold: float = TARGET_THRESHOLD) -> "MarchGrid":
        """The same from any density function (analytic scenes)."""
        class _F:
            pass
        f = _F()
        f.aabb = aabb
        f.density = density_fn
        return MarchGrid.from_field(f, resolution, step=step, eps=eps, threshold=threshold)

    def state_dict(self) -> dict:
        return {"density": self.density, "occupancy": self.occupancy, "aabb": self.aabb, "step": float(self.step),
                "eps": float(self.eps)}

    @staticmethod
    def from_state(g: dict, device) -> "MarchGrid":
        return MarchGrid(g["density"].to(device), g["occupancy"].to(device), g["aabb"].to(device), float(g["step"]),
                         float(g["eps"]))

    def march(self, x: torch.Tensor, w: torch.Tensor, t_max: torch.Tensor | None = None,
              skip: bool = True, return_samples: bool = False):
        return visibility_march(self.density, self.aabb, x.float(), w.float(), self.step,
                                self.occupancy if skip else None, self.eps, t_max, return_samples)


def distill_targets(grid: MarchGrid, x: torch.Tensor, w: torch.Tensor):
    """Stop-gradient targets (V, D) [N] from marching the density grid."""
    with torch.no_grad():
        return grid.march(x.detach(), w.detach())
