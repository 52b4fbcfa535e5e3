"""LLFF forward-facing captures: poses_bounds.npy and the images / images_<d> folders.

Conventions chosen here:
- poses_bounds.npy is [N, 17]: a 3x5 matrix per view, row-major, whose columns are LLFF's [down, right,
  back] camera axes, the camera centre and (H, W, focal) of the full-size images, then near, far (depths
  of the 0.1 / 99.9 percentiles of the view's COLMAP points). Views follow the sorted image file names.
- c2w are OpenGL ([right, up, back] columns). As in NeRF's LLFF loader (recenter=True, bd_factor=0.75),
  positions and bounds are first scaled by 1 / (bd_factor * min near), then the average pose is moved to
  the identity; world_from_file records that similarity (p_world = world_from_file @ [p_file, 1]).
- downscale d picks the folder images_<d> (images for 1); the focal scales with the image size actually
  found over the H, W in the file; the principal point is the image centre.
- Splits: views 0, test_every, 2 * test_every, ... are test, the rest train (the LLFF / mip-NeRF rule).
- The box is the hull of every camera's frustum between its near and far bound, unless aabb is given.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import DataError
from ..files import UnsafeFile, check_regular
from .blender import (FLOAT32_MAX, IMAGE_EXTENSIONS, JSON_LIMIT, background_colour, box_tensor, check_downscale, check_size, data_error,
                      evenly_spaced, read_image)
from .types import Cameras, LlffScene, Split


def read_poses_bounds(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """poses_bounds.npy -> c2w [N, 4, 4] float64 OpenGL, hwf [N, 3] (H, W, focal) and bounds [N, 2] (near, far)."""
    path = Path(path)
    try:
        check_regular(path, JSON_LIMIT)  # np.load would wait on a FIFO, or read /dev/zero forever
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise data_error(path, "file not found") from None
    except UnsafeFile as e:
        raise data_error(path, f"{e} (poses_bounds.npy is at most 256 MB)") from None
    except (OSError, ValueError) as e:
        raise data_error(path, f"not a readable .npy array ({e})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0 or not np.issubdtype(arr.dtype, np.number):
        raise data_error(path, f"expected a numeric [N, 17] array (3x5 pose + near, far per view), got "
                               f"{arr.dtype} {tuple(arr.shape)}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise data_error(path, "has non-finite entries")
    if np.abs(arr).max() > FLOAT32_MAX:
        raise data_error(path, f"has entries beyond float32's range (|x| up to {np.abs(arr).max():.3g})")
    poses, bounds = arr[:, :15].reshape(-1, 3, 5), arr[:, 15:]
    c2w = np.tile(np.eye(4), (len(arr), 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1] = poses[:, :, 1], -poses[:, :, 0]  # [down, right] -> [right, up]
    c2w[:, :3, 2:4] = poses[:, :, 2:4]
    rot = c2w[:, :3, :3]
    err = np.abs(np.einsum("nki,nkj->nij", rot, rot) - np.eye(3)).max((1, 2))
    for i in range(len(arr)):
        if err[i] > 1e-4 or np.linalg.det(rot[i]) < 0:
            raise data_error(path, f"view {i}: the 3x3 of the pose is not a rotation (orthonormality error "
                                   f"{err[i]:.2g}, det {np.linalg.det(rot[i]):.3g})")
        if not (bounds[i, 0] > 0 and bounds[i, 1] > bounds[i, 0]) or (poses[i, :, 4] <= 0).any():
            raise data_error(path, f"view {i}: needs 0 < near < far and positive H, W, focal, got bounds "
                                   f"{bounds[i].tolist()} hwf {poses[i, :, 4].tolist()}")
    return c2w, poses[:, :, 4].copy(), bounds.copy()


def average_pose(c2w: np.ndarray) -> np.ndarray:
    """[4, 4] mean camera of c2w [N, 4, 4]: mean centre, mean back axis, up from the mean up axis."""
    back = c2w[:, :3, 2].sum(0)
    back /= np.linalg.norm(back)
    right = np.cross(c2w[:, :3, 1].sum(0), back)
    right /= np.linalg.norm(right)
    out = np.eye(4)
    out[:3, :4] = np.stack([right, np.cross(back, right), back, c2w[:, :3, 3].mean(0)], 1)
    return out


def frustum_box(c2w: np.ndarray, intr: np.ndarray, width: int, height: int, bounds: np.ndarray) -> np.ndarray:
    """[2, 3] box around every camera's frustum between its near and far: c2w [N, 4, 4], intr [N, 4]."""
    u, v = np.array([0.0, width, 0.0, width]), np.array([0.0, 0.0, height, height])
    x = (u[None] - intr[:, 2:3]) / intr[:, 0:1]
    y = -(v[None] - intr[:, 3:4]) / intr[:, 1:2]
    d = np.stack([x, y, -np.ones_like(x)], -1)  # [N, 4, 3], depth 1 along -z
    d = np.concatenate([d * bounds[:, None, 0:1], d * bounds[:, None, 1:2]], 1)
    pts = np.einsum("nij,nkj->nki", c2w[:, :3, :3], d) + c2w[:, None, :3, 3]
    return np.stack([pts.min((0, 1)), pts.max((0, 1))])


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in IMAGE_EXTENSIONS and not p.name.startswith(".")
                  and p.is_file())


def load_llff(root, *, downscale: int = 8, test_every: int = 8, max_images: int | None = None,
              recenter: bool = True, bd_factor: float | None = 0.75, aabb=None,
              background: str = "white") -> LlffScene:
    """Load an LLFF capture folder (poses_bounds.npy + images_<downscale>/); see the module docstring.

    max_images: evenly spaced views kept per split; bd_factor None keeps the file's scale; aabb: [2, 3]
    override. Images [N, H, W, 3] float32 in [0, 1].
    """
    root = Path(root)
    if not root.is_dir():
        raise data_error(root, "dataset folder not found")
    downscale = check_downscale(downscale)
    if isinstance(test_every, bool) or not isinstance(test_every, int) or test_every < 2:
        raise DataError(f"test_every must be an integer >= 2, not {test_every!r}")
    bg = background_colour(background)
    pb = root / "poses_bounds.npy"
    c2w, hwf, bounds = read_poses_bounds(pb)
    folder = root / ("images" if downscale == 1 else f"images_{downscale}")
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("images"))
        raise data_error(folder, f"image folder for downscale {downscale} not found "
                                 f"(found: {', '.join(found) or 'none'})")
    files = _image_files(folder)
    if len(files) != len(c2w):
        raise data_error(folder, f"holds {len(files)} images but {pb.name} has {len(c2w)} poses")
    if np.abs(hwf[:, :2] - hwf[:1, :2]).max() > 0:
        raise data_error(pb, "views disagree on the image size H, W (one camera expected)")

    sc = 1.0 if bd_factor is None else 1.0 / (float(bounds.min()) * bd_factor)
    c2w[:, :3, 3] *= sc
    bounds = bounds * sc
    world_from_file = np.diag([sc, sc, sc, 1.0])
    if recenter:
        inv_avg = np.linalg.inv(average_pose(c2w))
        c2w, world_from_file = inv_avg @ c2w, inv_avg @ world_from_file

    test_idx = list(range(0, len(files), test_every))
    train_idx = [i for i in range(len(files)) if i % test_every]
    if not train_idx:
        raise data_error(folder, f"{len(files)} views leave none for training with test_every={test_every}")
    train_idx = [train_idx[j] for j in evenly_spaced(len(train_idx), max_images)]
    test_idx = [test_idx[j] for j in evenly_spaced(len(test_idx), max_images)]
    images, first = {}, None
    for i in sorted(train_idx + test_idx):
        images[i], _ = read_image(files[i], bg, f"view {i} of {folder.name}")
        first = check_size(images[i], files[i], first, folder.name)
    (w, h, first_file), (hh, ww) = first, hwf[0, :2]
    if abs(w / ww * hh - h) > 1.0:
        raise data_error(first_file, f"image is {w}x{h} but {pb.name} says {ww:g}x{hh:g} (aspect ratio differs)")
    n = len(c2w)
    intr = np.stack([hwf[:, 2] * w / ww, hwf[:, 2] * h / hh, np.full(n, w / 2), np.full(n, h / 2)], 1)

    def split(idx: list[int]) -> Split:
        cams = Cameras(torch.from_numpy(c2w[idx]).float(), torch.from_numpy(intr[idx]).float(), w, h)
        return Split(torch.from_numpy(np.stack([images[i] for i in idx])), cams,
                     [f"{folder.name}/{files[i].name}" for i in idx])

    box = frustum_box(c2w, intr, w, h, bounds) if aabb is None else aabb
    return LlffScene(name=root.resolve().name, train=split(train_idx), test=split(test_idx),
                     aabb=box_tensor(box, None), background=bg,
                     train_bounds=torch.from_numpy(bounds[train_idx]).float(),
                     test_bounds=torch.from_numpy(bounds[test_idx]).float(),
                     world_from_file=torch.from_numpy(world_from_file))
