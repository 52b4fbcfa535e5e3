"""Trilinear interpolation of a dense feature grid, forward and backward (atomic scatter-add).

The grid is stored flat as [X*Y*Z, F] (x slowest, z fastest); coordinates are in voxel units,
0 .. X-1 along x (vertex aligned), clamped into the grid. Launch both kernels with dim (N, F) so
neighbouring threads touch neighbouring features (coalesced on the GPU).
"""
from typing import Any

import warp as wp

# Gradients are hand-written below: skipping Warp's adjoint code halves compile time.
wp.set_module_options({"enable_backward": False})


@wp.func
def cell_and_fraction(c: Any, res: int):
    """Clamp a coordinate into [0, res-1]; return (lower index, fraction) of its cell."""
    zero = type(c)(0.0)
    top = type(c)(float(res - 1))
    cc = wp.min(wp.max(c, zero), top)
    base = int(wp.floor(cc))
    base = wp.min(base, wp.max(res - 2, 0))
    return base, cc - type(c)(float(base))


@wp.func
def clamped_corner(base: int, bit: int, res: int):
    return wp.min(base + bit, res - 1)


@wp.func
def corner_weight(corner: int, fx: Any, fy: Any, fz: Any):
    """Trilinear weight of cell corner `corner` (bits x, y, z = corner >> 2, >> 1, & 1) at fractions f."""
    one = type(fx)(1.0)
    wx = wp.where((corner >> 2) == 1, fx, one - fx)
    wy = wp.where(((corner >> 1) & 1) == 1, fy, one - fy)
    wz = wp.where((corner & 1) == 1, fz, one - fz)
    return wx * wy * wz


@wp.func
def corner_index(corner: int, bx: int, by: int, bz: int, res_x: int, res_y: int, res_z: int):
    """Flat index (x slowest, z fastest) of cell corner `corner` of the cell whose lower corner is b."""
    return ((clamped_corner(bx, corner >> 2, res_x) * res_y + clamped_corner(by, (corner >> 1) & 1, res_y)) * res_z
            + clamped_corner(bz, corner & 1, res_z))


@wp.kernel
def trilinear_forward(
    grid: wp.array2d(dtype=Any),
    coords: wp.array2d(dtype=Any),
    res_x: int,
    res_y: int,
    res_z: int,
    out: wp.array2d(dtype=Any),
):
    i, f = wp.tid()
    bx, fx = cell_and_fraction(coords[i, 0], res_x)
    by, fy = cell_and_fraction(coords[i, 1], res_y)
    bz, fz = cell_and_fraction(coords[i, 2], res_z)
    acc = type(fx)(0.0)
    for corner in range(8):
        v = corner_index(corner, bx, by, bz, res_x, res_y, res_z)
        acc += corner_weight(corner, fx, fy, fz) * grid[v, f]
    out[i, f] = acc


@wp.kernel
def trilinear_backward(
    grad_out: wp.array2d(dtype=Any),
    coords: wp.array2d(dtype=Any),
    res_x: int,
    res_y: int,
    res_z: int,
    grad_grid: wp.array2d(dtype=Any),
):
    """grad_grid must be zeroed before the launch: it is accumulated with atomics. A zero gradient is
    skipped: the sample buffer's unused slots (copies of one dummy point) would send their atomics to the
    same 8 voxels, and same-address atomics serialise."""
    i, f = wp.tid()
    g = grad_out[i, f]
    if g == type(g)(0.0):
        return
    bx, fx = cell_and_fraction(coords[i, 0], res_x)
    by, fy = cell_and_fraction(coords[i, 1], res_y)
    bz, fz = cell_and_fraction(coords[i, 2], res_z)
    for corner in range(8):
        v = corner_index(corner, bx, by, bz, res_x, res_y, res_z)
        wp.atomic_add(grad_grid, v, f, corner_weight(corner, fx, fy, fz) * g)
