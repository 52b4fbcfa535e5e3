"""Trilinear lookup of a dense latent grid (kernels/trilinear.py), forward and backward."""
from __future__ import annotations

import torch

from ..kernels import trilinear as trilinear_kernels
from ..twins.trilinear import trilinear_torch
from .launch import alloc_output, launch, twins_enabled


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid, coords):
        res = grid.shape[:3]
        feats = grid.shape[3]
        flat = grid.contiguous().view(-1, feats)
        coords = coords.contiguous()
        out = alloc_output((coords.shape[0], feats), grid)
        if coords.shape[0] > 0:
            launch(trilinear_kernels.trilinear_forward, (coords.shape[0], feats),
                   [flat, coords, res[0], res[1], res[2]], [out], grid.device)
        ctx.save_for_backward(coords)
        ctx.grid_shape = grid.shape
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (coords,) = ctx.saved_tensors
        return trilinear_grid_grad(grad_out.contiguous(), coords, ctx.grid_shape), None


def trilinear_grid_grad(grad_out: torch.Tensor, coords: torch.Tensor, grid_shape) -> torch.Tensor:
    """The gradient [X, Y, Z, F] of a trilinear lookup's grid from the gradient of its output [N, F] (any
    strides: Warp arrays keep torch's) at coords [N, 3] in voxel units: atomic scatter-add."""
    x, y, z, feats = grid_shape
    grad_grid = torch.zeros(x * y * z, feats, dtype=grad_out.dtype, device=grad_out.device)
    if coords.shape[0] > 0:
        launch(trilinear_kernels.trilinear_backward, (coords.shape[0], feats), [grad_out, coords, x, y, z],
               [grad_grid], grad_out.device)
    return grad_grid.view(grid_shape)


def trilinear(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Trilinear lookup. grid [X, Y, Z, F], coords [N, 3] in voxel units (same dtype) -> [N, F].

    Differentiable in grid only (coordinates carry no gradient; normals use finite differences).
    """
    if coords.dtype != grid.dtype:
        raise TypeError(f"trilinear: coords dtype {coords.dtype} != grid dtype {grid.dtype}")
    if twins_enabled():
        return trilinear_torch(grid, coords)
    return _Trilinear.apply(grid, coords)
