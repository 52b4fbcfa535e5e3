"""Relightable procedural scenes: analytic density with a per-point albedo, known lights, and ground-truth
images under those lights with true cast shadows.

The image model is the one of gridnerf/relight/:

    C = A * (ambient + sum_l E_l max(0, n . l) V(x + bias n, l)) + (1 - alpha) * bg

with, per camera ray, A the albedo composited by the dense reference renderer (no skipping, no background,
so premultiplied by the opacity alpha), x = o + d * depth / alpha the expected termination point,
n = -grad sigma / |grad sigma| of the ANALYTIC density (autograd, exact; -d where the gradient vanishes)
and V = exp(-int sigma) marched through the ANALYTIC density towards the light (to the box exit, or to a
point light) by the dense plain-torch march `march_density_fn`: every sample of every shadow ray, no grid,
no skipping. A MarchGrid would bake a trilinear vertex grid of the density into the ground truth, the
same approximation the trained model makes, so it could hide the model's errors; the dense march costs
seconds at these image sizes.

Scenes (RELIGHT_SCENES): "tabletop" (spheres, a box and a torus on a chequered ground slab) and "pair" (a
sphere on a slab, the tiny case for tests). Cameras follow the procedural layout (golden spiral, look_at
the origin) restricted to the upper hemisphere, as the ground slab hides everything from below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import DataError
from ..types import Surface
from ..data.blender import background_colour
from ..data.types import Cameras
from ..rays import camera_rays
from ..reference import render_rays_dense
from ..twins import march_density_fn
from .analytic import GOLDEN, AnalyticScene, Primitive, fibonacci_sphere, look_at

RELIGHT_SCENES = ("tabletop", "pair")


class AlbedoScene(AnalyticScene):
    """An AnalyticScene whose colour is a view-independent albedo: the density-weighted mean of the
    primitives' colours, the first primitive (the ground slab) optionally chequered.

    query(x [N, 3], d [N, 3]) -> (sigma [N], albedo [N, 3] in [0, 1]).
    checker: relative albedo swing of the slab's chequer (0 = plain); checker_size: side of a square.
    """

    def __init__(self, primitives: list[Primitive], peak: float, edge: float, checker: float = 0.0,
                 checker_size: float = 0.3):
        super().__init__(primitives, peak, edge, view_strength=0.0)
        self.checker = checker
        self.checker_size = checker_size

    def _albedo_from_parts(self, x: torch.Tensor, parts: torch.Tensor) -> torch.Tensor:
        colours = x.new_tensor([p.colour for p in self.primitives])[None].expand(x.shape[0], -1, -1)
        if self.checker > 0:
            k = math.pi / self.checker_size
            # A smooth chequer (tanh of a product of sines), so the field stays differentiable and learnable.
            pattern = torch.tanh(4.0 * torch.sin(k * x[:, 0]) * torch.sin(k * x[:, 1]))
            slab = colours[:, 0] * (1.0 - 0.5 * self.checker + 0.5 * self.checker * pattern)[:, None]
            colours = torch.cat([slab[:, None], colours[:, 1:]], 1)
        return (parts[:, :, None] * colours).sum(1) / (parts.sum(-1)[:, None] + 1e-6)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        parts = self._parts(x)
        return parts.sum(-1), self._albedo_from_parts(x, parts)


def relightable_field(name: str = "tabletop") -> AlbedoScene:
    """The analytic field of a relightable scene (see RELIGHT_SCENES); the slab is primitive 0."""
    if name == "tabletop":
        top = -0.34  # the slab's upper face
        return AlbedoScene([
            Primitive("box", (0.0, 0.0, top - 0.06), (0.9, 0.9, 0.06), (0.8, 0.78, 0.72)),
            Primitive("sphere", (0.28, 0.22, top + 0.3), (0.3,), (0.85, 0.25, 0.2)),
            Primitive("sphere", (-0.42, 0.32, top + 0.2), (0.2,), (0.2, 0.7, 0.3)),
            Primitive("box", (-0.2, -0.38, top + 0.24), (0.16, 0.16, 0.24), (0.25, 0.4, 0.85)),
            Primitive("torus", (0.45, -0.4, top + 0.085), (0.2, 0.085), (0.9, 0.8, 0.25), tilt=0.5 * math.pi),
        ], peak=60.0, edge=0.02, checker=0.3)
    if name == "pair":
        return AlbedoScene([
            Primitive("box", (0.0, 0.0, -0.4), (0.8, 0.8, 0.08), (0.8, 0.8, 0.8)),
            Primitive("sphere", (0.0, 0.0, 0.0), (0.32,), (0.85, 0.35, 0.2)),
        ], peak=60.0, edge=0.02)
    raise DataError(f"unknown relightable scene {name!r}; choose one of {', '.join(RELIGHT_SCENES)}")


def default_lights(name: str = "tabletop"):  # noqa: ARG001  (one set for every scene, for now)
    """(lights A for training, lights B held out): gridnerf.relight.Light lists, directional and point.

    A's azimuths are spread around the scene (30, 150, 270 degrees) so that every upward-facing surface
    is lit by at least two of them; B's lie between A's (90, 210) at other elevations and colours:
    unseen lights, not lights from an unseen side of the scene."""
    from ..relight import directional_light, point_light

    lights_a = [directional_light(40.0, 30.0, 0.85),
                directional_light(55.0, 150.0, (0.9, 0.85, 0.8)),
                point_light((0.0, -2.2, 1.8), (4.8, 4.8, 5.2))]
    lights_b = [directional_light(28.0, 90.0, (0.8, 0.85, 0.9)),
                point_light((-1.9, -1.1, 1.9), 4.6)]
    return lights_a, lights_b


# ----------------------------------------------------------------------------------------- ground truth

def analytic_normals(density_fn, x: torch.Tensor, fallback: torch.Tensor, chunk: int = 1 << 15) -> torch.Tensor:
    """n = -grad sigma / |grad sigma| [N, 3] by autograd of an analytic density; fallback [N, 3] where the
    gradient vanishes (deep inside matter or far outside)."""
    outs = []
    for s in range(0, x.shape[0], chunk):
        with torch.enable_grad():
            xs = x[s:s + chunk].detach().requires_grad_(True)
            (g,) = torch.autograd.grad(density_fn(xs).sum(), xs)
        outs.append(-g)
    g = torch.cat(outs) if outs else x.new_zeros(0, 3)
    norm = torch.linalg.norm(g, dim=-1, keepdim=True)
    return torch.where(norm > 1e-6, g / norm.clamp(min=1e-12), fallback)


GroundTruthSurface = Surface  # per camera ray of the analytic scene (gridnerf.types)


@torch.no_grad()
def true_surface(scene_field: AlbedoScene, rays_o: torch.Tensor, rays_d: torch.Tensor, render_box: torch.Tensor,
                 step: float, chunk: int = 4096) -> GroundTruthSurface:
    """Dense reference render of the analytic field (no background) and the expected surface per ray."""

    out = render_rays_dense(scene_field, rays_o, rays_d, render_box.to(rays_o), step, None, chunk=chunk)
    alpha = out.opacity
    x = rays_o + (out.depth / alpha.clamp(min=1e-6))[:, None] * rays_d
    n = analytic_normals(scene_field.density, x, -rays_d)
    return GroundTruthSurface(out.rgb, alpha, x, n)


def true_visibility(scene_field: AlbedoScene, aabb: torch.Tensor, step: float, chunk: int = 1 << 11):
    """A visibility function (x, w, t_max) -> (V, D) marching the analytic density densely (no grid, no
    skipping, no early stop): the ground truth for shadows."""

    def fn(x, w, t_max=None):
        return march_density_fn(scene_field.density, x, w, aabb.to(x), step, t_max, chunk)
    return fn


@torch.no_grad()
def shade_true(surface: GroundTruthSurface, light, visibility, bias: float, ambient: float,
               background: torch.Tensor | None, min_opacity: float = 1e-4) -> torch.Tensor:
    """The image model with ground-truth terms -> rgb [R, 3]; rays with opacity < min_opacity (their albedo
    is ~0) skip the shadow march."""
    from ..relight import shade

    return shade(surface, light, visibility, bias, ambient, background, min_opacity=min_opacity)


# ----------------------------------------------------------------------------------------- scenes

@dataclass
class RelightableScene:
    """A relightable procedural scene and its ground truth.

    field: the analytic AlbedoScene; aabb [2, 3]; background [3]; train / test: Cameras;
    lights_a (training) / lights_b (held out): lists of gridnerf.relight.Light;
    images["train_a"] [LA, N, H, W, 3], images["test_a"] [LA, M, H, W, 3], images["test_b"] [LB, M, H, W, 3]
    (and optionally images["train_b"] [LB, N, H, W, 3]): the views of a split under every light of a group
    (float, in [0, 1], over the background);
    albedo / opacity["train" | "test"]: the ground-truth A [N, H, W, 3] and alpha [N, H, W] of each view;
    ambient, bias (the shadow-ray offset along n), step (the marching step of the ground truth).
    """

    name: str
    field: AlbedoScene
    aabb: torch.Tensor
    background: torch.Tensor
    train: Cameras
    test: Cameras
    lights_a: list
    lights_b: list
    images: dict = field(default_factory=dict)
    albedo: dict = field(default_factory=dict)
    opacity: dict = field(default_factory=dict)
    ambient: float = 0.15
    bias: float = 0.1
    step: float = 0.0

    def cameras(self, split: str) -> Cameras:
        return self.train if split == "train" else self.test

    def lights(self, group: str) -> list:
        return self.lights_a if group == "a" else self.lights_b


def _cameras(positions: torch.Tensor, resolution: int, focal: float, device) -> Cameras:
    n = positions.shape[0]
    c2w = look_at(positions).float().to(device)
    intr = torch.tensor([focal, focal, 0.5 * resolution, 0.5 * resolution], device=device).repeat(n, 1)
    return Cameras(c2w, intr, resolution, resolution)


def make_relightable_scene(name: str = "tabletop", resolution: int = 64, n_train: int = 24, n_test: int = 8,
                           lights_a=None, lights_b=None, background: str = "white", seed: int = 0,
                           device="cpu", dtype=torch.float32, radius: float = 3.2, fov_deg: float = 40.0,
                           ambient: float = 0.15, bias: float = 0.1, step: float | None = None,
                           z_min: float = 0.25, groups=("train_a", "test_a", "test_b")) -> RelightableScene:
    """Render a relightable scene: by default train views under lights A (`train_a`), test views under
    lights A (`test_a`) and under the held-out lights B (`test_b`); `groups` may add "train_b" (the
    training views under the held-out lights: relighting without novel-view error). See
    RelightableScene. Deterministic for a seed (it sets the cameras' azimuth phase); lights default to
    `default_lights(name)`.

    bias: shadow rays start at x + bias n. The expected termination point sits inside the soft boundary
    (edge 0.02) of the surface it hit; 0.1 (five edge widths) keeps a lit surface from shadowing itself
    through that boundary: V > 0.98 for lights up to ~65 degrees from the normal (0.06 would give 0.9).
    step: the dense marching step of camera and shadow rays (default: box diagonal / 256).
    """
    scene_field = relightable_field(name)
    da, db = default_lights(name)
    lights_a = da if lights_a is None else list(lights_a)
    lights_b = db if lights_b is None else list(lights_b)
    gen = torch.Generator().manual_seed(seed)
    phase = float(torch.rand((), generator=gen, dtype=torch.float64)) * 2.0 * math.pi
    bg = background_colour(background).to(device=device, dtype=dtype)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=device)
    focal = 0.5 * resolution / math.tan(0.5 * math.radians(fov_deg))
    margin = 10.0 * scene_field.edge  # outside this the density is < peak * exp(-10)
    lo, hi = scene_field.bounds()
    render_box = torch.stack([torch.maximum(lo - margin, aabb[0].cpu()),
                              torch.minimum(hi + margin, aabb[1].cpu())]).to(device)
    step = step if step is not None else 2.0 * math.sqrt(3.0) / 256.0
    visibility = true_visibility(scene_field, aabb, step)

    cams = {"train": _cameras(fibonacci_sphere(n_train, radius, phase, z_min), resolution, focal, device),
            "test": _cameras(fibonacci_sphere(n_test, radius, phase + 0.5 * GOLDEN, z_min), resolution, focal,
                             device)}
    scene = RelightableScene(name, scene_field, aabb, bg, cams["train"], cams["test"], lights_a, lights_b,
                             ambient=ambient, bias=bias, step=step)
    for split in ("train", "test"):
        wanted = tuple(g for g in ("a", "b") if f"{split}_{g}" in groups)
        cam = cams[split]
        per_light = {g: [] for g in wanted}
        albedo, opacity = [], []
        for k in range(len(cam)):
            o, d = camera_rays(cam.c2w[k].to(dtype), cam.intrinsics[k].to(dtype), resolution, resolution)
            surf = true_surface(scene_field, o, d, render_box, step)
            albedo.append(surf.albedo.reshape(resolution, resolution, 3))
            opacity.append(surf.opacity.reshape(resolution, resolution))
            for g in wanted:
                per_light[g].append([shade_true(surf, light, visibility, bias, ambient, bg)
                                     .clamp(0.0, 1.0).reshape(resolution, resolution, 3)
                                     for light in scene.lights(g)])
        scene.albedo[split] = torch.stack(albedo)
        scene.opacity[split] = torch.stack(opacity)
        for g in wanted:
            # [views][lights] -> [L, N, H, W, 3]
            scene.images[f"{split}_{g}"] = torch.stack([torch.stack(v) for v in per_light[g]]).transpose(0, 1) \
                .contiguous()
    return scene
