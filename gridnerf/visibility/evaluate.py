"""Accuracy of a visibility head against the march of a density snapshot."""
from __future__ import annotations

import torch

from .head import VisibilityHead
from .targets import MarchGrid


@torch.no_grad()
def evaluate_head(head: VisibilityHead, grid: MarchGrid, x: torch.Tensor, w: torch.Tensor,
                  chunk: int = 1 << 16) -> dict:
    """Mean |V - V_t|, median |D - D_t| (and in voxels of the grid) on held-out pairs."""
    dv, dd = [], []
    for s in range(0, x.shape[0], chunk):
        v_t, d_t = grid.march(x[s:s + chunk], w[s:s + chunk])
        v, d = head(x[s:s + chunk], w[s:s + chunk])
        dv.append((v - v_t).abs())
        dd.append((d - d_t).abs())
    dv, dd = torch.cat(dv), torch.cat(dd)
    voxel = float(((grid.aabb[1] - grid.aabb[0]) / (torch.tensor(grid.density.shape, device=dv.device) - 1)).max())
    return {"mean_abs_v": float(dv.mean()), "median_abs_d": float(dd.median()),
            "median_abs_d_voxels": float(dd.median()) / voxel, "voxel": voxel, "n": int(x.shape[0])}
