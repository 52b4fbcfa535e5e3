"""Contracted space (scene.space = contract): contract() and its inverse, the t grid, and the skipping march
in contracted space against its brute-force twin."""
import math

import pytest
import torch
import torch.nn.functional as F

from gridnerf import ops, twins
from gridnerf.contraction import CONTRACTED_BOX, Contraction, contract, lipschitz_inf, uncontract
from gridnerf.ops import build_bitfield, level_table, march_contract, march_contract_counts
from gridnerf.sampling import contract_samples, contract_t_grid

BOX = torch.tensor(CONTRACTED_BOX)


def blob_occupancy(res, levels, device, gen, fraction=0.2):
    """A realistic occupancy grid over the contracted box: smooth blobs plus isolated single cells."""
    coarse = torch.rand(1, 1, 4, 4, 4, generator=gen)
    dens = F.interpolate(coarse, size=res, mode="trilinear", align_corners=True)[0, 0] ** 4
    flat = dens.reshape(-1)
    thr = torch.quantile(flat, 1.0 - fraction).reshape(1)
    flat[torch.randint(0, flat.shape[0], (max(1, flat.shape[0] // 200),), generator=gen)] = thr + 1.0
    bits = build_bitfield(dens.to(device), thr.to(device), levels)
    return bits, torch.tensor(level_table(res, levels)[0], dtype=torch.int32, device=device)


def contract_rays(n, gen, dtype=torch.float32):
    """Normalised rays as captures give them: origins mostly inside the unit ball (cameras), some farther
    out (up to |o| = 6), random unit directions, a few axis-aligned; plus degenerate rays (a zero
    direction, a NaN origin, an infinite direction)."""
    o = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    o = o / o.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** 0.5
    far = torch.rand(n, generator=gen) < 0.2
    o[far] *= 1.0 + 5.0 * torch.rand(int(far.sum()), 1, generator=gen, dtype=torch.float64)
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = torch.rand(n, generator=gen) < 0.1
    d[axis] = F.one_hot(torch.randint(0, 3, (int(axis.sum()),), generator=gen), 3).double()
    d = d / d.norm(dim=-1, keepdim=True)
    if n >= 8:
        d[0] = 0.0
        o[1, 0] = float("nan")
        d[2, 1] = float("inf")
    return o.to(dtype), d.to(dtype)


def sample_keys(ray_idx, t0, grid):
    j = torch.searchsorted(grid.double().cpu(), t0.double().cpu())
    return set(zip(ray_idx.cpu().tolist(), j.tolist()))


# ------------------------------------------------------------------------------------------- contract()

def test_contract_and_its_inverse():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4000, 3, generator=gen, dtype=torch.float64) * torch.logspace(-2, 4, 4000, dtype=torch.float64)[:, None]
    c = contract(x)
    m = x.abs().amax(-1)
    assert (c.abs().amax(-1) < 2.0).all()
    torch.testing.assert_close(c.abs().amax(-1), torch.where(m <= 1, m, 2 - 1 / m), rtol=1e-12, atol=0)
    inside = m <= 1
    assert inside.any() and (~inside).any() and torch.equal(c[inside], x[inside])  # identity inside, exactly
    torch.testing.assert_close(c / c.abs().amax(-1, keepdim=True), x / m[:, None], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(uncontract(c), x, rtol=1e-10, atol=1e-12)  # the inverse, in float64
    u = torch.rand(3000, 3, generator=gen, dtype=torch.float64) * 3.998 - 1.999
    torch.testing.assert_close(contract(uncontract(u)), u, rtol=1e-10, atol=1e-12)
    # continuous across the unit cube's surface, and monotone along rays from the origin
    e = F.normalize(torch.randn(500, 3, generator=gen, dtype=torch.float64), dim=-1)
    e = e / e.abs().amax(-1, keepdim=True)  # on the unit cube's surface
    torch.testing.assert_close(contract(e * (1 + 1e-9)), e, rtol=0, atol=1e-8)
    r = torch.logspace(-1, 3, 50, dtype=torch.float64)
    norms = contract(e[:1] * r[:, None]).abs().amax(-1)
    assert (norms[1:] > norms[:-1]).all()


def test_contraction_lipschitz_bound_holds():
    """The march's skipping relies on |c(x) - c(y)|inf <= L * |x - y|inf with L = lipschitz_inf of the
    smallest norm along the segment (1 inside the unit cube, <= 4/3 and <= 4/m outside)."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(20000, 3, generator=gen, dtype=torch.float64) * torch.logspace(-1, 2, 20000, dtype=torch.float64)[:, None]
    y = x + 1e-3 * torch.randn(20000, 3, generator=gen, dtype=torch.float64) * x.abs().amax(-1, keepdim=True)
    lo = torch.minimum(x.abs().amax(-1), y.abs().amax(-1)) - (x - y).abs().amax(-1)  # a lower bound of the norm
    bound = torch.where(lo >= 1.5, 4.0 / lo, torch.full_like(lo, 4.0 / 3.0))
    moved = (contract(x) - contract(y)).abs().amax(-1)
    assert (moved <= bound * (x - y).abs().amax(-1) * (1 + 1e-9)).all()
    m = torch.linspace(0.5, 100, 2000, dtype=torch.float64)
    L = lipschitz_inf(m)
    assert float(L.max()) <= 4 / 3 + 1e-12 and (L <= torch.where(m > 1, 4 / m, 1.0) + 1e-12).all()
    worst = (contract(x) - contract(y)).abs().amax(-1) / (x - y).abs().amax(-1)
    assert float(worst.max()) > 1.0  # the bound is needed: the contraction is not 1-Lipschitz in L-inf


# ------------------------------------------------------------------------------------------- the t grid

@pytest.mark.parametrize("step,t_lin,near,far", [(0.01, 2.0, 0.05, 1000.0), (0.037, 3.5, 0.0, 50.0),
                                                  (0.05, 2.0, 0.3, 1.5)])
def test_t_grid_is_monotone_and_continuous_at_t_lin(step, t_lin, near, far):
    g = contract_t_grid(step, t_lin, near, far, torch.float64)
    mid = 0.5 * (g[:-1] + g[1:])
    assert (g[1:] > g[:-1]).all()
    # the closed form, sample for sample, and exactly the samples with the midpoint in [near, far)
    u0 = round(float(g[0]) / step)
    u = torch.arange(u0 - 1, u0 + g.shape[0] + 1, dtype=torch.float64)
    t = u * step
    closed = torch.where(t <= t_lin, t, t_lin * torch.exp(t / t_lin - 1))
    torch.testing.assert_close(g, closed[1:-1], rtol=1e-14, atol=0)
    assert float(mid[0]) >= near and float(mid[-1]) < far
    assert float(0.5 * (closed[0] + closed[1])) < near and float(0.5 * (closed[-2] + closed[-1])) >= far
    eps = 1e-9
    below, above = t_lin - eps * step, t_lin * math.exp(eps * step / t_lin)
    assert abs(above - below) < 1e-8
    steps = g[1:] - g[:-1]
    if far > t_lin:
        assert torch.allclose(steps[mid < t_lin - step], torch.full_like(steps[mid < t_lin - step], step))
        ratio = steps[1:] / steps[:-1]
        late = mid[1:] > t_lin + step
        torch.testing.assert_close(ratio[late], torch.full_like(ratio[late], math.exp(step / t_lin)), rtol=1e-9,
                                   atol=0)
        at = (mid[1:] - t_lin).abs() < 3 * step
        assert at.any() and float((steps[1:] - steps[:-1])[at].abs().max()) < 2 * step * step / t_lin  # no jump
    f32 = contract_t_grid(step, t_lin, near, far, torch.float32)
    assert f32.dtype == torch.float32 and torch.equal(f32, g.float()) and (f32[1:] > f32[:-1]).all()


def test_t_grid_rejects_bad_parameters():
    for args in [(0.0, 2.0, 0.0, 10.0), (0.01, 0.0, 0.0, 10.0), (0.01, 2.0, 5.0, 1.0), (0.01, 2.0, 0.0, math.inf)]:
        with pytest.raises(ValueError):
            contract_t_grid(*args)


def test_contract_samples_cover_the_grid_and_skip_degenerate_rays():
    sp = Contraction(t_lin=2.0, near=0.05, far=100.0)
    o, d = contract_rays(16, torch.Generator().manual_seed(2))
    idx, t0, t1 = sp.samples(o, d, 0.02)
    k = sp.samples_per_ray(0.02)
    assert idx.shape == (16 * k,) and torch.equal(idx, torch.arange(16).repeat_interleave(k))
    live = (t1 > t0).reshape(16, k)
    assert not live[:3].any() and live[3:].all()  # zero direction, NaN origin, infinite direction: none
    assert torch.equal(t0.reshape(16, k)[5], sp.t_grid(0.02)[:-1])


# ------------------------------------------------------------------------------------------- the march

@pytest.mark.parametrize("n_rays", [1, 9, 600])
@pytest.mark.parametrize("res,levels", [((1, 1, 1), 1), ((7, 5, 9), 3), ((16, 16, 16), 5), ((32, 24, 20), 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_contract_matches_twin(device, n_rays, res, levels, dtype):
    """Kernel vs brute-force twin: the same samples bit for bit (on CUDA up to a rare tie on a cell face)."""
    gen = torch.Generator().manual_seed(n_rays * 7 + sum(res) + levels)
    bits, table = blob_occupancy(res, levels, device, gen)
    o, d = contract_rays(n_rays, gen, dtype)
    o, d, box = o.to(device), d.to(device), BOX.to(dtype).to(device)
    grid = Contraction(t_lin=2.0, near=0.05, far=400.0).t_grid(0.013, dtype, device)
    with ops.poisoned_outputs():
        got = march_contract(o, d, grid, box, bits, table)
        counts = march_contract_counts(o, d, grid, box, bits, table)
    ref = twins.march_contract_torch(o, d, grid, box, bits, table)
    assert got[0].dtype == torch.int32 and got[1].dtype == dtype
    assert int(counts.sum()) == int(got[3]) and (got[0][1:] >= got[0][:-1]).all()
    assert torch.equal(torch.bincount(got[0].long(), minlength=n_rays)[:n_rays].int(), counts)
    if torch.equal(got[0], ref[0]):
        assert torch.equal(got[1], ref[1]) and torch.equal(got[2], ref[2]) and int(got[3]) == int(ref[3])
    else:  # only CUDA's fused multiply-add may move a midpoint across a cell face
        assert device.type == "cuda"
        a, b = sample_keys(got[0], got[1], grid), sample_keys(ref[0], ref[1], grid)
        assert len(a ^ b) <= max(2, len(b) // 1000)
    if n_rays >= 9:
        assert counts[:3].tolist() == [0, 0, 0]  # degenerate rays
        assert int(got[3]) > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_contract_full_and_empty_grids(device, dtype):
    """A full grid gives every sample of every ray (the dense reference's), an empty one none."""
    res, levels = (8, 8, 8), 4
    table = torch.tensor(level_table(res, levels)[0], dtype=torch.int32, device=device)
    dens = torch.rand(res, generator=torch.Generator().manual_seed(3)).to(device)
    o, d = contract_rays(50, torch.Generator().manual_seed(4), dtype)
    o, d, box = o.to(device), d.to(device), BOX.to(dtype).to(device)
    sp = Contraction(t_lin=2.0, near=0.0, far=50.0)
    grid = sp.t_grid(0.05, dtype, device)
    full = march_contract(o, d, grid, box, build_bitfield(dens, torch.full((1,), -1.0, device=device), levels),
                          table)
    idx, t0, t1 = sp.samples(o, d, 0.05)
    live = t1 > t0
    assert torch.equal(full[0].long(), idx[live]) and torch.equal(full[1], t0[live]) and torch.equal(full[2], t1[live])
    empty = march_contract(o, d, grid, box, build_bitfield(dens, torch.full((1,), 2.0, device=device), levels),
                           table)
    assert empty[0].shape == (0,)


@pytest.mark.parametrize("limit", [1, 3, 17])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_contract_rounds_and_capacity_match_twin(device, limit, dtype):
    """k_from / limit / resume (rendering in rounds) and the fixed training buffer, as the twin gives them;
    chaining the rounds gives the whole march."""
    gen = torch.Generator().manual_seed(limit)
    bits, table = blob_occupancy((12, 12, 12), 3, device, gen, fraction=0.3)
    o, d = contract_rays(200, gen, dtype)
    o, d, box = o.to(device), d.to(device), BOX.to(dtype).to(device)
    grid = Contraction(t_lin=2.0).t_grid(0.03, dtype, device)
    whole = march_contract(o, d, grid, box, bits, table)
    k_from = torch.randint(-1, 40, (200,), generator=gen).int().to(device)
    with ops.poisoned_outputs():
        got = march_contract(o, d, grid, box, bits, table, k_from=k_from, limit=limit, with_resume=True)
    ref = twins.march_contract_torch(o, d, grid, box, bits, table, k_from=k_from, limit=limit, with_resume=True)
    for a, b in zip(got, ref):
        assert torch.equal(a.cpu(), b.cpu())
    parts, start = [], None
    for _ in range(1000):
        idx, t0, t1, _, resume = march_contract(o, d, grid, box, bits, table, k_from=start, limit=limit,
                                                with_resume=True)
        parts.append((idx, t0))
        if not (resume >= 0).any():
            break
        start = torch.where(resume >= 0, resume, torch.full_like(resume, grid.shape[0]))
    idx = torch.cat([p[0] for p in parts])
    order = torch.sort(idx, stable=True).indices
    assert torch.equal(idx[order], whole[0]) and torch.equal(torch.cat([p[1] for p in parts])[order], whole[1])
    cap = int(whole[3]) // 2
    with ops.poisoned_outputs():
        buf = march_contract(o, d, grid, box, bits, table, capacity=cap)
    assert buf[0].shape == (cap,) and int(buf[3]) == int(whole[3])
    assert torch.equal(buf[0], whole[0][:cap]) and torch.equal(buf[1], whole[1][:cap])
    short = march_contract(o, d, grid, box, bits, table, capacity=int(whole[3]) + 5)
    assert (short[0][-5:] == 200).all() and (short[1][-5:] == 0).all() and (short[2][-5:] == 0).all()
