"""Relighting: lights, normals, head-vs-march shadows, and the relightable procedural scenes."""
import math

import numpy as np
import pytest
import torch
from gridnerf.scenes.analytic import analytic_field, fibonacci_sphere, look_at
from gridnerf.rays import camera_rays
from gridnerf.errors import GridNerfError
from gridnerf.metrics import psnr
from gridnerf.relight import (density_normals, directional_light, head_visibility, load_env_map,
                              march_visibility, parse_light, read_hdr, relight_view)
from gridnerf.render import render_rays
from gridnerf.visibility import Distiller, MarchGrid, VisibilityHead

AABB = torch.tensor([[-1.0] * 3, [1.0] * 3])


def test_parse_light():
    light = parse_light("dir:0,0")
    torch.testing.assert_close(light.direction, torch.tensor([0.0, 0.0, 1.0]))
    light = parse_light("dir:90,90", intensity=2.0)
    torch.testing.assert_close(light.direction, torch.tensor([0.0, 1.0, 0.0]), atol=1e-6, rtol=0)
    assert light.intensity.tolist() == [2.0, 2.0, 2.0]
    assert parse_light("point:1,2,3").position.tolist() == [1.0, 2.0, 3.0]
    for bad in ("dir:1", "sun:1,2", "point:a,b,c", "env:"):
        with pytest.raises(GridNerfError):
            parse_light(bad)


def _write_flat_hdr(path, rgb):
    h, w = rgb.shape[:2]
    m = rgb.max(-1)
    e = np.where(m > 0, np.ceil(np.log2(np.maximum(m, 1e-30))), 0).astype(np.int32)
    mant = np.where(m[..., None] > 0, rgb / np.ldexp(1.0, e)[..., None] * 256.0, 0)
    rgbe = np.concatenate([np.clip(mant, 0, 255).astype(np.uint8),
                           np.where(m > 0, e + 128, 0).astype(np.uint8)[..., None]], -1)
    with open(path, "wb") as f:
        f.write(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode())
        f.write(rgbe.tobytes())


def test_env_map_hdr_and_png(tmp_path):
    rgb = np.zeros((8, 16, 3), dtype=np.float32)
    rgb[:4] = [2.0, 1.0, 0.5]  # bright upper hemisphere
    _write_flat_hdr(tmp_path / "sky.hdr", rgb)
    back = read_hdr(tmp_path / "sky.hdr")
    np.testing.assert_allclose(back, rgb, rtol=1e-2, atol=1e-6)
    light = load_env_map(tmp_path / "sky.hdr", n_samples=200)
    up = light.env_dirs[:, 2] > 0.05
    assert (light.env_radiance[up, 0] > 0).all() and (light.env_radiance[light.env_dirs[:, 2] < -0.05] == 0).all()
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "sky.png", (np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    assert parse_light(f"env:{tmp_path / 'sky.png'}", env_samples=32).env_dirs.shape == (32, 3)


def test_density_normals_of_sphere_point_outwards():
    f = analytic_field("sphere")
    d = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    x = 0.5 * d
    n = density_normals(f.density, x, 1e-2)
    assert float((n * d).sum(-1).min()) > 0.999


def _views(n, res):
    focal = 0.5 * res / math.tan(math.radians(22.5))
    c2w = look_at(fibonacci_sphere(n, 3.2)).float()
    intr = torch.tensor([focal, focal, res / 2, res / 2])
    return c2w, intr


def test_head_shadows_match_march_on_tiny_scene():
    """The head distilled from a density grid shades like brute-force marching of that grid."""
    torch.manual_seed(0)
    f = analytic_field("spheres")
    grid = MarchGrid.from_density_fn(f.density, AABB, 48)
    res = 40
    c2w, intr = _views(6, res)
    rays = [camera_rays(c2w[k], intr, res, res) for k in range(6)]
    o = torch.cat([r[0] for r in rays])
    d = torch.cat([r[1] for r in rays])
    step = 2.0 / 128
    out = render_rays(f, o, d, AABB, step)
    head = VisibilityHead(AABB, resolution=24, feat_dim=8)
    gen = torch.Generator().manual_seed(3)
    dist = Distiller(head, grid=grid, batch=2048, uniform_fraction=0.3, refresh_every=0, generator=gen)
    for _ in range(300):
        idx = torch.randint(0, o.shape[0], (2048,), generator=gen)
        dist.step((o[idx], d[idx], out.depth[idx], out.opacity[idx]))
    h = 2 * grid.step
    kw = dict(normal_h=h, bias=2 * h, ambient=0.15, background=torch.ones(3))
    light = directional_light(45.0, 30.0)
    scores = []
    for k in range(2):
        march = relight_view(f, c2w[k], intr, res, res, AABB, step, light, march_visibility(grid), **kw)
        fast = relight_view(f, c2w[k], intr, res, res, AABB, step, light, head_visibility(head), **kw)
        scores.append(float(psnr(fast, march)))
    unlit = relight_view(f, c2w[0], intr, res, res, AABB, step, light, lambda x, w, t=None: (torch.ones(
        x.shape[0]), torch.zeros(x.shape[0])), **kw)
    assert float(psnr(unlit, march)) < 45.0  # there are shadows to get right
    assert min(scores) >= 30.0, scores


def test_point_and_env_lights_render():
    """A point light: linear in its intensity (ambient 0), the sphere dark when the light sits behind it
    and lit when it sits at the camera; one bounce only adds light."""
    torch.manual_seed(0)
    f = analytic_field("sphere")
    grid = MarchGrid.from_density_fn(f.density, AABB, 24)
    c2w, intr = _views(1, 16)
    kw = dict(normal_h=0.05, bias=0.1, ambient=0.0)

    def view(light, **extra):
        return relight_view(f, c2w[0], intr, 16, 16, AABB, 0.02, light, march_visibility(grid), **kw, **extra)

    img = view(parse_light("point:0,0,2", 4.0))
    assert img.shape == (16, 16, 3) and torch.isfinite(img).all() and img.max() > 0.05
    torch.testing.assert_close(view(parse_light("point:0,0,2", 8.0)), (2 * img).clamp(0, 1), rtol=0, atol=1e-6)
    cam = ",".join(f"{v:.4f}" for v in c2w[0, :3, 3].tolist())
    behind = ",".join(f"{-v:.4f}" for v in c2w[0, :3, 3].tolist())
    assert view(parse_light(f"point:{cam}", 4.0)).max() > 0.05 and view(parse_light(f"point:{behind}", 4.0)).max() == 0
    light = directional_light(30.0, 10.0)
    direct, bounce = view(light), view(light, indirect_samples=2)
    assert torch.isfinite(bounce).all() and (bounce >= direct - 1e-6).all() and (bounce > direct + 1e-3).any()
