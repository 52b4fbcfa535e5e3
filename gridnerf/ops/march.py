"""The skipping march through the occupancy bitfield (kernels/march.py)."""
from __future__ import annotations

import torch

from ..kernels import march as march_kernels
from .launch import alloc_output, launch
from .occupancy import warp_scalar


def march(rays_o, rays_d, aabb, bitfield, levels, step: float, capacity: int | None = None,
          k_from: torch.Tensor | None = None, limit: int = 0, with_resume: bool = False, segments: int = 1):
    """Skipping march through the occupancy bitfield (one Warp thread per ray, count then write pass).

    rays_o, rays_d: [R, 3] (float32 or float64); aabb: [2, 3] grid box; bitfield: [bytes] uint8 of every
    level; levels: [L, 4] int32 device table (see `level_table`). Samples are [k*step, (k+1)*step] with the
    midpoint in the box and in an occupied cell (kernels/march.py), sorted by ray.
    Returns (ray_indices [S] int32, t_start [S], t_end [S], demand [] int64 = samples before truncation).
    capacity None: S is the exact total (one host sync). capacity int: S = capacity and no host sync; samples
    past it are dropped and unused slots get ray index R (a dummy ray) and t_start = t_end = 0.
    Rounds (rendering): k_from [R] int32 starts ray r's march at sample k_from[r] (-1: at the box), and
    limit > 0 takes at most that many samples a ray; with_resume adds resume [R] int32 to the result, the
    k of each ray's first sample left out by the limit (-1: none left), the next round's k_from.
    segments > 1 (no rounds): `segments` threads a ray, each marching a run of its sample indices
    (kernels/march.py's *_segments): the same results, more threads for the latency-bound march.
    """
    dev, dt = rays_o.device, rays_o.dtype
    rays_o = rays_o.contiguous()
    frame = [rays_o, rays_d.to(dt).contiguous(), aabb.to(dt).contiguous(), bitfield.contiguous(), levels,
             levels.shape[0], warp_scalar(step, dt)]
    if segments > 1 and k_from is None and limit <= 0 and not with_resume:  # the same samples, bit for bit
        return count_and_write(march_kernels.march_count_segments, march_kernels.march_write_segments,
                               frame + [int(segments)], rays_o, capacity, False, segments)
    none = torch.empty(0, dtype=torch.int32, device=dev)  # the kernels' "no rounds": no fill in a training step
    head = frame + [none if k_from is None else k_from.int().contiguous(), int(limit)]
    return count_and_write(march_kernels.march_count, march_kernels.march_write, head, rays_o, capacity, with_resume)


def count_and_write(count_kernel, write_kernel, head: list, rays_o: torch.Tensor, capacity: int | None,
                    with_resume: bool, per_ray: int = 1):
    """A march's two passes: count_kernel(head..., counts, resume) per ray, the packed buffers, then
    write_kernel(head..., offsets, capacity, ray_indices, t_start, t_end) -> ops.march's results.
    per_ray > 1: that many threads a ray (the segmented kernels: count_kernel(head..., counts), no rounds),
    their counts and offsets [R * per_ray] in ray order."""
    n, dev = rays_o.shape[0] * per_ray, rays_o.device
    counts = alloc_output((n,), rays_o, torch.int32)
    resume = alloc_output((n,), rays_o, torch.int32) if with_resume else torch.empty(0, dtype=torch.int32, device=dev)
    if n:
        launch(count_kernel, n, head, [counts, resume] if per_ray == 1 else [counts], dev)
    demand, capacity, offsets, ray_indices, t_start, t_end = packed_outputs(counts, rays_o, capacity)
    if n:
        launch(write_kernel, n, head + [offsets, capacity], [ray_indices, t_start, t_end], dev)
    if with_resume:
        return ray_indices, t_start, t_end, demand, resume
    return ray_indices, t_start, t_end, demand


def packed_outputs(counts: torch.Tensor, rays_o: torch.Tensor, capacity: int | None):
    """The write pass's buffers for per-ray sample counts [R] int32 -> (demand [] int64, capacity, offsets [R]
    int32, ray_indices [S] int32, t_start [S], t_end [S]). capacity None: S = the exact total (one host sync);
    an int: S = capacity, no host sync, the slots left over owned by a dummy ray R with t_start = t_end = 0."""
    n, dev, dt = rays_o.shape[0], rays_o.device, rays_o.dtype
    csum = torch.cumsum(counts, 0, dtype=torch.int64)
    demand = csum[-1] if n else torch.zeros((), dtype=torch.int64, device=dev)
    if capacity is None:
        capacity = int(demand)
        ray_indices = alloc_output((capacity,), rays_o, torch.int32)
        t_start = alloc_output((capacity,), rays_o)
        t_end = alloc_output((capacity,), rays_o)
    else:
        ray_indices = torch.full((capacity,), n, dtype=torch.int32, device=dev)
        t_start = torch.zeros(capacity, dtype=dt, device=dev)
        t_end = torch.zeros(capacity, dtype=dt, device=dev)
    offsets = torch.clamp(csum - counts, max=capacity).to(torch.int32)
    return demand, capacity, offsets, ray_indices, t_start, t_end


def march_counts(rays_o, rays_d, aabb, bitfield, levels, step: float) -> torch.Tensor:
    """How many samples `march` gives each ray -> counts [R] int32 (the count pass alone, no host sync):
    what rendering uses to cut a view into chunks of bounded size before any sample is allocated."""
    n, dev, dt = rays_o.shape[0], rays_o.device, rays_o.dtype
    none = torch.empty(0, dtype=torch.int32, device=dev)
    head = [rays_o.contiguous(), rays_d.to(dt).contiguous(), aabb.to(dt).contiguous(), bitfield.contiguous(), levels,
            levels.shape[0], warp_scalar(step, dt), none, 0]
    counts = alloc_output((n,), rays_o, torch.int32)
    if n:
        launch(march_kernels.march_count, n, head, [counts, none], dev)
    return counts
