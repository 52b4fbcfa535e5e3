"""Multiresolution latent grid (Instant-NGP's encoding): L levels of F features, trilinear per level.

The parameters are one flat table [S, F]; level l owns rows offset_l .. offset_l + size_l. Its lattice has
N_l + 1 vertices per axis over the unit cube. A level that fits its share of the table (hashed_l == 0)
stores vertex (x, y, z) densely at row x + y (N+1) + z (N+1)^2; a finer one hashes it:
(x * 1 ^ y * 2654435761 ^ z * 805459861) mod T in uint32 arithmetic. `levels` [L, 3] int32 holds
(offset, N, hashed) per level. Points are in [0, 1]^3 (clamped into it). The kernels launch with dim
(L, N) or (L, N / run): neighbouring threads read the same level's table.
"""
from typing import Any

import warp as wp

from .trilinear import corner_weight

# Gradients are hand-written below: skipping Warp's adjoint code halves compile time.
wp.set_module_options({"enable_backward": False})

PRIME_Y = wp.constant(wp.uint32(2654435761))
PRIME_Z = wp.constant(wp.uint32(805459861))
vec8i = wp.types.vector(length=8, dtype=wp.int32)


@wp.func
def vertex_row(x: int, y: int, z: int, offset: int, res: int, hashed: int, table_size: int):
    """Table row of lattice vertex (x, y, z) of a level (offset, N = res, hashed)."""
    if hashed != 0:
        h = wp.uint32(x) ^ (wp.uint32(y) * PRIME_Y) ^ (wp.uint32(z) * PRIME_Z)
        t = wp.uint32(table_size)
        if (t & (t - wp.uint32(1))) == wp.uint32(0):  # a power of two: a mask, not an integer division
            return offset + int(h & (t - wp.uint32(1)))
        return offset + int(h % t)
    side = res + 1
    return offset + x + (y + z * side) * side


@wp.func
def cell_rows(bx: int, by: int, bz: int, offset: int, res: int, hashed: int, table_size: int):
    """Table rows of the 8 corners of cell (bx, by, bz) (corner bits x, y, z = c >> 2, >> 1, & 1)."""
    rows = vec8i()
    for corner in range(8):
        rows[corner] = vertex_row(bx + (corner >> 2), by + ((corner >> 1) & 1), bz + (corner & 1), offset, res,
                                  hashed, table_size)
    return rows


@wp.func
def unit_cell(c: Any, res: int):
    """A unit coordinate clamped into [0, 1], scaled by res: (lower vertex, fraction) of its cell."""
    zero = type(c)(0.0)
    one = type(c)(1.0)
    p = wp.min(wp.max(c, zero), one) * type(c)(float(res))
    base = wp.min(int(wp.floor(p)), res - 1)
    return base, p - type(c)(float(base))


@wp.kernel
def hashgrid_index(
    vertices: wp.array2d(dtype=wp.int32),
    levels: wp.array2d(dtype=wp.int32),
    level: int,
    table_size: int,
    rows: wp.array(dtype=wp.int32),
):
    """rows[i]: the table row of integer lattice vertex vertices[i] on level `level` (tests the hashing)."""
    i = wp.tid()
    rows[i] = vertex_row(vertices[i, 0], vertices[i, 1], vertices[i, 2], levels[level, 0], levels[level, 1],
                         levels[level, 2], table_size)


@wp.kernel
def hashgrid_forward(
    table: wp.array2d(dtype=Any),
    points: wp.array2d(dtype=Any),
    levels: wp.array2d(dtype=wp.int32),
    table_size: int,
    out: wp.array2d(dtype=Any),
):
    """out[i, l F + f]: trilinear of feature f of level l at points[i]. The table may be narrower than the
    points (float16 storage): values are read into the points' precision and accumulated there."""
    l, i = wp.tid()
    offset = levels[l, 0]
    res = levels[l, 1]
    hashed = levels[l, 2]
    bx, fx = unit_cell(points[i, 0], res)
    by, fy = unit_cell(points[i, 1], res)
    bz, fz = unit_cell(points[i, 2], res)
    rows = cell_rows(bx, by, bz, offset, res, hashed, table_size)  # once, not once a feature
    n_feat = table.shape[1]
    for f in range(n_feat):
        acc = type(fx)(0.0)
        for corner in range(8):
            acc += corner_weight(corner, fx, fy, fz) * type(fx)(table[rows[corner], f])
        out[i, l * n_feat + f] = acc


@wp.kernel
def hashgrid_backward(
    grad_out: wp.array2d(dtype=Any),
    points: wp.array2d(dtype=Any),
    levels: wp.array2d(dtype=wp.int32),
    table_size: int,
    grad_table: wp.array2d(dtype=Any),
):
    """grad_table [S, F] (the points' dtype) must be zeroed before the launch: atomic scatter-add.

    A point whose gradient on this level is zero adds nothing and is skipped: the sample buffer's unused
    slots (one dummy point, many copies) would otherwise send all their atomics to the same 8 rows, and
    same-address atomics serialise. On an H200 this kernel took 11.5 ms of a 15.4 ms lego_multires step
    (288 k slots, 186 k used) against 0.8 ms for 197 k samples without padding (benchmarks/hashgrid_bench.py)."""
    l, i = wp.tid()
    n_feat = grad_table.shape[1]
    zero = type(points[i, 0])(0.0)
    nonzero = int(0)
    for f in range(n_feat):
        if grad_out[i, l * n_feat + f] != zero:
            nonzero = 1
    if nonzero == 0:
        return
    offset = levels[l, 0]
    res = levels[l, 1]
    hashed = levels[l, 2]
    bx, fx = unit_cell(points[i, 0], res)
    by, fy = unit_cell(points[i, 1], res)
    bz, fz = unit_cell(points[i, 2], res)
    rows = cell_rows(bx, by, bz, offset, res, hashed, table_size)
    for corner in range(8):
        w = corner_weight(corner, fx, fy, fz)
        for f in range(n_feat):
            wp.atomic_add(grad_table, rows[corner], f, w * grad_out[i, l * n_feat + f])


@wp.func
def corner_weights(fx: Any, fy: Any, fz: Any):
    """The 8 trilinear weights of a cell (corner bits x, y, z = c >> 2, >> 1, & 1) at fractions f."""
    return wp.vector(corner_weight(0, fx, fy, fz), corner_weight(1, fx, fy, fz), corner_weight(2, fx, fy, fz),
                     corner_weight(3, fx, fy, fz), corner_weight(4, fx, fy, fz), corner_weight(5, fx, fy, fz),
                     corner_weight(6, fx, fy, fz), corner_weight(7, fx, fy, fz))


@wp.func
def zeros8(zero: Any):
    return wp.vector(zero, zero, zero, zero, zero, zero, zero, zero)


@wp.func
def scatter_cell(grad_table: wp.array2d(dtype=Any), acc: Any, f: int, bx: int, by: int, bz: int, offset: int,
                 res: int, hashed: int, table_size: int):
    """Add acc[c] (a cell's summed corner contributions to feature f) to the rows of its 8 corners."""
    rows = cell_rows(bx, by, bz, offset, res, hashed, table_size)
    for corner in range(8):
        wp.atomic_add(grad_table, rows[corner], f, acc[corner])


@wp.kernel
def hashgrid_backward_runs(
    grad_out: wp.array2d(dtype=Any),
    points: wp.array2d(dtype=Any),
    levels: wp.array2d(dtype=wp.int32),
    table_size: int,
    run: int,
    grad_table: wp.array2d(dtype=Any),
):
    """hashgrid_backward with a thread for `run` consecutive points of a level: consecutive points in one
    cell (a ray's samples on the coarse levels) sum their 8 corner contributions in registers and scatter
    them with one atomic a corner, not one a point. Coarse rows are the ones every ray hits, and atomics to
    one address serialise. Launch with dim (L, ceil(N / run)); grad_table zeroed before, as there."""
    l, t = wp.tid()
    n = points.shape[0]
    n_feat = grad_table.shape[1]
    offset = levels[l, 0]
    res = levels[l, 1]
    hashed = levels[l, 2]
    first = t * run
    last = wp.min(first + run, n)
    zero = type(points[first, 0])(0.0)
    for f in range(n_feat):
        acc = zeros8(zero)
        cx = int(-1)
        cy = int(-1)
        cz = int(-1)
        for i in range(first, last):
            g = grad_out[i, l * n_feat + f]
            if g != zero:  # the unused slots of a sample buffer: skipped, as in hashgrid_backward
                bx, fx = unit_cell(points[i, 0], res)
                by, fy = unit_cell(points[i, 1], res)
                bz, fz = unit_cell(points[i, 2], res)
                if bx != cx or by != cy or bz != cz:
                    if cx >= 0:
                        scatter_cell(grad_table, acc, f, cx, cy, cz, offset, res, hashed, table_size)
                    acc = zeros8(zero)
                    cx = bx
                    cy = by
                    cz = bz
                acc = acc + corner_weights(fx, fy, fz) * g
        if cx >= 0:
            scatter_cell(grad_table, acc, f, cx, cy, cz, offset, res, hashed, table_size)
