"""train.grid_adam = "masked": Adam whose grid group moves only the elements a step touched (DVGO's masked
Adam, kernels/optim.py); every other group is torch's fused Adam. The state has torch.optim.Adam's
keys (step, exp_avg, exp_avg_sq), so checkpoints load either way.

The update itself is `ops.masked_adam` (its twin `twins.masked_adam_torch`).
"""
from __future__ import annotations

import torch

from .ops import masked_adam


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
