"""View-direction encoding for the colour decoder (kernels/encoding.py)."""
from __future__ import annotations

import torch

from ..kernels import encoding as encoding_kernels
from ..twins.encoding import sh_dim, sh_encode_torch
from .launch import alloc_output, launch, twins_enabled


def sh_encode(d: torch.Tensor, degree: int = 3) -> torch.Tensor:
    """Real spherical harmonics of unit directions d [N, 3] up to `degree` (0..3) -> [N, (degree+1)^2].

    One Warp launch (kernels/encoding.py) instead of ~50 elementwise torch ops, which matters in a
    launch-bound training step; directions that need a gradient, or calls inside torch_twins(), take the
    differentiable torch twin."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be 0..3, got {degree}")
    if twins_enabled() or (d.requires_grad and torch.is_grad_enabled()):
        return sh_encode_torch(d, degree)
    d = d.contiguous()
    out = alloc_output((d.shape[0], sh_dim(degree)), d)
    if d.shape[0]:
        launch(encoding_kernels.sh_encode, d.shape[0], [d, degree], [out], d.device)
    return out
