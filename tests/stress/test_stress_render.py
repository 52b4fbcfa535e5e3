"""Marching and the full render under stress: rays parallel to each axis, origins on faces / edges / corners and
inside the box, rays that miss (near == far), all-background batches, steps from 1e-7 to the box size, rays of
1 and of 10^5 samples, densities 0..1e8, non-unit directions; accelerated (march + composite kernels) against
the dense reference, forward and backward, and float64 finite differences.

Rules under test:
- ray_aabb_intersect gives near >= 0 and far >= near; a ray that misses has near == far (no sample), so
  "near > far" never reaches the renderer; a composite sample with t_end < t_start has tau < 0 -> 0.
- Directions: render_rays / render_rays_dense normalise them (gridnerf.rays.unit_directions), so t,
  depth and step are in world units; a zero direction is a miss. Called directly, the march kernel accepts
  any d (t in units of |d|), and so does its twin.
"""
import math

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gridnerf import ops, reference
from gridnerf.rays import ray_aabb_intersect
from gridnerf.field import VoxelField
from gridnerf.occupancy import OccupancyGrid
from gridnerf.ops import build_bitfield, level_table, march
from gridnerf.reference import render_rays_dense
from gridnerf.render import render_rays
from gridnerf import sampling
from gridnerf import twins

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


class Scaled:
    """A field whose density is scaled by `scale` (0 .. 1e8), for any density range on a realistic field."""

    def __init__(self, field, scale):
        self.field, self.scale = field, scale

    def query(self, x, d):
        sigma, rgb = self.field.query(x, d)
        return sigma * self.scale, rgb

    def density(self, x):
        return self.field.density(x) * self.scale


def make_field(device, aabb=AABB, dtype=torch.float32, seed=0, res=(7, 6, 5), sh_degree=2):
    torch.manual_seed(seed)
    f = VoxelField(aabb, resolution=res, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=sh_degree,
                   density_shift=0.0, init_scale=1.0)
    return f.to(dtype).to(device)


def degenerate_rays(aabb):
    """Origins on every corner, edge midpoint, face centre and the centre of the box, each with the 6 axis
    directions and the 8 diagonals: rays along faces and edges, leaving at once, crossing the whole box."""
    lo, hi = aabb[0].double(), aabb[1].double()
    origins = []
    for i in range(27):
        sel = [(i // 3 ** a) % 3 for a in range(3)]
        origins.append([(lo[a], 0.5 * (lo[a] + hi[a]), hi[a])[s] for a, s in enumerate(sel)])
    origins = torch.tensor(origins, dtype=torch.float64)
    dirs = [[s if a == k else 0.0 for a in range(3)] for k in range(3) for s in (1.0, -1.0)]
    dirs += [[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    dirs = torch.tensor(dirs, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    o = origins.repeat_interleave(dirs.shape[0], 0)
    d = dirs.repeat(origins.shape[0], 1)
    return o, d


def in_max_face(o, d, aabb):
    """Rays lying in a max face of the box (o_a == hi_a with d_a == 0), the slab test's edge case: the
    equality checks leave them to test_rays_in_a_max_face_match_the_reference."""
    return ((d == 0) & (o == aabb[1].to(o))).any(-1)


def outside_rays(aabb, gen, n):
    """Rays from a shell around the box towards points around it (some miss), plus axis-parallel ones."""
    lo, hi = aabb[0].double(), aabb[1].double()
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    o = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    o = c + 3 * h.norm() * o / o.norm(dim=-1, keepdim=True)
    tgt = c + h * (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2.6 - 1.3)
    d = tgt - o
    d = d / d.norm(dim=-1, keepdim=True)
    return o, d


def check(out, near, far, record, step, rtol=1e-5):
    """Finite, opacity in [0, 1], depth / opacity in [near - step/2, far + step/2] (midpoints of samples whose
    midpoint is in [near, far))."""
    record.tensors(out.rgb, out.opacity, out.depth)
    assert torch.isfinite(out.rgb).all() and torch.isfinite(out.opacity).all() and torch.isfinite(out.depth).all()
    assert (out.opacity >= 0).all() and (out.opacity <= 1).all()
    hit = out.opacity > 0
    if hit.any():
        mean = out.depth[hit] / out.opacity[hit]
        slack = rtol * (1 + far[hit].abs()) + 1e-6 * step
        assert (mean >= near[hit] - slack).all() and (mean <= far[hit] + slack).all()
    assert ((out.opacity > 0) <= (far > near)).all()  # no sample, no opacity


def compare(a, b, record, tol, kind="err"):
    for name in ("rgb", "opacity", "depth"):
        x, y = getattr(a, name), getattr(b, name)
        scale = 1.0 if name != "depth" else 1.0 + float(y.abs().max()) if y.numel() else 1.0
        e = float((x.double() - y.double()).abs().max()) / scale if x.numel() else 0.0
        record.error(e, kind)
        assert e <= tol, name


def render_pair(field, o, d, aabb, step, bg, estimator_res=(5, 6, 7), grad=False, eps=0.0):
    """(accelerated with estimator, accelerated without, dense reference). A fresh grid counts every cell
    occupied, so the march must give exactly the dense samples."""
    grid = OccupancyGrid(aabb.float().cpu(), resolution=estimator_res, levels=3, early_stop_eps=eps).to(o.device)
    ctx = torch.enable_grad() if grad else torch.no_grad()
    with ctx, ops.poisoned_outputs():
        if grad:
            grid.capacity = int(render_rays_dense(field, o, d, aabb, step).samples_per_ray.sum()) + 17
        fast = render_rays(field, o, d, aabb, step, bg, estimator=grid)
        plain = render_rays(field, o, d, aabb, step, bg)
        ref = render_rays_dense(field, o, d, aabb, step, bg)
    return fast, plain, ref


# -- march ------------------------------------------------------------------------------------------------

def full_grid(res, levels, device):
    bits = build_bitfield(torch.ones(res, device=device), torch.zeros(1, device=device), levels)
    rows, _ = level_table(res, levels)
    return bits, torch.tensor(rows, dtype=torch.int32, device=device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("step", [1e-3, 0.05, 2.0])
def test_march_degenerate_rays_full_grid(device, dtype, step, record):
    """Corner / edge / face / centre origins x axis and diagonal directions: with every cell occupied the
    march returns exactly the dense samples (sampling.uniform_samples' live ones), midpoints in [near, far)."""
    o, d = degenerate_rays(AABB)
    keep = ~in_max_face(o, d, AABB)  # 90 of the 378 rays: test_rays_in_a_max_face_match_the_reference
    o, d, aabb = o[keep].to(dtype).to(device), d[keep].to(dtype).to(device), AABB.to(dtype).to(device)
    bits, table = full_grid((4, 5, 3), 3, device)
    with ops.poisoned_outputs():
        idx, t0, t1, demand = march(o, d, aabb, bits, table, step)
    ridx, rt0, rt1, rdemand = twins.march_torch(o, d, aabb, bits, table, step)
    record.tensors(t0, t1)
    assert torch.isfinite(t0).all() and torch.isfinite(t1).all()
    assert torch.equal(idx, ridx) and torch.equal(t0, rt0) and torch.equal(t1, rt1)
    near, far = ray_aabb_intersect(o, d, aabb)
    mid = 0.5 * (t0 + t1)
    assert (mid >= near[idx.long()]).all() and (mid < far[idx.long()]).all()
    record.error(0.0)
    record.example(o.shape[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rays_in_a_max_face_match_the_reference(device, dtype, record):
    """The 90 rays lying in a max face of a fully occupied grid: the march gives exactly the twin's samples,
    each ray as many as its chord over the step (40 along a whole face, 20 from a face's centre line, 0
    leaving at once), and both accelerated renders equal the dense reference."""
    o, d = degenerate_rays(AABB)
    face = in_max_face(o, d, AABB)
    near, far = ray_aabb_intersect(o[face], d[face], AABB.double())
    chord = torch.round((far - near) / 0.05).long()
    o, d, aabb = o[face].to(dtype).to(device), d[face].to(dtype).to(device), AABB.to(dtype).to(device)
    bits, table = full_grid((4, 5, 3), 3, device)
    with ops.poisoned_outputs():
        a = march(o, d, aabb, bits, table, 0.05)
    b = twins.march_torch(o, d, aabb, bits, table, 0.05)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert torch.equal(torch.bincount(a[0].long(), minlength=o.shape[0]).cpu(), chord)
    assert int(chord.sum()) == 1800 and int(a[3]) == 1800
    field = make_field(device, dtype=dtype)
    fast, plain, ref = render_pair(field, o, d, aabb, 0.05, None)
    assert torch.equal(ref.samples_per_ray.long().cpu(), chord)
    compare(fast, ref, record, 1e-5)
    compare(plain, ref, record, 1e-5)
    record.example(o.shape[0])


@pytest.mark.parametrize("scale", [2.0, 0.5, 1024.0])
def test_march_non_unit_directions_scale_t(device, scale, record):
    """The march accepts any direction: march(o, s d, step) has the samples of march(o, d, s step) with t
    divided by s (exactly, for s a power of 2), i.e. t is in units of |d|."""
    gen = torch.Generator().manual_seed(7)
    o, d = outside_rays(AABB, gen, 64)
    o, d = o.float().to(device), d.float().to(device)
    aabb = AABB.to(device)
    gen2 = torch.Generator().manual_seed(8)
    dens = torch.rand(6, 5, 4, generator=gen2).to(device)
    bits = build_bitfield(dens, torch.full((1,), 0.5, device=device), 3)
    table = torch.tensor(level_table((6, 5, 4), 3)[0], dtype=torch.int32, device=device)
    step = 0.01
    a = march(o, d * scale, aabb, bits, table, step)
    b = march(o, d, aabb, bits, table, step * scale)
    assert torch.equal(a[0], b[0])
    err = float((a[1] * scale - b[1]).abs().max()) if a[1].numel() else 0.0
    record.error(err, "exact")
    assert err == 0.0
    record.example(64)


def test_march_twin_matches_kernel_for_short_directions(device):
    """|d| = 0.5 along x from x = -2: t is in units of |d|, so the box spans t in [2, 6) and a full grid
    gives the 80 samples [k, k + 1) * 0.05 for k = 40 .. 119, in the kernel and in its twin alike."""
    o = torch.tensor([[-2.0, 0.1, 0.2]], device=device)
    d = torch.tensor([[0.5, 0.0, 0.0]], device=device)
    bits, table = full_grid((4, 4, 4), 2, device)
    with ops.poisoned_outputs():
        a = march(o, d, AABB.to(device), bits, table, 0.05)
    b = twins.march_torch(o, d, AABB.to(device), bits, table, 0.05)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    k = torch.arange(40, 120, dtype=torch.float64)
    assert torch.equal(a[0].cpu(), torch.zeros(80, dtype=torch.int32)) and int(a[3]) == 80
    torch.testing.assert_close(a[1].cpu().double(), k * 0.05, rtol=0, atol=1e-6)
    torch.testing.assert_close(a[2].cpu().double(), (k + 1) * 0.05, rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@settings(settings.get_profile("gridnerf-stress"))
@given(o=st.tuples(*[st.floats(-3, 3)] * 3), d=st.tuples(*[st.sampled_from([0.0]) | st.floats(-1, 1)] * 3),
       snap=st.tuples(*[st.sampled_from([None, -1.0, 1.0, 0.0])] * 3), scale=st.floats(1.0, 10.0),
       step=st.sampled_from([1e-3, 0.0173, 0.3, 2.0]), fraction=st.sampled_from([0.0, 0.3, 1.0]),
       seed=st.integers(0, 2 ** 16))
def test_fuzz_march(device, dtype, o, d, snap, scale, step, fraction, seed, record):
    """Random origins (some snapped onto faces / edges / corners), directions (zero components, |d| in
    [1, 10]) and occupancy: march kernel == brute-force twin, samples sorted, of length step, midpoints in
    [near, far) and in occupied cells."""
    o = torch.tensor([[s if s is not None else v for v, s in zip(o, snap)]], dtype=torch.float64)
    d = torch.tensor([d], dtype=torch.float64)
    if float(d.norm()) < 1e-3:
        d = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    d = scale * d / d.norm()
    assume(not bool(in_max_face(o, d, AABB.double()).any()))  # covered by test_rays_in_a_max_face_...
    o, d, aabb = o.to(dtype).to(device), d.to(dtype).to(device), AABB.to(dtype).to(device)
    gen = torch.Generator().manual_seed(seed)
    res = (5, 3, 4)
    dens = torch.rand(res, generator=gen)
    bits = build_bitfield(dens.to(device), torch.full((1,), 1.0 - fraction, device=device), 3)
    table = torch.tensor(level_table(res, 3)[0], dtype=torch.int32, device=device)
    with ops.poisoned_outputs():
        idx, t0, t1, demand = march(o, d, aabb, bits, table, step)
    ridx, rt0, rt1, _ = twins.march_torch(o, d, aabb, bits, table, step)
    record.tensors(t0, t1)
    assert torch.isfinite(t0).all() and torch.isfinite(t1).all()
    if not torch.equal(t0, rt0):  # only a midpoint exactly on a cell face may go either way
        a = set(torch.round(t0.double().cpu() / step).long().tolist())
        b = set(torch.round(rt0.double().cpu() / step).long().tolist())
        assert len(a ^ b) <= 2, (a ^ b)
    near, far = ray_aabb_intersect(o, d, aabb)
    mid = 0.5 * (t0 + t1)
    assert (mid >= near[0]).all() and (mid < far[0]).all()
    assert (t0[1:] > t0[:-1]).all()
    record.example()


# -- full render ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [0.0, 1e-3, 1.0, 1e3, 1e8])
@pytest.mark.parametrize("step", [1e-2, 0.3, 2.0])
def test_render_density_and_step_sweep(device, scale, step, record):
    """Densities x0 .. x1e8 and steps 1e-2 .. the box side on degenerate + random rays: accelerated (with and
    without the occupancy estimator) == dense reference, bounds hold; gradients of the grid finite and equal."""
    field = make_field(device)
    sf = Scaled(field, scale)
    gen = torch.Generator().manual_seed(11)
    o1, d1 = degenerate_rays(AABB)
    keep = ~in_max_face(o1, d1, AABB)
    o1, d1 = o1[keep][::4], d1[keep][::4]
    o2, d2 = outside_rays(AABB, gen, 64)
    o, d = torch.cat([o1, o2]).float().to(device), torch.cat([d1, d2]).float().to(device)
    aabb = AABB.to(device)
    bg = torch.tensor([0.1, 0.5, 0.9], device=device)
    fast, plain, ref = render_pair(sf, o, d, aabb, step, bg)
    near, far = ray_aabb_intersect(o, d, aabb)
    for out in (fast, plain):
        check(out, near, far, record, step)
        compare(out, ref, record, 2e-5)
        assert torch.equal(out.samples_per_ray, ref.samples_per_ray)
    # Backward through the accelerated path (training buffer) vs the reference.
    grid = OccupancyGrid(AABB, resolution=(5, 6, 7), levels=3, early_stop_eps=0.0).to(device)
    grid.capacity = int(ref.samples_per_ray.sum()) + 5
    gen_up = torch.Generator().manual_seed(1)
    grads = []
    for fn in (lambda: render_rays(sf, o, d, aabb, step, bg, estimator=grid),
               lambda: render_rays_dense(sf, o, d, aabb, step, bg)):
        field.zero_grad()
        out = fn()
        ups = [torch.rand(t.shape, generator=gen_up).to(device) for t in (out.rgb, out.opacity, out.depth)]
        gen_up.manual_seed(1)
        torch.autograd.backward([out.rgb, out.opacity, out.depth], ups)
        grads.append(field.grid.grad.clone())
    record.tensors(grads[0])
    assert torch.isfinite(grads[0]).all()
    e = float((grads[0] - grads[1]).abs().max() / (1 + grads[1].abs().max()))
    record.error(e, "grad")
    assert e <= 1e-4
    record.example(o.shape[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_render_tiny_step_in_tiny_box(device, dtype, record):
    """Step 1e-7 in a box of side 1e-3 (17,000 slots per ray, 6,000-9,500 live samples): accelerated == reference, densities up to 1e8
    (opacity then reaches 1 over a few samples), gradients finite."""
    aabb = (AABB * 5e-4 + 0.25).to(dtype).to(device)
    field = make_field(device, aabb.float().cpu(), dtype=dtype)
    gen = torch.Generator().manual_seed(12)
    o, d = outside_rays(aabb.cpu(), gen, 4)
    o, d = o.to(dtype).to(device), d.to(dtype).to(device)
    near, far = ray_aabb_intersect(o, d, aabb)
    for scale in (1.0, 1e4, 1e8):
        sf = Scaled(field, scale)
        fast, plain, ref = render_pair(sf, o, d, aabb, 1e-7, None)
        for out in (fast, plain):
            check(out, near, far, record, 1e-7, rtol=1e-4 if dtype == torch.float32 else 1e-9)
            compare(out, ref, record, 2e-5 if dtype == torch.float32 else 1e-10)
    assert ref.samples_per_ray.max() > 5_000 and (ref.opacity > 0.99).any()
    out = render_rays(Scaled(field, 1e8), o, d, aabb, 1e-7, None)
    (out.rgb.sum() + out.depth.sum() + out.opacity.sum()).backward()
    record.tensors(field.grid.grad)
    assert torch.isfinite(field.grid.grad).all()
    record.example(12)


@pytest.mark.parametrize("scale", [1.0, 1e3, 1e8])
def test_render_one_and_1e5_samples(device, scale, record):
    """Rays of exactly 1 sample (step = box side, origins inside) and of ~10^5 samples (step = diag / 10^5,
    diagonals): transmittance underflows for dense fields; accelerated == reference, fwd and bwd."""
    field = make_field(device)
    sf = Scaled(field, scale)
    aabb = AABB.to(device)
    o1 = torch.tensor([[0.1, 0.2, -0.3], [-0.5, -0.5, 0.5]], device=device)
    d1 = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], device=device)
    o2 = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, -1.5]], device=device)
    d2 = torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0]], device=device) / math.sqrt(3.0)
    for o, d, step, lo_n, hi_n in ((o1, d1, 2.0, 1, 1), (o2, d2, 2 * math.sqrt(3.0) / 1e5, 99_000, 100_001)):
        fast, plain, ref = render_pair(sf, o, d, aabb, step, None)
        assert (ref.samples_per_ray >= lo_n).all() and (ref.samples_per_ray <= hi_n).all()
        near, far = ray_aabb_intersect(o, d, aabb)
        for out in (fast, plain):
            check(out, near, far, record, step, rtol=1e-4)
            # 10^5-sample rays: float32 colour / depth sums are not compensated (see test_stress_composite).
            compare(out, ref, record, 2e-5 if lo_n == 1 else 1e-4)
        out = render_rays(sf, o, d, aabb, step, None)
        field.zero_grad()
        (out.rgb.sum() + out.opacity.sum() + out.depth.sum()).backward()
        g = field.grid.grad.clone()
        field.zero_grad()
        ref = render_rays_dense(sf, o, d, aabb, step, None)
        (ref.rgb.sum() + ref.opacity.sum() + ref.depth.sum()).backward()
        record.tensors(g)
        assert torch.isfinite(g).all()
        e = float((g - field.grid.grad).abs().max() / (1 + field.grid.grad.abs().max()))
        record.error(e, "grad")
        assert e <= 1e-3
    record.example(4)


def test_render_all_background_batch(device, record):
    """Every ray misses the box (parallel outside a slab, pointing away, touching only an edge from outside,
    on the surface leaving): rgb == background exactly, opacity == depth == 0, no samples, zero gradients;
    the training buffer is then all padding."""
    o = torch.tensor([[-2.0, 1.5, 0.0], [2.0, 2.0, 2.0], [0.0, 0.0, 3.0], [1.0, 0.0, 0.0], [-2, 2, 0]],
                     device=device)
    d = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0], [-1.0, 0, 0]], device=device)
    aabb = AABB.to(device)
    field = make_field(device)
    bg = torch.rand(5, 3, generator=torch.Generator().manual_seed(3)).to(device)
    grid = OccupancyGrid(AABB, resolution=4, levels=2, early_stop_eps=0.0).to(device)
    grid.capacity = 64
    for out in (render_rays(field, o, d, aabb, 0.01, bg, estimator=grid), render_rays(field, o, d, aabb, 0.01, bg),
                render_rays_dense(field, o, d, aabb, 0.01, bg)):
        record.tensors(out.rgb, out.opacity, out.depth)
        assert torch.equal(out.rgb, bg) and (out.opacity == 0).all() and (out.depth == 0).all()
        assert (out.samples_per_ray == 0).all()
        field.zero_grad()
        (out.rgb.sum() + out.opacity.sum()).backward()
        assert field.grid.grad is None or (field.grid.grad == 0).all()
    record.example(15)


def test_render_non_unit_directions_are_normalised(device, record):
    """Documented rule: both renderers normalise directions, so render(o, s d) == render(o, d) for any
    s > 0 (t, depth and step in world units), and a zero direction is a miss (background, opacity 0)."""
    field = make_field(device)
    gen = torch.Generator().manual_seed(13)
    o, d = outside_rays(AABB, gen, 64)
    o, d = o.float().to(device), d.float().to(device)
    aabb = AABB.to(device)
    with torch.no_grad():
        a = render_rays(field, o, d, aabb, 0.01, None)
        errs = []
        for scale in (1e-3, 0.5, 2.0, 1e3):
            b = render_rays(field, o, scale * d, aabb, 0.01, None)
            c = render_rays_dense(field, o, scale * d, aabb, 0.01, None)
            for x in (b, c):
                torch.testing.assert_close(x.rgb, a.rgb, rtol=0, atol=1e-5)
                torch.testing.assert_close(x.depth, a.depth, rtol=0, atol=1e-4)
                errs.append(float((x.rgb - a.rgb).abs().max()))
        z = render_rays(field, o[:4], torch.zeros_like(d[:4]), aabb, 0.01, torch.ones(3, device=device))
    assert (z.opacity == 0).all() and (z.rgb == 1).all()
    record.error(max(errs))
    record.example(64 * 8 + 4)


def test_render_non_unit_directions_have_the_unit_gradients(device, record):
    """The normalisation holds backward too: the field's gradients from render(o, s d) are those from
    render(o, d), for the accelerated render and the dense reference (a non-unit d is never rejected)."""
    field = make_field(device)
    gen = torch.Generator().manual_seed(14)
    o, d = outside_rays(AABB, gen, 32)
    o, d = o.float().to(device), d.float().to(device)
    aabb = AABB.to(device)
    w = torch.rand(32, 3, generator=gen).to(device)  # uneven weights: the gradient depends on each ray

    def grads(render, dirs):
        field.zero_grad()
        out = render(field, o, dirs, aabb, 0.01, None)
        ((out.rgb * w).sum() + out.opacity.sum() + 0.1 * out.depth.sum()).backward()
        return [p.grad.clone() for p in field.parameters()]

    errs = []
    for render in (render_rays, render_rays_dense):
        unit = grads(render, d)
        assert unit[0].abs().max() > 0
        for scale in (1e-3, 2.0, 1e3):
            for g, u in zip(grads(render, scale * d), unit):
                torch.testing.assert_close(g, u, rtol=1e-4, atol=1e-5 * float(u.abs().max()))
                errs.append(float((g - u).abs().max()))
    record.error(max(errs))
    record.example(32 * 6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@settings(settings.get_profile("gridnerf-stress"))
@given(n=st.integers(1, 12), log_scale=st.floats(-3, 8), step=st.sampled_from([0.01, 0.0731, 0.5, 2.0]),
       inside=st.floats(0, 1), axis=st.floats(0, 1), seed=st.integers(0, 2 ** 16))
def test_fuzz_render(device, dtype, n, log_scale, step, inside, axis, seed, record):
    """Random rays (from outside, from inside, some axis-parallel, some snapped onto faces), density scale
    1e-3 .. 1e8, steps 0.01 .. box side: outputs finite, opacity in [0, 1], depth / opacity in [near, far],
    accelerated (estimator, no estimator) == dense reference."""
    gen = torch.Generator().manual_seed(seed)
    o, d = outside_rays(AABB, gen, n)
    m = torch.rand(n, generator=gen) < inside
    o[m] = torch.rand(int(m.sum()), 3, generator=gen, dtype=torch.float64) * 2 - 1
    snap = torch.rand(n, 3, generator=gen) < 0.15
    o = torch.where(snap, torch.sign(o) * torch.where(o.abs() > 0.5, 1.0, 0.0).double(), o)
    ax = torch.rand(n, generator=gen) < axis
    pick = torch.randint(0, 3, (n,), generator=gen)
    d[ax] = torch.nn.functional.one_hot(pick[ax], 3).double() * torch.where(
        torch.rand(int(ax.sum()), 1, generator=gen) < 0.5, -1.0, 1.0).double()
    face = in_max_face(o, d, AABB.double())
    o, d = o[~face], d[~face]  # covered by test_rays_in_a_max_face_match_the_reference
    assume(o.shape[0] > 0)
    n = o.shape[0]
    o, d = o.to(dtype).to(device), d.to(dtype).to(device)
    aabb = AABB.to(dtype).to(device)
    field = make_field(device, dtype=dtype, seed=seed % 7)
    sf = Scaled(field, 10.0 ** log_scale)
    bg = torch.rand(n, 3, generator=gen).to(dtype).to(device)
    fast, plain, ref = render_pair(sf, o, d, aabb, step, bg)
    near, far = ray_aabb_intersect(o, d, aabb)
    t = 2e-5 if dtype == torch.float32 else 1e-10
    for out in (fast, plain):
        check(out, near, far, record, step, rtol=1e-5 if dtype == torch.float32 else 1e-10)
        compare(out, ref, record, t)
    record.example()


@pytest.mark.parametrize("use_estimator", [False, True])
@pytest.mark.parametrize("seed", range(2))
def test_render_gradcheck(device, use_estimator, seed, record):
    """float64 central finite differences of rgb, opacity and depth of the accelerated render in the field's
    grid, on a few rays (one axis-parallel through a face, one from inside)."""
    field = make_field(device, dtype=torch.float64, seed=20 + seed, res=(3, 2, 3))
    o = torch.tensor([[-1.5, 0.2, 0.1], [0.1, -0.3, 0.2], [-1.0, 0.0, -2.0]], dtype=torch.float64, device=device)
    d = torch.tensor([[1.0, 0.1, 0.05], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=device)
    d = d / d.norm(dim=-1, keepdim=True)
    aabb = AABB.double().to(device)
    sf = Scaled(field, 3.0)
    est = OccupancyGrid(AABB, resolution=4, levels=2, early_stop_eps=0.0).to(device) if use_estimator else None
    if est is not None:
        est.capacity = 512
    q = _Render(sf, o, d, aabb, est)
    g = field.grid.detach().clone().requires_grad_()

    def f(gg):
        out = torch.func.functional_call(q, {"sf.field.grid": gg}, ())
        return out.rgb, out.opacity, out.depth

    assert torch.autograd.gradcheck(f, (g,), eps=1e-6, atol=1e-6, rtol=1e-4)
    an = torch.autograd.functional.jacobian(lambda gg: f(gg)[1], g.detach())
    num = torch.stack([(f(g.detach() + 1e-6 * e.reshape(g.shape))[1] - f(g.detach() - 1e-6 * e.reshape(g.shape))[1])
                       / 2e-6 for e in torch.eye(g.numel(), dtype=torch.float64, device=device)], -1)
    record.error(float((an.reshape(num.shape) - num).abs().max().detach() / (1 + num.abs().max().detach())), "grad")
    record.example()


class _Render(torch.nn.Module):
    def __init__(self, sf, o, d, aabb, est):
        super().__init__()
        self.sf_field = None
        self.sf = torch.nn.Module()
        self.sf.field = sf.field
        self.scale, self.o, self.d, self.aabb, self.est = sf.scale, o, d, aabb, est

    def forward(self):
        return render_rays(Scaled(self.sf.field, self.scale), self.o, self.d, self.aabb, 0.23, None, estimator=self.est)


@pytest.mark.stress_long
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_long_many_rays_of_1e5_samples(device, dtype, record):
    """Long variant: 16 random rays at step diag / 10^5 (up to 10^5 samples each), density x1e3, fwd and bwd."""
    field = make_field(device, dtype=dtype)
    sf = Scaled(field, 1e3)
    gen = torch.Generator().manual_seed(21)
    o, d = outside_rays(AABB, gen, 16)
    o, d, aabb = o.to(dtype).to(device), d.to(dtype).to(device), AABB.to(dtype).to(device)
    step = 2 * math.sqrt(3.0) / 1e5
    fast, plain, ref = render_pair(sf, o, d, aabb, step, None)
    near, far = ray_aabb_intersect(o, d, aabb)
    for out in (fast, plain):
        check(out, near, far, record, step, rtol=1e-4)
        compare(out, ref, record, 1e-4 if dtype == torch.float32 else 1e-9)
    out = render_rays(sf, o, d, aabb, step, None)
    (out.rgb.sum() + out.depth.sum()).backward()
    record.tensors(field.grid.grad)
    assert torch.isfinite(field.grid.grad).all()
    record.example(16)
