"""Torch wrappers of kernels/visibility.py and the density grid they march: the target march (no autograd:
visibility targets are stop-gradient) and the visibility head's MLP inputs (differentiable in its latent
grid only)."""
from __future__ import annotations

import torch

from ..kernels import visibility as visibility_kernels
from .launch import alloc_output, launch
from .trilinear import trilinear_grid_grad


def visibility_march(density: torch.Tensor, aabb: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
                     step: float, occupancy: torch.Tensor | None = None, eps: float = 1e-4,
                     t_max: torch.Tensor | None = None, return_samples: bool = False):
    """March a density vertex grid from points x along unit directions w (Warp kernel, one thread each).

    density: [X, Y, Z] over aabb [2, 3] (float32 or float64; the dtype of x rules); x, w: [N, 3];
    occupancy: None or [Ox, Oy, Oz] cells over aabb (bool / uint8, 0 = empty, skipped);
    eps: stop once the transmittance falls below it (0 = never); t_max: None or [N] per-ray limit.
    Returns V [N] (transmittance to the box exit or t_max) and D [N] = sum T_i alpha_i t_i (expected
    termination depth, not normalised by 1 - V), plus the samples evaluated [N] int32 if asked.
    Runs under no_grad semantics: nothing here carries a gradient.
    """
    dt = x.dtype
    dev = x.device
    n = x.shape[0]
    with torch.no_grad():
        dens = density.detach().to(device=dev, dtype=dt).contiguous()
        a = aabb.detach().to(device=dev, dtype=dt).reshape(-1)
        # fill_ with numbers, not torch.tensor([...], device=...): that is a host-to-device copy, which
        # synchronises the stream (the march runs in every distillation step)
        params = torch.empty(8, dtype=dt, device=dev)
        params[:6].copy_(a)
        params[6:7].fill_(float(step))
        params[7:8].fill_(float(eps))
        if occupancy is None:
            occ = torch.zeros((1, 1, 1), dtype=torch.uint8, device=dev)
            use = 0
        else:
            occ = occupancy.detach().to(device=dev, dtype=torch.uint8).contiguous()
            use = 1
        if t_max is None:
            tm = torch.full((n,), float("inf"), dtype=dt, device=dev)
        else:
            tm = t_max.detach().to(device=dev, dtype=dt).contiguous()
        vis = alloc_output((n,), x)
        depth = alloc_output((n,), x)
        samples = alloc_output((n,), x, dtype=torch.int32)
        if n > 0:
            launch(visibility_kernels.visibility_march, n,
                   [dens, occ, use, params, x.detach().contiguous(), w.detach().to(dt).contiguous(), tm],
                   [vis, depth, samples], dev)
    if return_samples:
        return vis, depth, samples
    return vis, depth


def head_input_width(feat_dim: int, dir_freqs: int, pos_freqs: int, probe_samples: int) -> int:
    """Columns of the visibility head's MLP input."""
    return feat_dim + 3 * (1 + 2 * max(dir_freqs, 0)) + 3 * (1 + 2 * max(pos_freqs, 0)) + probe_samples


class _HeadInputs(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid, x, w, aabb, probe_density, probe_step, probe_voxel, dir_freqs, pos_freqs,
                probe_samples):
        n = x.shape[0]
        res, feats = grid.shape[:3], grid.shape[3]
        # stored column-major (a transposed view): the kernel's stores coalesce (one thread per row wrote
        # 232-byte strided rows: 2.2x slower on an H200), and the MLP's first Linear reads it without a copy
        inputs = alloc_output((head_input_width(feats, dir_freqs, pos_freqs, probe_samples), n), x).t()
        coords = alloc_output((n, 3), x)
        t_exit = alloc_output((n,), x)
        if n > 0:
            launch(visibility_kernels.head_inputs, n,
                   [grid.detach().contiguous().view(-1, feats), res[0], res[1], res[2], aabb, probe_density,
                    probe_voxel, probe_step, x, w, max(dir_freqs, 0), max(pos_freqs, 0), probe_samples],
                   [inputs, coords, t_exit], x.device)
        ctx.save_for_backward(coords)
        ctx.grid_shape = grid.shape
        ctx.mark_non_differentiable(t_exit)
        return inputs, t_exit

    @staticmethod
    def backward(ctx, g_inputs, _g_exit):
        if not ctx.needs_input_grad[0]:
            return (None,) * 10
        (coords,) = ctx.saved_tensors
        feats = ctx.grid_shape[3]
        # the first F columns, as a strided view (no copy)
        return (trilinear_grid_grad(g_inputs[:, :feats], coords, ctx.grid_shape),) + (None,) * 9


def head_inputs(grid: torch.Tensor, x: torch.Tensor, w: torch.Tensor, aabb: torch.Tensor, dir_freqs: int,
                pos_freqs: int, probe_samples: int = 0, probe_density: torch.Tensor | None = None,
                probe_step: torch.Tensor | None = None, probe_voxel: torch.Tensor | None = None):
    """The visibility head's MLP input and box-exit distance in one Warp kernel (one thread per query).

    grid: latent grid [X, Y, Z, F] over aabb [2, 3] (same dtype as x); x, w: [N, 3] (w unit);
    probe_density: [X', Y', Z'] or [X', Y', Z', 1] over aabb, probe_voxel [3] its voxel size, probe_step
    h (0-d or [1] device tensor, never read on the host); the probe is needed only for probe_samples K > 0.
    Returns inputs [N, F + 3 (1 + 2 dir_freqs) + 3 (1 + 2 pos_freqs) + K] (column-major: strides (1, N)) =
    [trilinear(grid, unit (res - 1)) | fourier(w, dir_freqs) | fourier(2 unit - 1, pos_freqs) |
    log1p(max(sigma(clamp(x + k h w)), 0) h), k = 1..K] with unit = (x - lo) / (hi - lo), and t_exit [N]
    (ray_aabb_intersect's far). Differentiable in grid only; no host sync.
    """
    dt, dev = x.dtype, x.device
    if grid.dtype != dt:
        raise TypeError(f"head_inputs: x dtype {dt} != grid dtype {grid.dtype}")
    if probe_density is None:
        if probe_samples:
            raise ValueError("head_inputs: probe_samples > 0 needs probe_density, probe_step, probe_voxel")
        probe_density, probe_step, probe_voxel = x.new_zeros(1, 1, 1), x.new_zeros(1), x.new_ones(3)
    with torch.no_grad():
        probe = probe_density.detach().to(device=dev, dtype=dt)
        probe = probe.reshape(probe.shape[:3]).contiguous()
        step = probe_step.detach().to(device=dev, dtype=dt).reshape(1)
        voxel = probe_voxel.detach().to(device=dev, dtype=dt).reshape(3).contiguous()
        box = aabb.detach().to(device=dev, dtype=dt).contiguous()
    return _HeadInputs.apply(grid, x.detach().contiguous(), w.detach().to(dt).contiguous(), box, probe, step,
                             voxel, int(dir_freqs), int(pos_freqs), int(probe_samples))
