"""instant-ngp / nerfstudio loader: one transforms.json for a real capture.

Conventions chosen here:
- Poses are the file's OpenGL camera-to-world matrices in the file's own units. instant-ngp's `scale`
  and `offset` (position -> position * scale + offset) are applied only when the file has one of them
  (the missing one then takes instant-ngp's default, 0.33 or [0.5, 0.5, 0.5]); instant-ngp's axis
  cycling is not applied (the box below is a cube, so it does not care).
- The box is instant-ngp's: the unit cube [0, 1]^3 inflated about its centre 0.5 to side aabb_scale
  (default 1). With scale/offset in the file that is the box itself; without them it is that box mapped
  back through instant-ngp's default scale/offset, i.e. centred at 0 with half-side 0.5 * aabb_scale / 0.33
  (about 1.5 for aabb_scale 1, like the Blender box). A top-level "aabb" [[xmin, ymin, zmin], [xmax, ymax,
  zmax]] (gridnerf's own key, written by `gridnerf import colmap` and `process`; in the world frame of the
  poses as loaded) is the box instead.
- Intrinsics fl_x, fl_y, cx, cy, w, h are read per frame, falling back to the top level; fl_x may come
  from camera_angle_x (fl_y from camera_angle_y, else fl_y = fl_x); cx, cy default to the image centre;
  w, h default to the image size and must match it when given.
- Lens distortion: camera_model OPENCV (k1, k2, p1, p2, k3; the default when only the keys are there) and
  OPENCV_FISHEYE (k1..k4) become Cameras.distortion / distortion_coeffs (gridnerf.distortion's order), kept
  as they are by downscaling (they act on normalised coordinates); PINHOLE frames join an OPENCV split with
  zero coefficients. Other models (FISHEYE, EQUIRECTANGULAR, is_fisheye), OPENCV's k4 and a split mixing
  OPENCV with OPENCV_FISHEYE are refused.
- Splits: train_filenames / test_filenames (and val_filenames) when present; otherwise frames sorted by
  file_path go every 8th (index 0, 8, ...) to test, the rest to train (the nerfstudio / mip-NeRF rule).
- Depth bounds: a per-frame "depth_bounds" [near, far] (gridnerf's key, written by `gridnerf import colmap`
  and `process`: distances along the view axis, in the file's units) on every frame makes an LlffScene whose
  train_bounds / test_bounds are scaled by `scale` like the positions (the offset moves no distance), as
  scene.space = "ndc" needs; on some frames only, or not two finite numbers 0 < near < far, it is refused.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from ..distortion import coeffs_from_transforms
from ..errors import DataError
from .blender import (FLOAT32_MAX, area_downscale, background_colour, box_tensor, check_downscale, check_intrinsics,
                      check_size, data_error, evenly_spaced, frames_of, parse_c2w, positive_number, read_image,
                      read_json, require, resolve_image, stack_alpha, train_alpha)
from .types import Cameras, LlffScene, SceneData, Split

NGP_SCALE = 0.33
NGP_OFFSET = (0.5, 0.5, 0.5)
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _number(value, key: str, path: Path, where: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise data_error(path, f"{where}: {key!r} must be a finite number, not {value!r}")
    return float(value)


def _lens(frame: dict, meta: dict, path: Path, where: str) -> tuple[str, list[float]]:
    """(model, coeffs) of a frame (its keys over the top level's): PINHOLE with [], OPENCV with 5 or
    OPENCV_FISHEYE with 4 coefficients; anything else is one DataError line."""
    lens = {k: frame.get(k, meta.get(k)) for k in DISTORTION_KEYS + ("camera_model",)}
    lens = {k: v for k, v in lens.items() if v is not None}
    for key in DISTORTION_KEYS:
        if key in lens:
            _number(lens[key], key, path, where)
    if frame.get("is_fisheye", meta.get("is_fisheye", False)) and lens.get("camera_model") != "OPENCV_FISHEYE":
        raise data_error(path, f"{where}: is_fisheye cameras are supported only as camera_model OPENCV_FISHEYE "
                               "(k1..k4)")
    if not any(lens.get(k, 0.0) for k in DISTORTION_KEYS):
        lens.setdefault("camera_model", "PINHOLE")  # no coefficients and no model: a pinhole
    try:
        model, coeffs = coeffs_from_transforms(lens)
    except DataError as e:
        raise data_error(path, f"{where}: {e}; undistort the images first (e.g. colmap image_undistorter)") from None
    return ("PINHOLE", []) if model == "OPENCV" and not any(coeffs) else (model, coeffs)


def _split_lens(lenses: list[tuple[str, list[float]]], path: Path, split: str):
    """(model or None, coeffs [N, K] float32 or None) of a split from its frames' (model, coeffs)."""
    models = {m for m, _ in lenses}
    if models == {"PINHOLE"}:
        return None, None
    if models not in ({"OPENCV"}, {"OPENCV", "PINHOLE"}, {"OPENCV_FISHEYE"}):
        raise data_error(path, f"split {split!r} mixes camera models {sorted(models)}; one distortion model a "
                               "split is supported (PINHOLE frames may join OPENCV ones)")
    model = "OPENCV_FISHEYE" if "OPENCV_FISHEYE" in models else "OPENCV"
    return model, torch.tensor([c if m != "PINHOLE" else [0.0] * 5 for m, c in lenses], dtype=torch.float32)


def _intrinsics(frame: dict, meta: dict, width: int, height: int, path: Path, img: Path, where: str):
    """(fx, fy, cx, cy) in pixels of the full-size image; w, h in the file must match the image."""
    def get(key):
        return frame.get(key, meta.get(key))

    for key, actual in (("w", width), ("h", height)):
        if get(key) is not None and positive_number(get(key), key, path, where) != actual:
            raise data_error(img, f"image is {width}x{height} but {path.name} says {key}={get(key)} ({where})")
    if get("fl_x") is not None:
        fx = positive_number(get("fl_x"), "fl_x", path, where)
    elif get("camera_angle_x") is not None:
        fx = 0.5 * width / math.tan(0.5 * positive_number(get("camera_angle_x"), "camera_angle_x", path, where))
    else:
        raise data_error(path, f"{where}: missing key 'fl_x' (or 'camera_angle_x')")
    if get("fl_y") is not None:
        fy = positive_number(get("fl_y"), "fl_y", path, where)
    elif get("camera_angle_y") is not None:
        fy = 0.5 * height / math.tan(0.5 * positive_number(get("camera_angle_y"), "camera_angle_y", path, where))
    else:
        fy = fx
    cx = _number(get("cx"), "cx", path, where) if get("cx") is not None else 0.5 * width
    cy = _number(get("cy"), "cy", path, where) if get("cy") is not None else 0.5 * height
    return fx, fy, cx, cy


def _scale_offset(meta: dict, path: Path):
    """(scale, offset [3]) to apply to camera positions, or None when the file has neither key."""
    if "scale" not in meta and "offset" not in meta:
        return None
    scale = positive_number(meta.get("scale", NGP_SCALE), "scale", path)
    offset = meta.get("offset", NGP_OFFSET)
    if not (isinstance(offset, list) and len(offset) == 3):
        raise data_error(path, f"'offset' must be a list of 3 numbers, not {offset!r}")
    return scale, torch.tensor([_number(v, "offset", path, "top level") for v in offset])


def _file_box(box, path: Path) -> list[list[float]]:
    """The file's "aabb" as [[xmin, ymin, zmin], [xmax, ymax, zmax]] floats, else DataError."""
    ok = isinstance(box, list) and len(box) == 2 and all(isinstance(r, list) and len(r) == 3 for r in box)
    if not ok:
        raise data_error(path, f"'aabb' must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], not {box!r}")
    out = [[_number(v, "aabb", path, "top level") for v in r] for r in box]
    if not all(lo < hi for lo, hi in zip(*out)):
        raise data_error(path, f"'aabb' needs min < max on every axis, got {out}")
    return out


def _depth_bounds(frames: list[dict], where: list[str], path: Path, scale: float) -> np.ndarray | None:
    """[F, 2] float64 (near, far) of every frame's "depth_bounds" times scale, None when no frame has one;
    DataError when only some frames have one or one is not [near, far] with 0 < near < far, finite."""
    has = ["depth_bounds" in f for f in frames]
    if not any(has):
        return None
    if not all(has):
        i = has.index(False)
        raise data_error(path, f"{where[i]} ({frames[i]['file_path']}) has no 'depth_bounds' but {sum(has)} of "
                               f"{len(frames)} frames do: give every frame [near, far] or none")
    out = []
    for f, at in zip(frames, where):
        b = f["depth_bounds"]
        numbers = isinstance(b, list) and len(b) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in b)
        near, far = [float(v) * scale for v in b] if numbers else (0.0, 0.0)
        if not (0 < near < far <= FLOAT32_MAX and 0 < np.float32(near) < np.float32(far)):
            raise data_error(path, f"{at} ({f['file_path']}): 'depth_bounds' must be [near, far], two finite "
                                   f"numbers with 0 < near < far (in float32, after the file's scale), not {b!r}")
        out.append([near, far])
    return np.array(out, np.float64)


def _split_indices(meta: dict, keys: list[str], root: Path, path: Path, test_every: int) -> dict:
    """{'train': [...], 'test': [...], and 'val' when listed}: indices into frames sorted by file_path."""
    present = [s for s in ("train", "test", "val") if f"{s}_filenames" in meta]
    if not present:
        return {"train": [i for i in range(len(keys)) if i % test_every != 0],
                "test": [i for i in range(len(keys)) if i % test_every == 0]}
    base = os.path.abspath(root)
    lookup = {os.path.normpath(os.path.join(base, k)): i for i, k in enumerate(keys)}
    out = {}
    for s in present:
        names = meta[f"{s}_filenames"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise data_error(path, f"'{s}_filenames' must be a list of strings")
        idx = [lookup.get(os.path.normpath(os.path.join(base, n))) for n in names]
        if None in idx:
            raise data_error(path, f"'{s}_filenames' entry {names[idx.index(None)]!r} matches no frame")
        out[s] = sorted(set(idx))
    if "test" not in out and "val" in out:
        out["test"] = out.pop("val")
    for s, other in (("train", "test"), ("test", "train")):
        if s not in out:
            held = set(out[other]) | set(out.get("val", []))
            out[s] = [i for i in range(len(keys)) if i not in held]
    return out


def load_nerfstudio(source, *, root=None, origin=None, background: str = "white", downscale: int = 1,
                    max_images: int | None = None, aabb=None, test_every: int = 8) -> SceneData:
    """Load an instant-ngp / nerfstudio capture (see the module docstring for the conventions).

    source: the dataset folder (holding transforms.json), the json file itself, or a transforms dict already
    in memory (e.g. gridnerf.data.colmap.colmap_to_transforms'), whose image paths are relative to `root`
    (required with a dict; else the json's folder) and whose errors name `origin` (default root).
    downscale: integer area-filter factor; max_images: evenly spaced frames kept per split; aabb: [2, 3]
    override of the box. Images [N, H, W, 3] float32.
    """
    if isinstance(source, dict):
        if root is None:
            raise DataError("load_nerfstudio: a transforms dict needs root, the folder its file paths start from")
        root, meta = Path(root), source
        path = Path(origin) if origin is not None else root
        if not root.is_dir():
            raise data_error(root, "dataset folder not found")
        if not isinstance(meta.get("frames"), list):
            raise data_error(path, "transforms have no 'frames' list")
    else:
        source = Path(source)
        path = source / "transforms.json" if source.is_dir() else source
        if not source.exists():
            raise data_error(source, "dataset folder not found")
        root = path.parent
        meta = read_json(path)
    bg = background_colour(background)
    downscale = check_downscale(downscale)
    if isinstance(test_every, bool) or not isinstance(test_every, int) or test_every < 2:
        raise DataError(f"test_every must be an integer >= 2, not {test_every!r}")
    frames = frames_of(meta, path)
    for i, f in enumerate(frames):
        require(f, "file_path", path, f"frame {i}")
    order = sorted(range(len(frames)), key=lambda i: str(frames[i]["file_path"]))
    frames = [frames[i] for i in order]
    where = [f"frame {i}" for i in order]
    keys = [str(f["file_path"]) for f in frames]
    transform = _scale_offset(meta, path)
    bounds = _depth_bounds(frames, where, path, 1.0 if transform is None else transform[0])
    split_bounds = {}  # split -> its views' bounds [N, 2] float32 (or None), filled by load

    def load(split: str, idx: list[int]) -> Split:
        if not idx:
            raise data_error(path, f"split {split!r} is empty")
        idx = [idx[j] for j in evenly_spaced(len(idx), max_images)]
        images, alphas, c2ws, intr, lenses, first = [], [], [], [], [], None
        for i in idx:
            f, at = frames[i], where[i]
            lenses.append(_lens(f, meta, path, at))
            c2w = parse_c2w(require(f, "transform_matrix", path, at), path, f"{at} ({f['file_path']})")
            if transform is not None:
                c2w[:3, 3] = c2w[:3, 3] * transform[0] + transform[1]
            img_path = resolve_image(root, f["file_path"], path, at)
            img, alpha = read_image(img_path, bg, f"{at} of {path.name}")
            first = check_size(img, img_path, first, split)
            intr.append(_intrinsics(f, meta, img.shape[1], img.shape[0], path, img_path, at))
            images.append(area_downscale(img, downscale))
            alphas.append(train_alpha(alpha, split, downscale))
            c2ws.append(c2w)
        if images[0].shape[0] == 0 or images[0].shape[1] == 0:
            raise data_error(first[2], f"downscale {downscale} leaves no pixels of a {first[0]}x{first[1]} image")
        model, coeffs = _split_lens(lenses, path, split)
        check_intrinsics(torch.tensor(intr, dtype=torch.float32) / downscale, [keys[i] for i in idx], path)
        cams = Cameras(torch.stack(c2ws), torch.tensor(intr, dtype=torch.float32) / downscale,
                       images[0].shape[1], images[0].shape[0], model, coeffs)
        split_bounds[split] = None if bounds is None else torch.from_numpy(bounds[idx]).float()
        return Split(torch.from_numpy(np.stack(images)), cams, [keys[i] for i in idx], stack_alpha(alphas))

    splits = _split_indices(meta, keys, root, path, test_every)
    a = positive_number(meta.get("aabb_scale", 1), "aabb_scale", path)
    if "aabb" in meta:
        default_box = _file_box(meta["aabb"], path)
    elif transform is None:
        default_box = ((-0.5 * a / NGP_SCALE,) * 3, (0.5 * a / NGP_SCALE,) * 3)
    else:
        default_box = ((0.5 - 0.5 * a,) * 3, (0.5 + 0.5 * a,) * 3)
    scene = dict(name=root.resolve().name, train=load("train", splits["train"]), test=load("test", splits["test"]),
                 aabb=box_tensor(aabb, default_box), background=bg,
                 val=load("val", splits["val"]) if "val" in splits else None)
    if bounds is None:
        return SceneData(**scene)
    world_from_file = torch.eye(4, dtype=torch.float64)
    if transform is not None:
        world_from_file[:3, :3] *= transform[0]
        world_from_file[:3, 3] = transform[1].double()
    return LlffScene(**scene, train_bounds=split_bounds["train"], test_bounds=split_bounds["test"],
                     world_from_file=world_from_file)
