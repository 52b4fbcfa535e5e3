"""Ray marching in contracted space (scene.space = contract): one thread per ray, a count and a write pass.

Sample j of every ray is [t_grid[j], t_grid[j + 1]] of its normalised distance t (gridnerf.sampling's
contract t grid: all K = len(t_grid) - 1 samples of a ray, midpoints in [near, far)); it is taken when the
level-0 cell holding contract(o + mid * d) (the L-infinity contraction into the grid box, [-2, 2]^3) is
occupied: the rule of the brute-force twin (gridnerf/twins/march_contract.py), which tests every sample.

Skipping, exact: in an empty cell the march climbs to the coarsest empty level there, as kernels/march.py
does, and takes gap = the distance (L-infinity, contracted) from the point to that block's faces, less a
rounding slack. Contracted cells are not boxes in world space, so instead of a face crossing it uses the
contraction's Lipschitz bound (gridnerf.contraction.lipschitz_inf): a world step of L-infinity length D
moves the contracted point by at most D * L, with L = 1 inside the unit cube, <= 4/3 everywhere and
<= 4 / m' where the segment keeps its norm m' >= 1.5; the longest such D with D * L <= gap is skipped (a
binary search finds the first sample past it). Every skipped sample lies strictly inside the empty block,
so the samples are the twin's. Degenerate rays (a non-finite origin or direction, a zero direction) get no
sample. Rounds (rendering): k_from[r] >= 0 starts ray r at sample k_from[r], limit > 0 takes at most that
many samples a ray, and the count pass's resume[r] is the first sample left out (-1: none), as in march.py.
"""
from typing import Any

import warp as wp

from .march import cell_index, grid_frame, ray_at
from .occupancy import bit_is_set

wp.set_module_options({"enable_backward": False, "fuse_fp": False})  # round exactly as the torch twin does

SKIP_TOL = 4.0e-6  # rounding slack of a contracted point, per unit of |o| + t |d| (several float32 ulps)
BIG = 1.0e30


@wp.func
def contract_point(x: Any):
    """contract(x) with gridnerf.contraction.contract's arithmetic: m = max |x_i|, x (2 - 1/m) / m beyond 1."""
    one = type(x[0])(1.0)
    m = wp.max(wp.max(wp.abs(x[0]), wp.abs(x[1])), wp.abs(x[2]))
    if m <= one:
        return x
    s = (type(m)(2.0) - one / m) / m
    return wp.vector(x[0] * s, x[1] * s, x[2] * s)


@wp.func
def grid_mid(t_grid: wp.array(dtype=Any), j: int):
    """Midpoint of sample j, as the renderer computes it: 0.5 * (t_start + t_end)."""
    return t_grid.dtype(0.5) * (t_grid[j] + t_grid[j + 1])


@wp.func
def first_mid_at(t_grid: wp.array(dtype=Any), j: int, n: int, t: Any):
    """The first j' in [j, n] whose midpoint is >= t (midpoints do not decrease; n when none is)."""
    a = j
    b = n
    while a < b:
        h = (a + b) >> 1
        if grid_mid(t_grid, h) < t:
            a = h + 1
        else:
            b = h
    return a


@wp.func
def block_gap(c: Any, lo: Any, cell: Any, ci: int, level: int, res: int, gap: Any):
    """min(gap, distance along one axis from c to the faces of the level block holding cell ci). A face on
    the grid's boundary bounds nothing: points beyond it are clamped into the same cell."""
    below = (ci >> level) << level
    above = wp.min(((ci >> level) + 1) << level, res)
    if below > 0:
        gap = wp.min(gap, c - (lo + type(lo)(float(below)) * cell))
    if above < res:
        gap = wp.min(gap, (lo + type(lo)(float(above)) * cell) - c)
    return gap


@wp.func
def skip_length(gap: Any, m: Any, slack: Any):
    """The longest world step D (L-infinity) whose contracted image stays within gap, from a point of norm m
    (known to within slack): 3/4 gap anywhere (L <= 4/3), gap when the step stays in the unit cube (L = 1),
    gap m' / (4 + gap) when it keeps the norm at or above 1.5 (L <= 4 / norm)."""
    one = type(gap)(1.0)
    length = type(gap)(0.75) * gap
    if m + slack + gap <= one:
        length = gap
    far = gap * (m - slack) / (type(gap)(4.0) + gap)
    if m - slack - far >= type(gap)(1.5) and far > length:
        length = far
    return length


@wp.func
def next_contract_sample(
    j: int,
    n: int,
    o: Any,
    d: Any,
    t_grid: wp.array(dtype=Any),
    lo: Any,
    cell: Any,
    inv_cell: Any,
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
):
    """The first j' >= j (< n) whose sample lies in an occupied cell, or -1 if none is left."""
    rx = levels[0, 0]
    ry = levels[0, 1]
    rz = levels[0, 2]
    zero = t_grid.dtype(0.0)
    o_inf = wp.max(wp.max(wp.abs(o[0]), wp.abs(o[1])), wp.abs(o[2]))
    d_inf = wp.max(wp.max(wp.abs(d[0]), wp.abs(d[1])), wp.abs(d[2]))
    result = int(-1)
    searching = bool(True)
    while searching and j < n:
        tm = grid_mid(t_grid, j)
        x = wp.vector(o[0] + tm * d[0], o[1] + tm * d[1], o[2] + tm * d[2])
        c = contract_point(x)
        cx = cell_index(c[0], lo[0], inv_cell[0], rx)
        cy = cell_index(c[1], lo[1], inv_cell[1], ry)
        cz = cell_index(c[2], lo[2], inv_cell[2], rz)
        if bit_is_set(bits, levels[0, 3], (cx * ry + cy) * rz + cz):
            result = j
            searching = False
        else:
            level = int(0)
            climbing = bool(True)
            while climbing and level + 1 < n_levels:
                up = level + 1
                c_up = ((cx >> up) * levels[up, 1] + (cy >> up)) * levels[up, 2] + (cz >> up)
                if bit_is_set(bits, levels[up, 3], c_up):
                    climbing = False
                else:
                    level = up
            gap = t_grid.dtype(BIG)
            gap = block_gap(c[0], lo[0], cell[0], cx, level, rx, gap)
            gap = block_gap(c[1], lo[1], cell[1], cy, level, ry, gap)
            gap = block_gap(c[2], lo[2], cell[2], cz, level, rz, gap)
            slack = t_grid.dtype(SKIP_TOL) * (t_grid.dtype(8.0) + o_inf + tm * d_inf)
            gap = wp.min(gap - slack, t_grid.dtype(4.0))  # (no block is wider than the grid)
            j_next = j + 1
            if gap > zero:
                m = wp.max(wp.max(wp.abs(x[0]), wp.abs(x[1])), wp.abs(x[2]))
                t_safe = tm + t_grid.dtype(0.999) * skip_length(gap, m, slack) / d_inf
                j_next = first_mid_at(t_grid, j + 1, n, t_safe)
            j = j_next
    return result


@wp.func
def ray_sample_count(o: Any, d: Any, t_grid: wp.array(dtype=Any)):
    """K for a ray with a finite origin and a finite, non-zero direction; 0 for any other."""
    finite = wp.isfinite(o[0] + o[1] + o[2] + d[0] + d[1] + d[2])
    zero = t_grid.dtype(0.0)
    if not finite or (d[0] == zero and d[1] == zero and d[2] == zero):
        return int(0)
    return t_grid.shape[0] - 1


@wp.func
def first_j(k_from: wp.array(dtype=wp.int32), r: int):
    """Where ray r's search starts: sample 0, or k_from[r] when the march resumes in rounds."""
    j = int(0)
    if k_from.shape[0] > 0:
        j = wp.max(j, k_from[r])
    return j


@wp.kernel
def march_contract_count(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    t_grid: wp.array(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    k_from: wp.array(dtype=wp.int32),
    limit: int,
    counts: wp.array(dtype=wp.int32),
    resume: wp.array(dtype=wp.int32),
):
    """counts[r]: ray r's samples from k_from[r] on, at most `limit` (<= 0: all); resume[r] (when resume is
    not empty): the first sample left out by the limit, -1 when none is left."""
    r = wp.tid()
    o = ray_at(rays_o, r)
    d = ray_at(rays_d, r)
    lo, hi, cell, inv = grid_frame(aabb, levels)
    n = ray_sample_count(o, d, t_grid)
    count = int(0)
    j = next_contract_sample(first_j(k_from, r), n, o, d, t_grid, lo, cell, inv, bits, levels, n_levels)
    while j >= 0 and (limit <= 0 or count < limit):
        count += 1
        j = next_contract_sample(j + 1, n, o, d, t_grid, lo, cell, inv, bits, levels, n_levels)
    counts[r] = count
    if resume.shape[0] > 0:
        resume[r] = j


@wp.kernel
def march_contract_write(
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    t_grid: wp.array(dtype=Any),
    aabb: wp.array2d(dtype=Any),
    bits: wp.array(dtype=wp.uint8),
    levels: wp.array2d(dtype=wp.int32),
    n_levels: int,
    k_from: wp.array(dtype=wp.int32),
    limit: int,
    offsets: wp.array(dtype=wp.int32),
    capacity: int,
    ray_indices: wp.array(dtype=wp.int32),
    t_start: wp.array(dtype=Any),
    t_end: wp.array(dtype=Any),
):
    """Ray r writes its samples (the count pass's) from slot offsets[r] on; slots at or past `capacity` are
    dropped."""
    r = wp.tid()
    o = ray_at(rays_o, r)
    d = ray_at(rays_d, r)
    lo, hi, cell, inv = grid_frame(aabb, levels)
    n = ray_sample_count(o, d, t_grid)
    s = offsets[r]
    end = capacity
    if limit > 0:
        end = s + wp.min(limit, capacity - s)
    j = next_contract_sample(first_j(k_from, r), n, o, d, t_grid, lo, cell, inv, bits, levels, n_levels)
    while j >= 0 and s < end:
        ray_indices[s] = r
        t_start[s] = t_grid[j]
        t_end[s] = t_grid[j + 1]
        s += 1
        j = next_contract_sample(j + 1, n, o, d, t_grid, lo, cell, inv, bits, levels, n_levels)
