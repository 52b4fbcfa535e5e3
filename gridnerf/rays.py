"""Ray generation from pinhole cameras and ray / box intersection (torch, any dtype, no host sync)."""
from __future__ import annotations

import torch


def pixel_rays(c2w: torch.Tensor, intrinsics: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """Rays through pixel positions.

    c2w: [N, 4, 4] OpenGL camera-to-world; intrinsics: [N, 4] (fx, fy, cx, cy);
    u, v: [N] pixel coordinates (column, row), pixel centres at +0.5.
    Returns origins [N, 3] and unit directions [N, 3].
    """
    fx, fy, cx, cy = intrinsics.to(c2w.dtype).unbind(-1)
    u, v = u.to(c2w.dtype), v.to(c2w.dtype)
    d_cam = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], -1)
    d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], d_cam)
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    return c2w[:, :3, 3].expand_as(d).contiguous(), d


def camera_rays(c2w: torch.Tensor, intrinsics: torch.Tensor, width: int, height: int):
    """All rays of one camera: c2w [4, 4], intrinsics [4] -> origins, dirs [H*W, 3] in row-major order."""
    dev, dt = c2w.device, c2w.dtype
    v, u = torch.meshgrid(torch.arange(height, device=dev, dtype=dt) + 0.5,
                          torch.arange(width, device=dev, dtype=dt) + 0.5, indexing="ij")
    n = height * width
    return pixel_rays(c2w[None].expand(n, 4, 4), intrinsics[None].expand(n, 4), u.reshape(-1), v.reshape(-1))


def project(points: torch.Tensor, c2w: torch.Tensor, intrinsics: torch.Tensor):
    """Points [N, 3] into one OpenGL camera (c2w [4, 4], intrinsics [4] fx, fy, cx, cy): depth [N] along
    the view axis (-z), pixel coordinates u, v [N] (column, row; pixel centres at +0.5), and 1 / depth [N]
    (depth clamped to 1e-6)."""
    p = (points - c2w[:3, 3]) @ c2w[:3, :3]  # camera frame: x right, y up, looking down -z
    depth = -p[:, 2]
    inv = 1.0 / torch.clamp(depth, min=1e-6)
    fx, fy, cx, cy = intrinsics.unbind()
    return depth, fx * p[:, 0] * inv + cx, -fy * p[:, 1] * inv + cy, inv


def ray_aabb_intersect(origins: torch.Tensor, dirs: torch.Tensor, aabb: torch.Tensor):
    """Slab test. origins, dirs [R, 3]; aabb [2, 3] -> near, far [R] with near >= 0.

    A ray that misses the box gets near == far (an empty interval), so callers need no mask. A zero
    direction component keeps its slab whole when the origin lies inside it, faces included, and empty
    otherwise. Misses (NaN origins and zero directions too) get near == far == 0.
    """
    lo, hi = aabb[0].to(origins), aabb[1].to(origins)
    flat = dirs == 0
    safe = torch.where(flat, torch.ones_like(dirs), dirs)
    t0 = (lo - origins) / safe
    t1 = (hi - origins) / safe
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(dirs, float("inf"))
    tmin = torch.where(flat, torch.where(inside, -inf, inf), torch.minimum(t0, t1))
    tmax = torch.where(flat, torch.where(inside, inf, -inf), torch.maximum(t0, t1))
    near = torch.clamp(tmin.amax(-1), min=0.0)
    far = tmax.amin(-1)
    miss = ~(far >= near) | ~torch.isfinite(near) | flat.all(-1)  # also catches NaN origins
    zero = torch.zeros_like(near)
    return torch.where(miss, zero, near), torch.where(miss, zero, far)


def unit_directions(dirs: torch.Tensor) -> torch.Tensor:
    """Directions [R, 3] scaled to unit length; zero-length ones stay zero (ray_aabb_intersect: a miss).

    Both renderers apply this, so t, depth and step are in world units whatever |d| the caller gave.
    """
    norm = torch.linalg.norm(dirs, dim=-1, keepdim=True)
    return dirs / torch.where(norm > 0, norm, torch.ones_like(norm))


def ndc_points(p: torch.Tensor, fx: float, fy: float, width: int, height: int, near: float) -> torch.Tensor:
    """Points [N, 3] with z < 0 -> their NDC [N, 3]: (-2 fx / W x / z, -2 fy / H y / z, 1 + 2 near / z)."""
    x, y, z = p.unbind(-1)
    return torch.stack([(-2.0 * fx / width) * x / z, (-2.0 * fy / height) * y / z, 1.0 + 2.0 * near / z], -1)


def ndc_rays(rays_o: torch.Tensor, rays_d: torch.Tensor, fx: float, fy: float, width: int, height: int,
             near: float):
    """NeRF's normalised device coordinates for forward-facing scenes (cameras looking down -z): rays [R, 3]
    -> NDC origins, directions [R, 3] (not unit). Each origin first moves along its ray to the plane
    z = -near; the frustum of a camera at the origin with focal fx, fy and size width x height then maps
    to [-1, 1]^3, z = -near to -1 and z = -inf to +1, reached at NDC t = 1. Needs d_z < 0."""
    t = -(near + rays_o[:, 2]) / rays_d[:, 2]
    o = rays_o + t[:, None] * rays_d
    ox, oy, oz = o.unbind(-1)
    dx, dy, dz = rays_d.unbind(-1)
    ax, ay = -2.0 * fx / width, -2.0 * fy / height
    o_ndc = ndc_points(o, fx, fy, width, height, near)
    d_ndc = torch.stack([ax * (dx / dz - ox / oz), ay * (dy / dz - oy / oz), -2.0 * near / oz], -1)
    return o_ndc, d_ndc
