"""Twin of kernels/trilinear.py (`gridnerf.ops.trilinear`)."""
from __future__ import annotations

import torch


def trilinear_torch(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Twin of `gridnerf.ops.trilinear`: grid [X, Y, Z, F], coords [N, 3] in voxel units
    (0 .. X-1 along x, clamped into the grid; NaN reads as 0) -> features [N, F]."""
    res = torch.tensor(grid.shape[:3], device=coords.device, dtype=coords.dtype)
    # NaN coordinates read the grid's low face, as the kernel's min/max clamp does.
    c = torch.minimum(torch.clamp(torch.nan_to_num(coords, nan=0.0), min=0.0), res - 1)
    base = torch.minimum(torch.floor(c), torch.clamp(res - 2, min=0)).long()
    frac = c - base.to(c.dtype)
    out = 0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ix = torch.clamp(base[:, 0] + dx, max=grid.shape[0] - 1)
                iy = torch.clamp(base[:, 1] + dy, max=grid.shape[1] - 1)
                iz = torch.clamp(base[:, 2] + dz, max=grid.shape[2] - 1)
                wx = frac[:, 0] if dx else 1 - frac[:, 0]
                wy = frac[:, 1] if dy else 1 - frac[:, 1]
                wz = frac[:, 2] if dz else 1 - frac[:, 2]
                out = out + (wx * wy * wz)[:, None] * grid[ix, iy, iz]
    return out
