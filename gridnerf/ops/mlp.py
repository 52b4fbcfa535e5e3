"""The fused ReLU MLP (kernels/mlp.py) as an autograd Function: forward, and a backward that recomputes
the activations on chip and returns the gradients of x, the weights and the biases."""
from __future__ import annotations

import torch
import warp as wp

from ..kernels import mlp as mlp_kernels
from ..twins.mlp import fused_mlp_torch
from .launch import alloc_output, launch, twins_enabled

# (layers) -> (forward, backward) kernels
_KERNELS = {2: (mlp_kernels.mlp2_forward, mlp_kernels.mlp2_backward),
            3: (mlp_kernels.mlp3_forward, mlp_kernels.mlp3_backward)}
# compute dtype -> (Warp scalar naming it, rescale the backward's gradients); the weights' dtype (acc) for each
_LO = {torch.float16: (wp.float16(0.0), 1), torch.float32: (wp.float32(0.0), 0), torch.float64: (wp.float64(0.0), 0)}
_ACC = {torch.float16: torch.float32, torch.float32: torch.float32, torch.float64: torch.float64}
_WP = {torch.float16: wp.float16, torch.float32: wp.float32, torch.float64: wp.float64}
_DECLARED: set = set()  # compute dtypes whose kernel overloads are declared
# ops.launch launches with Warp's default block size: 256 threads on CUDA, 1 on the CPU
_LANES = {"cuda": 256, "cpu": 1}
# blocks a streaming multiprocessor (forward, backward): the backward's blocks each write partial sums
_BLOCKS_PER_SM = (8, 2)
_CPU_BLOCKS = 3
_SMS: dict = {}


def fused_mlp_fits(widths) -> bool:
    """Whether a net of layer widths [in, hidden..., out] runs fused: 2 or 3 layers, in <= 32, hidden <= 64,
    out <= 16."""
    widths = list(widths)
    return (len(widths) in (3, 4) and 1 <= widths[0] <= mlp_kernels.IN_MAX and 1 <= widths[-1] <= mlp_kernels.OUT_MAX
            and all(1 <= w <= mlp_kernels.HIDDEN_MAX for w in widths[1:-1]))


def fused_mlp_prepare(dtypes) -> None:
    """Declare the kernels for these compute dtypes before their first launch, so that the module builds
    once for all of them (fused_mlp declares its dtype itself; a later new one rebuilds the module)."""
    for lo in dtypes:
        if lo not in _DECLARED:
            mlp_kernels.declare_overloads(_WP[_ACC[lo]], _WP[lo])
            _DECLARED.add(lo)


def _blocks(n_tiles: int, device: torch.device, backward: bool) -> int:
    if device.type != "cuda":
        return max(1, min(n_tiles, _CPU_BLOCKS))
    key = device.index if device.index is not None else torch.cuda.current_device()
    if key not in _SMS:
        _SMS[key] = torch.cuda.get_device_properties(key).multi_processor_count
    return max(1, min(n_tiles, _SMS[key] * _BLOCKS_PER_SM[int(backward)]))


class _FusedMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, lo, *params):
        forward_kernel = _KERNELS[len(params) // 2][0]
        n, dev = x.shape[0], x.device
        y = alloc_output((n, params[-1].shape[0]), params[0])
        if n > 0:
            blocks = _blocks(-(-n // mlp_kernels.TILE), dev, False)
            launch(forward_kernel, (blocks, _LANES[dev.type]), [x, *params, _LO[lo][0], blocks], [y], dev)
        ctx.save_for_backward(x, *params)
        ctx.lo = lo
        return y

    @staticmethod
    def backward(ctx, dy):
        x, *params = ctx.saved_tensors
        backward_kernel = _KERNELS[len(params) // 2][1]
        n, dev = x.shape[0], x.device
        want_dx = ctx.needs_input_grad[0]
        dx = alloc_output(x.shape if want_dx else (0, x.shape[1]), x)
        blocks = _blocks(-(-n // mlp_kernels.TILE_BWD), dev, True)
        # every block's partial sums, one row a block: [blocks, sum of the parameters' sizes]
        sizes = [p.numel() for p in params]
        part = alloc_output((blocks, sum(sizes)), params[0])
        views, start = [], 0
        for p, size in zip(params, sizes):
            views.append(part[:, start:start + size].view(blocks, *p.shape))
            start += size
        if n > 0:
            lo, rescale = _LO[ctx.lo]
            launch(backward_kernel, (blocks, _LANES[dev.type]),
                   [x, *params, dy.contiguous(), lo, blocks, rescale, int(want_dx)], [dx, *views], dev)
        else:
            part.zero_()
            dx.zero_()
        total = part.sum(0)
        grads, start = [], 0
        for p, size in zip(params, sizes):
            grads.append(total[start:start + size].view(p.shape))
            start += size
        return (dx if want_dx else None), None, *grads


def _check(x: torch.Tensor, weights, biases, lo: torch.dtype) -> None:
    if len(weights) not in (2, 3) or len(biases) != len(weights):
        raise ValueError(f"fused_mlp: 2 or 3 layers (weights and biases), not {len(weights)} and {len(biases)}")
    acc = weights[0].dtype
    if lo not in _ACC or _ACC[lo] != acc:
        raise TypeError(f"fused_mlp: compute dtype {lo} with {acc} weights (float16 or float32 with float32, "
                        "float64 with float64)")
    if not x.dtype.is_floating_point or x.dim() != 2:
        raise ValueError(f"fused_mlp: x must be a float [N, in], not {tuple(x.shape)} {x.dtype}")
    widths = [x.shape[1]]
    for w, b in zip(weights, biases):
        if w.dtype != acc or b.dtype != acc or w.dim() != 2 or b.shape != (w.shape[0],) or w.shape[1] != widths[-1]:
            raise ValueError(f"fused_mlp: layer {len(widths)}: weight {tuple(w.shape)} {w.dtype} and bias "
                             f"{tuple(b.shape)} {b.dtype} do not follow width {widths[-1]} in {acc}")
        widths.append(w.shape[0])
    if not fused_mlp_fits(widths):
        raise ValueError(f"fused_mlp: widths {widths} do not fit the kernels (in <= {mlp_kernels.IN_MAX}, hidden "
                         f"<= {mlp_kernels.HIDDEN_MAX}, out <= {mlp_kernels.OUT_MAX})")


def fused_mlp(x: torch.Tensor, weights, biases, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A ReLU MLP in one kernel: x [N, in] (any float dtype) -> y [N, out] in the weights' dtype.

    weights [out_l, in_l] and biases [out_l] of 2 or 3 layers (nn.Linear's parameters; in <= 32, hidden
    <= 64, out <= 16). dtype: the compute precision (default the weights'): float16 rounds x, the weights
    and the hidden activations to half precision and accumulates in float32. Differentiable in x, the
    weights and the biases.
    """
    lo = dtype or weights[0].dtype
    _check(x, weights, biases, lo)
    if twins_enabled():
        return fused_mlp_torch(x, weights, biases, dtype)
    fused_mlp_prepare((lo,))
    params = [t.contiguous() for wb in zip(weights, biases) for t in wb]
    # x in the weights' dtype: the kernels' overloads are declared for that (a new one recompiles them all)
    return _FusedMLP.apply(x.to(weights[0].dtype).contiguous(), lo, *params)
