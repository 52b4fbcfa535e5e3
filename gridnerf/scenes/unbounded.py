"""Built-in scenes beyond a box: "unbounded" (a 360 capture of a table-top group with pillars and a textured
far shell behind it), whose views the dense reference renders in contracted space, and a forward-facing
procedural capture with LLFF-style near / far bounds (make_forward_scene, for scene.space = "ndc")."""
from __future__ import annotations

import math

import torch

from ..contraction import Contraction, uncontract
from ..data.blender import background_colour
from ..data.types import LlffScene
from ..data.types import Cameras, SceneData, Split
from ..rays import camera_rays
from ..reference import render_rays_dense
from .analytic import AnalyticScene, Primitive, look_at, unbounded_field

RING_RADIUS = 2.0  # the cameras' ring around the origin: the auto normalisation's radius (gridnerf.spaces)
GROUND_TRUTH_STEP = math.sqrt(3.0) * 2.0 / 256  # the reference's linear step in normalised units


class ContractedField:
    """A world field seen from contracted space: query(c [N, 3], d) -> (sigma, rgb) at the world point
    center + radius * uncontract(c), sigma per normalised unit (radius x the world density). The oracle
    of a contract-space render of an analytic scene."""

    def __init__(self, world, center=(0.0, 0.0, 0.0), radius: float = 1.0):
        self.world, self.center, self.radius = world, center, float(radius)

    def _world(self, c: torch.Tensor) -> torch.Tensor:
        return c.new_tensor(self.center) + self.radius * uncontract(c)

    def density(self, c: torch.Tensor) -> torch.Tensor:
        return self.world.density(self._world(c)) * self.radius

    def query(self, c: torch.Tensor, d: torch.Tensor):
        sigma, rgb = self.world.query(self._world(c), d)
        return sigma * self.radius, rgb


def ring_cameras(n: int, phase: float, resolution: int, fov_deg: float, heights=(0.25, -0.25)) -> Cameras:
    """n cameras evenly around a ring of RING_RADIUS (heights alternating), looking at the origin, +Z up."""
    a = phase + 2.0 * math.pi * torch.arange(n, dtype=torch.float64) / n
    z = torch.tensor([heights[k % len(heights)] for k in range(n)], dtype=torch.float64)
    pos = torch.stack([RING_RADIUS * torch.cos(a), RING_RADIUS * torch.sin(a), z], -1)
    focal = 0.5 * resolution / math.tan(0.5 * math.radians(fov_deg))
    intr = torch.tensor([focal, focal, 0.5 * resolution, 0.5 * resolution]).repeat(n, 1)
    return Cameras(look_at(pos).float(), intr, resolution, resolution)


def make_unbounded_scene(name: str = "unbounded", resolution: int = 64, n_train: int = 48, n_test: int = 8,
                         background: str = "white", seed: int = 0, device="cpu", fov_deg: float = 60.0,
                         test_resolution: int = 0, step: float = GROUND_TRUTH_STEP) -> SceneData:
    """Render the "unbounded" scene: train views on a ring of radius 2 (heights +-0.25), test views between
    them at height 0, every image through the dense reference in contracted space (center 0, radius 2, the
    default sampling; far = 4x the shell's normalised distance, past which its opacity leaves ~0 light).
    SceneData.aabb is the unit ball's box in world units ([-2, 2]^3): what scene.space = "box" would see."""
    world = unbounded_field()
    field = ContractedField(world, radius=RING_RADIUS)
    shell = world.primitives[-1].size[0] / RING_RADIUS
    sampling = Contraction(t_lin=2.0, near=0.05, far=4.0 * shell)
    gen = torch.Generator().manual_seed(seed)
    phase = float(torch.rand((), generator=gen, dtype=torch.float64)) * 2.0 * math.pi
    bg = background_colour(background).to(device)
    aabb = torch.tensor([[-RING_RADIUS] * 3, [RING_RADIUS] * 3], device=device)

    def split(cams: Cameras, prefix: str) -> Split:
        o, d = (torch.cat(t) for t in zip(*(camera_rays(cams.c2w[k].to(device), cams.intrinsics[k].to(device),
                                                       cams.width, cams.height) for k in range(len(cams)))))
        with torch.no_grad():
            out = render_rays_dense(field, o / RING_RADIUS, d, aabb, step, bg, chunk=4096, space=sampling)
        n, h, w = len(cams), cams.height, cams.width
        return Split(out.rgb.clamp(0.0, 1.0).reshape(n, h, w, 3), Cameras(cams.c2w.to(device), cams.intrinsics.to(device),
                     w, h), [f"{prefix}_{k:03d}" for k in range(n)], out.opacity.clamp(0.0, 1.0).reshape(n, h, w))

    train = split(ring_cameras(n_train, phase, resolution, fov_deg), "train")
    test = split(ring_cameras(n_test, phase + math.pi / max(n_train, 1), test_resolution or resolution, fov_deg,
                              heights=(0.0,)), "test")
    return SceneData(name=name, train=train, test=test, aabb=aabb, background=bg)


def forward_field() -> AnalyticScene:
    """A forward-facing world: objects 2.5 to 9 units down -z and a back wall at 30 (cameras at z ~ 0)."""
    return AnalyticScene([
        Primitive("box", (0.0, 0.0, -31.0), (22.0, 22.0, 1.0), (0.55, 0.6, 0.7)),
        Primitive("sphere", (-0.7, 0.25, -2.8), (0.35,), (0.9, 0.35, 0.2)),
        Primitive("box", (1.0, -0.6, -4.5), (0.4, 0.6, 0.4), (0.25, 0.7, 0.35)),
        Primitive("torus", (0.2, 0.8, -6.0), (0.9, 0.2), (0.3, 0.4, 0.9), tilt=1.2),
        Primitive("sphere", (1.8, 1.4, -8.0), (0.8,), (0.95, 0.85, 0.3)),
    ], peak=40.0, edge=0.05, view_strength=0.1)


def make_forward_scene(resolution: int = 32, n_views: int = 15, background: str = "black", seed: int = 0,
                       device="cpu", fov_deg: float = 55.0, test_every: int = 8, step: float = 0.04) -> LlffScene:
    """A forward-facing capture like LLFF's: n_views cameras on a jittered 0.6 x 0.4 grid at z = 0, all
    looking down -z, rendered by the dense reference in the world box of the content; near / far bounds
    [N, 2] per view (2.3, 31) and LLFF's split (every test_every-th view held out)."""
    world = forward_field()
    gen = torch.Generator().manual_seed(seed)
    cols = math.ceil(math.sqrt(n_views * 1.5))
    k = torch.arange(n_views, dtype=torch.float64)
    pos = torch.stack([(k % cols) / max(cols - 1, 1) * 0.6 - 0.3, (k // cols) / max((n_views - 1) // cols, 1) * 0.4 - 0.2,
                       torch.zeros(n_views, dtype=torch.float64)], -1)
    pos[:, :2] += 0.02 * torch.randn(n_views, 2, generator=gen, dtype=torch.float64)
    c2w = torch.eye(4).repeat(n_views, 1, 1)
    c2w[:, :3, 3] = pos.float()
    h, w = resolution, int(round(resolution * 4 / 3))
    focal = 0.5 * w / math.tan(0.5 * math.radians(fov_deg))
    intr = torch.tensor([focal, focal, 0.5 * w, 0.5 * h]).repeat(n_views, 1)
    box = torch.tensor([[-22.5, -22.5, -32.5], [22.5, 22.5, -1.0]], device=device)
    bg = background_colour(background).to(device)
    images = []
    for i in range(n_views):
        o, d = camera_rays(c2w[i].to(device), intr[i].to(device), w, h)
        with torch.no_grad():
            images.append(render_rays_dense(world, o, d, box, step, bg, chunk=4096).rgb.clamp(0, 1).reshape(h, w, 3))
    bounds = torch.tensor([[2.3, 31.0]]).repeat(n_views, 1)
    test = list(range(0, n_views, test_every))
    train = [i for i in range(n_views) if i % test_every]

    def split(idx):
        return Split(torch.stack([images[i] for i in idx]), Cameras(c2w[idx].to(device), intr[idx].to(device), w, h),
                     [f"view_{i:03d}" for i in idx])

    return LlffScene(name="forward", train=split(train), test=split(test), aabb=box, background=bg,
                     train_bounds=bounds[train], test_bounds=bounds[test], world_from_file=torch.eye(4, dtype=torch.float64))
