"""The masked grid Adam update (kernels/optim.py)."""
from __future__ import annotations

from ..kernels import optim as optim_kernels
from .launch import launch


def masked_adam(param, grad, exp_avg, exp_avg_sq, lr, step, found_inf, beta1: float, beta2: float,
                eps: float) -> None:
    """In place on param, exp_avg, exp_avg_sq (float32, contiguous, any shape): Adam where grad != 0.
    lr, step (the step count t, already counting this step), found_inf: [1] float32 device tensors."""
    flat = [t.view(-1) for t in (param, grad, exp_avg, exp_avg_sq)]
    if flat[0].numel():
        launch(optim_kernels.masked_adam, flat[0].numel(), [*flat, lr, step, found_inf, float(beta1), float(beta2),
                                                            float(eps)], [], param.device)
