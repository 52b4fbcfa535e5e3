"""COLMAP capture folders: find the sparse model next to the images, convert it to a transforms dict
(gridnerf.data.colmap) and load it like a nerfstudio capture, in memory, with a box sized from the model.

Layout: DIR/images/ holds the photographs; the model is the first of DIR/sparse/0, DIR/sparse, DIR/colmap/sparse/0
with a cameras.bin or cameras.txt (and images.bin / images.txt beside it). The box is the model's 3D points'
[1, 99] percentiles per axis grown by 10 % of that size each side (colmap world units, unscaled), unless aabb
is given; a model without points3D gets the box of the camera centres grown by its largest side each way.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .blender import data_error
from .colmap import colmap_to_transforms, read_points3d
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


def capture_box(model_dir, transforms: dict, percentile: float = 1.0, margin: float = 0.1) -> np.ndarray:
    """[2, 3] box of a COLMAP capture in its world frame (see the module docstring)."""
    model_dir = Path(model_dir)
    files = [model_dir / f"points3D{e}" for e in (".bin", ".txt") if (model_dir / f"points3D{e}").is_file()]
    pts = read_points3d(files[0]).xyz if files else np.zeros((0, 3))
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
    meta = colmap_to_transforms(model, images, relative_to=root)
    box = capture_box(model, meta) if aabb is None else aabb
    return load_nerfstudio(meta, root=root, origin=model, aabb=box, **kwargs)
