"""Views of the built-in analytic scenes rendered by the dense reference renderer: a SceneData like a
loaded dataset's, with exact alpha."""
from __future__ import annotations

import math

import torch

from ..data.blender import background_colour
from ..data.types import Cameras, SceneData, Split
from ..rays import camera_rays, ray_aabb_intersect
from ..reference import render_rays_dense
from .analytic import GOLDEN, analytic_field, fibonacci_sphere, look_at


def make_procedural_scene(name: str = "spheres", resolution: int = 64, n_train: int = 48, n_test: int = 8,
                          background: str = "white", seed: int = 0, device="cpu",
                          radius: float = 3.2, fov_deg: float = 45.0, test_resolution: int = 0) -> SceneData:
    """Render a built-in scene: train views on a golden spiral over the whole sphere, test views on a
    second spiral offset in azimuth; images [N, resolution, resolution, 3] float32 over the background
    (the test views test_resolution pixels a side, with the same field of view; 0 = resolution)."""
    field = analytic_field(name)
    gen = torch.Generator().manual_seed(seed)
    phase = float(torch.rand((), generator=gen, dtype=torch.float64)) * 2.0 * math.pi
    bg = background_colour(background)
    # March only the box around the objects: outside it the density is < peak * exp(-10).
    margin = 10.0 * field.edge
    lo, hi = field.bounds()
    render_box = torch.stack([lo - margin, hi + margin]).to(device)
    step = 2.0 * math.sqrt(3.0) / 256.0  # scene box diagonal / 256

    def split(n: int, phase_n: float, prefix: str, resolution: int) -> Split:
        focal = 0.5 * resolution / math.tan(0.5 * math.radians(fov_deg))
        c2w = look_at(fibonacci_sphere(n, radius, phase_n)).float().to(device)
        intr = torch.tensor([focal, focal, 0.5 * resolution, 0.5 * resolution], device=device).repeat(n, 1)
        o, d = (torch.cat(t) for t in zip(*(camera_rays(c2w[k], intr[k], resolution, resolution)
                                               for k in range(n))))
        near, far = ray_aabb_intersect(o, d, render_box)
        hit = far > near  # rays missing the objects' box see the background only
        rgb = bg.to(device).repeat(o.shape[0], 1)
        alpha = torch.zeros(o.shape[0], device=device)
        with torch.no_grad():
            if hit.any():
                out = render_rays_dense(field, o[hit], d[hit], render_box, step, bg.to(device), chunk=2048)
                rgb[hit], alpha[hit] = out.rgb, out.opacity
        images = rgb.clamp(0.0, 1.0).reshape(n, resolution, resolution, 3)
        return Split(images, Cameras(c2w, intr, resolution, resolution), [f"{prefix}_{k:03d}" for k in range(n)],
                     alpha.clamp(0.0, 1.0).reshape(n, resolution, resolution))

    train = split(n_train, phase, "train", resolution)
    test = split(n_test, phase + 0.5 * GOLDEN, "test", test_resolution or resolution)
    return SceneData(name=name, train=train, test=test,
                     aabb=torch.tensor([[-1.0] * 3, [1.0] * 3], device=device), background=bg.to(device))
