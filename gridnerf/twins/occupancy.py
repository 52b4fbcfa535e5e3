"""Twins of kernels/occupancy.py (`gridnerf.ops.occupancy`): the same signatures, in plain torch."""
from __future__ import annotations

import torch


def scatter_max_torch(indices: torch.Tensor, values: torch.Tensor, n_cells: int) -> torch.Tensor:
    """Per-cell maximum of sampled values: indices [N] int, values [N] float32 -> fresh [n_cells] float32,
    -1 where no sample fell."""
    fresh = torch.full((n_cells,), -1.0, dtype=torch.float32, device=values.device)
    return fresh.scatter_reduce(0, indices.long(), values.float(), reduce="amax", include_self=True)


def decayed_max_torch(density: torch.Tensor, fresh: torch.Tensor, decay: float) -> torch.Tensor:
    """[C] float32: max(density * decay, fresh) where density >= 0 (seen) and fresh >= 0 (sampled), else density."""
    keep = (density < 0) | (fresh < 0)
    return torch.where(keep, density, torch.maximum(density * decay, fresh))


def pack_bits_torch(density: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """density [C] float32, threshold [1] -> bitfield [ceil(C / 8)] uint8, bit set where density > threshold."""
    occ = density.reshape(-1) > threshold.reshape(())
    return pack_bool_bits(occ)


def unpack_bits_torch(bits: torch.Tensor, n_cells: int) -> torch.Tensor:
    """bitfield [>= ceil(n_cells / 8)] uint8 -> occupied [n_cells] bool."""
    shifts = torch.arange(8, device=bits.device, dtype=torch.uint8)
    return ((bits[:, None] >> shifts) & 1).bool().reshape(-1)[:n_cells]


def coarsen_bits_torch(fine: torch.Tensor, fine_res) -> torch.Tensor:
    """A level's bitfield for cells [rx, ry, rz] -> the next coarser level (ceil(r / 2) per axis): a coarse
    cell is occupied if any of its children is."""
    rx, ry, rz = (int(r) for r in fine_res)
    occ = unpack_bits_torch(fine, rx * ry * rz).reshape(rx, ry, rz)
    occ = torch.nn.functional.pad(occ, (0, rz % 2, 0, ry % 2, 0, rx % 2))
    cx, cy, cz = occ.shape[0] // 2, occ.shape[1] // 2, occ.shape[2] // 2
    return pack_bool_bits(occ.reshape(cx, 2, cy, 2, cz, 2).any(5).any(3).any(1).reshape(-1))


def build_bitfield_torch(density: torch.Tensor, threshold: torch.Tensor, n_levels: int) -> torch.Tensor:
    """density [X, Y, Z], threshold [1] -> every level's bitfield, concatenated (finest first) [bytes] uint8."""
    res = tuple(density.shape)
    parts = [pack_bits_torch(density, threshold)]
    for _ in range(n_levels - 1):
        parts.append(coarsen_bits_torch(parts[-1], res))
        res = tuple(-(-r // 2) for r in res)
    return torch.cat(parts)


def cell_of_points_torch(x: torch.Tensor, aabb: torch.Tensor, res) -> torch.Tensor:
    """Level-0 cell [N, 3] long of points x [N, 3] (clamped into the grid), by the march kernel's formula."""
    lo, hi = aabb[0].to(x), aabb[1].to(x)
    r = torch.tensor([float(v) for v in res], dtype=x.dtype, device=x.device)
    u = (x - lo) * (r / (hi - lo))
    return torch.floor(torch.minimum(torch.clamp(u, min=0.0), r - 1)).long()


def pack_bool_bits(occ: torch.Tensor) -> torch.Tensor:
    """bool [C] -> [ceil(C / 8)] uint8, cell i at bit (i & 7) of byte (i >> 3)."""
    pad = (-occ.shape[0]) % 8
    occ = torch.cat([occ, occ.new_zeros(pad)]).reshape(-1, 8).to(torch.uint8)
    shifts = torch.arange(8, device=occ.device, dtype=torch.uint8)
    return (occ << shifts).sum(-1).to(torch.uint8)
