"""The PyTorch twin of kernels/mlp.py: a small ReLU MLP with the fused kernels' rounding points."""
from __future__ import annotations

import torch


def _rounded(t: torch.Tensor, lo: torch.dtype, acc: torch.dtype) -> torch.Tensor:
    """t in acc, its value rounded through lo; the gradient passes straight (the kernels' rounding of
    gradients is their own, below the tests' tolerance)."""
    t = t.to(acc)
    if lo == acc:
        return t
    return t + (t.to(lo).to(acc) - t).detach()


def fused_mlp_torch(x: torch.Tensor, weights, biases, dtype: torch.dtype | None = None) -> torch.Tensor:
    """y [N, out] = W_n relu(... relu(W_1 x + b_1) ...) + b_n in the weights' dtype (acc): x [N, in] (any
    float dtype), weights [out_l, in_l] (nn.Linear's), biases [out_l]. `dtype` (default acc) is the compute
    precision: x, the weights and each hidden activation are rounded to it; sums stay in acc."""
    acc = weights[0].dtype
    lo = dtype or acc
    h = _rounded(x, lo, acc)
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = h @ _rounded(w, lo, acc).T + b
        if i < len(weights) - 1:
            h = _rounded(torch.relu(h), lo, acc)
    return h
