"""Built-in analytic fields: closed-form density and colour (`query(x, d)`, like a trained field).

The fields are the ground truth for tests (visibility, occupancy, convergence): they work in any float
dtype on any device and are differentiable in x. Every object lies well inside the scene box [-1, 1]^3.
Densities are peak * sigmoid(-sdf / edge) per primitive (finite, smooth, ~0 far outside); colours are
the density-weighted mean of the primitives' colours times a mild view-dependent factor in [0.9, 1].
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import DataError

SCENES = ("spheres", "sphere", "unbounded")  # unbounded: a 360 scene with distant content (gridnerf/scenes/unbounded.py)

_EPS2 = 1e-12  # keeps sqrt differentiable at exactly 0
_LIGHT = (0.48, 0.6, 0.64)  # unit vector: view-dependent shading direction
GOLDEN = math.pi * (3.0 - math.sqrt(5.0))  # golden angle (radians)


@dataclass(frozen=True)
class Primitive:
    kind: str  # "sphere" | "box" | "torus" | "shell" (everything beyond radius size[0] from centre)
    centre: tuple[float, float, float]
    size: tuple[float, ...]  # sphere (r,), box half-extents (hx, hy, hz), torus (R, r) in its local xz plane
    colour: tuple[float, float, float]
    tilt: float = 0.0  # torus: rotation about the x axis (radians)


def _sdf(p: Primitive, x: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Signed distance [N] to one primitive (negative inside); x: the coordinates as three [N] tensors."""
    q = [xi - ci for xi, ci in zip(x, p.centre)]
    if p.kind == "sphere":
        return torch.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + _EPS2) - p.size[0]
    if p.kind == "box":
        q = [qi.abs() - hi for qi, hi in zip(q, p.size)]
        outside = torch.sqrt(sum(qi.clamp(min=0.0) ** 2 for qi in q) + _EPS2)
        return outside + torch.maximum(torch.maximum(q[0], q[1]), q[2]).clamp(max=0.0)
    if p.kind == "shell":
        return p.size[0] - torch.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + _EPS2)
    c, s = math.cos(p.tilt), math.sin(p.tilt)
    y = c * q[1] - s * q[2]
    z = s * q[1] + c * q[2]
    ring = torch.sqrt(q[0] ** 2 + z ** 2 + _EPS2) - p.size[0]
    return torch.sqrt(ring ** 2 + y ** 2 + _EPS2) - p.size[1]


class AnalyticScene:
    """A union of smooth-edged primitives: query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3]).

    peak: density inside (per unit length); edge: width of the sigmoid falloff at the surface;
    view_strength: rgb is scaled by a factor in [1 - view_strength, 1] depending on d.
    """

    def __init__(self, primitives: list[Primitive], peak: float, edge: float, view_strength: float = 0.1):
        self.primitives = primitives
        self.peak = peak
        self.edge = edge
        self.view_strength = view_strength

    def _parts(self, x: torch.Tensor) -> torch.Tensor:
        """Per-primitive densities [N, P]."""
        cols = tuple(x.t().contiguous())
        # The clamp keeps sigmoid out of subnormal floats (30x slower on CPU); the tail is peak * 1e-13.
        logits = [(_sdf(p, cols) * (-1.0 / self.edge)).clamp(min=-30.0) for p in self.primitives]
        return torch.sigmoid(torch.stack(logits, -1)) * self.peak

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """sigma [N] >= 0 at points x [N, 3]."""
        return self._parts(x).sum(-1)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        """x, d [N, 3] (d unit) -> sigma [N], rgb [N, 3] in [0, 1]."""
        parts = self._parts(x)
        sigma = parts.sum(-1)
        colours = x.new_tensor([p.colour for p in self.primitives])
        base = (parts @ colours) / (sigma[:, None] + 1e-6)
        shade = 1.0 - 0.5 * self.view_strength * (1.0 - d.to(x.dtype) @ x.new_tensor(_LIGHT))
        return sigma, base * shade[:, None]

    def bounds(self) -> torch.Tensor:
        """[2, 3] float32 box holding every primitive (before the sigmoid tail)."""
        centres = torch.tensor([p.centre for p in self.primitives])
        ext = torch.tensor([p.size if p.kind == "box" else (sum(p.size),) * 3 for p in self.primitives])
        return torch.stack([(centres - ext).amin(0), (centres + ext).amax(0)])


def analytic_field(name: str = "spheres") -> AnalyticScene:
    """The true field of a built-in scene (see SCENES)."""
    if name == "sphere":
        return AnalyticScene([Primitive("sphere", (0.0, 0.0, 0.0), (0.5,), (0.9, 0.45, 0.2))],
                             peak=50.0, edge=0.02, view_strength=0.0)
    if name == "spheres":
        return AnalyticScene([
            Primitive("sphere", (0.35, 0.3, 0.1), (0.3,), (0.9, 0.2, 0.15)),
            Primitive("sphere", (-0.4, 0.25, -0.15), (0.25,), (0.15, 0.75, 0.25)),
            Primitive("sphere", (0.0, -0.4, 0.25), (0.28,), (0.2, 0.3, 0.9)),
            Primitive("sphere", (-0.15, 0.05, 0.55), (0.15,), (0.95, 0.85, 0.2)),
            Primitive("box", (0.1, 0.0, -0.5), (0.45, 0.45, 0.08), (0.7, 0.7, 0.72)),
            Primitive("torus", (0.0, 0.0, 0.0), (0.7, 0.05), (0.85, 0.4, 0.85), tilt=0.5),
        ], peak=60.0, edge=0.02)
    if name == "unbounded":
        return unbounded_field()
    raise DataError(f"unknown built-in scene {name!r}; choose one of {', '.join(SCENES)}")


class UnboundedField(AnalyticScene):
    """An AnalyticScene with an edge width a primitive (near objects sharp, distant ones wide enough for the
    growing steps of contracted space) whose last primitive, a shell, is textured by direction: a ground /
    sky gradient under a smooth chequer of azimuth and elevation."""

    def __init__(self, primitives: list[Primitive], peak: float, edges: list[float], view_strength: float = 0.1):
        super().__init__(primitives, peak, min(edges), view_strength)
        self.edges = edges

    def _parts(self, x: torch.Tensor) -> torch.Tensor:
        cols = tuple(x.t().contiguous())
        logits = [(_sdf(p, cols) * (-1.0 / e)).clamp(min=-30.0) for p, e in zip(self.primitives, self.edges)]
        return torch.sigmoid(torch.stack(logits, -1)) * self.peak

    def query(self, x: torch.Tensor, d: torch.Tensor):
        parts = self._parts(x)
        sigma = parts.sum(-1)
        colours = x.new_tensor([p.colour for p in self.primitives])[None].expand(x.shape[0], -1, -1).clone()
        u = x / torch.sqrt((x * x).sum(-1, keepdim=True) + _EPS2)
        sky = 0.5 + 0.5 * torch.tanh(3.0 * u[:, 2:])
        base = (1 - sky) * x.new_tensor([0.45, 0.36, 0.26]) + sky * x.new_tensor([0.55, 0.72, 0.95])
        chequer = torch.sin(5.0 * torch.atan2(u[:, 1], u[:, 0])) * torch.sin(4.0 * torch.asin(u[:, 2].clamp(-1, 1)))
        colours[:, -1] = base * (0.75 + 0.25 * torch.tanh(3.0 * chequer))[:, None]
        rgb = (parts[:, :, None] * colours).sum(1) / (sigma[:, None] + 1e-6)
        shade = 1.0 - 0.5 * self.view_strength * (1.0 - d.to(x.dtype) @ x.new_tensor(_LIGHT))
        return sigma, rgb * shade[:, None]


def unbounded_field() -> UnboundedField:
    """The world field of the built-in "unbounded" scene (cameras on a ring of radius 2 around the origin):
    a table-top group within 0.8 of the origin, five pillars at distance 5 and a textured shell beyond 40."""
    ring = [Primitive("box", (5.0 * math.cos(a), 5.0 * math.sin(a), 0.0), (0.5, 0.5, 1.6), c)
            for a, c in zip([0.3 + 2 * math.pi * k / 5 for k in range(5)],
                            [(0.85, 0.3, 0.25), (0.3, 0.7, 0.35), (0.3, 0.4, 0.85), (0.9, 0.8, 0.3), (0.7, 0.4, 0.8)])]
    near = [Primitive("box", (0.0, 0.0, -0.45), (0.6, 0.6, 0.08), (0.72, 0.72, 0.75)),
            Primitive("sphere", (0.0, 0.0, 0.0), (0.35,), (0.9, 0.45, 0.2)),
            Primitive("sphere", (0.4, -0.3, -0.2), (0.17,), (0.95, 0.85, 0.2)),
            Primitive("torus", (-0.3, 0.35, -0.25), (0.2, 0.07), (0.3, 0.5, 0.9), tilt=0.4)]
    shell = Primitive("shell", (0.0, 0.0, 0.0), (40.0,), (0.5, 0.5, 0.5))
    return UnboundedField(near + ring + [shell], peak=60.0, edges=[0.02] * 4 + [0.05] * 5 + [0.5])


def look_at(positions: torch.Tensor) -> torch.Tensor:
    """OpenGL camera-to-world [N, 4, 4] for cameras at positions [N, 3] looking at the origin, +Z up."""
    back = positions / torch.linalg.norm(positions, dim=-1, keepdim=True)
    up = positions.new_tensor([0.0, 0.0, 1.0]).expand_as(back)
    up = torch.where((back[:, 2:].abs() > 0.999), positions.new_tensor([0.0, 1.0, 0.0]), up)
    right = torch.linalg.cross(up, back)
    right = right / torch.linalg.norm(right, dim=-1, keepdim=True)
    cam_up = torch.linalg.cross(back, right)
    c2w = torch.eye(4, dtype=positions.dtype).repeat(positions.shape[0], 1, 1)
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, cam_up, back, positions
    return c2w


def fibonacci_sphere(n: int, radius: float, phase: float = 0.0, z_min: float = -1.0) -> torch.Tensor:
    """n points [n, 3] (float64) spread evenly over a sphere by the golden spiral, rotated by phase;
    z_min > -1 restricts them to the cap z / radius in [z_min, 1] (equal-area steps in z)."""
    i = torch.arange(n, dtype=torch.float64)
    z = 1.0 - (1.0 - z_min) * (i + 0.5) / n
    phi = i * GOLDEN + phase
    r = torch.sqrt(1.0 - z * z)
    return radius * torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
