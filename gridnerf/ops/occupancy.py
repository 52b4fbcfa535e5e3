"""The occupancy grid's kernels (kernels/occupancy.py): per-cell max, decay, bit packing, coarser levels."""
from __future__ import annotations

import torch
import warp as wp

from ..kernels import occupancy as occ_kernels
from .launch import alloc_output, launch


def level_table(resolution, n_levels: int):
    """Rows (res_x, res_y, res_z, byte offset) of every level, finest first, and the total byte count."""
    rows, offset = [], 0
    for level in range(n_levels):
        r = tuple(-(-int(s) // 2 ** level) for s in resolution)
        rows.append((*r, offset))
        offset += -(-(r[0] * r[1] * r[2]) // 8)
    return rows, offset


def warp_scalar(value: float, dtype: torch.dtype):
    """A Python float as the Warp scalar of a torch dtype (float64 stays float64)."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


def scatter_max(indices: torch.Tensor, values: torch.Tensor, n_cells: int) -> torch.Tensor:
    """Per-cell maximum of sampled values: indices [N] int32, values [N] float32 -> fresh [n_cells] float32,
    -1 where no sample fell."""
    fresh = torch.full((n_cells,), -1.0, dtype=torch.float32, device=values.device)
    if indices.shape[0]:
        launch(occ_kernels.scatter_max, indices.shape[0], [indices.int().contiguous(), values.float().contiguous()],
               [fresh], values.device)
    return fresh


def decayed_max(density: torch.Tensor, fresh: torch.Tensor, decay: float) -> torch.Tensor:
    """[C] float32: max(density * decay, fresh) where density >= 0 (seen) and fresh >= 0 (sampled), else density."""
    out = alloc_output(density.shape, density)
    if density.shape[0]:
        launch(occ_kernels.decayed_max, density.shape[0], [density.contiguous(), fresh.contiguous(), float(decay)],
               [out], density.device)
    return out


def pack_bits(density: torch.Tensor, threshold: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """density [C] float32, threshold [1] float32 (device) -> bitfield [ceil(C / 8)] uint8 (bit set where
    density > threshold). `out` may be a view into a larger bitfield."""
    density = density.reshape(-1).contiguous()
    n = density.shape[0]
    out = alloc_output((-(-n // 8),), density, torch.uint8) if out is None else out
    if out.shape[0]:
        launch(occ_kernels.pack_bits, out.shape[0], [density, threshold.float().contiguous(), n], [out],
               density.device)
    return out


def coarsen_bits(fine: torch.Tensor, fine_res, out: torch.Tensor | None = None) -> torch.Tensor:
    """A level's bitfield for cells [rx, ry, rz] -> the next coarser level (ceil(r / 2) per axis), a coarse cell
    occupied if any child is. `out` may be a view into a larger bitfield."""
    fx, fy, fz = (int(r) for r in fine_res)
    cx, cy, cz = -(-fx // 2), -(-fy // 2), -(-fz // 2)
    out = alloc_output((-(-(cx * cy * cz) // 8),), fine) if out is None else out
    if out.shape[0]:
        launch(occ_kernels.coarsen_bits, out.shape[0], [fine.contiguous(), fx, fy, fz, cx, cy, cz], [out], fine.device)
    return out


def build_bitfield(density: torch.Tensor, threshold: torch.Tensor, n_levels: int) -> torch.Tensor:
    """density [X, Y, Z], threshold [1] -> every level's bitfield, concatenated (finest first) [bytes] uint8."""
    rows, total = level_table(density.shape, n_levels)
    bits = alloc_output((total,), density, torch.uint8)
    ends = [row[3] for row in rows[1:]] + [total]
    pack_bits(density, threshold, bits[rows[0][3]:ends[0]])
    for level in range(1, n_levels):
        coarsen_bits(bits[rows[level - 1][3]:ends[level - 1]], rows[level - 1][:3], bits[rows[level][3]:ends[level]])
    return bits
