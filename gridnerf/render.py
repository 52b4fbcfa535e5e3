"""render_rays(): the accelerated path — march -> field -> composite (Warp kernels)."""
from __future__ import annotations

import torch

from .config import MLP_DTYPE_NAMES
from .rays import unit_directions
from .ops import composite
from .sampling import live_samples, uniform_samples
from .types import RenderOutput

# render.mlp_dtype -> the autocast dtype (None: float32, no autocast)
MLP_DTYPES = dict(zip(MLP_DTYPE_NAMES, (None, torch.float16, torch.bfloat16)))


def render_rays(field, rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float,
                background=None, estimator=None, chunk: int | None = None, mlp_dtype: str = "float32") -> RenderOutput:
    """Render rays [R, 3] through `field` (query(x, d) -> sigma, rgb); directions are normalised first.

    With `estimator=None` every ray is marched uniformly across the box at `step` (the same samples as
    the dense reference); an estimator (gridnerf.occupancy.OccupancyGrid) supplies a subset of them instead:
    `estimator.sample(field, rays_o, rays_d, step)` -> packed (ray_indices, t_start, t_end) sorted by ray,
    possibly padded with samples of a dummy ray index R. Without grad, a field with decode/color and an
    estimator with sample_decoded reuse the early-termination pass's density and decode only the colour.
    `chunk` splits large batches (evaluation); training passes None. mlp_dtype (a key of MLP_DTYPES)
    runs that rendering path's decoder MLPs under autocast at lower precision (sigma's softplus in float32).
    """
    rays_d = unit_directions(rays_d)
    if chunk is not None and rays_o.shape[0] > chunk:
        bgs = [background if background is None or background.dim() == 1 else background[s:s + chunk]
               for s in range(0, rays_o.shape[0], chunk)]
        return RenderOutput.cat([
            render_rays(field, rays_o[s:s + chunk], rays_d[s:s + chunk], aabb, step, bg, estimator,
                        mlp_dtype=mlp_dtype)
            for s, bg in zip(range(0, rays_o.shape[0], chunk), bgs)])
    n = rays_o.shape[0]
    if estimator is not None and not torch.is_grad_enabled() and hasattr(field, "decode") \
            and hasattr(estimator, "sample_decoded"):
        # rendering: the early-termination pass has decoded the density of every kept sample already
        low = MLP_DTYPES[mlp_dtype]
        with torch.autocast(rays_o.device.type, dtype=low, enabled=low is not None):
            idx, t0, t1, sigma, geo = estimator.sample_decoded(field, rays_o, rays_d, step)
            idx = idx.long()
            rgb = field.color(geo, rays_d[idx])
        sigma, rgb = sigma.to(rays_o.dtype), rgb.to(rays_o.dtype)
    else:
        rays_o, rays_d, idx, t0, t1 = packed_samples(field, rays_o, rays_d, aabb, step, estimator)
        mid = 0.5 * (t0 + t1)
        x = rays_o[idx] + mid[:, None] * rays_d[idx]
        sigma, rgb = field.query(x, rays_d[idx])
    out_rgb, opacity, depth = composite(sigma, rgb, t0, t1, idx, n, background)
    live = (t1 > t0).to(rays_o.dtype)
    spr = torch.zeros(rays_o.shape[0], dtype=rays_o.dtype, device=rays_o.device).index_add(0, idx, live)
    return RenderOutput(out_rgb, opacity, depth, spr[:n])


def packed_samples(field, rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float,
                   estimator=None):
    """Samples of R rays (unit directions), uniform or from the estimator, sorted by ray:
    -> (rays_o, rays_d, ray_indices [S] long, t_start [S], t_end [S]).

    A fixed-size (training) buffer ends in padding owned by a dummy ray R: the returned rays then carry
    a zero row R to gather from, and composite(..., n_rays=R) ignores that padding (zero gradients), so no
    host sync is needed to cut it off.
    """
    if estimator is None:
        ray_idx, t0, t1 = live_samples(*uniform_samples(rays_o, rays_d, aabb, step))
    else:
        ray_idx, t0, t1 = estimator.sample(field, rays_o, rays_d, step)
        rays_o = torch.cat([rays_o, rays_o.new_zeros(1, 3)])
        rays_d = torch.cat([rays_d, rays_d.new_zeros(1, 3)])
    return rays_o, rays_d, ray_idx.long(), t0, t1
