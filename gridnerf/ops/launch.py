"""Launching Warp kernels on torch tensors: the one door between torch and Warp.

Kernels launch on the device of their inputs and, on CUDA, on torch's current stream, so no
host-device synchronisation is needed. Outputs are allocated with `alloc_output`, which the tests switch to
NaN-poisoned memory (`poisoned_outputs()`) so that any element a kernel fails to write shows up.
"""
from __future__ import annotations

import contextlib
import math
import threading

import torch
import warp as wp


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


def alloc_output(shape, like: torch.Tensor, dtype=None) -> torch.Tensor:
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


# Recorded launch commands, one cache a thread: a command's parameters are re-pointed before each launch,
# so two threads sharing one could launch with each other's arguments (the viewer's render thread takes
# turns with training, but a library user's threads need not).
_LOCAL = threading.local()


def _launches() -> dict:
    cache = getattr(_LOCAL, "launches", None)
    if cache is None:
        cache = _LOCAL.launches = {}
    return cache


def _signature(arg):
    return (arg.dtype, arg.dim(), arg.device) if isinstance(arg, torch.Tensor) else type(arg)


def same_scalar(a, b) -> bool:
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
    launches = _launches()
    entry = launches.get(key)
    if entry is None:
        conv = [wp.from_torch(t, requires_grad=False) if isinstance(t, torch.Tensor) else t for t in inputs]
        outs = [wp.from_torch(t, requires_grad=False) for t in outputs]
        cmd = wp.launch(kernel, dim=dim, inputs=conv, outputs=outs, device=wp_device, record_cmd=True)
        cmd.fwd_args = None  # (kept for Warp's own captures, unused here) must not pin the first call's tensors
        # [command, its dim, its scalar arguments]: unchanged ones are not packed again
        launches[key] = [cmd, dim, {i: a for i, a in enumerate(args) if not isinstance(a, torch.Tensor)}]
    else:
        cmd, last_dim, scalars = entry
        for i, arg in enumerate(args):
            if isinstance(arg, torch.Tensor):
                cmd.set_param_at_index_from_ctype(i, wp.from_torch(arg, requires_grad=False, return_ctype=True))
            elif not same_scalar(scalars[i], arg):
                cmd.set_param_at_index(i, arg)
                scalars[i] = arg
        if dim != last_dim:
            cmd.set_dim(dim)
            entry[1] = dim
    cmd.launch(stream)


def twins_enabled() -> bool:
    """True inside `torch_twins()`: the field's lookups then run their PyTorch twins."""
    return _TWINS
