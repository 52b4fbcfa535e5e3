"""Lens distortion (plain torch, float32 / float64, no host sync): OpenCV's radial-tangential model and its
equidistant fisheye model on normalised image coordinates, their inverse by vectorised Newton steps, and
rays through pixels of distorted cameras: CameraRays (training batches) and view_rays (whole views), the one
way a Cameras set becomes rays, pinhole or not.

Normalised coordinates are OpenCV's: x = (u - cx) / fx, y = (v - cy) / fy (y down), pixel centres at +0.5
as in gridnerf.rays. Coefficients, last axis of `coeffs` ([K] for one camera or [N, K] per ray):
  PINHOLE         none (coeffs is ignored and may be None)
  OPENCV          k1, k2, p1, p2[, k3]  (OpenCV's order; k3 optional)
  OPENCV_FISHEYE  k1, k2, k3, k4        (theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8))
"""
from __future__ import annotations

import math
from collections import OrderedDict

import torch

from .errors import DataError
from .rays import camera_rays, pixel_rays

MODELS = ("PINHOLE", "OPENCV", "OPENCV_FISHEYE")
NEWTON_STEPS = 8  # quadratic convergence: 4 reach float64 round-off on phone / GoPro-like lenses; 4 of margin


def _check_model(model: str):
    if model not in MODELS:
        raise DataError(f"unsupported distortion model {model!r}; supported: {', '.join(MODELS)}")


def _terms(coeffs, n: int, like: torch.Tensor) -> list[torch.Tensor]:
    """The first n coefficients as tensors broadcastable to like (missing trailing ones are 0)."""
    c = torch.as_tensor(coeffs, dtype=like.dtype, device=like.device)
    k = c.shape[-1]
    return [c[..., i] if i < k else torch.zeros_like(c[..., 0]) for i in range(n)]


def _opencv_terms(coeffs, like):
    k = torch.as_tensor(coeffs).shape[-1]
    if k not in (4, 5):
        raise DataError(f"OPENCV distortion takes 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {k}")
    return _terms(coeffs, 5, like)


def _fisheye_terms(coeffs, like):
    if torch.as_tensor(coeffs).shape[-1] != 4:
        raise DataError(f"OPENCV_FISHEYE distortion takes 4 coefficients (k1, k2, k3, k4), "
                        f"got {torch.as_tensor(coeffs).shape[-1]}")
    return _terms(coeffs, 4, like)


def _fisheye_poly(k, theta: torch.Tensor):
    """theta_d(theta) and its derivative."""
    t2 = theta * theta
    poly = 1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
    dpoly = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    return theta * poly, dpoly


def distort(model: str, coeffs, x: torch.Tensor, y: torch.Tensor):
    """Undistorted normalised coordinates x, y [N] -> distorted xd, yd [N].

    OPENCV_FISHEYE: theta = atan(r) here, valid in front of the camera; project_distorted also handles
    rays beyond 90 degrees."""
    _check_model(model)
    if model == "PINHOLE":
        return x, y
    if model == "OPENCV":
        k1, k2, p1, p2, k3 = _opencv_terms(coeffs, x)
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    r = torch.sqrt(x * x + y * y)
    theta_d, _ = _fisheye_poly(_fisheye_terms(coeffs, x), torch.atan(r))
    scale = torch.where(r > 0, theta_d / torch.where(r > 0, r, torch.ones_like(r)), torch.ones_like(r))
    return x * scale, y * scale


def fisheye_theta(coeffs, theta_d: torch.Tensor, iters: int = NEWTON_STEPS) -> torch.Tensor:
    """Angle theta [N] off the optical axis with theta * (1 + k1 theta^2 + ...) = theta_d [N] (Newton from theta_d)."""
    k = _fisheye_terms(coeffs, theta_d)
    theta = theta_d
    for _ in range(iters):
        g, dg = _fisheye_poly(k, theta)
        dg = torch.where(dg.abs() > 1e-12, dg, torch.full_like(dg, float("inf")))  # flat spot: stay put
        theta = theta - (g - theta_d) / dg
    return theta


def undistort(model: str, coeffs, xd: torch.Tensor, yd: torch.Tensor, iters: int = NEWTON_STEPS):
    """Distorted normalised coordinates xd, yd [N] -> undistorted x, y [N], the inverse of distort.

    OPENCV: 2-D Newton on the residual with its Jacobian, from x = xd; a step is skipped where the Jacobian is
    singular. Within the region where the lens model is one-to-one (every calibrated image) it converges to
    round-off. OPENCV_FISHEYE: 1-D Newton on theta (fisheye_theta), then x = tan(theta) xd / theta_d."""
    _check_model(model)
    if model == "PINHOLE":
        return xd, yd
    if model == "OPENCV_FISHEYE":
        rd = torch.sqrt(xd * xd + yd * yd)
        r = torch.tan(fisheye_theta(coeffs, rd, iters))
        scale = torch.where(rd > 0, r / torch.where(rd > 0, rd, torch.ones_like(rd)), torch.ones_like(rd))
        return xd * scale, yd * scale
    k1, k2, p1, p2, k3 = _opencv_terms(coeffs, xd)
    x, y = xd, yd
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x  # d fx / dx
        b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y  # d fx / dy = d fy / dx
        d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x  # d fy / dy
        det = a * d - b * b
        det = torch.where(det.abs() > 1e-12, det, torch.full_like(det, float("inf")))
        x, y = x - (d * fx - b * fy) / det, y - (a * fy - b * fx) / det
    return x, y


def camera_frame_directions(model: str, coeffs, xd: torch.Tensor, yd: torch.Tensor, iters: int = NEWTON_STEPS):
    """Distorted normalised coordinates [N] -> directions [N, 3] in the OpenGL camera frame (x right, y up,
    looking down -z), not normalised: (x, -y, -1) for PINHOLE / OPENCV, unit length for the fisheye (whose
    rays may point sideways or behind, theta > 90 degrees)."""
    _check_model(model)
    if model != "OPENCV_FISHEYE":
        x, y = undistort(model, coeffs, xd, yd, iters)
        return torch.stack([x, -y, -torch.ones_like(x)], -1)
    rd = torch.sqrt(xd * xd + yd * yd)
    theta = fisheye_theta(coeffs, rd, iters)
    s = torch.where(rd > 0, torch.sin(theta) / torch.where(rd > 0, rd, torch.ones_like(rd)), torch.ones_like(rd))
    return torch.stack([xd * s, -yd * s, -torch.cos(theta)], -1)


def distorted_pixel_rays(c2w: torch.Tensor, fx, fy, cx, cy, model: str, coeffs, u: torch.Tensor, v: torch.Tensor,
                         iters: int = NEWTON_STEPS):
    """Rays through pixel positions of distorted cameras; with PINHOLE (or zero OPENCV coefficients) exactly
    rays.pixel_rays.

    c2w: [N, 4, 4] OpenGL camera-to-world; fx, fy, cx, cy: [N] tensors or numbers; coeffs: [K] or [N, K];
    u, v: [N] pixel coordinates (column, row), pixel centres at +0.5. -> origins [N, 3], unit directions [N, 3].
    """
    dt = c2w.dtype
    fx, fy, cx, cy = (torch.as_tensor(t, dtype=dt, device=c2w.device) for t in (fx, fy, cx, cy))
    u, v = u.to(dt), v.to(dt)
    d_cam = camera_frame_directions(model, coeffs, (u - cx) / fx, (v - cy) / fy, iters)
    return rays_from_directions(c2w, d_cam)


def rays_from_directions(c2w: torch.Tensor, d_cam: torch.Tensor):
    """Camera-frame directions [N, 3] (OpenGL) through cameras c2w [N, 4, 4] -> origins, unit dirs [N, 3]."""
    d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], d_cam.to(c2w.dtype))
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    return c2w[:, :3, 3].expand_as(d).contiguous(), d


def project_distorted(points: torch.Tensor, c2w: torch.Tensor, fx, fy, cx, cy, model: str, coeffs):
    """Points [N, 3] into one distorted OpenGL camera (c2w [4, 4]): depth [N] along the view axis (-z) and
    pixel coordinates u, v [N] (pixel centres at +0.5). The fisheye uses the angle off the axis, so it also
    maps points beside or behind the camera; the others need depth > 0."""
    _check_model(model)
    p = (points - c2w[:3, 3]) @ c2w[:3, :3]
    X, Y, Z = p[:, 0], -p[:, 1], -p[:, 2]  # OpenCV camera frame
    if model == "OPENCV_FISHEYE":
        r = torch.sqrt(X * X + Y * Y)
        theta_d, _ = _fisheye_poly(_fisheye_terms(coeffs, X), torch.atan2(r, Z))
        scale = torch.where(r > 0, theta_d / torch.where(r > 0, r, torch.ones_like(r)), 1 / Z.clamp(min=1e-12))
        xd, yd = X * scale, Y * scale
    else:
        inv = 1.0 / torch.clamp(Z, min=1e-12)
        xd, yd = distort(model, coeffs, X * inv, Y * inv)
    return Z, fx * xd + cx, fy * yd + cy


def camera_directions(width: int, height: int, fx: float, fy: float, cx: float, cy: float, model: str, coeffs=None,
                      *, device=None, dtype=torch.float32, iters: int = NEWTON_STEPS) -> torch.Tensor:
    """Unit directions [H, W, 3] in the OpenGL camera frame through every pixel centre of one camera, solved in
    float64 and returned as dtype. Rotate them with rays_from_directions."""
    f64 = torch.float64
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=f64) + 0.5,
                          torch.arange(width, device=device, dtype=f64) + 0.5, indexing="ij")
    c = None if coeffs is None else torch.as_tensor(coeffs, dtype=f64, device=device)
    d = camera_frame_directions(model, c, ((u - cx) / fx).reshape(-1), ((v - cy) / fy).reshape(-1), iters)
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    return d.reshape(height, width, 3).to(dtype)


class DirectionCache:
    """camera_directions of recently used cameras, keyed by their parameters (plain numbers, so a lookup never
    syncs with the device); the least recently used of more than max_entries is dropped."""

    def __init__(self, max_entries: int = 16):
        self.max_entries = max_entries
        self._items: OrderedDict = OrderedDict()

    def get(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float, model: str, coeffs=None, *,
            device=None, dtype=torch.float32) -> torch.Tensor:
        """[H, W, 3] unit camera-frame directions (computed on a miss)."""
        key = (int(width), int(height), float(fx), float(fy), float(cx), float(cy), model,
               tuple(float(c) for c in (coeffs if coeffs is not None else ())), str(torch.device(device or "cpu")),
               dtype)
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        d = camera_directions(width, height, fx, fy, cx, cy, model, coeffs, device=device, dtype=dtype)
        self._items[key] = d
        while len(self._items) > self.max_entries:
            self._items.popitem(last=False)
        return d

    def __len__(self) -> int:
        return len(self._items)


def coeffs_from_transforms(meta: dict) -> tuple[str, list[float]]:
    """(model, coeffs) of a nerfstudio transforms.json camera (a frame dict merged over the top level):
    camera_model PINHOLE / OPENCV (k1, k2, p1, p2, k3) / OPENCV_FISHEYE (k1..k4); a missing key is 0."""
    model = meta.get("camera_model", "OPENCV")
    get = lambda k: float(meta.get(k, 0.0))  # noqa: E731
    if model == "OPENCV_FISHEYE":
        return model, [get("k1"), get("k2"), get("k3"), get("k4")]
    if model not in ("OPENCV", "PINHOLE"):
        raise DataError(f"unsupported camera_model {model!r}; supported: {', '.join(MODELS)}")
    if get("k4") != 0.0:
        raise DataError(f"OPENCV k4 (the r^8 radial term) is not supported, got k4={get('k4')}")
    coeffs = [get("k1"), get("k2"), get("p1"), get("p2"), get("k3")]
    return ("PINHOLE", []) if model == "PINHOLE" and not any(coeffs) else ("OPENCV", coeffs)


def _camera_key(cameras, i: int) -> tuple:
    """Host-side parameters of camera i of a Cameras set: (fx, fy, cx, cy, model, coeffs) as plain numbers."""
    fx, fy, cx, cy = (float(v) for v in cameras.intrinsics[i].tolist())
    coeffs = tuple(float(c) for c in cameras.distortion_coeffs[i].tolist())
    return fx, fy, cx, cy, cameras.distortion, coeffs


def view_rays(cameras, i: int, device, cache: DirectionCache | None = None):
    """All rays of camera i of a Cameras set (c2w, intrinsics, width, height, distortion, distortion_coeffs),
    row-major -> origins, unit dirs [H*W, 3] float32 on device. Pinhole sets: exactly rays.camera_rays;
    distorted ones: camera_directions (from `cache` when given) rotated by c2w (reads the camera's
    parameters on the host: for evaluation, not a training step)."""
    c2w = cameras.c2w[i].to(device)
    if not cameras.distorted:
        return camera_rays(c2w, cameras.intrinsics[i].to(device), cameras.width, cameras.height)
    key = _camera_key(cameras, i)
    get = cache.get if cache is not None else camera_directions
    d_cam = get(cameras.width, cameras.height, *key, device=device, dtype=c2w.dtype).reshape(-1, 3)
    return rays_from_directions(c2w[None].expand(d_cam.shape[0], 4, 4), d_cam)


class CameraRays:
    """Rays through pixels of one Cameras set on one device, with no host sync per call.

    Pinhole sets go through rays.pixel_rays (bit-identical to it). Distorted sets solve the undistorted
    camera-frame directions of every pixel once here, one [H, W, 3] table per distinct camera (a capture
    with one intrinsic camera keeps one table), and a batch gathers them: no Newton steps per batch.
    """

    def __init__(self, cameras, device):
        self.device = torch.device(device)
        self.c2w = cameras.c2w.to(self.device)
        self.intrinsics = cameras.intrinsics.to(self.device)
        self.width, self.height = cameras.width, cameras.height
        self.distorted = cameras.distorted
        self.tables = self.table_of = None
        if self.distorted:
            keys = [_camera_key(cameras, i) for i in range(len(cameras))]
            distinct = list(dict.fromkeys(keys))
            self.tables = torch.stack([camera_directions(self.width, self.height, *k, device=self.device)
                                       for k in distinct])  # [U, H, W, 3]
            self.table_of = torch.tensor([distinct.index(k) for k in keys], device=self.device)  # [N]

    def pixel_rays(self, img: torch.Tensor, row: torch.Tensor, col: torch.Tensor):
        """img, row, col: [n] long indices -> origins, unit dirs [n, 3] through those pixels' centres."""
        if not self.distorted:
            return pixel_rays(self.c2w[img], self.intrinsics[img], col.float() + 0.5, row.float() + 0.5)
        return rays_from_directions(self.c2w[img], self.tables[self.table_of[img], row, col])

    def covering_pinhole(self):
        """(intrinsics [N, 4], width, height) of pinhole cameras whose images cover these cameras' views (for
        pinhole-only code such as the occupancy grid's visibility test), or None where some pixel looks
        sideways or back (fisheye beyond 90 degrees). Pinhole sets: their own. Reads the tables (host sync)."""
        if not self.distorted:
            return self.intrinsics, self.width, self.height
        d = self.tables.double()
        if not bool((d[..., 2] < -1e-6).all()):
            return None
        x, y = d[..., 0] / -d[..., 2], d[..., 1] / d[..., 2]  # normalised, y down
        lo = torch.stack([x.amin((1, 2)), y.amin((1, 2))], -1)[self.table_of]  # [N, 2]
        hi = torch.stack([x.amax((1, 2)), y.amax((1, 2))], -1)[self.table_of]
        f = self.intrinsics[:, :2].double()
        lo, hi = lo - 1.0 / f, hi + 1.0 / f  # pixel centres: a pixel's margin reaches the image edges
        size = ((hi - lo) * f).amax(0)
        intr = torch.cat([f, -lo * f], -1).to(self.intrinsics.dtype)
        return intr, int(math.ceil(float(size[0]))), int(math.ceil(float(size[1])))
