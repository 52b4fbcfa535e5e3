"""train.grid_adam = "masked": Adam whose grid group moves only the elements a step touched (DVGO's masked
Adam, kernels/optim.py); every other group is torch's fused Adam. The state has torch.optim.Adam's
keys (step, exp_avg, exp_avg_sq), so checkpoints load either way.

masked_adam(...) launches the kernel; masked_adam_torch(...) is its PyTorch twin (same signature).
"""
from __future__ import annotations

import torch

from .kernels import optim as optim_kernels
from .ops import launch


def masked_adam(param, grad, exp_avg, exp_avg_sq, lr, step, found_inf, beta1: float, beta2: float,
                eps: float) -> None:
    """In place on param, exp_avg, exp_avg_sq (float32, contiguous, any shape): Adam where grad != 0.
    lr, step (the step count t, already counting this step), found_inf: [1] float32 device tensors."""
    flat = [t.view(-1) for t in (param, grad, exp_avg, exp_avg_sq)]
    if flat[0].numel():
        launch(optim_kernels.masked_adam, flat[0].numel(), [*flat, lr, step, found_inf, float(beta1), float(beta2),
                                                            float(eps)], [], param.device)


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


class MaskedGridAdam(torch.optim.Adam):
    """torch.optim.Adam (fused) for every group except the one named "grid", which takes masked_adam.
    The trainer's non-finite guard sets `found_inf` (as for fused Adam); a learning rate may be a float
    or a device tensor (a CUDA-graph replay updates it in place)."""

    @torch.no_grad()
    def step(self, closure=None):
        if closure is not None:
            raise ValueError("MaskedGridAdam.step takes no closure")
        groups = self.param_groups
        grid = [g for g in groups if g.get("name") == "grid"]
        self.param_groups = [g for g in groups if g.get("name") != "grid"]
        try:
            super().step()  # torch's own update (and state) for the other groups
        finally:
            self.param_groups = groups
        for group in grid:
            self._masked_step(group)

    def _masked_step(self, group) -> None:
        beta1, beta2 = group["betas"]
        for p in group["params"]:
            if p.grad is None:
                continue
            state = self.state[p]
            if not state:
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            found = getattr(self, "found_inf", None)
            found = torch.zeros(1, device=p.device) if found is None else found.reshape(1).float()
            state["step"].add_(1.0 - found.reshape(()))  # a skipped (non-finite) step does not count
            lr = group["lr"]
            lr = lr.reshape(1).float() if torch.is_tensor(lr) else torch.full((1,), float(lr), device=p.device)
            masked_adam(p, p.grad.contiguous(), state["exp_avg"], state["exp_avg_sq"], lr,
                        state["step"].reshape(1), found, beta1, beta2, group["eps"])
