"""The accelerated render path against the dense reference on the same field and samples."""
import pytest
import torch

from gridnerf import ops

from gridnerf.rays import ray_aabb_intersect
from gridnerf.field import VoxelField
from gridnerf.reference import render_rays_dense
from gridnerf.render import render_rays


def random_rays(n, gen, device, dtype=torch.float32):
    """Rays from a shell around the unit box towards points inside it, some missing it."""
    o = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    o = 3.0 * o / o.norm(dim=-1, keepdim=True)
    target = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 1.4
    d = target - o
    d = d / d.norm(dim=-1, keepdim=True)
    return o.to(dtype).to(device), d.to(dtype).to(device)


def count_queries(field, sizes: list) -> None:
    """From now on, field.query appends the size of each query to `sizes`."""
    query = field.query

    def counting_query(x, dirs):
        sizes.append(x.shape[0])
        return query(x, dirs)

    field.query = counting_query


@pytest.mark.parametrize("plain_reference", [False, True])
def test_accelerated_equals_reference_fp32(device, plain_reference, monkeypatch):
    """plain_reference: the dense reference runs the field's lookups through their PyTorch twins too
    (ops.torch_twins), so no Warp kernel is shared between the two renders."""
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=device)
    field = VoxelField(aabb, resolution=(17, 12, 9), feat_dim=8, hidden=32, geo_feat_dim=7, sh_degree=2,
                       density_shift=0.0, init_scale=1.0).to(device)
    o, d = random_rays(300, gen, device)
    bg = torch.tensor([1.0, 1.0, 1.0], device=device)
    step = 2 * 3 ** 0.5 / 128
    with torch.no_grad():
        fast = render_rays(field, o, d, aabb, step, bg)
        if plain_reference:
            def no_warp(*args, **kwargs):
                raise AssertionError("a Warp kernel ran inside ops.torch_twins()")

            with monkeypatch.context() as m, ops.torch_twins():
                m.setattr(ops, "launch", no_warp)
                ref = render_rays_dense(field, o, d, aabb, step, bg)
        else:
            ref = render_rays_dense(field, o, d, aabb, step, bg)
    for name in ("rgb", "opacity", "depth"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert torch.isfinite(a).all()
        assert (a - b).abs().max() <= 1e-5, name
    assert torch.equal(fast.samples_per_ray, ref.samples_per_ray)
    # Some rays really are opaque-ish and some miss, so the comparison covers both regimes.
    near, far = ray_aabb_intersect(o, d, aabb)
    assert (far <= near).any() and (fast.opacity > 0.5).any()
    miss = far <= near
    torch.testing.assert_close(fast.rgb[miss], bg.expand(int(miss.sum()), 3))
    assert (fast.opacity[miss] == 0).all()


def test_field_gradients_flow_through_render(device):
    torch.manual_seed(1)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=device)
    field = VoxelField(aabb, resolution=8, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=1).to(device)
    gen = torch.Generator().manual_seed(1)
    o, d = random_rays(64, gen, device)
    out = render_rays(field, o, d, aabb, 0.05, torch.ones(3, device=device))
    out.rgb.sum().backward()
    assert torch.isfinite(field.grid.grad).all() and field.grid.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in field.color_net.parameters())


def test_dense_reference_bounds_samples_per_chunk(device):
    """max_samples splits the rays so no field query exceeds it, and the image does not change."""
    torch.manual_seed(2)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=device)
    field = VoxelField(aabb, resolution=9, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=1,
                       density_shift=0.0, init_scale=1.0).to(device)
    o, d = random_rays(97, torch.Generator().manual_seed(2), device)
    step = 2 * 3 ** 0.5 / 64
    sizes = []
    with torch.no_grad():
        whole = render_rays_dense(field, o, d, aabb, step, torch.ones(3, device=device))
        count_queries(field, sizes)
        split = render_rays_dense(field, o, d, aabb, step, torch.ones(3, device=device), max_samples=1000)
    assert len(sizes) > 1 and max(sizes) <= 1000
    for name in ("rgb", "opacity", "depth", "samples_per_ray"):
        torch.testing.assert_close(getattr(split, name), getattr(whole, name), rtol=0, atol=1e-6)


def test_dense_paths_query_only_live_samples_and_render_the_same(device):
    """uniform_samples gives every ray the longest ray's slot count; both uniform renderers drop the dead
    slots before the field query, and the image equals compositing every slot (float64)."""
    from gridnerf.sampling import live_samples, uniform_samples
    from gridnerf.twins import composite_torch

    torch.manual_seed(3)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=device, dtype=torch.float64)
    field = VoxelField(aabb, resolution=9, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=1,
                       density_shift=0.0, init_scale=1.0).to(device).double()
    o, d = random_rays(200, torch.Generator().manual_seed(3), device, torch.float64)
    step = 2 * 3 ** 0.5 / 64
    bg = torch.ones(3, device=device, dtype=torch.float64)
    ray_idx, t0, t1 = uniform_samples(o, d, aabb, step)
    live = t1 > t0
    assert (~live).sum() > 0.2 * live.numel()  # the padding is real
    kept = live_samples(ray_idx, t0, t1)
    assert torch.equal(kept[0], ray_idx[live]) and torch.equal(kept[1], t0[live]) and torch.equal(kept[2], t1[live])
    sizes = []
    with torch.no_grad():
        mid = 0.5 * (t0 + t1)
        sigma, rgb = field.query(o[ray_idx] + mid[:, None] * d[ray_idx], d[ray_idx])
        every_slot = composite_torch(sigma, rgb, t0, t1, ray_idx, o.shape[0], bg)
        count_queries(field, sizes)
        dense = render_rays_dense(field, o, d, aabb, step, bg)
        fast = render_rays(field, o, d, aabb, step, bg)
    assert sizes == [int(live.sum())] * 2
    for out in (dense, fast):
        for a, b in zip((out.rgb, out.opacity, out.depth), every_slot):
            torch.testing.assert_close(a, b, rtol=0.0, atol=1e-12)
