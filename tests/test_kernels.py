"""Each Warp kernel against its PyTorch twin: forward values, gradients and poisoned outputs."""
import math

import pytest
import torch

from gridnerf import ops
from gridnerf import twins


def random_grid(res, feats, dtype, device, gen):
    return (torch.rand(*res, feats, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype).to(device)


def random_coords(n, res, dtype, device, gen, margin=0.3):
    """Coordinates spanning the grid and a little beyond it (clamping is part of the contract)."""
    lo = -margin
    hi = torch.tensor(res, dtype=torch.float64) - 1 + margin
    u = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return (lo + u * (hi - lo)).to(dtype).to(device)


@pytest.mark.parametrize("n", [1, 7, 1000])
@pytest.mark.parametrize("res,feats", [((2, 2, 2), 1), ((5, 3, 7), 4), ((9, 9, 9), 16)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trilinear_matches_twin(device, n, res, feats, dtype):
    gen = torch.Generator().manual_seed(n * 31 + feats)
    grid = random_grid(res, feats, dtype, device, gen).requires_grad_(True)
    coords = random_coords(n, res, dtype, device, gen)
    with ops.poisoned_outputs():
        out = ops.trilinear(grid, coords)
    ref = twins.trilinear_torch(grid, coords)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)
    g_out = torch.randn(out.shape, generator=gen, dtype=torch.float64).to(dtype).to(device)
    (g_k,) = torch.autograd.grad(out, grid, g_out)
    (g_t,) = torch.autograd.grad(ref, grid, g_out)
    torch.testing.assert_close(g_k, g_t, atol=tol * 10, rtol=tol * 10)


def test_trilinear_reproduces_affine_xyz_field(device):
    """f = a + b.x + c.y + d.z + e.xyz is trilinear, so interpolation must be exact."""
    res = (6, 5, 4)
    a, b, c, d, e = 0.3, -1.2, 0.7, 2.1, 0.45
    axes = [torch.arange(r, dtype=torch.float64) for r in res]
    x, y, z = torch.meshgrid(*axes, indexing="ij")
    grid = (a + b * x + c * y + d * z + e * x * y * z)[..., None].to(device)
    gen = torch.Generator().manual_seed(3)
    coords = random_coords(500, res, torch.float64, device, gen, margin=0.0)
    out = ops.trilinear(grid, coords)[:, 0]
    px, py, pz = coords.unbind(-1)
    torch.testing.assert_close(out, a + b * px + c * py + d * pz + e * px * py * pz, atol=1e-12, rtol=0)


def test_trilinear_backward_with_zero_gradients(device):
    """Zero gradients are skipped (the sample buffer's unused slots, copies of one point): the gradient still
    equals the twin's with zero rows, single zero entries and a block of duplicate points."""
    gen = torch.Generator().manual_seed(8)
    res = (5, 6, 4)
    grid = random_grid(res, 4, torch.float64, device, gen).requires_grad_(True)
    coords = torch.cat([random_coords(300, res, torch.float64, device, gen),
                        torch.full((200, 3), 1.3, dtype=torch.float64, device=device)])
    g_out = torch.randn(500, 4, generator=gen, dtype=torch.float64).to(device)
    g_out[300:] = 0.0
    g_out[:100, 1] = 0.0
    (g_k,) = torch.autograd.grad(ops.trilinear(grid, coords), grid, g_out)
    (g_t,) = torch.autograd.grad(twins.trilinear_torch(grid, coords), grid, g_out)
    torch.testing.assert_close(g_k, g_t, atol=1e-12, rtol=1e-12)
    assert int((g_k != 0).sum()) > grid.numel() // 2


def test_trilinear_gradcheck_float64(device):
    gen = torch.Generator().manual_seed(5)
    grid = random_grid((3, 4, 2), 2, torch.float64, device, gen).requires_grad_(True)
    coords = random_coords(6, (3, 4, 2), torch.float64, device, gen)
    assert torch.autograd.gradcheck(lambda g: ops.trilinear(g, coords), (grid,))


def random_packed(n_rays, max_samples, dtype, device, gen, empty_rays=True):
    """Packed samples sorted by ray: realistic densities, strictly increasing t per ray."""
    lo = 0 if empty_rays else 1
    counts = torch.randint(lo, max_samples + 1, (n_rays,), generator=gen)
    ray_idx = torch.repeat_interleave(torch.arange(n_rays), counts)
    s = int(counts.sum())
    delta = 0.01 + 0.05 * torch.rand(s, generator=gen, dtype=torch.float64)
    t_end = torch.zeros(s, dtype=torch.float64)
    start = 0
    for c in counts.tolist():
        t_end[start:start + c] = 2.0 + torch.cumsum(delta[start:start + c], 0)
        start += c
    t_start = t_end - delta
    sigma = torch.rand(s, generator=gen, dtype=torch.float64) ** 2 * 40
    rgb = torch.rand(s, 3, generator=gen, dtype=torch.float64)
    cast = lambda t: t.to(dtype).to(device)
    return cast(sigma), cast(rgb), cast(t_start), cast(t_end), ray_idx.to(device)


@pytest.mark.parametrize("n_rays,max_samples", [(1, 1), (1, 300), (13, 17), (257, 64)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("with_background", [False, True])
def test_composite_matches_twin(device, n_rays, max_samples, dtype, with_background):
    gen = torch.Generator().manual_seed(n_rays * 7 + max_samples)
    sigma, rgb, t0, t1, ray_idx = random_packed(n_rays, max_samples, dtype, device, gen)
    sigma.requires_grad_(True)
    rgb.requires_grad_(True)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=dtype, device=device) if with_background else None
    with ops.poisoned_outputs():
        out = ops.composite(sigma, rgb, t0, t1, ray_idx, n_rays, bg)
    ref = twins.composite_torch(sigma, rgb, t0, t1, ray_idx, n_rays, bg)
    tol = 2e-6 if dtype == torch.float32 else 1e-12
    for a, b in zip(out, ref):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=tol, rtol=tol)
    grads_out = [torch.randn(t.shape, generator=gen, dtype=torch.float64).to(dtype).to(device) for t in out]
    with ops.poisoned_outputs():  # the backward kernel's gradient buffers start as NaN too
        g_k = torch.autograd.grad(out, (sigma, rgb), grads_out)
    g_t = torch.autograd.grad(ref, (sigma, rgb), grads_out)
    gtol = 5e-5 if dtype == torch.float32 else 1e-10
    for a, b in zip(g_k, g_t):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=gtol, rtol=gtol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_composite_ignores_trailing_padding(device, dtype):
    """Samples of ray index >= n_rays at the end (a training buffer's padding) change no output and get
    exactly zero gradients, while the real samples' gradients equal the twin's on the unpadded batch."""
    gen = torch.Generator().manual_seed(21)
    n_rays = 37
    sigma, rgb, t0, t1, ray_idx = random_packed(n_rays, 20, dtype, device, gen)
    pad = 500
    cast = lambda t: t.to(dtype).to(device)
    sigma_p = torch.cat([sigma, cast(torch.rand(pad, generator=gen, dtype=torch.float64) * 30)]).requires_grad_(True)
    rgb_p = torch.cat([rgb, cast(torch.rand(pad, 3, generator=gen, dtype=torch.float64))]).requires_grad_(True)
    t0_p = torch.cat([t0, cast(torch.zeros(pad))])
    t1_p = torch.cat([t1, cast(torch.rand(pad, generator=gen, dtype=torch.float64))])  # even non-empty padding
    idx_p = torch.cat([ray_idx, torch.full((pad,), n_rays, dtype=ray_idx.dtype, device=device)])
    with ops.poisoned_outputs():
        out = ops.composite(sigma_p, rgb_p, t0_p, t1_p, idx_p, n_rays)
    sigma.requires_grad_(True)
    rgb.requires_grad_(True)
    ref = twins.composite_torch(sigma, rgb, t0, t1, ray_idx, n_rays)
    tol = 2e-6 if dtype == torch.float32 else 1e-12
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, atol=tol, rtol=tol)
    grads_out = [torch.randn(t.shape, generator=gen, dtype=torch.float64).to(dtype).to(device) for t in out]
    with ops.poisoned_outputs():  # padding's gradients must be written (as zeros), not left unwritten
        g_k = torch.autograd.grad(out, (sigma_p, rgb_p), grads_out)
    g_t = torch.autograd.grad(ref, (sigma, rgb), grads_out)
    s = sigma.shape[0]
    for a, b in zip(g_k, g_t):
        assert torch.equal(a[s:], torch.zeros_like(a[s:]))
        torch.testing.assert_close(a[:s], b, atol=5e-5 if dtype == torch.float32 else 1e-10, rtol=1e-4)


def test_composite_gradcheck_float64(device):
    gen = torch.Generator().manual_seed(11)
    sigma, rgb, t0, t1, ray_idx = random_packed(4, 6, torch.float64, device, gen, empty_rays=False)
    sigma.requires_grad_(True)
    rgb.requires_grad_(True)
    bg = torch.tensor([0.1, 0.4, 0.8], dtype=torch.float64, device=device)
    fn = lambda s, c: ops.composite(s, c, t0, t1, ray_idx, 4, bg)
    assert torch.autograd.gradcheck(fn, (sigma, rgb))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_constant_density_opacity_closed_form(device, dtype):
    """Constant sigma over length L gives opacity 1 - exp(-sigma L), however it is cut into samples."""
    sigma_value, length = 1.7, 1.3
    n_rays = 4
    counts = [1, 3, 64, 1000]
    idx, t0, t1 = [], [], []
    for r, k in enumerate(counts):
        edges = torch.linspace(0.5, 0.5 + length, k + 1, dtype=torch.float64)
        idx.append(torch.full((k,), r))
        t0.append(edges[:-1])
        t1.append(edges[1:])
    idx, t0, t1 = torch.cat(idx).to(device), torch.cat(t0).to(dtype).to(device), torch.cat(t1).to(dtype).to(device)
    sigma = torch.full_like(t0, sigma_value)
    rgb = torch.rand(t0.shape[0], 3, dtype=dtype, device=device)
    _, opacity, depth = ops.composite(sigma, rgb, t0, t1, idx, n_rays)
    exact = torch.full((n_rays,), 1 - math.exp(-sigma_value * length), dtype=torch.float64)
    # The float32 interval ends themselves carry rounding: check against the lengths actually given...
    lengths = torch.zeros(n_rays, dtype=torch.float64).index_add(0, idx.cpu(), (t1 - t0).double().cpu())
    given = 1 - torch.exp(-sigma_value * lengths)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(opacity.cpu().double(), given, atol=tol, rtol=0)
    # ...and against the closed form within what float32 interval ends allow.
    torch.testing.assert_close(opacity.cpu().double(), exact, atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)


def test_ray_without_samples_gives_background(device):
    gen = torch.Generator().manual_seed(2)
    sigma, rgb, t0, t1, ray_idx = random_packed(3, 5, torch.float32, device, gen, empty_rays=False)
    ray_idx = ray_idx + 1  # ray 0 has no samples now
    bg = torch.tensor([0.3, 0.6, 0.1], device=device)
    out, opacity, depth = ops.composite(sigma, rgb, t0, t1, ray_idx, 5, bg)
    torch.testing.assert_close(out[0], bg)
    torch.testing.assert_close(out[4], bg)
    assert opacity[0] == 0 and depth[0] == 0 and opacity[4] == 0


def test_launch_cache_repacks_only_changed_scalars():
    """ops.launch keeps a recorded command per kernel and argument types: a scalar equal to the last one
    is not packed again, but a zero of the other sign (or another type) is."""
    import warp as wp

    from gridnerf.ops.launch import same_scalar

    assert same_scalar(3, 3) and not same_scalar(3, 4) and not same_scalar(1, 1.0)
    assert same_scalar(0.5, 0.5) and not same_scalar(0.0, -0.0)
    assert same_scalar(wp.float32(0.25), wp.float32(0.25)) and not same_scalar(wp.float32(0.0), wp.float32(-0.0))
    assert not same_scalar(wp.float32(0.25), wp.float64(0.25))


def test_launch_cache_is_per_thread():
    """Two threads launching the same kernel with their own tensors each get their own result: a recorded
    command is re-pointed before each launch, so the cache must not be shared between threads."""
    import importlib
    import sys
    import threading

    launch_module = importlib.import_module("gridnerf.ops.launch")  # (gridnerf.ops.launch is also a function)

    gen = torch.Generator().manual_seed(4)
    grids = [random_grid((4, 4, 4), 3, torch.float32, "cpu", gen) for _ in range(2)]
    coords = [random_coords(257, (4, 4, 4), torch.float32, "cpu", gen) for _ in range(2)]
    expected = [twins.trilinear_torch(g, c) for g, c in zip(grids, coords)]
    ops.trilinear(grids[0], coords[0])  # the module loads once, before the threads
    errors, caches = [], []
    start = threading.Barrier(2)

    def work(k):
        start.wait()
        for _ in range(100):
            out = ops.trilinear(grids[k], coords[k])
            if not torch.allclose(out, expected[k], atol=1e-6):
                errors.append(k)
        caches.append(launch_module._launches())

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # interleave the threads inside launches (a shared cache then fails now and then)
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors
    assert len(caches) == 2 and caches[0] is not caches[1]
