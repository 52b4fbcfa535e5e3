"""What the viewer draws besides the field: the scene box, the training cameras as frusta with their images,
the occupied cells (by gridnerf.occupancy_rule), and where the browser's camera starts."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..occupancy_rule import cell_occupied, occupied
from .camera import fov_from_focal, viser_from_c2w

MAX_OCCUPANCY_POINTS = 200_000
THUMB_SIDE = 96  # pixels on the longer side of a frustum's image


def box_edges(aabb) -> np.ndarray:
    """The 12 edges of a box [2, 3] as line segments [12, 2, 3]."""
    lo, hi = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # index 4i + 2j + k
    pairs = [(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit]
    return np.stack([corners[[a, b]] for a, b in pairs])


def add_scene_box(server, aabb, color=(255, 160, 40)):
    """The scene box as 12 line segments at /scene_box."""
    return server.scene.add_line_segments("/scene_box", box_edges(aabb), color, thickness=3.0,
                                          thickness_units="screen")


def thumbnail(image: torch.Tensor, side: int = THUMB_SIDE) -> np.ndarray:
    """[H, W, 3] floats in [0, 1] -> uint8, downscaled (box filter) so the longer side is <= side."""
    img = image.detach().float().cpu()
    f = max(1, int(math.ceil(max(img.shape[:2]) / side)))
    if f > 1:
        img = torch.nn.functional.avg_pool2d(img.permute(2, 0, 1)[None], f, ceil_mode=True)[0].permute(1, 2, 0)
    return (img.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def frustum_scale(cameras, aabb) -> float:
    """A frustum depth that reads well: 6% of the cameras' mean distance to the box centre."""
    centre = 0.5 * (aabb[0] + aabb[1]).double().cpu()
    dist = (cameras.c2w[:, :3, 3].double().cpu() - centre).norm(dim=-1)
    return max(float(dist.mean()) * 0.06, 1e-3)


def add_frusta(server, split, aabb, on_click=None) -> list:
    """One frustum a training camera of `split` (image on it) under /cameras/; on_click(event, i)."""
    cams = split.cameras
    scale = frustum_scale(cams, aabb)
    handles = []
    for i in range(len(cams)):
        fy = float(cams.intrinsics[i, 1])
        wxyz, pos = viser_from_c2w(cams.c2w[i].double().cpu().numpy())
        img = thumbnail(split.images[i]) if split.images.shape[1] > 0 else None
        h = server.scene.add_camera_frustum(f"/cameras/{i:04d}", fov=fov_from_focal(fy, cams.height),
                                            aspect=cams.width / cams.height, scale=scale, image=img,
                                            format="jpeg", jpeg_quality=85, wxyz=wxyz, position=pos,
                                            color=(40, 120, 220))
        if on_click is not None:
            h.on_click(lambda event, i=i: on_click(event, i))
        handles.append(h)
    return handles


def up_direction(cameras) -> np.ndarray:
    """The training cameras' mean up vector (their OpenGL +Y), normalised; +Z when they cancel out."""
    up = cameras.c2w[:, :3, 1].double().mean(0).cpu().numpy()
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


@torch.no_grad()
def occupied_cells(view, cells: int = 0, threshold: float = 0.01):
    """Centres [N, 3] (float32, at most MAX_OCCUPANCY_POINTS, evenly thinned) and the cell size [3] of the
    cells that the run's occupancy rule calls occupied: with an estimator, its running cell density
    (unseen cells are empty) against the rule at its threshold and step; else the field's density at the
    vertices of a `cells`^3 grid over the box (occupancy_rule.cell_occupied, conservative). Device work:
    call inside a turn."""
    est = view.estimator
    if est is not None:
        occ = occupied(est.density, est.step, est.tau)
        box = est.aabb
    else:
        n = max(2, int(cells or 64))
        box = view.aabb
        axes = [torch.linspace(float(box[0, k]), float(box[1, k]), n + 1, device=view.device) for k in range(3)]
        pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        dens = torch.cat([view.field.density(pts[s:s + view.chunk]) for s in range(0, pts.shape[0], view.chunk)])
        occ = cell_occupied(dens.reshape(n + 1, n + 1, n + 1), n, view.step, threshold)
    res = torch.tensor(occ.shape, dtype=torch.float64)
    box = box.double().cpu()
    size = (box[1] - box[0]) / res
    idx = occ.nonzero().cpu().double()
    if idx.shape[0] > MAX_OCCUPANCY_POINTS:
        idx = idx[torch.linspace(0, idx.shape[0] - 1, MAX_OCCUPANCY_POINTS).long()]
    centres = box[0] + (idx + 0.5) * size
    return centres.float().numpy(), size.numpy()
