"""View-direction encodings for the colour decoder."""
from __future__ import annotations

import torch

from . import ops
from .kernels import encoding as encoding_kernels

_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
       -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def sh_dim(degree: int) -> int:
    return (degree + 1) ** 2


def sh_encode(d: torch.Tensor, degree: int = 3) -> torch.Tensor:
    """Real spherical harmonics of unit directions d [N, 3] up to `degree` (0..3) -> [N, (degree+1)^2].

    One Warp launch (kernels/encoding.py) instead of ~50 elementwise torch ops, which matters in a
    launch-bound training step; directions that need a gradient, or calls inside ops.torch_twins(), take the
    differentiable torch twin."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be 0..3, got {degree}")
    if ops._TWINS or (d.requires_grad and torch.is_grad_enabled()):
        return sh_encode_torch(d, degree)
    d = d.contiguous()
    out = ops._alloc((d.shape[0], sh_dim(degree)), d)
    if d.shape[0]:
        ops.launch(encoding_kernels.sh_encode, d.shape[0], [d, degree], [out], d.device)
    return out


def sh_encode_torch(d: torch.Tensor, degree: int = 3) -> torch.Tensor:
    """Twin of sh_encode in plain (differentiable) torch: d [N, 3] -> [N, (degree+1)^2]."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be 0..3, got {degree}")
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * zz - xx - yy), _C2[3] * x * z, _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [_C3[0] * y * (3 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4 * zz - xx - yy),
                _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy),
                _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, -1)
