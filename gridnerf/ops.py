"""autograd.Functions around the Warp kernels: the only place where torch meets Warp.

Kernels launch on the device of their inputs and, on CUDA, on torch's current stream, so no
host-device synchronisation is needed. Outputs are allocated with `_alloc`, which the tests switch to
NaN-poisoned memory (`poisoned_outputs()`) so that any element a kernel fails to write shows up.
"""
from __future__ import annotations

import contextlib
import math

import torch
import warp as wp

from .kernels import composite as composite_kernels
from .kernels import trilinear as trilinear_kernels

_POISON = False
_TWINS = False


@contextlib.contextmanager
def torch_twins():
    """Within this block the field's Warp lookups (ops.trilinear, encoding.sh_encode) run their PyTorch
    twins: reference.render_rays_dense is then plain PyTorch end to end, the oracle the tests use."""
    global _TWINS
    old, _TWINS = _TWINS, True
    try:
        yield
    finally:
        _TWINS = old


@contextlib.contextmanager
def poisoned_outputs():
    """Within this block every kernel output starts as NaN (int outputs as -1) instead of garbage."""
    global _POISON
    old, _POISON = _POISON, True
    try:
        yield
    finally:
        _POISON = old


def _alloc(shape, like: torch.Tensor, dtype=None) -> torch.Tensor:
    dtype = dtype or like.dtype
    if _POISON:
        fill = float("nan") if dtype.is_floating_point else -1
        return torch.full(shape, fill, dtype=dtype, device=like.device)
    return torch.empty(shape, dtype=dtype, device=like.device)


_WP_DEVICES: dict = {}
_WP_STREAMS: dict = {}


def _warp_device(device: torch.device):
    key = str(device)
    if key not in _WP_DEVICES:
        if wp.config.log_level < wp.LOG_WARNING:
            wp.config.log_level = wp.LOG_WARNING  # module-load chatter would drown the progress bar
        wp.init()
        _WP_DEVICES[key] = wp.device_from_torch(device)
    return _WP_DEVICES[key]


def _warp_stream(device: torch.device):
    """torch's current stream as a Warp stream, cached by its handle: wp.stream_from_torch builds a new
    wp.Stream each call, a cost paid on every launch of the training step."""
    ts = torch.cuda.current_stream(device)
    key = (ts.device_index, ts.cuda_stream)
    stream = _WP_STREAMS.get(key)
    if stream is None:
        stream = _WP_STREAMS[key] = wp.stream_from_torch(ts)
    return stream


_LAUNCHES: dict = {}


def _signature(arg):
    return (arg.dtype, arg.dim(), arg.device) if isinstance(arg, torch.Tensor) else type(arg)


def _same_scalar(a, b) -> bool:
    """b may replace a without repacking (same type and value; floats, Warp's too, the same sign of zero)."""
    if type(a) is not type(b) or not a == b:
        return False
    a, b = getattr(a, "value", a), getattr(b, "value", b)  # wp.float32(x).value is x
    return not isinstance(a, float) or math.copysign(1.0, a) == math.copysign(1.0, b)


def launch(kernel, dim, inputs, outputs, device: torch.device):
    """Launch a Warp kernel on torch tensors on torch's current stream.

    The first launch of a kernel with a given device, dimensionality and argument types resolves its
    overload and records a launch command; later ones only re-point its parameters (array descriptors
    from wp.from_torch(return_ctype=True)) and relaunch it. A plain wp.launch costs ~50 us of host time
    (overload resolution, wp.array objects), several times a torch op, in a launch-bound training step.
    """
    wp_device = _warp_device(device)
    stream = _warp_stream(device) if device.type == "cuda" else None
    args = (*inputs, *outputs)
    key = (kernel, str(device), 1 if isinstance(dim, int) else len(dim), tuple(map(_signature, args)))
    entry = _LAUNCHES.get(key)
    if entry is None:
        conv = [wp.from_torch(t, requires_grad=False) if isinstance(t, torch.Tensor) else t for t in inputs]
        outs = [wp.from_torch(t, requires_grad=False) for t in outputs]
        cmd = wp.launch(kernel, dim=dim, inputs=conv, outputs=outs, device=wp_device, record_cmd=True)
        cmd.fwd_args = None  # (kept for Warp's own captures, unused here) must not pin the first call's tensors
        # [command, its dim, its scalar arguments]: unchanged ones are not packed again
        _LAUNCHES[key] = [cmd, dim, {i: a for i, a in enumerate(args) if not isinstance(a, torch.Tensor)}]
    else:
        cmd, last_dim, scalars = entry
        for i, arg in enumerate(args):
            if isinstance(arg, torch.Tensor):
                cmd.set_param_at_index_from_ctype(i, wp.from_torch(arg, requires_grad=False, return_ctype=True))
            elif not _same_scalar(scalars[i], arg):
                cmd.set_param_at_index(i, arg)
                scalars[i] = arg
        if dim != last_dim:
            cmd.set_dim(dim)
            entry[1] = dim
    cmd.launch(stream)


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid, coords):
        res = grid.shape[:3]
        feats = grid.shape[3]
        flat = grid.contiguous().view(-1, feats)
        coords = coords.contiguous()
        out = _alloc((coords.shape[0], feats), grid)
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
    if _TWINS:
        from .reference import trilinear_torch

        return trilinear_torch(grid, coords)
    return _Trilinear.apply(grid, coords)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, rgb, t_start, t_end, offsets):
        n_rays = offsets.shape[0] - 1
        out_rgb = _alloc((n_rays, 3), sigma)
        opacity = _alloc((n_rays,), sigma)
        depth = _alloc((n_rays,), sigma)
        if n_rays > 0:
            launch(composite_kernels.composite_forward, n_rays, [sigma, rgb, t_start, t_end, offsets],
                   [out_rgb, opacity, depth], sigma.device)
        ctx.save_for_backward(sigma, rgb, t_start, t_end, offsets)
        return out_rgb, opacity, depth

    @staticmethod
    def backward(ctx, g_rgb, g_opacity, g_depth):
        sigma, rgb, t_start, t_end, offsets = ctx.saved_tensors
        n_rays = offsets.shape[0] - 1
        g_rgb = torch.zeros_like(g_rgb) if g_rgb is None else g_rgb.contiguous()
        g_opacity = torch.zeros(n_rays, dtype=sigma.dtype, device=sigma.device) if g_opacity is None \
            else g_opacity.contiguous()
        g_depth = torch.zeros(n_rays, dtype=sigma.dtype, device=sigma.device) if g_depth is None \
            else g_depth.contiguous()
        grad_sigma = _alloc(sigma.shape, sigma)
        grad_rgb = _alloc(rgb.shape, rgb)
        if n_rays > 0:
            launch(composite_kernels.composite_backward, n_rays,
                   [sigma, rgb, t_start, t_end, offsets, g_rgb, g_opacity, g_depth],
                   [grad_sigma, grad_rgb], sigma.device)
        # Samples past the last ray's run (padding of ray index >= n_rays) belong to no thread: zero grads.
        tail = torch.arange(sigma.shape[0], device=sigma.device) >= offsets[-1]
        grad_sigma.masked_fill_(tail, 0.0)
        grad_rgb.masked_fill_(tail[:, None], 0.0)
        return grad_sigma, grad_rgb, None, None, None


def composite(sigma, rgb, t_start, t_end, ray_indices, n_rays: int, background=None):
    """Volume-render packed samples sorted by ray (Warp kernels, fwd + bwd).

    sigma, t_start, t_end: [S]; rgb: [S, 3]; ray_indices: [S] int, non-decreasing;
    background: None, [3] or [n_rays, 3]. Returns rgb [n_rays, 3], opacity [n_rays] and depth [n_rays]
    (weighted mean of sample midpoints, not normalised). Differentiable in sigma and rgb.
    Samples must be sorted by ray: this is not checked, as a check would synchronise with the host.
    Trailing samples with ray index >= n_rays (the padding of a fixed-size training buffer) are ignored
    and get zero gradients: no thread walks them, so padding costs nothing.
    """
    from .reference import segment_offsets

    offsets = segment_offsets(ray_indices, n_rays).to(torch.int32)
    dt = sigma.dtype
    out_rgb, opacity, depth = _Composite.apply(sigma.contiguous(), rgb.to(dt).contiguous(),
                                               t_start.to(dt).contiguous(), t_end.to(dt).contiguous(),
                                               offsets)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background.to(dt).expand(n_rays, 3)
    return out_rgb, opacity, depth
