"""Ray marching through a multi-level occupancy bitfield: one thread per ray, a count and a write pass.

Samples lie on one global grid along every ray: sample k is [k * step, (k + 1) * step], taken when its
midpoint lies in the ray's box interval [near, far) and the level-0 cell holding the midpoint
o + mid * d is occupied. This is the rule of `reference.uniform_samples` plus the occupancy test, so the
marched samples are a subset of the dense reference's, bit for bit. A sample in an empty cell makes the
march climb to the coarsest level whose cell there is still empty and jump to the first sample past
that block's exit face, backing off by a few ulps so a sample on the face is tested, not skipped.

levels: [L, 4] int32 rows (res_x, res_y, res_z, byte offset into bits), level 0 the finest
(bit layout in kernels/occupancy.py). aabb: [2, 3] (min, max) of the grid. Directions need not be unit
(t is then in units of |d|); a zero component is handled exactly, an all-zero direction gives no samples.
Rounds (rendering): k_from[r] >= 0 starts ray r at sample k_from[r], limit > 0 takes at most that many
samples a ray, and march_count's resume[r] is the k of the first sample the limit left out (-1: none).
"""
from typing import Any

import warp as wp

from .occupancy import bit_is_set

# No FMA contraction: the slab and sample arithmetic must round exactly as the torch twin does (separate
# multiply and add), or a sample on the box boundary can appear on one side and not the other.
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

FACE_TOL = 4.0e-6  # relative slack at block faces: a few float32 ulps of the coordinates involved


@wp.func
def _slab(o: Any, d: Any, lo: Any, hi: Any, near: Any, far: Any):
    """Clip [near, far] by one axis slab, with the arithmetic of data.rays.ray_aabb_intersect (so both
    give the same bits): a zero component keeps the slab whole if o lies in it, faces included."""
    if d == type(d)(0.0):
        if o < lo or o > hi:
            return near, type(near)(-1.0)
        return near, far
    t0 = (lo - o) / d
    t1 = (hi - o) / d
    return wp.max(near, wp.min(t0, t1)), wp.min(far, wp.max(t0, t1))


@wp.func
def ray_box(o: Any, d: Any, lo: Any, hi: Any):
    """(near, far) of a ray and a box, near >= 0. A miss (also NaN input or a zero direction) gives
    near == far == 0, as ray_aabb_intersect does, so no sample and no endless loop."""
    zero = type(o[0])(0.0)
    big = type(o[0])(1.0e30)  # far stays here only if every component of d is zero
    near = zero
    far = big
    near, far = _slab(o[0], d[0], lo[0], hi[0], near, far)
    near, far = _slab(o[1], d[1], lo[1], hi[1], near, far)
    near, far = _slab(o[2], d[2], lo[2], hi[2], near, far)
    finite = wp.isfinite(o[0] + o[1] + o[2] + d[0] + d[1] + d[2])  # min/max may drop a NaN: test inputs
    if not finite or not (far >= near) or not (far < big):
        near = zero
        far = zero
    return near, far


@wp.func
def sample_mid(k: int, step: Any):
    """Midpoint of sample k, computed as the renderer does: 0.5 * (t_start + t_end)."""
    return type(step)(0.5) * (type(step)(float(k)) * step + type(step)(float(k + 1)) * step)


@wp.func
def first_sample(near: Any, step: Any):
    """The first k whose midpoint is >= near."""
    k = wp.max(int(wp.ceil(near / step - type(step)(0.5))) - 1, 0)
    while sample_mid(k, step) < near:
        k += 1
    return k


@wp.func
def cell_index(x: Any, lo: Any, inv_cell: Any, res: int):
    """Level-0 cell of a coordinate, clamped into the grid (same formula as the PyTorch twin)."""
    u = (x - lo) * inv_cell
    u = wp.min(wp.max(u, type(u)(0.0)), type(u)(float(res - 1)))
    return int(wp.floor(u))


@wp.func
def _block_exit(o: Any, d: Any, lo: Any, cell: Any, c: int, level: int, res: int, t_exit: Any, tol: Any):
    """Lower (t_exit, tol) to where the ray leaves, along one axis, the level block holding cell c."""
    face = int(0)
    if d > type(d)(0.0):
        face = wp.min(((c >> level) + 1) << level, res)
    elif d < type(d)(0.0):
        face = (c >> level) << level
    else:
        return t_exit, tol
    plane = lo + type(lo)(float(face)) * cell
    t = (plane - o) / d
    if t < t_exit:
        one = type(d)(1.0)
        return t, type(d)(FACE_TOL) * (one + wp.abs(o) + wp.abs(plane)) / wp.abs(d)
    return t_exit, tol


@wp.func
def next_sample(
    k: int,
    o: Any,
    d: Any,
    far: Any,
    lo: Any,
    cell: Any,
    inv_cell: Any,
    step: Any,
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
):
    """The first k' >= k whose sample lies in an occupied cell, or -1 if none is left before far."""
    rx = levels[0, 0]
    ry = levels[0, 1]
    rz = levels[0, 2]
    result = int(-1)
    searching = bool(True)
    while searching:
        tm = sample_mid(k, step)
        if tm >= far:
            searching = False
        else:
            cx = cell_index(o[0] + tm * d[0], lo[0], inv_cell[0], rx)
            cy = cell_index(o[1] + tm * d[1], lo[1], inv_cell[1], ry)
            cz = cell_index(o[2] + tm * d[2], lo[2], inv_cell[2], rz)
            if bit_is_set(bits, levels[0, 3], (cx * ry + cy) * rz + cz):
                result = k
                searching = False
            else:
                # Climb while the parent block is empty too: the jump then clears the largest empty block.
                level = int(0)
                climbing = bool(True)
                while climbing and level + 1 < n_levels:
                    up = level + 1
                    c_up = ((cx >> up) * levels[up, 1] + (cy >> up)) * levels[up, 2] + (cz >> up)
                    if bit_is_set(bits, levels[up, 3], c_up):
                        climbing = False
                    else:
                        level = up
                t_exit = far
                tol = type(far)(0.0)
                t_exit, tol = _block_exit(o[0], d[0], lo[0], cell[0], cx, level, rx, t_exit, tol)
                t_exit, tol = _block_exit(o[1], d[1], lo[1], cell[1], cy, level, ry, t_exit, tol)
                t_exit, tol = _block_exit(o[2], d[2], lo[2], cell[2], cz, level, rz, t_exit, tol)
                k_next = int(wp.ceil((t_exit - tol) / step - type(step)(0.5)))
                k = wp.max(k + 1, k_next)
    return result


@wp.func
def ray_at(rays: wp.array2d(dtype=Any), r: int):
    return wp.vector(rays[r, 0], rays[r, 1], rays[r, 2])


@wp.func
def grid_frame(aabb: wp.array2d(dtype=Any), levels: wp.array2d(dtype=wp.int32)):
    """(lo, hi, cell size, cells per unit length) of the level-0 grid, as 3-vectors."""
    lo = wp.vector(aabb[0, 0], aabb[0, 1], aabb[0, 2])
    hi = wp.vector(aabb[1, 0], aabb[1, 1], aabb[1, 2])
    one = aabb.dtype(1.0)
    cell = wp.vector(one, one, one)
    inv = wp.vector(one, one, one)
    for a in range(3):
        res = aabb.dtype(float(levels[0, a]))
        cell[a] = (hi[a] - lo[a]) / res
        inv[a] = res / (hi[a] - lo[a])
    return lo, hi, cell, inv


@wp.func
def ray_in_grid(rays_o: wp.array2d(dtype=Any), rays_d: wp.array2d(dtype=Any), aabb: wp.array2d(dtype=Any),
                levels: wp.array2d(dtype=wp.int32), r: int):
    """Ray r and the grid it marches: (o, d, lo, cell size, cells per unit length, near, far)."""
    o = ray_at(rays_o, r)
    d = ray_at(rays_d, r)
    lo, hi, cell, inv = grid_frame(aabb, levels)
    near, far = ray_box(o, d, lo, hi)
    return o, d, lo, cell, inv, near, far


@wp.func
def first_of_ray(k_from: wp.array(dtype=wp.int32), r: int, near: Any, step: Any):
    """Where ray r's search starts: its first sample in the box, or k_from[r] when that lies further on
    (a march resumed in rounds; -1 = from the start; an empty k_from: every ray from the start)."""
    k = first_sample(near, step)
    if k_from.shape[0] > 0:
        k = wp.max(k, k_from[r])
    return k


@wp.func
def count_samples(
    k: int,
    limit: int,
    o: Any,
    d: Any,
    far: Any,
    lo: Any,
    cell: Any,
    inv: Any,
    step: Any,
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
):
    """(samples from sample k on before far, at most `limit` (<= 0: all); the k of the first one left out,
    -1 when none is left)."""
    n = int(0)
    k = next_sample(k, o, d, far, lo, cell, inv, step, bits, levels, n_levels)
    while k >= 0 and (limit <= 0 or n < limit):
        n += 1
        k = next_sample(k + 1, o, d, far, lo, cell, inv, step, bits, levels, n_levels)
    return n, k


@wp.func
def write_samples(
    k: int,
    s: int,
    end: int,
    r: int,
    o: Any,
    d: Any,
    far: Any,
    lo: Any,
    cell: Any,
    inv: Any,
    step: Any,
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    ray_indices: wp.array(dtype=wp.int32),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
):
    """Ray r's samples from sample k on (before far) into slots s, s + 1, ... before `end`."""
    k = next_sample(k, o, d, far, lo, cell, inv, step, bits, levels, n_levels)
    while k >= 0 and s < end:
        ray_indices[s] = r
        t_start[s] = type(step)(float(k)) * step
        t_end[s] = type(step)(float(k + 1)) * step
        s += 1
        k = next_sample(k + 1, o, d, far, lo, cell, inv, step, bits, levels, n_levels)


@wp.kernel
def march_count(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    step: Any,
    k_from: wp.array(dtype=wp.int32),
    limit: int,
    counts: wp.array(dtype=wp.int32),
    resume: wp.array(dtype=wp.int32),
):
    """counts[r]: ray r's samples from k_from[r] on, at most `limit` (<= 0: all); resume[r] (when resume is
    not empty): the k of its first sample left out by the limit, -1 when none is left."""
    r = wp.tid()
    o, d, lo, cell, inv, near, far = ray_in_grid(rays_o, rays_d, aabb, levels, r)
    n, k = count_samples(first_of_ray(k_from, r, near, step), limit, o, d, far, lo, cell, inv, step, bits, levels,
                         n_levels)
    counts[r] = n
    if resume.shape[0] > 0:  # (empty when the caller does not march in rounds)
        resume[r] = k


@wp.kernel
def march_write(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    step: Any,
    k_from: wp.array(dtype=wp.int32),
    limit: int,
    offsets: wp.array(dtype=wp.int32),
    capacity: int,
    ray_indices: wp.array(dtype=wp.int32),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
):
    """Ray r writes its samples (march_count's: from k_from[r], at most `limit`) from slot offsets[r] on;
    slots at or past `capacity` are dropped."""
    r = wp.tid()
    o, d, lo, cell, inv, near, far = ray_in_grid(rays_o, rays_d, aabb, levels, r)
    s = offsets[r]
    end = capacity
    if limit > 0:
        end = s + wp.min(limit, capacity - s)  # not min(capacity, s + limit): s + limit may overflow int32
    write_samples(first_of_ray(k_from, r, near, step), s, end, r, o, d, far, lo, cell, inv,
                  step, bits, levels, n_levels, ray_indices, t_start, t_end)


# -- the same march over ray segments: `segments` threads a ray -----------------------------------------
# One thread a ray leaves a training step's march at a few thousand threads, each stepping through hundreds
# of grid cells in turn (latency-bound). Here thread (r, j) marches the j-th of `segments` equal runs of ray
# r's sample indices; the segments' samples, packed by (r, j), are march_count/march_write's exactly (a
# sample is taken by its own occupancy test, wherever its search started). No rounds, no limit.


@wp.func
def segment_of_ray(near: Any, far: Any, step: Any, j: int, segments: int):
    """(first k, far bound) of segment j of a ray: runs of L = ceil(n / segments) sample indices from the
    ray's first sample, n an over-estimate of its samples; the last segment ends where the ray does."""
    k0 = first_sample(near, step)
    n = wp.max(int(wp.ceil(far / step)) - k0 + 1, 1)
    length = (n + segments - 1) / segments
    k = k0 + j * length
    seg_far = far
    if j + 1 < segments:
        seg_far = wp.min(far, type(step)(float(k + length)) * step)  # sample_mid(k) < this iff k < k + length
    return k, seg_far


@wp.kernel
def march_count_segments(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    step: Any,
    segments: int,
    counts: wp.array(dtype=wp.int32),
):
    """counts[r * segments + j]: the samples of segment j of ray r (thread r * segments + j)."""
    tid = wp.tid()
    r = tid / segments
    o, d, lo, cell, inv, near, far = ray_in_grid(rays_o, rays_d, aabb, levels, r)
    k, seg_far = segment_of_ray(near, far, step, tid - r * segments, segments)
    n, k = count_samples(k, 0, o, d, seg_far, lo, cell, inv, step, bits, levels, n_levels)
    counts[tid] = n


@wp.kernel
def march_write_segments(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    step: Any,
    segments: int,
    offsets: wp.array(dtype=wp.int32),
    capacity: int,
    ray_indices: wp.array(dtype=wp.int32),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
):
    """Segment j of ray r writes its samples from slot offsets[r * segments + j] on; slots at or past
    `capacity` are dropped."""
    tid = wp.tid()
    r = tid / segments
    o, d, lo, cell, inv, near, far = ray_in_grid(rays_o, rays_d, aabb, levels, r)
    k, seg_far = segment_of_ray(near, far, step, tid - r * segments, segments)
    write_samples(k, offsets[tid], capacity, r, o, d, seg_far, lo, cell, inv, step, bits, levels, n_levels,
                  ray_indices, t_start, t_end)
