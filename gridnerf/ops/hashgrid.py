"""Multiresolution latent grid lookup (kernels/hashgrid.py), forward and backward (atomic scatter-add)."""
from __future__ import annotations

import torch

from ..kernels import hashgrid as hashgrid_kernels
# the level layout is plain Python, shared with the twin: re-exported here for the field
from ..twins.hashgrid import HashLevel, hashgrid_encode_torch, hashgrid_layout, level_tensor  # noqa: F401
from .launch import alloc_output, launch, twins_enabled

# (table dtype, points dtype) pairs: the points' dtype is the output's and the accumulation's
_DTYPES = {(torch.float32, torch.float32), (torch.float64, torch.float64), (torch.float16, torch.float32)}


class _HashgridEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, points, levels, table_size, read_dtype):
        n, n_levels = points.shape[0], levels.shape[0]
        out = alloc_output((n, n_levels * table.shape[1]), points)
        if n > 0 and n_levels > 0:
            values = table if read_dtype is None else table.detach().to(read_dtype).contiguous()
            launch(hashgrid_kernels.hashgrid_forward, (n_levels, n), [values, points, levels, table_size], [out],
                   points.device)
        ctx.save_for_backward(points, levels)
        ctx.table_size = table_size
        ctx.table_shape, ctx.table_dtype = table.shape, table.dtype
        return out

    @staticmethod
    def backward(ctx, grad_out):
        points, levels = ctx.saved_tensors
        grad = hashgrid_table_grad(grad_out.contiguous(), points, levels, ctx.table_size, ctx.table_shape)
        return grad.to(ctx.table_dtype), None, None, None, None


# Consecutive points a backward thread sums before scattering (1: a thread a point), on every device, as
# measured by benchmarks/hashgrid_bench.py on 196 k samples of 8192 rays (2026-12-25): 8 against 1 is 1.6x
# faster on the CPU, and on an H200 1.85x on samples packed as the march leaves them (0.53 against 0.98 ms)
# and 1.09x on spread ones (0.79 against 0.86); 16 is slower than 8 on both.
BACKWARD_RUN = 8


def hashgrid_table_grad(grad_out: torch.Tensor, points: torch.Tensor, levels: torch.Tensor, table_size: int,
                        table_shape, run: int | None = None) -> torch.Tensor:
    """The table's gradient [S, F] (grad_out's dtype: float32 accumulates a float16 table's) from the
    gradient of an encoding [N, L F] at points [N, 3]: atomic scatter-add. A thread takes `run` consecutive
    points (default BACKWARD_RUN) and scatters once a cell they share; run 1 is one thread a point."""
    run = BACKWARD_RUN if run is None else int(run)
    if run < 1:
        raise ValueError(f"hashgrid_table_grad: run must be >= 1, not {run}")
    grad = torch.zeros(tuple(table_shape), dtype=grad_out.dtype, device=grad_out.device)
    n = points.shape[0]
    if n > 0 and levels.shape[0] > 0:
        if run == 1:
            launch(hashgrid_kernels.hashgrid_backward, (levels.shape[0], n),
                   [grad_out, points, levels, table_size], [grad], grad_out.device)
        else:
            launch(hashgrid_kernels.hashgrid_backward_runs, (levels.shape[0], -(-n // run)),
                   [grad_out, points, levels, table_size, run], [grad], grad_out.device)
    return grad


def _check(table: torch.Tensor, points: torch.Tensor, levels: torch.Tensor) -> None:
    if (table.dtype, points.dtype) not in _DTYPES:
        raise TypeError(f"hashgrid_encode: table {table.dtype} with points {points.dtype} (float32/float32, "
                        "float64/float64 or float16/float32)")
    if table.dim() != 2 or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"hashgrid_encode: table [S, F] and points [N, 3], not {tuple(table.shape)} and "
                         f"{tuple(points.shape)}")
    if levels.dtype != torch.int32 or levels.dim() != 2 or levels.shape[1] != 3:
        raise ValueError(f"hashgrid_encode: levels must be [L, 3] int32, not {tuple(levels.shape)} {levels.dtype}")


def hashgrid_encode(table: torch.Tensor, points: torch.Tensor, levels: torch.Tensor, table_size: int,
                    read_dtype: torch.dtype | None = None) -> torch.Tensor:
    """Multiresolution grid encoding. table [S, F] (float32, float64, or float16 with float32 points),
    points [N, 3] in [0, 1]^3 (clamped), levels [L, 3] int32 (twins.level_tensor of hashgrid_layout), T the
    hashed levels' row count -> features [N, L F] (level-major) in the points' dtype.

    read_dtype torch.float16 (with a float32 table and points): the forward reads a float16 copy of the table
    (half the bytes, and a 2^19-row table of 16 levels fits an H100's 50 MB L2), while the gradient is the
    float32 table's, summed in float32: Instant-NGP's half-precision storage with full-precision weights.
    Differentiable in the table only (points carry no gradient).
    """
    _check(table, points, levels)
    if read_dtype is not None and not (read_dtype == torch.float16 and table.dtype == points.dtype == torch.float32):
        raise TypeError(f"hashgrid_encode: read_dtype {read_dtype} needs float16 with a float32 table and points, "
                        f"not {table.dtype} / {points.dtype}")
    if twins_enabled():
        if read_dtype is not None:  # the rounded values forward, the float32 table's gradient backward
            table = table + (table.detach().to(read_dtype).to(table.dtype) - table.detach())
        return hashgrid_encode_torch(table, points, levels, table_size)
    return _HashgridEncode.apply(table.contiguous(), points.contiguous(), levels.contiguous(), int(table_size),
                                 read_dtype)


def hashgrid_index(vertices: torch.Tensor, levels: torch.Tensor, level: int, table_size: int) -> torch.Tensor:
    """Table rows [M] (int32) of integer lattice vertices [M, 3] (int32) on level `level` of `levels`."""
    rows = alloc_output((vertices.shape[0],), vertices, dtype=torch.int32)
    if vertices.shape[0] > 0:
        launch(hashgrid_kernels.hashgrid_index, vertices.shape[0],
               [vertices.to(torch.int32).contiguous(), levels.contiguous(), int(level), int(table_size)], [rows],
               vertices.device)
    return rows
