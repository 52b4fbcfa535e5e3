"""render_rays(): the accelerated path — march -> field -> composite (Warp kernels)."""
from __future__ import annotations

import math

import torch

from .config import MLP_DTYPE_NAMES
from .rays import unit_directions
from .ops import composite
from .sampling import live_samples, uniform_samples
from .types import RenderOutput

# render.mlp_dtype -> the autocast dtype (None: float32, no autocast)
MLP_DTYPES = dict(zip(MLP_DTYPE_NAMES, (None, torch.float16, torch.bfloat16)))


def render_rays(field, rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float,
                background=None, estimator=None, chunk: int | None = None, mlp_dtype: str = "float32",
                chunk_samples: int | None = None, space=None) -> RenderOutput:
    """Render rays [R, 3] through `field` (query(x, d) -> sigma, rgb); directions are normalised first.

    With `estimator=None` every ray is marched uniformly across the box at `step` (the same samples as
    the dense reference); an estimator (gridnerf.occupancy.OccupancyGrid) supplies a subset of them instead:
    `estimator.sample(field, rays_o, rays_d, step)` -> packed (ray_indices, t_start, t_end) sorted by ray,
    possibly padded with samples of a dummy ray index R. Without grad, a field with decode/color and an
    estimator with sample_decoded reuse the early-termination pass's density and decode only the colour.
    `chunk` splits large batches (evaluation) into runs of at most that many rays, and `chunk_samples`
    (with `chunk`) also into runs of at most about that many marched samples (plan_chunks), which bounds
    the memory of rendering whatever the occupancy; training passes None. mlp_dtype (a key of MLP_DTYPES)
    runs that rendering path's decoder MLPs under autocast at lower precision (sigma's softplus in float32).
    space: None (a linear box: samples on a fixed-step grid, the field at o + t d) or a
    gridnerf.contraction.Contraction (the field at contract(o + t d), samples on its t grid; aabb is then the
    contracted grid box and the estimator must march the same space).
    """
    rays_d = unit_directions(rays_d)
    if chunk is not None and (rays_o.shape[0] > chunk or chunk_samples is not None):
        spans = plan_chunks(rays_o, rays_d, aabb, step, estimator, chunk, chunk_samples, space)
        if len(spans) > 1:
            return RenderOutput.cat([
                render_rays(field, rays_o[a:b], rays_d[a:b], aabb, step,
                            background if background is None or background.dim() == 1 else background[a:b],
                            estimator, mlp_dtype=mlp_dtype, space=space)
                for a, b in spans])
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
        rays_o, rays_d, idx, t0, t1 = packed_samples(field, rays_o, rays_d, aabb, step, estimator, space)
        mid = 0.5 * (t0 + t1)
        x = rays_o[idx] + mid[:, None] * rays_d[idx] if space is None else space.points(rays_o[idx], rays_d[idx], mid)
        sigma, rgb = field.query(x, rays_d[idx])
    out_rgb, opacity, depth = composite(sigma, rgb, t0, t1, idx, n, background)
    live = (t1 > t0).to(rays_o.dtype)
    spr = torch.zeros(rays_o.shape[0], dtype=rays_o.dtype, device=rays_o.device).index_add(0, idx, live)
    return RenderOutput(out_rgb, opacity, depth, spr[:n])


def plan_chunks(rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float, estimator=None,
                max_rays: int = 1 << 15, max_samples: int | None = None, space=None) -> list[tuple[int, int]]:
    """Consecutive [start, end) ray ranges covering R rays (unit directions), each of at most max_rays rays
    and, with max_samples, at most max_samples + one ray's samples of the rendering march: the estimator's
    exact counts (its count pass; two host reads), else the dense march's slots (every ray of a run gets
    the box diagonal's; in contracted space the t grid's). The memory of rendering a range is then bounded by its samples, not by how much of
    the box the occupancy grid still marks (all of it early in training)."""
    n = rays_o.shape[0]
    cuts = [0]
    if max_samples is not None and n:
        if estimator is not None and hasattr(estimator, "sample_counts"):
            csum = torch.cumsum(estimator.sample_counts(rays_o, rays_d, step).long(), 0)
            total = int(csum[-1])
            marks = torch.arange(1, math.ceil(total / max_samples), device=csum.device) * max_samples
            cuts += sorted({c for c in torch.searchsorted(csum, marks, right=True).tolist() if 0 < c < n})
        else:
            diagonal = float((aabb[1] - aabb[0]).norm())
            slots = math.ceil(diagonal / step) + 3 if space is None else space.samples_per_ray(step)
            per_run = max(1, max_samples // slots)  # uniform_samples' (or the t grid's) slots a ray
            max_rays = min(max_rays, per_run)
    cuts.append(n)
    spans = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        spans += [(s, min(s + max_rays, b)) for s in range(a, b, max_rays)]
    return spans or [(0, 0)]


def packed_samples(field, rays_o: torch.Tensor, rays_d: torch.Tensor, aabb: torch.Tensor, step: float,
                   estimator=None, space=None):
    """Samples of R rays (unit directions), uniform or from the estimator, sorted by ray:
    -> (rays_o, rays_d, ray_indices [S] long, t_start [S], t_end [S]).

    A fixed-size (training) buffer ends in padding owned by a dummy ray R: the returned rays then carry
    a zero row R to gather from, and composite(..., n_rays=R) ignores that padding (zero gradients), so no
    host sync is needed to cut it off.
    """
    if estimator is None:
        dense = uniform_samples(rays_o, rays_d, aabb, step) if space is None else space.samples(rays_o, rays_d, step)
        ray_idx, t0, t1 = live_samples(*dense)
    else:
        ray_idx, t0, t1 = estimator.sample(field, rays_o, rays_d, step)
        rays_o = torch.cat([rays_o, rays_o.new_zeros(1, 3)])
        rays_d = torch.cat([rays_d, rays_d.new_zeros(1, 3)])
    return rays_o, rays_d, ray_idx.long(), t0, t1
