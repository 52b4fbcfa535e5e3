"""Twin of kernels/optim.py (`gridnerf.ops.masked_adam`)."""
from __future__ import annotations

import torch


def masked_adam_torch(param, grad, exp_avg, exp_avg_sq, lr, step, found_inf, beta1: float, beta2: float,
                      eps: float) -> None:
    """Twin of masked_adam: the same update by torch ops (torch.optim.Adam's arithmetic order)."""
    on = (grad != 0) & (found_inf[0] <= 0)
    m = torch.where(on, beta1 * exp_avg + (1 - beta1) * grad, exp_avg)
    v = torch.where(on, beta2 * exp_avg_sq + (1 - beta2) * grad * grad, exp_avg_sq)
    bias1 = 1 - beta1 ** step[0]
    bias2 = 1 - beta2 ** step[0]
    new = param - (lr[0] / bias1) * m / (torch.sqrt(v) / torch.sqrt(bias2) + eps)
    param.copy_(torch.where(on, new, param))
    exp_avg.copy_(m)
    exp_avg_sq.copy_(v)
