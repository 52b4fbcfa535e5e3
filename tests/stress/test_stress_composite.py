"""Compositing under stress: densities 0..1e8 and inf/NaN, steps 1e-7..box size, rays of 1 and 10^5 samples,
transmittance underflow, opacity exactly 1, empty rays and all-background batches; forward and backward.

The rule under test (kernels/composite.py): tau = sigma * (t_end - t_start); NaN or negative tau counts as 0,
tau above TAU_MAX = 1e3 is clamped to TAU_MAX, and the gradient flows only where 0 <= tau <= TAU_MAX.
Depth is the weighted sum of sample midpoints (not normalised): depth / opacity lies in [near, far].
"""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gridnerf import ops
from gridnerf.kernels.composite import TAU_MAX
from gridnerf.twins import composite_torch

DTYPES = [torch.float32, torch.float64]
SIGMAS = [0.0, 1e-3, 1.0, 1e3, 1e5, 1e8]
DELTAS = [1e-7, 1e-4, 1e-2, 1.0, 2.0]  # 2.0 = the side of the [-1, 1]^3 box


def tol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-11


def pack(rays, dtype, device, gen):
    """rays: list of (t_start list, t_end list, sigma list) -> packed tensors (+ random colours)."""
    t0 = torch.tensor([v for r in rays for v in r[0]], dtype=torch.float64)
    t1 = torch.tensor([v for r in rays for v in r[1]], dtype=torch.float64)
    sigma = torch.tensor([v for r in rays for v in r[2]], dtype=torch.float64)
    idx = torch.cat([torch.full((len(r[0]),), i, dtype=torch.long) for i, r in enumerate(rays)]) if rays \
        else torch.zeros(0, dtype=torch.long)
    rgb = torch.rand(t0.shape[0], 3, generator=gen, dtype=torch.float64)
    return [x.to(dtype).to(device) for x in (sigma, rgb, t0, t1)] + [idx.to(device)]


def run_both(sigma, rgb, t0, t1, idx, n_rays, bg=None, gen=None):
    """Kernel (poisoned outputs) and twin, forward and backward with the same random upstream gradients."""
    s1, c1 = sigma.clone().requires_grad_(), rgb.clone().requires_grad_()
    s2, c2 = sigma.clone().requires_grad_(), rgb.clone().requires_grad_()
    with ops.poisoned_outputs():
        fast = ops.composite(s1, c1, t0, t1, idx, n_rays, bg)
    ref = composite_torch(s2, c2, t0, t1, idx, n_rays, bg)
    gen = gen or torch.Generator().manual_seed(0)
    ups = [torch.rand(o.shape, generator=gen, dtype=torch.float64).to(o) for o in fast]
    if sigma.shape[0]:
        with ops.poisoned_outputs():  # the backward kernel's gradient buffers start as NaN too
            torch.autograd.backward(fast, ups)
        # Gradients are checked against the float64 per-ray oracle (the twin's own float64 sums drift after
        # very opaque rays, see test_twin_float64_keeps_accuracy_after_opaque_rays).
        s3 = sigma.detach().double().clone().requires_grad_()
        c3 = rgb.detach().double().clone().requires_grad_()
        ex = composite_exact(s3, c3, t0, t1, idx, n_rays, bg)
        torch.autograd.backward(ex, [u.double() for u in ups])
        grads = (s1.grad, c1.grad, s3.grad, c3.grad)
    else:
        grads = (torch.zeros_like(sigma),) * 2 + (torch.zeros_like(sigma),) * 2
    return [o.detach() for o in fast], [o.detach() for o in ref], grads


def composite_exact(sigma, rgb, t0, t1, idx, n_rays, bg=None):
    """Float64 oracle, ray by ray (no batch-wide cumulative sum), on the same t values and the same rule."""
    sigma, rgb, t0, t1 = (x.double() for x in (sigma, rgb, t0, t1))
    tau = sigma * (t1 - t0)
    tau = torch.where(tau > TAU_MAX, torch.full_like(tau, TAU_MAX), tau)
    tau = torch.where((tau >= 0) & (tau <= TAU_MAX), tau, torch.zeros_like(tau))
    c = torch.zeros(n_rays, 3, dtype=torch.float64, device=sigma.device)
    a = torch.zeros(n_rays, dtype=torch.float64, device=sigma.device)
    d = torch.zeros(n_rays, dtype=torch.float64, device=sigma.device)
    for r in range(n_rays):
        m = idx == r
        if not bool(m.any()):
            continue
        tr = tau[m]
        w = torch.exp(-(torch.cumsum(tr, 0) - tr)) * -torch.expm1(-tr)
        c[r] = (w[:, None] * rgb[m]).sum(0)
        a[r] = -torch.expm1(-tr.sum())
        d[r] = (w * 0.5 * (t0[m] + t1[m])).sum()
    if bg is not None:
        c = c + (1 - a)[:, None] * bg.double().expand(n_rays, 3)
    return c, a, d


def twin_slack(sigma, t0, t1):
    """The twin's float64 exclusive sums come from one batch-wide cumulative sum: their absolute error grows
    with the optical depth of all the rays before and with the number of samples (a random walk of roundings
    of size eps64 * batch total): slack 4 eps64 * total * sqrt(S)."""
    tau = torch.clamp(torch.nan_to_num(sigma.detach().double() * (t1.double() - t0.double()), nan=0.0), 0.0,
                      TAU_MAX)
    return 4 * 2.3e-16 * float(tau.sum()) * math.sqrt(max(1, tau.numel()))


def compare(fast, ref, exact, record, t, slack):
    """kernel vs float64 oracle within t (relative to 1 + |value|); kernel vs twin within t + slack."""
    for x, y, z in zip(fast, ref, exact):
        e = rel_err(x, z)
        record.error(e, "exact")
        assert e <= t
        e = rel_err(x, y)
        record.error(e)
        assert e <= t + slack


def grad_check(gs, gc, rgs, rgc, record, t):
    """Kernel gradients vs the float64 oracle's, relative to 1 + the largest oracle gradient."""
    record.tensors(gs, gc)
    assert torch.isfinite(gs).all() and torch.isfinite(gc).all()
    if not gs.numel():
        return
    e = max(float((gs.double() - rgs).abs().max() / (1 + rgs.abs().max())),
            float((gc.double() - rgc).abs().max() / (1 + rgc.abs().max())))
    record.error(e, "grad")
    assert e <= t


def rel_err(a, b):
    return ((a.double() - b.double()).abs() / (1.0 + b.double().abs())).max() if a.numel() else torch.tensor(0.0)


def ray_bounds(t0, t1, sigma, idx, n_rays):
    """near / far of each ray over its samples with positive optical depth (+inf / -inf if none)."""
    live = (t1 > t0) & (sigma > 0)
    inf = torch.full((n_rays,), math.inf, dtype=t0.dtype, device=t0.device)
    near = inf.scatter_reduce(0, idx[live], t0[live], "amin")
    far = (-inf).scatter_reduce(0, idx[live], t1[live], "amax")
    return near, far


def check_outputs(rgb, opacity, depth, near, far, record, rtol):
    record.tensors(rgb, opacity, depth)
    assert torch.isfinite(rgb).all() and torch.isfinite(opacity).all() and torch.isfinite(depth).all()
    assert (opacity >= 0).all() and (opacity <= 1).all()
    hit = opacity > 0
    if hit.any():
        mean = depth[hit] / opacity[hit]
        slack = rtol * (1 + far[hit].abs())
        assert (mean >= near[hit] - slack).all() and (mean <= far[hit] + slack).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n_samples", [1, 1000])
def test_density_and_step_sweep(device, dtype, n_samples, record):
    """Every (sigma, delta) of SIGMAS x DELTAS on one ray each, starting at t = 1: closed form (float64 from the
    same t values), twin, bounds; gradients finite and equal to the twin's autograd."""
    gen = torch.Generator().manual_seed(n_samples)
    rays = []
    for s in SIGMAS:
        for dl in DELTAS:
            k = torch.arange(n_samples, dtype=torch.float64)
            rays.append(((1.0 + k * dl).tolist(), (1.0 + (k + 1) * dl).tolist(), [s] * n_samples))
    sigma, rgb, t0, t1, idx = pack(rays, dtype, device, gen)
    n = len(rays)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, n, gen=gen)
    near, far = ray_bounds(t0, t1, sigma, idx, n)
    check_outputs(c, a, d, near, far, record, tol(dtype))
    # Closed form in float64 on the very t values the kernel saw.
    tau = torch.clamp(sigma.double() * (t1.double() - t0.double()), 0.0, TAU_MAX)
    total = torch.zeros(n, dtype=torch.float64, device=device).index_add(0, idx, tau)
    exact_opacity = -torch.expm1(-total)
    err = (a.double() - exact_opacity).abs().max()
    record.error(err, "exact")
    assert err <= 10 * tol(dtype)
    compare((c, a, d), (rc, ra, rd), composite_exact(sigma, rgb, t0, t1, idx, n), record, 10 * tol(dtype),
            twin_slack(sigma, t0, t1))
    grad_check(gs, gc, rgs, rgc, record, 10 * tol(dtype))
    record.example(n)


@pytest.mark.parametrize("dtype", DTYPES)
def test_inf_nan_negative_densities_follow_the_rule(device, dtype, record):
    """+inf -> tau = TAU_MAX, -inf / NaN / negative -> 0 (also inf * zero length = NaN -> 0); zero gradient
    there. Outputs equal those of the explicitly sanitised densities, kernel and twin alike."""
    inf, nan = math.inf, math.nan
    specials = [inf, -inf, nan, -1.0, -1e30]
    rays = []
    for sp in specials:
        for pos in (0, 2, 4):  # the bad sample first, in the middle, last
            sig = [0.5, 2.0, 0.1, 3.0, 1.0]
            sig[pos] = sp
            rays.append(([0.1 * i for i in range(5)], [0.1 * (i + 1) for i in range(5)], sig))
    rays.append(([0.3, 0.3], [0.3, 0.5], [inf, 1.0]))  # inf on a zero-length sample
    gen = torch.Generator().manual_seed(3)
    sigma, rgb, t0, t1, idx = pack(rays, dtype, device, gen)
    n = len(rays)
    delta = t1 - t0
    clean = torch.where(torch.isnan(sigma) | (sigma < 0), torch.zeros_like(sigma), sigma)
    clean = torch.where(torch.isinf(clean) & (delta > 0), TAU_MAX / torch.where(delta > 0, delta, 1.0), clean)
    clean = torch.where(torch.isinf(clean), torch.zeros_like(clean), clean)
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=dtype, device=device)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, n, bg, gen)
    (c2, a2, d2), _, _ = run_both(clean, rgb, t0, t1, idx, n, bg, gen)
    near, far = ray_bounds(t0, t1, clean, idx, n)
    check_outputs(c, a, d, near, far, record, tol(dtype))
    for x, y in ((c, c2), (a, a2), (d, d2)):
        assert rel_err(x, y) <= 10 * tol(dtype)
    compare((c, a, d), (rc, ra, rd), composite_exact(clean, rgb, t0, t1, idx, n, bg), record, 10 * tol(dtype),
            twin_slack(clean, t0, t1))
    bad = ~torch.isfinite(sigma) | (sigma < 0)
    grad_check(gs, gc, rgs, rgc, record, 10 * tol(dtype))
    assert (gs[bad] == 0).all() and (rgs[bad] == 0).all()
    record.example(n)


@pytest.mark.parametrize("dtype", DTYPES)
def test_long_rays_and_transmittance_underflow(device, dtype, record):
    """Rays of 10^5 samples: opaque ones (tau 1 per sample, total 1e5; and sigma 1e8, each sample clamped) whose
    transmittance underflows to 0, and faint ones (tau 1e-4 and 1e-6 per sample) whose opacity must keep the
    accuracy of the dtype (compensated sum)."""
    n_s = 100_000
    gen = torch.Generator().manual_seed(4)
    k = torch.arange(n_s, dtype=torch.float64)
    delta = 2.0 / n_s
    t0l, t1l = (1.0 + k * delta).tolist(), (1.0 + (k + 1) * delta).tolist()
    rays = [(t0l, t1l, [1.0 / delta] * n_s), (t0l, t1l, [1e8] * n_s),
            (t0l, t1l, [1e-4 / delta] * n_s), (t0l, t1l, [1e-6 / delta] * n_s)]
    sigma, rgb, t0, t1, idx = pack(rays, dtype, device, gen)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, 4, gen=gen)
    near, far = ray_bounds(t0, t1, sigma, idx, 4)
    check_outputs(c, a, d, near, far, record, 1e-4 if dtype == torch.float32 else 1e-10)
    assert a[0] == 1.0 and a[1] == 1.0
    tau = torch.clamp(sigma.double() * (t1.double() - t0.double()), 0.0, TAU_MAX)
    exact = -torch.expm1(-torch.zeros(4, dtype=torch.float64, device=device).index_add(0, idx, tau))
    err = ((a.double() - exact).abs() / exact).max()
    record.error(err, "exact")
    assert err <= (1e-5 if dtype == torch.float32 else 1e-12)
    # Colour and depth are plain (uncompensated) float32 sums over 10^5 weights: ~2.5e-4 relative error seen.
    compare((c, a, d), (rc, ra, rd), composite_exact(sigma, rgb, t0, t1, idx, 4), record,
            1e-3 if dtype == torch.float32 else 1e-10, twin_slack(sigma, t0, t1))
    grad_check(gs, gc, rgs, rgc, record, 1e-3 if dtype == torch.float32 else 1e-10)
    record.example(4)


@pytest.mark.parametrize("dtype", DTYPES)
def test_opacity_exactly_one(device, dtype, record):
    """One sample with tau = 50, 1e3 (the clamp) and 1e8: opacity is exactly 1, the background contributes
    exactly 0, colour and depth are the sample's; later samples get weight exactly 0 and finite gradients."""
    rays = [([0.5], [1.0], [100.0]), ([0.5], [1.0], [2e3]), ([0.5], [1.0], [2e8]),
            ([0.5, 1.0, 1.5], [1.0, 1.5, 2.0], [2e8, 3.0, 1e8])]
    gen = torch.Generator().manual_seed(5)
    sigma, rgb, t0, t1, idx = pack(rays, dtype, device, gen)
    bg = torch.tensor([7.0, 8.0, 9.0], dtype=dtype, device=device)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, 4, bg, gen)
    assert (a == 1.0).all() and (ra == 1.0).all()
    first = torch.tensor([0, 1, 2, 3], device=device)
    err = max(float((c - rgb[first]).abs().max()), float((d - 0.75).abs().max()))
    record.error(err, "exact")
    assert err <= tol(dtype)
    record.tensors(c, a, d, gs, gc)
    assert torch.isfinite(gs).all() and torch.isfinite(gc).all()
    assert (gc[4:] == 0).all()  # behind an opaque sample: zero weight, zero colour gradient
    record.example(4)


@pytest.mark.parametrize("dtype", DTYPES)
def test_empty_rays_and_all_background_batches(device, dtype, record):
    """Rays with no samples (first, middle, last of a batch), rays whose samples all have zero or reversed
    length (t_end <= t_start: tau <= 0 counts as 0, so 'near > far' contributes nothing), a batch with no
    sample at all and a batch of no ray: rgb == background exactly, opacity 0, depth 0, zero gradients."""
    gen = torch.Generator().manual_seed(6)
    bg = torch.tensor([0.25, 0.5, 0.75], dtype=dtype, device=device)
    # Rays 0, 2 and 5 have no samples; 3 has zero-length samples; 4 has reversed ones.
    t0 = torch.tensor([0.1, 0.2, 0.5, 0.5, 0.9, 0.8], dtype=dtype, device=device)
    t1 = torch.tensor([0.2, 0.3, 0.5, 0.5, 0.3, 0.2], dtype=dtype, device=device)
    idx = torch.tensor([1, 1, 3, 3, 4, 4], device=device)
    sigma = torch.tensor([1.0, 2.0, 1e8, math.inf, 1e8, 5.0], dtype=dtype, device=device)
    rgb = torch.rand(6, 3, generator=gen, dtype=torch.float64).to(dtype).to(device)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, 6, bg, gen)
    empty = torch.tensor([0, 2, 3, 4, 5], device=device)
    record.tensors(c, a, d, gs, gc)
    assert torch.equal(c[empty], bg.expand(5, 3)) and (a[empty] == 0).all() and (d[empty] == 0).all()
    assert torch.equal(rc[empty], bg.expand(5, 3)) and (ra[empty] == 0).all()
    assert (gs[2:] == 0).all() and (gc[2:] == 0).all() and torch.isfinite(gs).all()
    # No sample at all, per-ray backgrounds; and no ray at all.
    for n_rays in (5, 0):
        e = torch.zeros(0, dtype=dtype, device=device)
        bgr = torch.rand(n_rays, 3, generator=gen, dtype=torch.float64).to(dtype).to(device)
        s = e.clone().requires_grad_()
        col = torch.zeros(0, 3, dtype=dtype, device=device).requires_grad_()
        with ops.poisoned_outputs():
            c, a, d = ops.composite(s, col, e, e, torch.zeros(0, dtype=torch.long, device=device), n_rays, bgr)
        record.tensors(c, a, d)
        assert torch.equal(c, bgr) and (a == 0).all() and (d == 0).all() and c.shape == (n_rays, 3)
        (c.sum() + a.sum() + d.sum()).backward()
        assert s.grad is None or s.grad.shape == (0,)
    record.example(8)


def test_twin_float64_keeps_accuracy_after_opaque_rays(record):
    """The float64 twin (the reference every fast path is checked against) should match a per-ray float64
    oracle to 1e-10 however opaque the rays before are in the batch."""
    n_s = 100_000
    k = torch.arange(n_s, dtype=torch.float64)
    delta = 2.0 / n_s
    t0, t1 = 1.0 + k * delta, 1.0 + (k + 1) * delta
    t0, t1 = torch.cat([t0, t0]), torch.cat([t1, t1])
    sigma = torch.cat([torch.full((n_s,), 1e8, dtype=torch.float64), torch.full((n_s,), 1e-4 / delta,
                                                                                dtype=torch.float64)])
    rgb = torch.rand(2 * n_s, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    idx = torch.repeat_interleave(torch.arange(2), n_s)
    ref = composite_torch(sigma, rgb, t0, t1, idx, 2)
    exact = composite_exact(sigma, rgb, t0, t1, idx, 2)
    err = max(float(rel_err(x, y)) for x, y in zip(ref, exact))
    record.error(err, "exact")
    assert err <= 1e-10


# -- property-based fuzzing -----------------------------------------------------------------------------

SIGMA_ST = st.one_of(st.just(0.0), st.floats(1e-6, 1e8).map(float), st.sampled_from([math.inf, math.nan, -1.0]))


@st.composite
def packed_rays(draw):
    n_rays = draw(st.integers(1, 6))
    rays = []
    for _ in range(n_rays):
        n = draw(st.integers(0, 40))
        start = draw(st.floats(0.0, 5.0))
        deltas = draw(st.lists(st.floats(1e-7, 2.0), min_size=n, max_size=n))
        # Log-uniform densities are more telling than uniform ones: draw the exponent.
        sig = [draw(st.one_of(st.floats(-6.0, 8.0).map(lambda e: 10.0 ** e), SIGMA_ST)) for _ in range(n)]
        t, t0, t1 = start, [], []
        for dl in deltas:
            t0.append(t)
            t += dl
            t1.append(t)
        rays.append((t0, t1, sig))
    return rays


@pytest.mark.parametrize("dtype", DTYPES)
@settings(settings.get_profile("gridnerf-stress"))
@given(rays=packed_rays(), seed=st.integers(0, 2 ** 16))
def test_fuzz_composite(device, dtype, record, rays, seed):
    """Random packed rays: outputs finite, opacity in [0, 1], depth / opacity in [near, far], kernel == twin
    (forward and gradients), gradients finite; inf / NaN / negative densities follow the rule."""
    gen = torch.Generator().manual_seed(seed)
    sigma, rgb, t0, t1, idx = pack(rays, dtype, device, gen)
    n = len(rays)
    bg = torch.rand(n, 3, generator=gen, dtype=torch.float64).to(dtype).to(device)
    (c, a, d), (rc, ra, rd), (gs, gc, rgs, rgc) = run_both(sigma, rgb, t0, t1, idx, n, bg, gen)
    clean = torch.where(torch.isnan(sigma) | (sigma < 0), torch.zeros_like(sigma), sigma)
    near, far = ray_bounds(t0, t1, clean, idx, n)
    check_outputs(c, a, d, near, far, record, 1e-4 if dtype == torch.float32 else 1e-10)
    t = 1e-4 if dtype == torch.float32 else 1e-10
    compare((c, a, d), (rc, ra, rd), composite_exact(sigma, rgb, t0, t1, idx, n, bg), record, t,
            twin_slack(sigma, t0, t1))
    grad_check(gs, gc, rgs, rgc, record, t)
    record.example()


# -- gradients against float64 finite differences -----------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_gradcheck_against_finite_differences(device, seed, record):
    """torch.autograd.gradcheck (float64 central differences) of the kernel's rgb, opacity and depth in sigma
    and rgb, on small random rays: densities log-uniform in [1e-2, 1e2], steps in [1e-3, 1], some empty rays,
    clear of the clamp's kinks (tau = 0 and tau = TAU_MAX)."""
    gen = torch.Generator().manual_seed(100 + seed)
    n_rays = 4
    counts = torch.randint(0, 6, (n_rays,), generator=gen)
    idx = torch.repeat_interleave(torch.arange(n_rays), counts).to(device)
    s = int(counts.sum())
    delta = 10 ** (torch.rand(s, generator=gen, dtype=torch.float64) * 3 - 3)
    t0 = (torch.rand(s, generator=gen, dtype=torch.float64) * 2).to(device)
    t0 = t0 + torch.cumsum(delta.to(device), 0)  # increasing along the packed array: sorted per ray too
    t1 = t0 + delta.to(device)
    sigma = (10 ** (torch.rand(s, generator=gen, dtype=torch.float64) * 4 - 2)).to(device).requires_grad_()
    rgb = torch.rand(s, 3, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    bg = torch.rand(3, generator=gen, dtype=torch.float64).to(device)

    def f(sg, cl):
        return ops.composite(sg, cl, t0, t1, idx, n_rays, bg)

    assert torch.autograd.gradcheck(f, (sigma, rgb), eps=1e-7, atol=1e-7, rtol=1e-5)
    # Figure for the report: the largest |analytic - numerical| over the Jacobian.
    num = torch.autograd.functional.jacobian(lambda sg: f(sg, rgb)[1], sigma.detach())
    fd = torch.stack([(f(sigma.detach() + 1e-7 * e, rgb)[1] - f(sigma.detach() - 1e-7 * e, rgb)[1]) / 2e-7
                      for e in torch.eye(s, dtype=torch.float64, device=device)], -1) if s else num
    record.error(((num - fd).abs().max() / (1 + fd.abs().max())) if s else 0.0, "grad")
    record.example()
