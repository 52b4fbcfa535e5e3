"""Trilinear interpolation and the field under stress: coordinates on vertices, edges, faces and corners of the
grid, far outside it (1e30, +-inf), degenerate resolutions (1 and 2 per axis), feature values up to 1e8,
NaN coordinates; densities decoded up to 1e8; forward and backward, against the twin and float64 finite
differences.

Rule (kernels/trilinear.py): coordinates are clamped into [0, res - 1] per axis, so any finite or infinite
coordinate reads the grid's boundary; the output is a convex combination of the 8 corner values.
"""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gridnerf import ops
from gridnerf.field import VoxelField
from gridnerf.twins import trilinear_torch

RESOLUTIONS = [(1, 1, 1), (2, 2, 2), (1, 5, 3), (17, 12, 9)]
COEF = (0.3, -1.7, 0.9, 2.1, 0.05)


def affine_grid(res, dtype, device, scale=1.0):
    """Grid [X, Y, Z, 2] of f = a + b x + c y + d z + e xyz at the vertices (and -f as the second feature)."""
    x, y, z = torch.meshgrid(*(torch.arange(r, dtype=torch.float64) for r in res), indexing="ij")
    a, b, c, d, e = COEF
    f = scale * (a + b * x + c * y + d * z + e * x * y * z)
    return torch.stack([f, -f], -1).to(dtype).to(device)


def affine_at(coords, res, scale=1.0):
    """The affine field at coordinates clamped into the grid (the documented rule), float64."""
    top = torch.tensor([r - 1 for r in res], dtype=torch.float64)
    c = torch.minimum(torch.clamp(coords.double().cpu(), min=0.0), top)
    a, b, cc, d, e = COEF
    f = scale * (a + b * c[:, 0] + cc * c[:, 1] + d * c[:, 2] + e * c[:, 0] * c[:, 1] * c[:, 2])
    return torch.stack([f, -f], -1)


def special_coords(res):
    """Every vertex of the bounding box (corners), edge and face midpoints, the centre, just inside and just
    outside each face, far outside (1e30) and infinite."""
    pts = []
    tops = [float(r - 1) for r in res]
    for i in range(3 ** 3):
        sel = [(i // 3 ** a) % 3 for a in range(3)]  # 0 = low face, 1 = middle, 2 = high face
        pts.append([(0.0, 0.5 * t, t)[s] for s, t in zip(sel, tops)])
    for a in range(3):
        for v in (-1e-6, 1e-6, tops[a] - 1e-6, tops[a] + 1e-6, -1e30, 1e30, -math.inf, math.inf, -3.0, tops[a] + 7.5):
            p = [0.5 * t for t in tops]
            p[a] = v
            pts.append(p)
    pts.append([math.inf, -math.inf, 1e30])
    return torch.tensor(pts, dtype=torch.float64)


@pytest.mark.parametrize("res", RESOLUTIONS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [1.0, 1e8])
def test_trilinear_special_coordinates(device, res, dtype, scale, record):
    """Affine xyz field reproduced at corners / edges / faces / outside (clamped), kernel == twin; gradients:
    finite, the twin's, and a partition of unity (each point's 8 weights sum to 1)."""
    grid = affine_grid(res, dtype, device, scale)
    coords = special_coords(res).to(dtype).to(device)
    g1 = grid.clone().requires_grad_()
    with ops.poisoned_outputs():
        out = ops.trilinear(g1, coords)
    record.tensors(out)
    assert torch.isfinite(out).all()
    exact = affine_at(coords, res, scale)
    t = (1e-6 if dtype == torch.float32 else 1e-13) * scale * 100
    err = (out.double().cpu() - exact).abs().max()
    record.error(err / scale, "exact")
    assert err <= t
    g2 = grid.clone().requires_grad_()
    ref = trilinear_torch(g2, coords)
    record.error((out - ref).abs().max() / scale)
    assert (out - ref).abs().max() <= t
    up = torch.rand(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(out)
    out.backward(up)
    ref.backward(up)
    record.tensors(g1.grad)
    assert torch.isfinite(g1.grad).all()
    gerr = (g1.grad - g2.grad).abs().max()
    record.error(gerr, "grad")
    assert gerr <= (1e-5 if dtype == torch.float32 else 1e-12)
    torch.testing.assert_close(g1.grad.sum((0, 1, 2)), up.sum(0), rtol=1e-5, atol=1e-4)
    record.example(coords.shape[0])


def test_trilinear_nan_coordinates_twin_matches_kernel(device):
    grid = affine_grid((3, 4, 5), torch.float32, device)
    coords = torch.tensor([[math.nan, 1.0, 1.0], [math.nan] * 3], device=device)
    with ops.poisoned_outputs():
        out = ops.trilinear(grid, coords)
    assert torch.isfinite(out).all()  # the kernel's behaviour: NaN -> coordinate 0
    torch.testing.assert_close(trilinear_torch(grid, coords), out)


def test_trilinear_nan_coordinates_kernel_is_finite(device, record):
    """The kernel's (undocumented) behaviour on NaN coordinates: read as 0 per axis, finite, no crash."""
    grid = affine_grid((3, 4, 5), torch.float32, device)
    coords = torch.tensor([[math.nan, 1.0, 2.0], [math.nan] * 3], device=device)
    with ops.poisoned_outputs():
        out = ops.trilinear(grid, coords)
    record.tensors(out)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.cpu().double(), affine_at(torch.tensor([[0.0, 1.0, 2.0], [0.0] * 3]), (3, 4, 5)),
                               rtol=1e-6, atol=1e-6)
    record.example(2)


@pytest.mark.parametrize("seed", range(3))
def test_trilinear_gradcheck(device, seed, record):
    """float64 finite differences of the kernel in the grid; a third of the points on vertices/faces."""
    gen = torch.Generator().manual_seed(seed)
    res = (3, 2, 4)
    grid = torch.randn(*res, 2, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    c = torch.rand(12, 3, generator=gen, dtype=torch.float64) * torch.tensor([r + 1.0 for r in res]) - 1.0
    c[:4] = torch.round(c[:4])
    coords = c.to(device)
    assert torch.autograd.gradcheck(lambda g: ops.trilinear(g, coords), (grid,), eps=1e-6, atol=1e-8)
    an = torch.autograd.functional.jacobian(lambda g: ops.trilinear(g, coords), grid.detach())
    num = torch.autograd.functional.jacobian(lambda g: trilinear_torch(g, coords), grid.detach())
    record.error((an - num).abs().max(), "grad")
    record.example()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@settings(settings.get_profile("gridnerf-stress"))
@given(res=st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6)),
       coords=st.lists(st.tuples(*[st.one_of(st.floats(-10, 10), st.floats(allow_nan=False, width=32))] * 3),
                       min_size=1, max_size=30),
       seed=st.integers(0, 2 ** 16))
def test_fuzz_trilinear(device, dtype, res, coords, seed, record):
    """Any non-NaN coordinate (inf included): kernel == twin, finite, within [min, max] of the grid (a convex
    combination), gradient == twin's and sums to the upstream gradient."""
    gen = torch.Generator().manual_seed(seed)
    grid = (torch.randn(*res, 3, generator=gen, dtype=torch.float64) * 10).to(dtype).to(device)
    c = torch.tensor(coords, dtype=torch.float64).to(dtype).to(device)
    g1 = grid.clone().requires_grad_()
    with ops.poisoned_outputs():
        out = ops.trilinear(g1, c)
    g2 = grid.clone().requires_grad_()
    ref = trilinear_torch(g2, c)
    record.tensors(out)
    assert torch.isfinite(out).all()
    t = 1e-4 if dtype == torch.float32 else 1e-11
    lo, hi = grid.amin((0, 1, 2)), grid.amax((0, 1, 2))
    assert (out >= lo - t).all() and (out <= hi + t).all()
    record.error((out - ref).abs().max())
    assert (out - ref).abs().max() <= t
    up = torch.randn(out.shape, generator=gen, dtype=torch.float64).to(out)
    out.backward(up)
    ref.backward(up)
    record.error((g1.grad - g2.grad).abs().max(), "grad")
    assert torch.isfinite(g1.grad).all() and (g1.grad - g2.grad).abs().max() <= t
    record.example()


# -- the field ------------------------------------------------------------------------------------------

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def make_field(device, dtype=torch.float32, density_bias=0.0, seed=0, res=(5, 4, 6)):
    torch.manual_seed(seed)
    f = VoxelField(AABB, resolution=res, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=2, density_shift=0.0,
                   init_scale=1.0)
    with torch.no_grad():
        f.density_net[-1].bias[0] += density_bias
    return f.to(dtype).to(device)


def box_points(dtype, device):
    """Corners, edge and face midpoints of the box, the centre, points just outside, far outside and at 1e30."""
    pts = torch.tensor([[(-1.0, 0.0, 1.0)[(i // 3 ** a) % 3] for a in range(3)] for i in range(27)],
                       dtype=torch.float64)
    extra = torch.tensor([[1 + 1e-6, 0, 0], [-1 - 1e-6, 0.5, -0.5], [5.0, 5.0, 5.0], [1e30, -1e30, 0.0],
                          [0.3, -0.2, 0.9]], dtype=torch.float64)
    return torch.cat([pts, extra]).to(dtype).to(device)


@pytest.mark.parametrize("density_bias", [-1e3, 0.0, 1e3, 1e8])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_field_extremes(device, density_bias, dtype, record):
    """Densities from 0 (softplus underflow) to 1e8, at box corners / edges / faces / outside / 1e30, with unit,
    non-unit and zero view directions: sigma >= 0 finite, rgb in [0, 1]; gradients of every parameter finite."""
    field = make_field(device, dtype, density_bias)
    x = box_points(dtype, device)
    gen = torch.Generator().manual_seed(2)
    d = torch.randn(x.shape[0], 3, generator=gen, dtype=torch.float64).to(dtype).to(device)
    d[:10] = d[:10] / d[:10].norm(dim=-1, keepdim=True)
    d[-1] = 0.0
    sigma, rgb = field.query(x, d)
    record.tensors(sigma, rgb)
    assert torch.isfinite(sigma).all() and (sigma >= 0).all()
    assert torch.isfinite(rgb).all() and (rgb >= 0).all() and (rgb <= 1).all()
    if density_bias >= 1e3:
        assert (sigma > 0.5 * density_bias).all()
    (sigma.sum() + rgb.sum()).backward()
    for p in field.parameters():
        record.tensors(p.grad)
        assert p.grad is None or torch.isfinite(p.grad).all()
    record.example(x.shape[0])


class _Query(torch.nn.Module):
    """forward = field.query, so torch.func.functional_call can swap the grid for a gradcheck input."""

    def __init__(self, field):
        super().__init__()
        self.field = field

    def forward(self, x, d):
        return self.field.query(x, d)


def test_field_gradcheck(device, record):
    """float64 finite differences of the field's sigma and rgb in its grid, points on faces/edges/outside."""
    field = make_field(device, torch.float64, seed=3, res=(3, 3, 2))
    x = box_points(torch.float64, device)[::3]
    gen = torch.Generator().manual_seed(3)
    d = torch.randn(x.shape[0], 3, generator=gen, dtype=torch.float64).to(device)
    d = d / d.norm(dim=-1, keepdim=True)
    q = _Query(field)
    g = field.grid.detach().clone().requires_grad_()

    def f(gg):
        return torch.func.functional_call(q, {"field.grid": gg}, (x, d))

    assert torch.autograd.gradcheck(f, (g,), eps=1e-6, atol=1e-7)
    record.example()
