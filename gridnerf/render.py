"""render_rays(): the accelerated path — march -> field -> composite (Warp kernels)."""
from __future__ import annotations

import torch

from .ops import composite
from .reference import uniform_samples
from .types import RenderOutput


def render_rays(field, rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float,
                background=None, estimator=None, chunk: int | None = None) -> RenderOutput:
    """Render rays [R, 3] (unit directions) through `field` (query(x, d) -> sigma, rgb).

    With `estimator=None` every ray is marched uniformly across the box at `step` (the same samples as
    the dense reference); an occupancy estimator, when given, supplies skipping samples instead.
    `chunk` splits large batches (evaluation); training passes None.
    """
    if chunk is not None and rays_o.shape[0] > chunk:
        bgs = [background if background is None or background.dim() == 1 else background[s:s + chunk]
               for s in range(0, rays_o.shape[0], chunk)]
        return RenderOutput.cat([
            render_rays(field, rays_o[s:s + chunk], rays_d[s:s + chunk], aabb, step, bg, estimator)
            for s, bg in zip(range(0, rays_o.shape[0], chunk), bgs)])
    n = rays_o.shape[0]
    if estimator is None:
        ray_idx, t0, t1 = uniform_samples(rays_o, rays_d, aabb, step)
    else:
        ray_idx, t0, t1 = estimator.sample(field, rays_o, rays_d, step)
    mid = 0.5 * (t0 + t1)
    x = rays_o[ray_idx] + mid[:, None] * rays_d[ray_idx]
    sigma, rgb = field.query(x, rays_d[ray_idx])
    out_rgb, opacity, depth = composite(sigma, rgb, t0, t1, ray_idx, n, background)
    live = (t1 > t0).to(rays_o.dtype)
    spr = torch.zeros(n, dtype=rays_o.dtype, device=rays_o.device).index_add(0, ray_idx, live)
    return RenderOutput(out_rgb, opacity, depth, spr)
