"""What `gridnerf inspect` shows of the cameras, as plain numpy arrays (no pyvista here):
`camera_frusta(cameras)`: pyramid corners, up markers and image thumbnails of pinhole cameras;
`frusta_mesh` the same as triangles for saving."""
from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field

import numpy as np
import torch

from .grids import as_numpy


@dataclass
class Frusta:
    """Camera pyramids in world units (OpenGL cameras: looking down -Z, +Y up in the image).

    centres [N, 3]; corners [N, 4, 3] of the image plane at distance `depth` in the order top-left,
    top-right, bottom-right, bottom-left (as the image is seen); up [N, 3, 3] a triangle standing on
    the top edge (pointing to +Y of the camera: where the image's first row is); forward [N, 3] unit.
    """

    centres: np.ndarray
    corners: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    depth: float
    images: np.ndarray | None = None   # [N, h, w, 3] uint8 thumbnails, when asked
    names: list[str] = dataclass_field(default_factory=list)

    def __len__(self) -> int:
        return self.centres.shape[0]


def default_frustum_depth(centres: np.ndarray, aabb=None) -> float:
    """A frustum size readable next to the scene: 15% of the cameras' median distance to the box centre
    (to their centroid when there is no box)."""
    if aabb is not None:
        a = as_numpy(aabb).reshape(2, 3).astype(np.float64)
        centre = 0.5 * (a[0] + a[1])
    elif len(centres) >= 2:
        centre = centres.mean(0)
    else:
        return 0.1
    d = float(np.median(np.linalg.norm(centres - centre, axis=1))) if len(centres) else 0.0
    return 0.15 * d if d > 0 else 0.1


def camera_frusta(cameras, depth: float | None = None, aabb=None, images=None, thumb_size: int = 64,
                  names=None) -> Frusta:
    """Frusta of gridnerf Cameras (c2w [N, 4, 4], intrinsics [N, 4] fx, fy, cx, cy, width, height).
    images [N, H, W, 3] in [0, 1] (optional) become thumbnails of at most thumb_size pixels a side."""
    c2w = as_numpy(cameras.c2w).astype(np.float64)
    K = as_numpy(cameras.intrinsics).astype(np.float64)
    W, H = float(cameras.width), float(cameras.height)
    centres = c2w[:, :3, 3]
    if depth is None:
        depth = default_frustum_depth(centres, aabb)
    fx, fy, cx, cy = K[:, 0], K[:, 1], K[:, 2], K[:, 3]

    def cam_point(u, v):
        # pixel (u, v) at distance `depth` along the optical axis, in camera coordinates (OpenGL)
        return np.stack([(u - cx) / fx * depth, -(v - cy) / fy * depth, -np.full_like(fx, depth)], -1)

    zero, w, h = np.zeros_like(fx), np.full_like(fx, W), np.full_like(fx, H)
    local = np.stack([cam_point(zero, zero), cam_point(w, zero), cam_point(w, h), cam_point(zero, h)], 1)
    tri = np.stack([cam_point(0.2 * w, zero), cam_point(0.8 * w, zero), cam_point(0.5 * w, -0.35 * h)], 1)
    R = c2w[:, :3, :3]
    to_world = lambda p: np.einsum("nij,nkj->nki", R, p) + centres[:, None, :]
    forward = -R[:, :, 2]
    forward = forward / np.maximum(np.linalg.norm(forward, axis=1, keepdims=True), 1e-12)
    thumbs = None if images is None else thumbnails(images, thumb_size)
    return Frusta(centres, to_world(local), to_world(tri), forward, float(depth), thumbs, list(names or []))


def frusta_mesh(fr: Frusta):
    """The frusta as triangles (4 sides and the up marker a camera) for saving: gridnerf.export.Mesh,
    side faces red and up markers blue as vertex colours."""
    from ..export import Mesh

    n = len(fr)
    verts, faces, cols = [], [], []
    for i in range(n):
        base = 8 * i
        c, k, u = fr.centres[i], fr.corners[i], fr.up[i]
        verts += [c, *k, *u]
        faces += [[base, base + 1 + j, base + 1 + (j + 1) % 4] for j in range(4)] + [[base + 5, base + 6, base + 7]]
        cols += [(214, 39, 40)] * 5 + [(31, 119, 180)] * 3
    v = np.asarray(verts, dtype=np.float32).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    nrm = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for j in range(3):
            np.add.at(nrm, f[:, j], fn)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return Mesh(v, f, nrm.astype(np.float32), np.asarray(cols, dtype=np.uint8).reshape(-1, 3))


def thumbnails(images, max_side: int = 64) -> np.ndarray:
    """[N, H, W, 3] float in [0, 1] (or uint8) -> [N, h, w, 3] uint8 with max(h, w) <= max_side
    (area averaging)."""
    t = torch.as_tensor(as_numpy(images))
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    n, H, W = t.shape[:3]
    s = min(1.0, max_side / max(H, W))
    h, w = max(1, round(H * s)), max(1, round(W * s))
    x = t[..., :3].permute(0, 3, 1, 2).float()
    if (h, w) != (H, W):
        x = torch.nn.functional.interpolate(x, size=(h, w), mode="area")
    return (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
