"""The skipping march against the brute-force traversal, the dense samples it must be a subset of, and the
renderer on degenerate rays."""
import math

import pytest
import torch
import torch.nn.functional as F

from helpers import cuda_syncs_raise
from gridnerf import ops
from gridnerf.field import VoxelField
from gridnerf.occupancy import OccupancyGrid
from gridnerf.ops import build_bitfield, level_table, march
from gridnerf.reference import render_rays_dense
from gridnerf.sampling import uniform_samples
from gridnerf.render import render_rays
from gridnerf import twins

AABB = torch.tensor([[-1.0, -0.7, -1.2], [1.0, 0.8, 1.1]])


def blob_density(res, gen, fraction=0.25):
    """A realistic density grid [X, Y, Z]: smooth blobs plus isolated single cells (thin structures);
    returns (density, threshold) with about `fraction` of the cells above the threshold."""
    coarse = torch.rand(1, 1, 4, 4, 4, generator=gen)
    smooth = F.interpolate(coarse, size=res, mode="trilinear", align_corners=True)[0, 0]
    dens = smooth ** 4
    flat = dens.reshape(-1)
    thr = torch.quantile(flat, 1.0 - fraction).reshape(1)
    singles = torch.randint(0, flat.shape[0], (max(1, flat.shape[0] // 200),), generator=gen)
    flat[singles] = thr + 1.0
    return dens, thr


def occupancy_grid(res, levels, device, gen, fraction=0.25):
    dens, thr = blob_density(res, gen, fraction)
    bits = build_bitfield(dens.to(device), thr.to(device), levels)
    rows, _ = level_table(res, levels)
    return bits, torch.tensor(rows, dtype=torch.int32, device=device), dens > thr


def random_rays(n, gen, aabb, dtype=torch.float32):
    """Rays from outside and from inside the box, towards the box or away from it, plus a few exactly
    axis-aligned ones."""
    lo, hi = aabb[0].double(), aabb[1].double()
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    o = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    o = centre + 3.0 * half.norm() * o / o.norm(dim=-1, keepdim=True)
    inside = torch.rand(n, generator=gen) < 0.3
    o[inside] = lo + (hi - lo) * torch.rand(int(inside.sum()), 3, generator=gen, dtype=torch.float64)
    target = centre + half * (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2.6 - 1.3)
    d = target - o
    axis = torch.rand(n, generator=gen) < 0.15
    pick = torch.randint(0, 3, (n,), generator=gen)
    sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).double()
    d[axis] = F.one_hot(pick[axis], 3).double() * sign[axis, None]
    d = d / d.norm(dim=-1, keepdim=True)
    return o.to(dtype), d.to(dtype)


def degenerate_rays(aabb, dtype=torch.float32):
    """Axis-aligned (inside, outside, along a face), from inside, grazing an edge, through a corner,
    missing, touching only a corner (zero-length interval) and leaving from the surface."""
    lo, hi = aabb[0].tolist(), aabb[1].tolist()
    c = [0.5 * (a + b) for a, b in zip(lo, hi)]
    s2 = 1 / math.sqrt(2.0)
    s3 = 1 / math.sqrt(3.0)
    rows = [
        ([lo[0] - 1, c[1], c[2]], [1, 0, 0]),            # along +x through the centre
        ([c[0], hi[1] + 2, c[2]], [0, -1, 0]),           # along -y
        ([c[0], c[1], c[2]], [0, 0, 1]),                 # from the centre, along +z
        ([lo[0] - 1, hi[1] + 0.5, c[2]], [1, 0, 0]),     # parallel to x, outside the y slab
        ([lo[0] - 1, lo[1], c[2]], [1, 0, 0]),           # along x, exactly in the face y = lo
        ([lo[0] - 1, lo[1], lo[2]], [1, 0, 0]),          # along x, exactly on an edge
        ([c[0], c[1], c[2]], [s3, -s3, s3]),             # from the centre to a corner
        ([lo[0] - 1, hi[1] + 1, c[2]], [s2, -s2, 0]),    # entering through the edge (x = lo, y = hi)
        ([lo[0] - 1, hi[1] - 1, c[2]], [s2, s2, 0]),     # grazing that edge from outside
        ([lo[0] - 9, hi[1] + 9, c[2]], [1, 0, 0]),       # parallel to x far outside: inf in the slab test
        ([lo[0] - 1, lo[1] - 1, lo[2] - 1], [s3, s3, s3]),  # through the corner lo (diagonal-ish box)
        ([hi[0] + 1, hi[1] + 1, hi[2] + 1], [s3, s3, s3]),  # pointing away: misses
        ([lo[0] - 1, lo[1] - 1, c[2]], [-s2, s2, 0]),    # touches nothing
        ([hi[0], c[1], c[2]], [1, 0, 0]),                # on the surface, leaving: empty interval
        ([hi[0] - 1e-3, hi[1] - 1e-3, c[2]], [s2, s2, 0]),  # just inside, leaving at once
    ]
    o = torch.tensor([r[0] for r in rows], dtype=torch.float64)
    d = torch.tensor([r[1] for r in rows], dtype=torch.float64)
    return o.to(dtype), (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def sample_keys(ray_idx, t0, step):
    return set(zip(ray_idx.cpu().tolist(), torch.round(t0.double().cpu() / step).long().tolist()))


def on_a_face(keys, o, d, step, aabb, res, tol=1e-4):
    """Whether every (ray, k) sample's midpoint lies within tol (cell units) of a cell face."""
    if not keys:
        return True
    r = torch.tensor([k[0] for k in keys])
    k = torch.tensor([k[1] for k in keys], dtype=torch.float64)
    x = o[r].double().cpu() + ((k + 0.5) * step)[:, None] * d[r].double().cpu()
    lo, hi = aabb[0].double().cpu(), aabb[1].double().cpu()
    u = (x - lo) / (hi - lo) * torch.tensor(res, dtype=torch.float64)
    frac = u - torch.round(u)
    return bool((frac.abs() < tol).any(-1).all())


@pytest.mark.parametrize("n_rays", [1, 7, 1000])
@pytest.mark.parametrize("res,levels", [((1, 1, 1), 1), ((5, 7, 3), 3), ((16, 16, 16), 5), ((13, 9, 20), 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_matches_brute_force(device, n_rays, res, levels, dtype):
    """Kernel vs twin: the same samples (exactly, up to ties on a cell face), so every emitted sample is in
    an occupied cell and every occupied cell's dense samples are emitted."""
    gen = torch.Generator().manual_seed(n_rays * 13 + sum(res) + levels)
    bits, table, _ = occupancy_grid(res, levels, device, gen)
    o, d = random_rays(n_rays, gen, AABB, dtype)
    o, d, aabb = o.to(device), d.to(device), AABB.to(dtype).to(device)
    step = 0.0173
    with ops.poisoned_outputs():
        ray_idx, t0, t1, demand = march(o, d, aabb, bits, table, step)
    ref_idx, ref_t0, ref_t1, ref_demand = twins.march_torch(o, d, aabb, bits, table, step)
    assert ray_idx.dtype == torch.int32 and t0.dtype == dtype
    assert torch.isfinite(t0).all() and torch.isfinite(t1).all()
    assert (ray_idx[1:] >= ray_idx[:-1]).all()
    torch.testing.assert_close(t1 - t0, torch.full_like(t0, step), atol=1e-6, rtol=1e-6)
    if torch.equal(ray_idx, ref_idx):
        assert torch.equal(t0, ref_t0) and torch.equal(t1, ref_t1) and int(demand) == int(ref_demand)
    else:  # only CUDA's fused multiply-add may move a midpoint across a face
        a, b = sample_keys(ray_idx, t0, step), sample_keys(ref_idx, ref_t0, step)
        assert len(a ^ b) <= max(2, len(b) // 1000)
        assert on_a_face(a ^ b, o, d, step, aabb, res)


@pytest.mark.parametrize("res,levels", [((5, 7, 3), 3), ((16, 16, 16), 5), ((13, 9, 20), 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_rays_match_brute_force_on_sparse_grids(device, res, levels, dtype):
    """The degenerate rays (axis-aligned, inside, grazing, corner, missing, zero-length) through sparse
    multi-level grids, where the kernel really skips: the twin's samples exactly (up to ties on a face),
    finite, and some of those rays do cross occupied cells."""
    gen = torch.Generator().manual_seed(sum(res) * 3 + levels)
    bits, table, _ = occupancy_grid(res, levels, device, gen, fraction=0.4)
    o, d = degenerate_rays(AABB, dtype)
    o, d, aabb = o.to(device), d.to(device), AABB.to(dtype).to(device)
    step = 0.0173
    with ops.poisoned_outputs():
        ray_idx, t0, t1, demand = march(o, d, aabb, bits, table, step)
    ref_idx, ref_t0, ref_t1, ref_demand = twins.march_torch(o, d, aabb, bits, table, step)
    assert int(ref_demand) > 0 and len(set(ref_idx.tolist())) >= 3
    assert torch.isfinite(t0).all() and torch.isfinite(t1).all() and (ray_idx[1:] >= ray_idx[:-1]).all()
    if torch.equal(ray_idx, ref_idx):
        assert torch.equal(t0, ref_t0) and torch.equal(t1, ref_t1) and int(demand) == int(ref_demand)
    else:  # only CUDA's fused multiply-add may move a midpoint across a face
        a, b = sample_keys(ray_idx, t0, step), sample_keys(ref_idx, ref_t0, step)
        assert len(a ^ b) <= 2 and on_a_face(a ^ b, o, d, step, aabb, res)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_full_occupancy_gives_exactly_the_dense_samples(device, dtype):
    """With every cell occupied the march returns the dense reference's live samples, bit for bit: the
    accelerated samples are a subset of the dense ones, for random and for degenerate rays."""
    gen = torch.Generator().manual_seed(3)
    res, levels = (6, 5, 7), 3
    dens = torch.ones(res)
    bits = build_bitfield(dens.to(device), torch.zeros(1, device=device), levels)
    table = torch.tensor(level_table(res, levels)[0], dtype=torch.int32, device=device)
    o1, d1 = random_rays(500, gen, AABB, dtype)
    o2, d2 = degenerate_rays(AABB, dtype)
    o, d, aabb = torch.cat([o1, o2]).to(device), torch.cat([d1, d2]).to(device), AABB.to(dtype).to(device)
    for step in (0.011, 0.1, 5.0):
        ray_idx, t0, t1, _ = march(o, d, aabb, bits, table, step)
        ref_idx, ref_t0, ref_t1 = uniform_samples(o, d, aabb, step)
        live = ref_t1 > ref_t0
        assert torch.equal(ray_idx.long(), ref_idx[live])
        assert torch.equal(t0, ref_t0[live]) and torch.equal(t1, ref_t1[live])


def test_every_sample_in_an_occupied_cell(device):
    """Recomputed in float64, independently of both implementations: each emitted midpoint lies in an
    occupied cell (or within 1e-4 cells of one: a tie on a face)."""
    gen = torch.Generator().manual_seed(5)
    res, levels = (24, 17, 30), 4
    bits, table, occ = occupancy_grid(res, levels, device, gen, fraction=0.1)
    o, d = random_rays(2000, gen, AABB)
    o, d, aabb = o.to(device), d.to(device), AABB.to(device)
    step = 0.0123
    ray_idx, t0, t1, _ = march(o, d, aabb, bits, table, step)
    assert ray_idx.shape[0] > 1000
    idx = ray_idx.long().cpu()
    mid = 0.5 * (t0 + t1).double().cpu()
    x = o.double().cpu()[idx] + mid[:, None] * d.double().cpu()[idx]
    u = (x - AABB[0].double()) / (AABB[1] - AABB[0]).double() * torch.tensor(res, dtype=torch.float64)
    r = torch.tensor(res)
    hits = torch.zeros(u.shape[0], dtype=torch.bool)
    for dx in (-1e-4, 1e-4):
        for dy in (-1e-4, 1e-4):
            for dz in (-1e-4, 1e-4):
                c = torch.minimum(torch.clamp(torch.floor(u + torch.tensor([dx, dy, dz])).long(), min=0), r - 1)
                hits |= occ[c[:, 0], c[:, 1], c[:, 2]]
    assert hits.all()


def test_every_crossed_occupied_cell_gets_samples(device):
    """Independent of the twins: traverse each ray in float64 at step / 64; every occupied cell a ray
    crosses over at least two marching steps must receive one of its samples."""
    gen = torch.Generator().manual_seed(8)
    res, levels = (11, 14, 9), 4
    bits, table, occ = occupancy_grid(res, levels, device, gen, fraction=0.15)
    o, d = random_rays(300, gen, AABB)
    step = 0.02
    ray_idx, t0, t1, _ = march(o.to(device), d.to(device), AABB.to(device), bits, table, step)
    idx = ray_idx.long().cpu()
    mid = 0.5 * (t0 + t1).double().cpu()
    x = o.double()[idx] + mid[:, None] * d.double()[idx]
    r = torch.tensor(res)
    scale = torch.tensor(res, dtype=torch.float64) / (AABB[1] - AABB[0]).double()
    cells = torch.minimum(torch.clamp(torch.floor((x - AABB[0].double()) * scale).long(), min=0), r - 1)
    got = set(zip(idx.tolist(), ((cells[:, 0] * res[1] + cells[:, 1]) * res[2] + cells[:, 2]).tolist()))
    fine = step / 64
    ts = (torch.arange(int(8.0 / fine), dtype=torch.float64) + 0.5) * fine
    for ray in range(o.shape[0]):
        xs = o[ray].double() + ts[:, None] * d[ray].double()
        u = (xs - AABB[0].double()) * scale
        inside = ((u >= 0) & (u < torch.tensor(res, dtype=torch.float64))).all(-1)
        c = torch.floor(u[inside]).long()
        lin = (c[:, 0] * res[1] + c[:, 1]) * res[2] + c[:, 2]
        if lin.numel() == 0:
            continue
        cells_hit, counts = torch.unique(lin, return_counts=True)
        flat_occ = occ.reshape(-1)
        for cell, count in zip(cells_hit.tolist(), counts.tolist()):
            if flat_occ[cell] and count >= 128:
                assert (ray, cell) in got, (ray, cell, count)


def test_capacity_mode_truncates_and_pads_without_sync(device):
    gen = torch.Generator().manual_seed(11)
    res, levels = (10, 12, 8), 3
    bits, table, _ = occupancy_grid(res, levels, device, gen)
    o, d = random_rays(200, gen, AABB)
    o, d, aabb = o.to(device), d.to(device), AABB.to(device)
    step = 0.02
    exact = march(o, d, aabb, bits, table, step)
    total = int(exact[3])
    assert total > 100
    for cap in (1, total // 3, total, total + 77):
        with cuda_syncs_raise(device.type == "cuda"):
            ray_idx, t0, t1, demand = march(o, d, aabb, bits, table, step, capacity=cap)
        twin = twins.march_torch(o, d, aabb, bits, table, step, capacity=cap)
        assert ray_idx.shape[0] == cap and int(demand) == total
        kept = min(cap, total)
        for a, b, e in zip((ray_idx, t0, t1), twin[:3], exact[:3]):
            assert torch.equal(a[:kept], e[:kept]) and torch.equal(a, b)
        assert (ray_idx[kept:] == o.shape[0]).all() and (t0[kept:] == 0).all() and (t1[kept:] == 0).all()


def test_empty_grid_and_no_rays(device):
    res = (4, 4, 4)
    table = torch.tensor(level_table(res, 3)[0], dtype=torch.int32, device=device)
    bits = build_bitfield(torch.zeros(res, device=device), torch.zeros(1, device=device), 3)
    gen = torch.Generator().manual_seed(0)
    o, d = random_rays(50, gen, AABB)
    with ops.poisoned_outputs():
        ray_idx, t0, t1, demand = march(o.to(device), d.to(device), AABB.to(device), bits, table, 0.01)
        assert ray_idx.shape[0] == 0 and int(demand) == 0
        ray_idx, t0, t1, demand = march(o.to(device), d.to(device), AABB.to(device), bits, table, 0.01, capacity=7)
        assert (ray_idx == 50).all() and (t0 == 0).all() and (t1 == 0).all() and int(demand) == 0  # all padding
        empty = torch.zeros(0, 3, device=device)
        ray_idx, t0, t1, demand = march(empty, empty, AABB.to(device), bits, table, 0.01, capacity=5)
        assert ray_idx.shape[0] == 5 and (ray_idx == 0).all() and (t0 == 0).all() and (t1 == 0).all()
        assert int(demand) == 0


def small_field(device, seed=0):
    torch.manual_seed(seed)
    return VoxelField(AABB.to(device), resolution=(9, 7, 11), feat_dim=8, hidden=32, geo_feat_dim=7,
                      sh_degree=2, density_shift=3.0, init_scale=1.0).to(device)


@pytest.mark.parametrize("eps", [0.0, 1e-4])
def test_degenerate_rays_render_like_the_reference(device, eps):
    """A grid that has not been updated counts every cell occupied: rendering then equals the dense
    reference, up to the early-terminated tail (< eps of transmittance), on degenerate rays too."""
    field = small_field(device)
    grid = OccupancyGrid(AABB, resolution=(7, 5, 6), levels=3, early_stop_eps=eps).to(device)
    gen = torch.Generator().manual_seed(2)
    o1, d1 = degenerate_rays(AABB)
    o2, d2 = random_rays(200, gen, AABB)
    o, d = torch.cat([o1, o2]).to(device), torch.cat([d1, d2]).to(device)
    bg = torch.tensor([0.9, 0.6, 0.3], device=device)
    step = 0.013
    with torch.no_grad():
        fast = render_rays(field, o, d, AABB.to(device), step, bg, estimator=grid)
        ref = render_rays_dense(field, o, d, AABB.to(device), step, bg)
    assert (ref.opacity > 1 - 1e-4).any()  # some rays are opaque: early termination matters
    tol = 1e-5 + 2 * eps
    for name in ("rgb", "opacity", "depth"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert torch.isfinite(a).all()
        assert (a - b).abs().max() <= tol * (10 if name == "depth" else 1), name
    if eps == 0:
        assert torch.equal(fast.samples_per_ray, ref.samples_per_ray)
    else:
        assert (fast.samples_per_ray <= ref.samples_per_ray).all()
        assert fast.samples_per_ray.sum() < ref.samples_per_ray.sum()


class QueryOnly:
    """A field seen through query/density alone (no decode/color): the two-pass rendering path."""

    def __init__(self, field):
        self.query, self.density = field.query, field.density


@pytest.mark.parametrize("eps", [0.0, 1e-4])
def test_rendering_reuses_the_early_termination_density(device, eps):
    """Without grad, render_rays decodes each marched sample once (sigma and geometry features, for the
    early-termination test) and then runs only the colour net on the kept ones; the image equals the
    two-pass path that re-queries the kept samples."""
    field = small_field(device, seed=5)
    grid = OccupancyGrid(AABB, resolution=(7, 5, 6), levels=3, early_stop_eps=eps).to(device)
    o, d = random_rays(300, torch.Generator().manual_seed(8), AABB)
    o, d = o.to(device), d.to(device)
    bg = torch.tensor([0.2, 0.5, 0.9], device=device)
    sizes = {"decode": [], "color": []}
    for name in sizes:
        def counting(*args, fn=getattr(field, name), name=name):
            sizes[name].append(args[0].shape[0])
            return fn(*args)
        setattr(field, name, counting)
    with torch.no_grad():
        fast = render_rays(field, o, d, AABB.to(device), 0.02, bg, estimator=grid)
        two_pass = render_rays(QueryOnly(field), o, d, AABB.to(device), 0.02, bg, estimator=grid)
    kept = int(fast.samples_per_ray.sum())
    assert len(sizes["decode"]) == 2 and sizes["color"][0] == kept  # (the second decode is two_pass's query)
    if eps > 0:
        assert sizes["decode"][0] > kept  # marched samples, some terminated early
    for name in ("rgb", "opacity", "depth", "samples_per_ray"):
        torch.testing.assert_close(getattr(fast, name), getattr(two_pass, name), atol=1e-6, rtol=0)
    assert (fast.opacity > 0.5).any()


def test_training_buffer_renders_like_exact_samples(device):
    """With grad enabled the estimator fills a fixed buffer (dummy-ray padding); results and gradients
    equal the exact-size path, and the padding receives zero gradient."""
    field = small_field(device, seed=4)
    grid = OccupancyGrid(AABB, resolution=(7, 5, 6), levels=3, early_stop_eps=0.0).to(device)
    gen = torch.Generator().manual_seed(6)
    o, d = random_rays(64, gen, AABB)
    o, d = o.to(device), d.to(device)
    bg = torch.rand(64, 3, generator=gen).to(device)
    step = 0.03
    with torch.no_grad():
        exact = render_rays(field, o, d, AABB.to(device), step, bg, estimator=grid)
    grid.capacity = int(exact.samples_per_ray.sum()) + 333
    out = render_rays(field, o, d, AABB.to(device), step, bg, estimator=grid)
    assert int(grid.demand) == int(exact.samples_per_ray.sum())
    for name in ("rgb", "opacity", "depth", "samples_per_ray"):
        torch.testing.assert_close(getattr(out, name), getattr(exact, name), atol=1e-6, rtol=1e-6)
    out.rgb.sum().backward()
    assert torch.isfinite(field.grid.grad).all() and field.grid.grad.abs().sum() > 0
    ref_field = small_field(device, seed=4)
    dense = render_rays_dense(ref_field, o, d, AABB.to(device), step, bg)
    dense.rgb.sum().backward()
    torch.testing.assert_close(field.grid.grad, ref_field.grid.grad, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("limit", [1, 3, 16])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_in_rounds_matches_twin_and_chains_to_the_whole_march(device, limit, dtype):
    """k_from / limit / resume (rendering in rounds): each round equals the twin's selection (poisoned
    outputs, so every count, resume and slot is written), and rounds chained by resume give exactly the
    one-pass march's samples, ray by ray."""
    gen = torch.Generator().manual_seed(limit)
    res, levels = (16, 16, 16), 5
    bits, table, _ = occupancy_grid(res, levels, device, gen)
    o, d = random_rays(300, gen, AABB, dtype)
    o, d, aabb = o.to(device), d.to(device), AABB.to(dtype).to(device)
    step = 0.0173
    whole = march(o, d, aabb, bits, table, step)
    # the twin's samples equal the kernel's unless a midpoint ties on a cell face (see above): then only
    # the chain is checked
    exact = torch.equal(whole[0], twins.march_torch(o, d, aabb, bits, table, step)[0])
    assert exact or device.type == "cuda"  # (no fused multiply-add on the CPU: exact there)
    k_from = torch.full((300,), -1, dtype=torch.int32, device=device)
    live = torch.arange(300, device=device)
    got = []
    for _ in range(400):
        with ops.poisoned_outputs():
            idx, t0, t1, demand, resume = march(o[live], d[live], aabb, bits, table, step, k_from=k_from,
                                                limit=limit, with_resume=True)
        twin = twins.march_torch(o[live], d[live], aabb, bits, table, step, k_from=k_from, limit=limit,
                                     with_resume=True)
        for a, b in zip((idx, t0, t1, demand, resume), twin):
            assert torch.equal(a, b) or not exact
        assert (torch.bincount(idx.long(), minlength=live.shape[0]) <= limit).all()
        got.append((live[idx.long()], t0))
        more = resume >= 0
        if not more.any():
            break
        live, k_from = live[more], resume[more]
    rays = torch.cat([g[0] for g in got])
    ts = torch.cat([g[1] for g in got])
    order = torch.sort(rays, stable=True).indices  # rounds come in t order within each ray
    assert torch.equal(rays[order].int(), whole[0]) and torch.equal(ts[order], whole[1])
    assert len(got) > 1


@pytest.mark.parametrize("segments", [2, 5, 16])
@pytest.mark.parametrize("res,levels", [((5, 7, 3), 3), ((16, 16, 16), 5), ((13, 9, 20), 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_march_over_segments_equals_the_march_a_thread_a_ray(device, segments, res, levels, dtype):
    """segments threads a ray (kernels/march.py's *_segments) give march()'s samples bit for bit: random
    and degenerate rays (misses, zero-length intervals, rays shorter than a segment a sample), both
    capacity modes, a sparse and a nearly full grid."""
    gen = torch.Generator().manual_seed(segments * 7 + sum(res) + levels)
    for fraction in (0.25, 0.9):
        bits, table, _ = occupancy_grid(res, levels, device, gen, fraction)
        o, d = random_rays(600, gen, AABB, dtype)
        od, dd = degenerate_rays(AABB, dtype)
        o, d, aabb = torch.cat([o, od]).to(device), torch.cat([d, dd]).to(device), AABB.to(dtype).to(device)
        for step in (0.0173, 0.31):  # ~100 samples a ray, and fewer samples than segments
            one = march(o, d, aabb, bits, table, step)
            with ops.poisoned_outputs():
                seg = march(o, d, aabb, bits, table, step, segments=segments)
            assert int(one[3]) > 0 and int(seg[3]) == int(one[3])
            for a, b in zip(seg[:3], one[:3]):
                assert torch.equal(a, b)
            cap = max(1, int(one[3]) * 2 // 3)
            with cuda_syncs_raise(device.type == "cuda"):
                seg = march(o, d, aabb, bits, table, step, capacity=cap, segments=segments)
            ref = march(o, d, aabb, bits, table, step, capacity=cap)
            for a, b in zip(seg, ref):
                assert torch.equal(a, b)


def test_march_over_segments_leaves_rounds_to_the_march_a_thread_a_ray(device):
    """k_from / limit / with_resume are the rendering rounds' march: segments does not apply there."""
    gen = torch.Generator().manual_seed(5)
    bits, table, _ = occupancy_grid((8, 8, 8), 3, device, gen)
    o, d = random_rays(100, gen, AABB)
    o, d, aabb = o.to(device), d.to(device), AABB.to(device)
    a = march(o, d, aabb, bits, table, 0.02, limit=3, with_resume=True, segments=8)
    b = march(o, d, aabb, bits, table, 0.02, limit=3, with_resume=True)
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and len(a) == 5
