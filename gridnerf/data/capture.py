"""COLMAP capture folders: find the sparse model next to the images, convert it to a transforms dict
(gridnerf.data.colmap) and load it like a nerfstudio capture, in memory, with a box sized from the model.

Layout: DIR/images/ holds the photographs; the model is the first of DIR/sparse/0, DIR/sparse, DIR/colmap/sparse/0
with a cameras.bin or cameras.txt (and images.bin / images.txt beside it). The box is the model's 3D points'
[1, 99] percentiles per axis grown by 10 % of that size each side (colmap world units, unscaled), unless aabb
is given; a model without points3D gets the box of the camera centres grown by its largest side each way.

capture_transforms makes the transforms.json of `gridnerf import colmap` and `process` from a model: the same
dict load_colmap loads, plus that box as its "aabb" key, so that the file loads to the same cameras, box and
per-view depth bounds (colmap_to_transforms' "depth_bounds", which scene.space = "ndc" needs). points3D is
read once for both.
The loaders read images only from inside a transforms.json's folder (resolve_image refuses '../' paths), so
photographs kept elsewhere are reached through a relative symlink FOLDER/images (image_link).
"""
from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np

from ..files import atomic_write_bytes
from .blender import data_error
from .colmap import ColmapPoints, colmap_to_transforms, model_file, read_cameras, read_points3d
from .nerfstudio import load_nerfstudio
from .types import SceneData

MODEL_DIRS = ("sparse/0", "sparse", "colmap/sparse/0")


def find_colmap_model(root) -> Path | None:
    """The COLMAP model folder of a capture folder (see the module docstring), or None."""
    root = Path(root)
    for sub in MODEL_DIRS:
        d = root / sub
        if any((d / f"cameras{e}").is_file() for e in (".bin", ".txt")):
            return d
    return None


def model_points(model_dir) -> ColmapPoints | None:
    """The model's points3D.bin (else points3D.txt), or None when it has neither."""
    files = [Path(model_dir) / f"points3D{e}" for e in (".bin", ".txt") if (Path(model_dir) / f"points3D{e}").is_file()]
    return read_points3d(files[0]) if files else None


def capture_box(model_dir, transforms: dict, percentile: float = 1.0, margin: float = 0.1,
                points: ColmapPoints | None = None) -> np.ndarray:
    """[2, 3] box of a COLMAP capture in its world frame (see the module docstring); points: the model's
    points3D when already read."""
    points = model_points(model_dir) if points is None else points
    pts = points.xyz if points is not None else np.zeros((0, 3))
    if len(pts) >= 8:
        lo, hi = np.percentile(pts, percentile, 0), np.percentile(pts, 100.0 - percentile, 0)
        pad = margin * (hi - lo) + 1e-6 * max(1.0, float(np.abs(pts).max()))
        return np.stack([lo - pad, hi + pad])
    centres = np.array([np.asarray(f["transform_matrix"])[:3, 3] for f in transforms["frames"]])
    lo, hi = centres.min(0), centres.max(0)
    side = max(float((hi - lo).max()), 1e-3)
    return np.stack([lo - side, hi + side])


def load_colmap(root, *, aabb=None, **kwargs) -> SceneData:
    """A capture folder with a COLMAP model and DIR/images -> SceneData (kwargs: load_nerfstudio's)."""
    root = Path(root)
    model = find_colmap_model(root)
    if model is None:
        raise data_error(root, f"no COLMAP model (cameras.bin or cameras.txt in {', '.join(MODEL_DIRS)})")
    images = root / "images"
    if not images.is_dir():
        raise data_error(images, f"images folder not found (the photographs of the COLMAP model in {model} "
                                 "are read from here)")
    points = model_points(model)
    meta = colmap_to_transforms(model, images, relative_to=root, points=points)
    box = capture_box(model, meta, points=points) if aabb is None else aabb
    return load_nerfstudio(meta, root=root, origin=model, aabb=box, **kwargs)


def model_and_images(folder, images=None) -> tuple[Path, Path]:
    """(model folder, images folder) of a capture folder (see find_colmap_model) or of a model folder itself;
    the images are `images` if given, else the images/ folder of the capture (for a model folder given
    directly: of the nearest of its three parents holding one). DataError when either is not there."""
    folder = Path(folder)
    if not folder.is_dir():
        raise data_error(folder, "folder not found")
    direct = any((folder / f"cameras{e}").is_file() for e in (".bin", ".txt"))
    model = folder if direct else find_colmap_model(folder)
    if model is None:
        raise data_error(folder, f"no COLMAP model (cameras.bin or cameras.txt here or in {', '.join(MODEL_DIRS)})")
    if images is not None:
        images = Path(images)
        if not images.is_dir():
            raise data_error(images, "images folder not found")
        return model, images
    homes = [folder, *list(folder.parents)[:3]] if direct else [folder]
    found = next((h / "images" for h in homes if (h / "images").is_dir()), None)
    if found is None:
        raise data_error(homes[-1] / "images", f"images folder not found (the photographs of the model in {model}); "
                                                "pass --images FOLDER")
    return model, found


def image_link(images_dir, folder, replace: bool = False) -> Path | None:
    """None when images_dir lies inside folder; else folder/images, the link through which a transforms.json
    in folder reaches the photographs (make_image_link), when that is free, already leads there, or is a
    symlink and replace is on; otherwise DataError."""
    base, target = os.path.abspath(folder), os.path.abspath(images_dir)
    if os.path.commonpath([base, target]) == base:
        return None
    link = Path(folder) / "images"
    if not os.path.lexists(link) or os.path.realpath(link) == os.path.realpath(target) or (replace and link.is_symlink()):
        return link
    raise data_error(link, f"exists and is not the photographs' folder {images_dir}: a transforms.json in {folder} "
                           f"reaches photographs outside it through this link; choose another output folder")


def make_image_link(link, images_dir, seen_from=None) -> None:
    """link -> images_dir as a relative symlink (relative to seen_from, default link's folder: where the link
    will finally be), replacing a symlink leading elsewhere; nothing when it already leads there."""
    link = Path(link)
    if os.path.lexists(link) and os.path.realpath(link) == os.path.realpath(images_dir):
        return
    if link.is_symlink():
        link.unlink()
    os.symlink(os.path.relpath(os.path.abspath(images_dir), os.path.abspath(seen_from or link.parent)), link,
               target_is_directory=True)


def capture_transforms(model_dir, images_dir, out_file, link=None) -> dict:
    """The transforms.json dict of a COLMAP model (colmap_to_transforms: file paths relative to out_file's
    folder, through `link` (image_link's) when given) with the capture's box as "aabb" (capture_box)."""
    points = model_points(model_dir)
    if link is None:
        meta = colmap_to_transforms(model_dir, images_dir, relative_to=Path(out_file).parent, points=points)
    else:
        meta = colmap_to_transforms(model_dir, images_dir, relative_to=images_dir, points=points)
        rel = Path(os.path.relpath(os.path.abspath(link), os.path.abspath(Path(out_file).parent)))
        for f in meta["frames"]:
            f["file_path"] = (rel / f["file_path"]).as_posix()
    meta["aabb"] = capture_box(model_dir, meta, points=points).tolist()
    return meta


def describe_model(model_dir, meta: dict) -> str:
    """'20 views, 1 camera (OPENCV 252x189), 774 points' of a model and its transforms dict."""
    model_dir = Path(model_dir)
    cams = read_cameras(model_file(model_dir, "cameras"))
    kinds = Counter(f"{c.model} {c.width}x{c.height}" for c in cams.values())
    listed = ", ".join(k if n == 1 else f"{n} x {k}" for k, n in kinds.items())
    files = [model_dir / f"points3D{e}" for e in (".bin", ".txt") if (model_dir / f"points3D{e}").is_file()]
    points = f"{len(read_points3d(files[0]))} points" if files else "no points3D (box from the cameras)"
    return f"{len(meta['frames'])} views, {len(cams)} camera{'s' if len(cams) != 1 else ''} ({listed}), {points}"


def write_transforms(path, meta: dict) -> None:
    """meta as indented JSON at path, written atomically."""
    atomic_write_bytes(Path(path), (json.dumps(meta, indent=2) + "\n").encode("utf-8"))
