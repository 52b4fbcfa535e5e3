"""Spherical-harmonics encoding: the Warp kernel against its torch twin, and the twin against the
defining property of a real SH basis (orthonormal over the sphere)."""
import math

import pytest
import torch

from gridnerf import ops
from gridnerf.ops import sh_encode
from gridnerf.twins import sh_dim, sh_encode_torch


def directions(n, dtype, gen):
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


@pytest.mark.parametrize("n", [1, 5, 1037])
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sh_kernel_matches_twin(device, n, degree, dtype):
    gen = torch.Generator().manual_seed(n + degree)
    d = directions(n, dtype, gen).to(device)
    with ops.poisoned_outputs():
        out = sh_encode(d, degree)
    ref = sh_encode_torch(d, degree)
    assert out.shape == (n, sh_dim(degree)) and torch.isfinite(out).all()
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)


def test_sh_twin_is_orthonormal():
    """Mean of Y_i Y_j over near-uniform points of the sphere, times 4 pi, is the identity."""
    n = 20000
    k = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (3 - math.sqrt(5)) * k
    r = torch.sqrt(1 - z * z)
    d = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    y = sh_encode_torch(d, 3)
    gram = 4 * math.pi * (y.t() @ y) / n
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=2e-3, rtol=0)


def test_sh_with_grad_uses_the_differentiable_twin():
    d = directions(9, torch.float64, torch.Generator().manual_seed(0)).requires_grad_(True)
    y = sh_encode(d, 3)
    (g,) = torch.autograd.grad(y.sum(), d)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    with pytest.raises(ValueError):
        sh_encode(d.detach(), 4)
