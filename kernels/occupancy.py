"""Occupancy grid upkeep: decayed-max density update, threshold + bit packing, coarser levels.

Cells are stored flat with the linear index (x * res_y + y) * res_z + z (z fastest), like the density grid
[res_x, res_y, res_z] they come from. A bitfield level holds 8 cells per byte: cell i is bit (i & 7) of byte
(i >> 3). Level l has ceil(res / 2^l) cells per axis; a coarse cell is occupied if any of its (up to 8)
children is. The density grid is float32 (its storage format); a negative value marks a cell no camera
sees, which is never updated and never occupied.
"""
import warp as wp


@wp.func
def bit_is_set(bits: wp.array(dtype=wp.uint8), byte_offset: int, cell: int):
    """Whether cell `cell` of the level starting at `byte_offset` is occupied."""
    return ((int(bits[byte_offset + (cell >> 3)]) >> (cell & 7)) & 1) == 1


@wp.kernel
def scatter_max(
    indices: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
    fresh: wp.array(dtype=wp.float32),
):
    """fresh[indices[i]] = max(fresh[indices[i]], values[i]); fresh starts at -1 (cell not sampled).
    Duplicate indices are fine: max is order-independent, so the result is deterministic."""
    i = wp.tid()
    wp.atomic_max(fresh, indices[i], values[i])


@wp.kernel
def decayed_max(
    density: wp.array(dtype=wp.float32),
    fresh: wp.array(dtype=wp.float32),
    decay: float,
    out: wp.array(dtype=wp.float32),
):
    """out = max(density * decay, fresh) where the cell is visible and was sampled, else density."""
    c = wp.tid()
    old = density[c]
    new = fresh[c]
    if old < 0.0 or new < 0.0:
        out[c] = old
    else:
        out[c] = wp.max(old * decay, new)


@wp.kernel
def pack_bits(
    density: wp.array(dtype=wp.float32),
    threshold: wp.array(dtype=wp.float32),
    n_cells: int,
    bits: wp.array(dtype=wp.uint8),
):
    """One thread per byte: bit set where density > threshold[0] (a device scalar, so no host sync)."""
    byte = wp.tid()
    thr = threshold[0]
    word = int(0)
    for b in range(8):
        c = byte * 8 + b
        if c < n_cells:
            if density[c] > thr:
                word = word | (1 << b)
    bits[byte] = wp.uint8(word)


@wp.kernel
def coarsen_bits(
    fine: wp.array(dtype=wp.uint8),
    fx: int,
    fy: int,
    fz: int,
    cx: int,
    cy: int,
    cz: int,
    coarse: wp.array(dtype=wp.uint8),
):
    """One thread per coarse byte: coarse cell (i, j, k) is set if any fine cell (2i+a, 2j+b, 2k+c) is."""
    byte = wp.tid()
    word = int(0)
    for b in range(8):
        c = byte * 8 + b
        if c < cx * cy * cz:
            i = c // (cy * cz)
            j = (c // cz) % cy
            k = c % cz
            hit = bool(False)
            for child in range(8):
                x = 2 * i + (child >> 2)
                y = 2 * j + ((child >> 1) & 1)
                z = 2 * k + (child & 1)
                if x < fx and y < fy and z < fz:
                    if bit_is_set(fine, 0, (x * fy + y) * fz + z):
                        hit = True
            if hit:
                word = word | (1 << b)
    coarse[byte] = wp.uint8(word)
