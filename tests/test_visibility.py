"""Visibility march kernel vs its twin, closed forms (slab, sphere), the head, and stop-gradient."""
import math

import pytest
import torch
from gridnerf.rays import ray_aabb_intersect
from gridnerf import ops
from gridnerf.density_grid import occupancy_from_density
from gridnerf.ops import head_inputs, visibility_march
from gridnerf.twins import (box_chord, box_exit, constant_chord_closed_form, head_forward_torch,
                                       head_inputs_torch, head_probe_torch, sphere_chord, visibility_march_torch)
from gridnerf.visibility import (Distiller, MarchGrid, VisibilityHead, distill_loss, evaluate_head,
                                 points_in_occupied, sample_directions)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True)


def random_case(n, res, dtype, device, gen, occ_res=None):
    dens = (torch.rand(*res, generator=gen, dtype=torch.float64) * 6.0).to(dtype).to(device)
    aabb = torch.tensor([[-1.0, -0.6, -1.3], [1.1, 0.7, 0.9]], dtype=dtype, device=device)
    x = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2.8 - 1.4).to(dtype).to(device)
    w = unit(torch.randn(n, 3, generator=gen, dtype=torch.float64)).to(dtype).to(device)
    occ = None
    if occ_res is not None:
        occ = (torch.rand(*occ_res, generator=gen) > 0.4).to(torch.uint8).to(device)
    return dens, aabb, x, w, occ


@pytest.mark.parametrize("n", [1, 7, 513])
@pytest.mark.parametrize("res,occ_res", [((2, 2, 2), None), ((5, 3, 7), (3, 2, 5)), ((17, 9, 12), (6, 5, 7)),
                                         ((17, 9, 12), (1, 1, 1))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("eps", [0.0, 1e-2])
def test_visibility_kernel_matches_twin(device, n, res, occ_res, dtype, eps):
    gen = torch.Generator().manual_seed(n * 13 + res[0])
    dens, aabb, x, w, occ = random_case(n, res, dtype, device, gen, occ_res)
    step = 0.037
    with ops.poisoned_outputs():
        vis, depth, samples = visibility_march(dens, aabb, x, w, step, occ, eps, return_samples=True)
    v_t, d_t, s_t = visibility_march_torch(dens, aabb, x, w, step, occ, eps)
    assert torch.isfinite(vis).all() and torch.isfinite(depth).all() and (samples >= 0).all()
    tol = 2e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(vis, v_t, atol=tol, rtol=tol)
    torch.testing.assert_close(depth, d_t, atol=tol * 4, rtol=tol)
    if device.type == "cpu":
        assert torch.equal(samples, s_t)
    else:  # FMA may move a midpoint across a cell face: allow a rare off-by-one
        assert (samples - s_t).abs().le(1).all()
    assert (vis >= 0).all() and (vis <= 1).all() and (depth >= 0).all()


def test_visibility_t_max_and_empty(device):
    gen = torch.Generator().manual_seed(2)
    dens, aabb, x, w, _ = random_case(64, (6, 6, 6), torch.float64, device, gen)
    t_max = torch.rand(64, generator=gen, dtype=torch.float64).to(device) * 1.5
    vis, depth = visibility_march(dens, aabb, x, w, 0.02, None, 0.0, t_max)
    v_t, d_t, _ = visibility_march_torch(dens, aabb, x, w, 0.02, None, 0.0, t_max)
    torch.testing.assert_close(vis, v_t, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(depth, d_t, atol=1e-12, rtol=1e-12)
    v0, d0 = visibility_march(dens, aabb, x[:0], w[:0], 0.02)
    assert v0.shape == (0,) and d0.shape == (0,)


def test_slab_closed_form(device):
    """Uniform density sigma filling a slab-shaped box: V = exp(-sigma L), D in closed form."""
    sigma = 2.5
    slab = torch.tensor([[-1.0, -1.0, -0.25], [1.0, 1.0, 0.25]], dtype=torch.float64, device=device)
    dens = torch.full((4, 4, 3), sigma, dtype=torch.float64, device=device)
    gen = torch.Generator().manual_seed(4)
    n = 400
    x = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2 - 1).to(device) * torch.tensor(
        [0.9, 0.9, 0.6], dtype=torch.float64, device=device)  # inside and outside the slab
    w = unit(torch.randn(n, 3, generator=gen, dtype=torch.float64)).to(device)
    step = 1e-3
    vis, depth = visibility_march(dens, slab, x, w, step, None, 0.0)
    t_in, t_out = box_chord(x, w, slab)
    v_c, d_c = constant_chord_closed_form(t_in, t_out, sigma)
    torch.testing.assert_close(vis, v_c, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(depth, d_c, atol=2e-6, rtol=0)
    # and the cut at t_max is the same closed form on [t_in, min(t_out, t_max)]
    t_max = torch.full((n,), 0.3, dtype=torch.float64, device=device)
    vis, depth = visibility_march(dens, slab, x, w, step, None, 0.0, t_max)
    v_c, d_c = constant_chord_closed_form(torch.minimum(t_in, t_max), torch.minimum(t_out, t_max), sigma)
    torch.testing.assert_close(vis, v_c, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(depth, d_c, atol=2e-6, rtol=0)


def sphere_grid(res, radius, sigma, device):
    """Constant density sigma in a sphere, sampled on a vertex grid over [-1, 1]^3 with a one-voxel
    linear ramp across the surface (the antialiased indicator: its chord integrals match the sharp one
    to second order in the voxel size)."""
    axis = torch.linspace(-1.0, 1.0, res, dtype=torch.float64)
    p = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1)
    h = 2.0 / (res - 1)
    sdf = torch.linalg.norm(p, dim=-1) - radius
    return (sigma * torch.clamp(0.5 - sdf / h, 0.0, 1.0)).to(device), h


@pytest.mark.parametrize("skip", [False, True])
def test_sphere_closed_form(device, skip):
    radius, sigma = 0.5, 3.0
    dens, h = sphere_grid(129, radius, sigma, device)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], dtype=torch.float64, device=device)
    gen = torch.Generator().manual_seed(6)
    n = 2000
    x = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 1.6 - 0.8).to(device)
    w = unit(torch.randn(n, 3, generator=gen, dtype=torch.float64)).to(device)
    step = 0.25 * h
    occ = occupancy_from_density(dens, 32, step) if skip else None
    vis, depth, samples = visibility_march(dens, aabb, x, w, step, occ, 0.0, return_samples=True)
    t_in, t_out = sphere_chord(x, w, (0.0, 0.0, 0.0), radius)
    v_c, d_c = constant_chord_closed_form(t_in, t_out, sigma)
    err_v = (vis - v_c).abs()
    err_d = (depth - d_c).abs()
    assert float(err_v.mean()) < 2e-3 and float(err_d.mean()) < 2e-3
    # Away from grazing chords and from starts inside the ramp, every ray is close.
    miss = torch.linalg.norm(torch.linalg.cross(x, w), dim=-1)  # closest approach to the centre
    clean = ((miss - radius).abs() > 2 * h) & ((torch.linalg.norm(x, dim=-1) - radius).abs() > 2 * h)
    assert float(clean.double().mean()) > 0.8
    assert float(err_v[clean].max()) < 0.01 and float(err_d[clean].max()) < 0.01
    if skip:  # skipping changes nothing but the work
        v_full, d_full, s_full = visibility_march(dens, aabb, x, w, step, None, 0.0, return_samples=True)
        torch.testing.assert_close(vis, v_full, atol=1e-12, rtol=0)
        torch.testing.assert_close(depth, d_full, atol=1e-12, rtol=0)
        assert float(samples.double().mean()) < 0.5 * float(s_full.double().mean())


def test_early_stop_close_to_full(device):
    dens, h = sphere_grid(33, 0.6, 40.0, device)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], dtype=torch.float32, device=device)
    gen = torch.Generator().manual_seed(8)
    x = (torch.rand(300, 3, generator=gen) * 2 - 1).to(device)
    w = unit(torch.randn(300, 3, generator=gen)).to(device)
    eps = 1e-4
    v0, d0, s0 = visibility_march(dens, aabb, x, w, 0.5 * h, None, 0.0, return_samples=True)
    v1, d1, s1 = visibility_march(dens, aabb, x, w, 0.5 * h, None, eps, return_samples=True)
    assert float((v1 - v0).abs().max()) <= eps and float((d1 - d0).abs().max()) <= eps * 2 * math.sqrt(3)
    assert int(s1.sum()) < int(s0.sum())


# ----------------------------------------------------------------------------------------- the head

def _sphere_scene_grid(res=48):
    from gridnerf.scenes.analytic import analytic_field

    f = analytic_field("sphere")
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    return MarchGrid.from_density_fn(f.density, aabb, res), aabb


def test_head_shapes_and_bounds():
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    head = VisibilityHead(aabb, resolution=5, feat_dim=3)
    for n in (1, 7):
        x = torch.rand(n, 3) * 2 - 1
        w = sample_directions(n, "cpu")
        v, d = head(x, w)
        assert v.shape == (n,) and d.shape == (n,)
        exit_ = ray_aabb_intersect(x, w, aabb)[1]
        assert (v > 0).all() and (v < 1).all() and (d >= 0).all() and (d <= exit_ + 1e-6).all()


def test_head_reaches_accuracy_on_tiny_scene():
    torch.manual_seed(0)
    grid, aabb = _sphere_scene_grid()
    head = VisibilityHead(aabb, resolution=16, feat_dim=8)
    gen = torch.Generator().manual_seed(1)
    dist = Distiller(head, grid=grid, batch=2048, uniform_fraction=1.0, refresh_every=0, generator=gen)
    for _ in range(400):
        dist.step()
    held = torch.Generator().manual_seed(99)
    x = points_in_occupied(grid.occupancy, aabb, 4000, held)
    w = sample_directions(4000, "cpu", held)
    stats = evaluate_head(head, grid, x, w)
    assert stats["mean_abs_v"] < 0.04, stats
    assert stats["median_abs_d_voxels"] < 1.0, stats


@pytest.mark.parametrize("probe", [0, 3])
def test_distillation_is_stop_gradient(probe):
    """A distillation step changes the head only: field parameters stay bit-identical, grads None
    (with the near-field probe too: it reads a detached copy of the density snapshot)."""
    from gridnerf.field import VoxelField

    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    field = VoxelField(aabb, resolution=9, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=1,
                       density_shift=1.0)
    before = {k: v.detach().clone() for k, v in field.state_dict().items()}
    head = VisibilityHead(aabb, resolution=5, feat_dim=4, probe_samples=probe)
    head_before = [p.detach().clone() for p in head.parameters()]
    dist = Distiller(head, field=field, grid_resolution=9, batch=256, refresh_every=1)
    # a rays batch too, built from the field's own render, with grad enabled on the field
    o = torch.tensor([[0.0, 0.0, 3.0]]).repeat(32, 1)
    d = unit(torch.tensor([[0.0, 0.0, -1.0]]) + 0.1 * torch.randn(32, 3))
    from gridnerf.render import render_rays

    out = render_rays(field, o, d, aabb, 0.05)
    for _ in range(3):
        dist.step((o, d, out.depth, out.opacity))
    loss = distill_loss(head, dist.grid, torch.rand(64, 3) * 2 - 1, sample_directions(64, "cpu"))[0]
    loss.backward()
    for k, v in field.state_dict().items():
        assert torch.equal(v, before[k]), k
    for p in field.parameters():
        assert p.grad is None
    assert any(not torch.equal(a, b) for a, b in zip(head.parameters(), head_before))


def test_probe_reads_the_density_snapshot_along_w(device):
    """probe(x, w)[:, k-1] = log(1 + sigma(x + k h w) h) with h = spacing * voxel; an affine density is
    reproduced exactly by the trilinear lookup, so the known answer is analytic."""
    gen = torch.Generator().manual_seed(5)
    aabb = torch.tensor([[-1.0, -0.5, -1.5], [1.0, 1.5, 0.5]], device=device)
    res = (9, 7, 11)
    axes = [torch.linspace(float(aabb[0, i]), float(aabb[1, i]), res[i], device=device) for i in range(3)]
    gx, gy, gz = torch.meshgrid(*axes, indexing="ij")

    def sigma(p):
        return 3.0 + 1.5 * p[..., 0] - 0.7 * p[..., 1] + 0.4 * p[..., 2]

    dens = sigma(torch.stack([gx, gy, gz], -1))
    head = VisibilityHead(aabb, resolution=4, feat_dim=2, probe_samples=5, probe_spacing=0.75).to(device)
    head.set_probe(dens)
    dens += 100.0  # set_probe copied it
    n = 300
    x = (aabb[0] + 0.2 + torch.rand(n, 3, generator=gen).to(device) * (aabb[1] - aabb[0] - 0.4)).contiguous()
    w = unit(torch.randn(n, 3, generator=gen)).to(device)
    h = 0.75 * min(float(aabb[1, i] - aabb[0, i]) / (res[i] - 1) for i in range(3))
    assert abs(float(head.probe_step) - h) < 1e-6
    got = head_probe_torch(head, x, w)
    kernel = head.inputs(x, w)[0][:, -5:]  # the kernel's probe columns
    assert got.shape == (n, 5)
    for k in range(1, 6):
        p = torch.minimum(torch.maximum(x + k * h * w, aabb[0]), aabb[1])
        want = torch.log1p(sigma(p).clamp(min=0) * h)
        torch.testing.assert_close(got[:, k - 1], want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(kernel[:, k - 1], want, rtol=1e-5, atol=1e-5)
    v, d = head(x, w)
    assert torch.isfinite(v).all() and torch.isfinite(d).all()


def test_probe_head_round_trips_through_its_file(tmp_path):
    """save_head/load_head keep the probe grid (whatever its shape) and so the head's answers; a head
    file from before the probe existed (no probe keys in its config) still loads."""
    import dataclasses

    from gridnerf.config import VisibilityConfig
    from gridnerf.visibility import head_from_config, load_head, save_head

    torch.manual_seed(3)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    vc = VisibilityConfig(resolution=6, feat_dim=3, hidden=16, probe_samples=4)
    head = head_from_config(vc, aabb)
    head.set_probe(torch.rand(13, 10, 8) * 5)
    save_head(head, vc, tmp_path / "v.pt")
    loaded = load_head(tmp_path / "v.pt", aabb)
    assert loaded.probe_density.shape == (13, 10, 8, 1)
    x, w = torch.rand(50, 3) * 2 - 1, sample_directions(50, "cpu")
    for a, b in zip(head(x, w), loaded(x, w)):
        assert torch.equal(a, b)

    old_vc = dataclasses.replace(vc, probe_samples=0)
    old = head_from_config(old_vc, aabb)
    state = {k: v for k, v in old.state_dict().items() if not k.startswith("probe_")}
    cfg = {k: v for k, v in dataclasses.asdict(old_vc).items() if not k.startswith("probe_")}
    torch.save({"format": "gridnerf-visibility", "version": 1, "head": state, "config": cfg, "extra": {}},
               tmp_path / "old.pt")
    legacy = load_head(tmp_path / "old.pt", aabb)
    assert legacy.probe_samples == 0
    for a, b in zip(old(x, w), legacy(x, w)):
        assert torch.equal(a, b)


# ----------------------------------------------------------------------------------------- the head's inputs kernel

HEAD_CASES = [  # feat_dim, probe_samples, dir_freqs, pos_freqs, latent grid resolution
    (8, 8, 4, 2, (6, 5, 7)),
    (5, 0, 0, 0, (2, 2, 2)),
    (5, 8, 1, 3, (4, 4, 4)),
    (8, 0, 4, 0, (9, 9, 9)),
    (8, 8, 0, 2, (3, 7, 2)),
]


def head_case(device, dtype, n, feat_dim=8, probe=8, dir_freqs=4, pos_freqs=2, res=(6, 5, 7), seed=0):
    """A head with a random latent grid [res, F] (not cubic unless res is) and a random probe snapshot (a few
    negative densities: the clamp), moved to device / dtype, and n queries: x over the box grown by 10% on
    each side (some outside), w unit."""
    gen = torch.Generator().manual_seed(seed + 31 * n + feat_dim)
    aabb = torch.tensor([[-1.0, -0.6, -1.3], [1.1, 0.7, 0.9]])
    head = VisibilityHead(aabb, resolution=res[0], feat_dim=feat_dim, hidden=16, layers=2, dir_freqs=dir_freqs,
                          pos_freqs=pos_freqs, probe_samples=probe, probe_spacing=0.8)
    head.grid = torch.nn.Parameter(torch.randn(*res, feat_dim, generator=gen))
    head.set_probe(torch.rand(9, 7, 11, generator=gen) * 6.0 - 0.3)
    head = head.to(device=device, dtype=dtype)
    ext = aabb[1] - aabb[0]
    x = aabb[0] - 0.1 * ext + torch.rand(n, 3, generator=gen, dtype=torch.float64) * 1.2 * ext
    w = unit(torch.randn(n, 3, generator=gen, dtype=torch.float64))
    return head, x.to(device=device, dtype=dtype), w.to(device=device, dtype=dtype)


def _tol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-10


@pytest.mark.parametrize("n", [1, 7, 1000])
@pytest.mark.parametrize("case", HEAD_CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_head_inputs_kernel_matches_twin(device, n, case, dtype):
    feat_dim, probe, dir_freqs, pos_freqs, res = case
    head, x, w = head_case(device, dtype, n, feat_dim, probe, dir_freqs, pos_freqs, res)
    with ops.poisoned_outputs():
        got, t_exit = head.inputs(x, w)
    want, t_want = head_inputs_torch(head, x, w)
    n_in = feat_dim + 3 * (1 + 2 * dir_freqs) + 3 * (1 + 2 * pos_freqs) + probe
    assert got.shape == want.shape == (n, n_in) and got.dtype == dtype
    assert torch.isfinite(got).all() and torch.isfinite(t_exit).all()
    tol = _tol(dtype)
    torch.testing.assert_close(got, want.detach(), atol=tol, rtol=tol)
    assert torch.equal(t_exit, t_want)
    assert got.requires_grad and not t_exit.requires_grad


@pytest.mark.parametrize("case", [HEAD_CASES[0], HEAD_CASES[1], HEAD_CASES[2]])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_head_inputs_grid_gradient_matches_twin(device, case, dtype):
    feat_dim, probe, dir_freqs, pos_freqs, res = case
    head, x, w = head_case(device, dtype, 777, feat_dim, probe, dir_freqs, pos_freqs, res, seed=1)
    x.requires_grad_(True)
    gen = torch.Generator().manual_seed(2)
    n_in = head.mlp[0].in_features
    r = torch.randn(777, n_in, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    with ops.poisoned_outputs():
        (head.inputs(x, w)[0] * r).sum().backward()
    got = head.grid.grad.clone()
    assert x.grad is None  # x, w and the probe carry no gradient
    head.grid.grad = None
    (head_inputs_torch(head, x.detach(), w)[0] * r).sum().backward()
    tol = _tol(dtype)
    torch.testing.assert_close(got, head.grid.grad, atol=10 * tol, rtol=tol)


def test_head_inputs_gradcheck(device):
    gen = torch.Generator().manual_seed(3)
    aabb = torch.tensor([[-1.0, -0.5, -0.8], [0.9, 0.6, 1.2]], dtype=torch.float64, device=device)
    grid = torch.randn(3, 2, 4, 2, generator=gen, dtype=torch.float64).to(device).requires_grad_(True)
    x = (torch.rand(5, 3, generator=gen, dtype=torch.float64) * 2 - 1).to(device)
    w = unit(torch.randn(5, 3, generator=gen, dtype=torch.float64)).to(device)
    probe = torch.rand(4, 3, 5, generator=gen, dtype=torch.float64).to(device)
    step = torch.full((), 0.1, dtype=torch.float64, device=device)
    voxel = (aabb[1] - aabb[0]) / torch.tensor([3.0, 2.0, 4.0], dtype=torch.float64, device=device)

    def f(g):
        return head_inputs(g, x, w, aabb, 1, 2, 2, probe, step, voxel)[0]

    assert torch.autograd.gradcheck(f, (grid,), eps=1e-6, atol=1e-8)


def test_head_inputs_degenerate_directions_match_twin(device):
    """t_exit follows ray_aabb_intersect's rules exactly: axis-aligned w (zero components, signed zeros), points
    on the faces, edges and corners, outside the box (in and out of the slabs of w's zero components), w = 0 and
    non-finite points; the other columns match the twin wherever x is finite."""
    aabb = torch.tensor([[-1.0, -0.5, -0.8], [0.9, 0.6, 1.2]])
    lo, hi = aabb[0].tolist(), aabb[1].tolist()
    mid = [0.5 * (a + b) for a, b in zip(lo, hi)]
    pts = [mid, lo, hi, [lo[0], mid[1], mid[2]], [hi[0], mid[1], mid[2]], [mid[0], lo[1], mid[2]],
           [mid[0], hi[1], mid[2]], [mid[0], mid[1], lo[2]], [mid[0], mid[1], hi[2]], [lo[0], hi[1], mid[2]],
           [hi[0], lo[1], hi[2]], [lo[0] - 0.3, mid[1], mid[2]], [hi[0] + 0.2, mid[1], mid[2]],
           [mid[0], hi[1] + 0.1, mid[2]], [lo[0] - 0.5, lo[1] - 0.5, lo[2] - 0.5], [hi[0] + 2, hi[1] + 2, hi[2] + 2],
           [mid[0], mid[1], lo[2] - 1.0], [float("nan"), mid[1], mid[2]], [float("inf"), mid[1], mid[2]]]
    s = math.sqrt(0.5)
    dirs = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [s, s, 0], [-s, 0, s],
            [0, -s, -s], [-0.0, 1, -0.0], [0.6, -0.0, 0.8], [0, 0, 0], [-0.0, -0.0, -0.0], [0.48, 0.6, 0.64]]
    p = torch.tensor(pts).repeat_interleave(len(dirs), 0)
    d = torch.tensor(dirs).repeat(len(pts), 1)
    for dtype in (torch.float32, torch.float64):
        head = VisibilityHead(aabb, resolution=5, feat_dim=3, probe_samples=4)
        head.set_probe(torch.rand(6, 5, 7, generator=torch.Generator().manual_seed(4)) * 3)
        head = head.to(device=device, dtype=dtype)
        x, w = p.to(device=device, dtype=dtype), d.to(device=device, dtype=dtype)
        with ops.poisoned_outputs():
            got, t_exit = head.inputs(x, w)
        want, t_want = head_inputs_torch(head, x, w)
        assert torch.equal(t_exit, t_want)
        assert torch.equal(t_want, box_exit(x, w, head.aabb))
        assert (t_exit[torch.isnan(x).any(-1) | (w == 0).all(-1)] == 0).all()
        finite = torch.isfinite(x).all(-1)
        tol = _tol(dtype)
        torch.testing.assert_close(got[finite], want[finite].detach(), atol=tol, rtol=tol)
    # the head's own bound 0 <= D <= t_exit holds on these too (a NaN point gives NaN, as it always did)
    v, dd = head(x, w)
    assert ((dd >= 0) & (dd <= t_exit))[finite].all() and torch.isfinite(v[finite]).all()


def test_head_inputs_empty_and_types(device):
    head, x, w = head_case(device, torch.float32, 4)
    got, t_exit = head.inputs(x[:0], w[:0])
    assert got.shape == (0, head.mlp[0].in_features) and t_exit.shape == (0,)
    with pytest.raises(TypeError):
        head_inputs(head.grid, x.double(), w.double(), head.aabb, 4, 2)
    with pytest.raises(ValueError):
        head_inputs(head.grid, x, w, head.aabb, 4, 2, probe_samples=3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("probe", [0, 8])
def test_head_forward_matches_twin_forward(device, dtype, probe):
    """VisibilityHead.forward (the kernel's inputs) = the MLP on the twin's inputs; the same with float64
    queries into a float32 head (cast to the head's dtype, answered in the query's)."""
    head, x, w = head_case(device, dtype, 513, probe=probe, res=(5, 5, 5))
    torch.nn.init.normal_(head.mlp[0].weight, std=0.5)  # inputs that matter
    tol = _tol(dtype)
    for a, b in zip(head(x, w), head_forward_torch(head, x, w)):
        assert a.dtype == dtype
        torch.testing.assert_close(a, b, atol=tol, rtol=tol)
    if dtype == torch.float32:
        for a, b in zip(head(x.double(), w.double()), head_forward_torch(head, x.double(), w.double())):
            assert a.dtype == torch.float64
            torch.testing.assert_close(a, b, atol=tol, rtol=tol)
