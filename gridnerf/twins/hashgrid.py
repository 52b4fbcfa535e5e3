"""Twin of kernels/hashgrid.py (`gridnerf.ops.hashgrid_encode`), and the level layout both use."""
from __future__ import annotations

import math
from typing import NamedTuple

import torch

PRIMES = (1, 2654435761, 805459861)  # per-axis multipliers of the spatial hash (Instant-NGP's)
_U32 = 0xFFFFFFFF


class HashLevel(NamedTuple):
    offset: int      # first table row of the level
    resolution: int  # N: cells per axis (N + 1 vertices)
    size: int        # rows owned: min(T, (N + 1)^3) rounded up to a multiple of 8
    hashed: bool     # (N + 1)^3 > T: vertices are hashed into T rows


def hashgrid_layout(n_levels: int, base_resolution: int, max_resolution: int, table_size: int) -> list[HashLevel]:
    """The levels of a multiresolution grid: N_l = floor(N_min b^l), b = (N_max / N_min)^(1 / (L - 1)).
    The sum of the sizes is the table's row count."""
    if n_levels < 1 or base_resolution < 1 or max_resolution < base_resolution or table_size < 1:
        raise ValueError(f"hashgrid_layout: bad levels {n_levels}, resolutions {base_resolution}..{max_resolution}"
                         f" or table size {table_size}")
    growth = (math.log(max_resolution) - math.log(base_resolution)) / max(1, n_levels - 1)
    levels, offset = [], 0
    for lv in range(n_levels):
        # the 1e-9 keeps N_min b^(L-1) (= N_max, up to rounding) from flooring to N_max - 1
        res = math.floor(base_resolution * math.exp(lv * growth) + 1e-9)
        vertices = (res + 1) ** 3
        size = -(-min(table_size, vertices) // 8) * 8
        levels.append(HashLevel(offset, res, size, vertices > table_size))
        offset += size
    return levels


def level_tensor(levels: list[HashLevel], device=None) -> torch.Tensor:
    """The kernels' level table [L, 3] int32: (offset, N, hashed) per level."""
    return torch.tensor([(lv.offset, lv.resolution, int(lv.hashed)) for lv in levels], dtype=torch.int32,
                        device=device)


def hashgrid_index_torch(vertices: torch.Tensor, levels: torch.Tensor, table_size: int) -> torch.Tensor:
    """Table rows [...] of integer lattice vertices [..., 3] (int64 or int32) on the levels [..., 3] of
    a level table (broadcast against the vertices): dense rows, or the uint32 spatial hash mod T."""
    v = vertices.long()
    lv = levels.long()
    offset, side, hashed = lv[..., 0], lv[..., 1] + 1, lv[..., 2] != 0
    dense = v[..., 0] + (v[..., 1] + v[..., 2] * side) * side
    h = v[..., 0] ^ ((v[..., 1] * PRIMES[1]) & _U32) ^ ((v[..., 2] * PRIMES[2]) & _U32)
    return offset + torch.where(hashed, h % table_size, dense)


def hashgrid_encode_torch(table: torch.Tensor, points: torch.Tensor, levels: torch.Tensor,
                          table_size: int) -> torch.Tensor:
    """Twin of `gridnerf.ops.hashgrid_encode`: table [S, F], points [N, 3] in [0, 1]^3 (clamped; NaN reads
    as 0), levels [L, 3] int32 -> features [N, L F] (level-major) in the points' dtype."""
    n_levels, n_feat = levels.shape[0], table.shape[1]
    res = levels[:, 1].to(points.dtype)                                           # [L]
    c = torch.clamp(torch.nan_to_num(points, nan=0.0), 0.0, 1.0)
    pos = c[:, None, :] * res[None, :, None]                                      # [N, L, 3]
    base = torch.minimum(torch.floor(pos), (res - 1)[None, :, None])
    frac = pos - base
    base = base.long()
    rows_lv = levels[None, :, :]
    values = table.to(points.dtype)
    out = 0
    for corner in range(8):
        bits = torch.tensor([corner >> 2, (corner >> 1) & 1, corner & 1], device=points.device)
        rows = hashgrid_index_torch(base + bits, rows_lv, table_size)             # [N, L]
        w = torch.where(bits.bool(), frac, 1 - frac).prod(-1)                     # [N, L]
        out = out + w[..., None] * values[rows]                                   # [N, L, F]
    if not torch.is_tensor(out):  # no levels
        return points.new_zeros(points.shape[0], 0)
    return out.reshape(points.shape[0], n_levels * n_feat)
