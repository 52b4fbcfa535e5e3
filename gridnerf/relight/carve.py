"""The carve that ends the hull stage of relightable training: the visibility hull of a density snapshot
seen from the training cameras, and the signed distance of the solid it leaves."""
from __future__ import annotations

import torch

from ..rays import project
from ..visibility import MarchGrid


def _in_view(pts: torch.Tensor, c2w: torch.Tensor, intrinsics: torch.Tensor, width: int, height: int):
    """[N] bool: points [N, 3] in front of an OpenGL camera c2w [4, 4] and inside its image."""
    depth, u, v, _ = project(pts, c2w, intrinsics)
    return (depth > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


@torch.no_grad()
def visibility_hull(grid: MarchGrid, vertices: torch.Tensor, c2w: torch.Tensor, intrinsics: torch.Tensor,
                    width: int, height: int, threshold: float = 0.5, chunk: int = 1 << 17) -> torch.Tensor:
    """Solid mask [N] of points [N, 3]: no camera (c2w [C, 4, 4], intrinsics [C, 4]) that has the point
    in its image sees it through `grid` with transmittance above threshold (marched from the point to
    the camera centre). Points no camera sees count as solid."""
    free = torch.zeros(vertices.shape[0], dtype=torch.bool, device=vertices.device)
    for c in range(c2w.shape[0]):
        for s in range(0, vertices.shape[0], chunk):
            x = vertices[s:s + chunk]
            seen = _in_view(x, c2w[c], intrinsics[c], width, height)
            to_cam = c2w[c, :3, 3] - x
            dist = torch.linalg.norm(to_cam, dim=-1)
            v, _ = grid.march(x, to_cam / dist.clamp(min=1e-9)[:, None], dist)
            free[s:s + chunk] |= seen & (v > threshold)
    return ~free


def signed_distance_from_solid(solid: torch.Tensor, voxel: torch.Tensor, blur: float = 1.0) -> torch.Tensor:
    """Signed distance [X, Y, Z] (negative inside) of a solid vertex mask [X, Y, Z] with vertex spacing
    voxel [3]: exact Euclidean distance transforms (scipy, on the host: a one-off), the surface half way
    between solid and free vertices, then a Gaussian blur of `blur` vertices against the staircase."""
    import numpy as np
    from scipy import ndimage

    m = solid.detach().cpu().numpy().astype(bool)
    spacing = voxel.detach().cpu().double().numpy()
    if m.all() or not m.any():
        raise ValueError("the carved hull is all solid or all free: no surface to start from")
    outside = ndimage.distance_transform_edt(~m, sampling=spacing)
    inside = ndimage.distance_transform_edt(m, sampling=spacing)
    half = 0.5 * float(spacing.min())
    sdf = np.where(m, -(inside - half), outside - half)
    if blur > 0:
        sdf = ndimage.gaussian_filter(sdf, blur, mode="nearest")
    return torch.from_numpy(sdf.astype(np.float32)).to(solid.device)
