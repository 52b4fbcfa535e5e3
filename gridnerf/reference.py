"""The dense reference renderer: plain PyTorch, no skipping, no early termination, float32 or float64.

Every accelerated path is tested against `render_rays_dense`; the twins of the kernels it may use live in
`gridnerf.twins` (inside `ops.torch_twins()` the field's lookups run them, so the render is plain PyTorch).
"""
from __future__ import annotations

import math

import torch

from .rays import ray_aabb_intersect, unit_directions
from .sampling import live_samples, uniform_samples
from .twins.composite import composite_torch
from .types import RenderOutput


def render_rays_dense(field, rays_o, rays_d, aabb, step: float, background=None, chunk: int = 1 << 16,
                      max_samples: int = 1 << 22, space=None):
    """The oracle renderer: march every ray across the whole box at a fixed step, no skipping.

    field: anything with query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3]);
    rays_o, rays_d: [R, 3] (d normalised here, as render_rays does); aabb: [2, 3]; background: None,
    [3] or [R, 3]. Runs in the dtype of rays_o (float64 for the strictest checks).
    Chunks hold at most `chunk` rays and about `max_samples` sample slots (a 400x400 view of a
    1024-step box is ~10^8 samples: its field query would not fit in GPU memory at once); the
    samples lie on one t grid, so the chunking does not change the result.
    space: None (the linear box) or a gridnerf.contraction.Contraction: then every ray takes every sample of
    its t grid and the field is queried at contract(o + t d) (aabb unused), the march's rule without skipping.
    """
    rays_d = unit_directions(rays_d)
    if rays_o.shape[0]:
        if space is None:
            near, far = ray_aabb_intersect(rays_o, rays_d, aabb.to(rays_o))
            slots = max(1, math.ceil(float((far - near).max()) / step)) + 3  # as uniform_samples counts them
        else:
            slots = space.samples_per_ray(step)
        chunk = max(1, min(chunk, max_samples // slots))
    outs = []
    for s in range(0, rays_o.shape[0], chunk):
        o, d = rays_o[s:s + chunk], rays_d[s:s + chunk]
        dense = uniform_samples(o, d, aabb.to(o), step) if space is None else space.samples(o, d, step)
        ray_idx, t0, t1 = live_samples(*dense)
        mid = 0.5 * (t0 + t1)
        x = o[ray_idx] + mid[:, None] * d[ray_idx] if space is None else space.points(o[ray_idx], d[ray_idx], mid)
        sigma, rgb = field.query(x, d[ray_idx])
        bg = None
        if background is not None:
            bg = background if background.dim() == 1 else background[s:s + chunk]
        c, a, dep = composite_torch(sigma.to(o.dtype), rgb.to(o.dtype), t0, t1, ray_idx, o.shape[0], bg)
        live = (t1 > t0).to(o.dtype)
        spr = torch.zeros(o.shape[0], dtype=o.dtype, device=o.device).index_add(0, ray_idx, live)
        outs.append(RenderOutput(c, a, dep, spr))
    return RenderOutput.cat(outs)
