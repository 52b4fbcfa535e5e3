"""Lens distortion: forward models against closed forms (and OpenCV where installed), Newton inverses to
round-off, rays of distorted cameras and their zero-distortion limit (rays.pixel_rays)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gridnerf.distortion import (DirectionCache, camera_directions, coeffs_from_transforms, distort,
                                 distorted_pixel_rays, fisheye_theta, project_distorted, undistort)
from gridnerf.errors import DataError
from gridnerf.rays import pixel_rays

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
W, H = 4032, 3024
LENSES = {  # (fx, fy, cx, cy, coeffs): a phone-like pinhole lens and a GoPro-like fisheye (corners ~106 deg)
    "OPENCV": (3260.5, 3258.25, 2011.5, 1515.75, [-0.12, 0.08, 1e-3, -5e-4, -0.02]),
    "OPENCV_FISHEYE": (1300.25, 1299.5, 2016.5, 1511.5, [0.05, -0.01, 0.003, -0.0005]),
}


def random_c2w(n: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.linalg.det(q).sign()[:, None, None]  # proper rotations
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3], c2w[:, :3, 3] = q, torch.randn(n, 3, generator=gen, dtype=torch.float64) * 3
    return c2w.to(dtype)


def pixels(n: int, gen: torch.Generator, dtype=torch.float64):
    """n pixel positions over the whole image, its four corners included."""
    u = torch.rand(n, generator=gen, dtype=torch.float64) * W
    v = torch.rand(n, generator=gen, dtype=torch.float64) * H
    u[:4], v[:4] = torch.tensor([0.0, W, 0.0, W]), torch.tensor([0.0, 0.0, H, H])
    return u.to(dtype), v.to(dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("model, coeffs", [("PINHOLE", None), ("OPENCV", [0.0] * 4), ("OPENCV", [0.0] * 5)])
def test_zero_distortion_is_pixel_rays(device, dtype, model, coeffs):
    gen = torch.Generator().manual_seed(0)
    n = 500
    c2w = random_c2w(n, gen, dtype).to(device)
    intr = torch.stack([torch.full((n,), 3260.5), torch.full((n,), 3258.25), torch.rand(n, generator=gen) * 50 + 1990,
                        torch.rand(n, generator=gen) * 50 + 1490], -1).to(device)
    u, v = (t.to(device) for t in pixels(n, gen, dtype))
    o_ref, d_ref = pixel_rays(c2w, intr, u, v)
    c = None if coeffs is None else torch.tensor(coeffs, device=device)
    o, d = distorted_pixel_rays(c2w, *intr.unbind(-1), model, c, u, v)
    assert d.dtype == dtype and torch.equal(o, o_ref) and torch.equal(d, d_ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("model", list(LENSES))
def test_round_trip_pixels_float64(device, model):
    """pixel -> ray (inverse model) -> point on the ray -> pixel (forward model), to 1e-5 px, corners included;
    and ray -> pixel -> ray for rays drawn at random inside the field of view."""
    fx, fy, cx, cy, coeffs = LENSES[model]
    gen = torch.Generator().manual_seed(1)
    n = 20000
    c2w = random_c2w(1, gen)[0].to(device)
    u, v = (t.to(device) for t in pixels(n, gen))
    k = torch.tensor(coeffs, dtype=torch.float64, device=device)
    o, d = distorted_pixel_rays(c2w.expand(n, 4, 4), fx, fy, cx, cy, model, k, u, v)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(n, dtype=torch.float64, device=device))
    t = torch.rand(n, generator=gen, dtype=torch.float64).to(device) * 10 + 0.1
    depth, u2, v2 = project_distorted(o + t[:, None] * d, c2w, fx, fy, cx, cy, model, k)
    err = torch.maximum((u2 - u).abs(), (v2 - v).abs()).max().item()
    assert err <= 1e-5, f"{model}: {err} px"
    if model == "OPENCV_FISHEYE":  # the corners look sideways past 90 degrees: behind the image plane
        assert (depth[:4] < 0).all() and (depth[4:] > 0).any()
    else:
        assert (depth > 0).all()
    d_rand = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1).to(device)
    d_rand = d_rand @ c2w[:3, :3].T
    d_cam = d_rand @ c2w[:3, :3]
    keep = -d_cam[:, 2] > 0.92  # within ~23 degrees of the axis: inside the image for both lenses
    _, u3, v3 = project_distorted(c2w[:3, 3] + d_rand[keep] * 2.5, c2w, fx, fy, cx, cy, model, k)
    assert (u3 > 0).all() and (u3 < W).all() and (v3 > 0).all() and (v3 < H).all()
    _, d3 = distorted_pixel_rays(c2w.expand(len(u3), 4, 4), fx, fy, cx, cy, model, k, u3, v3)
    assert (d3 - d_rand[keep]).norm(dim=-1).max().item() < 1e-12


@pytest.mark.parametrize("model", list(LENSES))
def test_round_trip_float32(model):
    fx, fy, cx, cy, coeffs = LENSES[model]
    gen = torch.Generator().manual_seed(2)
    c2w = torch.eye(4)
    u, v = pixels(5000, gen, torch.float32)
    o, d = distorted_pixel_rays(c2w.expand(5000, 4, 4), fx, fy, cx, cy, model, torch.tensor(coeffs), u, v)
    assert d.dtype == torch.float32
    _, u2, v2 = project_distorted(d, c2w, fx, fy, cx, cy, model, torch.tensor(coeffs))
    assert torch.maximum((u2 - u).abs(), (v2 - v).abs()).max().item() < 5e-3  # float32 at ~4000 px


def test_opencv_closed_form_and_quadratic_newton():
    x, y = torch.tensor([0.3, -0.45, 0.0], dtype=torch.float64), torch.tensor([-0.2, 0.33, 0.0], dtype=torch.float64)
    k1, k2, p1, p2, k3 = -0.12, 0.08, 1e-3, -5e-4, -0.02
    xd, yd = distort("OPENCV", torch.tensor([k1, k2, p1, p2, k3], dtype=torch.float64), x, y)
    r2 = 0.3**2 + 0.2**2
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    assert xd[0].item() == pytest.approx(0.3 * rad + 2 * p1 * 0.3 * -0.2 + p2 * (r2 + 2 * 0.09), abs=1e-15)
    assert yd[0].item() == pytest.approx(-0.2 * rad + p1 * (r2 + 2 * 0.04) + 2 * p2 * 0.3 * -0.2, abs=1e-15)
    assert xd[2].item() == 0.0 and yd[2].item() == 0.0
    # 4 Newton steps reach round-off at the image corner (a wrong Jacobian would converge linearly at best)
    c = torch.tensor([k1, k2, p1, p2, k3], dtype=torch.float64)
    xc, yc = torch.tensor([0.62], dtype=torch.float64), torch.tensor([-0.47], dtype=torch.float64)
    xa, ya = undistort("OPENCV", c, *distort("OPENCV", c, xc, yc), iters=4)
    assert abs(xa - xc).item() < 1e-13 and abs(ya - yc).item() < 1e-13
    xa, ya = undistort("OPENCV", c, *distort("OPENCV", c, xc, yc), iters=2)
    assert abs(xa - xc).item() > 1e-11  # not converged yet: the test above can fail


def test_fisheye_closed_form():
    k = torch.tensor([0.05, -0.01, 0.003, -0.0005], dtype=torch.float64)
    x, y = torch.tensor([0.8, 0.0], dtype=torch.float64), torch.tensor([-0.6, 0.0], dtype=torch.float64)
    xd, yd = distort("OPENCV_FISHEYE", k, x, y)
    th = math.atan(1.0)
    thd = th * (1 + 0.05 * th**2 - 0.01 * th**4 + 0.003 * th**6 - 0.0005 * th**8)
    assert (xd[0].item(), yd[0].item()) == (pytest.approx(0.8 * thd), pytest.approx(-0.6 * thd))
    assert (xd[1].item(), yd[1].item()) == (0.0, 0.0)
    zero = torch.zeros(4, dtype=torch.float64)
    td = torch.tensor([0.0, 0.5, 1.9], dtype=torch.float64)
    assert torch.equal(fisheye_theta(zero, td), td)  # equidistant: the angle is the radius
    xu, yu = undistort("OPENCV_FISHEYE", k, xd, yd)
    torch.testing.assert_close(xu, x, rtol=0, atol=1e-14)
    torch.testing.assert_close(yu, y, rtol=0, atol=1e-14)


def test_per_ray_coefficients_and_camera_directions():
    gen = torch.Generator().manual_seed(3)
    fx, fy, cx, cy, coeffs = LENSES["OPENCV"]
    c2w = random_c2w(4, gen)
    k = torch.tensor([coeffs, [0.1, -0.05, -1e-3, 2e-3, 0.0], [0.0] * 5, [-0.2, 0.05, 0.0, 1e-3, 0.01]],
                     dtype=torch.float64)
    u, v = pixels(4, gen)
    _, both = distorted_pixel_rays(c2w, fx, fy, cx, cy, "OPENCV", k, u, v)
    for i in range(4):
        _, one = distorted_pixel_rays(c2w[i:i + 1], fx, fy, cx, cy, "OPENCV", k[i], u[i:i + 1], v[i:i + 1])
        torch.testing.assert_close(both[i:i + 1], one, rtol=0, atol=1e-15)
    w, h = 40, 30
    dirs = camera_directions(w, h, 33.0, 32.0, 20.5, 14.5, "OPENCV", coeffs, dtype=torch.float64)
    vv, uu = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    eye = torch.eye(4, dtype=torch.float64).expand(w * h, 4, 4)
    _, ref = distorted_pixel_rays(eye, 33.0, 32.0, 20.5, 14.5, "OPENCV", torch.tensor(coeffs, dtype=torch.float64),
                                  uu.reshape(-1), vv.reshape(-1))
    torch.testing.assert_close(dirs.reshape(-1, 3), ref, rtol=0, atol=1e-15)
    cache = DirectionCache(max_entries=2)
    a = cache.get(w, h, 33.0, 32.0, 20.5, 14.5, "OPENCV", coeffs)
    assert a.dtype == torch.float32 and cache.get(w, h, 33.0, 32.0, 20.5, 14.5, "OPENCV", coeffs) is a
    torch.testing.assert_close(a, dirs.float())
    cache.get(w, h, 33.0, 32.0, 20.5, 14.5, "PINHOLE")
    cache.get(w, h, 34.0, 32.0, 20.5, 14.5, "PINHOLE")
    assert len(cache) == 2 and cache.get(w, h, 33.0, 32.0, 20.5, 14.5, "OPENCV", coeffs) is not a  # evicted


def test_coeffs_from_transforms_and_bad_input():
    assert coeffs_from_transforms({"camera_model": "OPENCV", "k1": 0.1, "p2": 0.2}) == ("OPENCV", [0.1, 0, 0, 0.2, 0])
    assert coeffs_from_transforms({"camera_model": "PINHOLE"}) == ("PINHOLE", [])
    assert coeffs_from_transforms({"camera_model": "OPENCV_FISHEYE", "k4": 0.5}) == ("OPENCV_FISHEYE", [0, 0, 0, 0.5])
    for bad, words in (({"camera_model": "EQUIRECTANGULAR"}, "EQUIRECTANGULAR"), ({"k4": 0.1}, "k4")):
        with pytest.raises(DataError, match=words):
            coeffs_from_transforms(bad)
    x = torch.zeros(3)
    with pytest.raises(DataError, match="FOV"):
        distort("FOV", None, x, x)
    with pytest.raises(DataError, match="4 or 5 coefficients"):
        undistort("OPENCV", torch.zeros(3), x, x)
    with pytest.raises(DataError, match="4 coefficients"):
        distort("OPENCV_FISHEYE", torch.zeros(5), x, x)


@pytest.mark.parametrize("model", list(LENSES))
def test_matches_opencv(model):
    """OpenCV itself (when installed) projects the same pixels."""
    cv2 = pytest.importorskip("cv2")
    fx, fy, cx, cy, coeffs = LENSES[model]
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform(-0.7, 0.7, (200, 2)), np.ones((200, 1))], 1) * rng.uniform(1, 5, (200, 1))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if model == "OPENCV":
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(coeffs))
    else:
        ref, _ = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, np.array(coeffs))
    p = torch.from_numpy(pts * [1, -1, -1])  # OpenCV camera frame -> OpenGL world of an identity camera
    _, u, v = project_distorted(p, torch.eye(4, dtype=torch.float64), fx, fy, cx, cy, model,
                                torch.tensor(coeffs, dtype=torch.float64))
    np.testing.assert_allclose(np.stack([u.numpy(), v.numpy()], -1), ref.reshape(-1, 2), rtol=0, atol=1e-6)
