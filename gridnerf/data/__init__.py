"""Dataset loading: NeRF-Synthetic (Blender), instant-ngp / nerfstudio, LLFF and COLMAP captures, returned as
SceneData. Imports torch, numpy and imageio only (no Warp, no renderer); built-in scenes are gridnerf.scenes'."""
from __future__ import annotations

from pathlib import Path

from ..errors import DataError
from .blender import load_blender
from .capture import find_colmap_model, load_colmap
from .llff import load_llff
from .nerfstudio import load_nerfstudio
from .types import Cameras, SceneData, Split

__all__ = ["load_dataset", "load_blender", "load_nerfstudio", "load_llff", "load_colmap", "Cameras", "SceneData",
           "Split"]


def load_dataset(source, scenes=(), **kwargs) -> SceneData:
    """A dataset path, its format detected from the files, in this order: transforms_train.json -> Blender,
    transforms.json (folder or the file itself) -> instant-ngp / nerfstudio, poses_bounds.npy -> LLFF
    (downscale picks images_<d>), a COLMAP model (sparse/0/cameras.bin|txt + images.bin|txt) beside images/
    -> converted in memory and loaded like nerfstudio. kwargs go to the loader; `scenes` (the built-in
    names) only words the not-found message."""
    path = Path(source)
    if not path.exists():
        builtin = f" (and not a built-in scene: {', '.join(scenes)})" if scenes else ""
        raise DataError(f"{path}: dataset folder not found{builtin}")
    if path.is_file():
        if path.name in ("transforms_train.json", "transforms_val.json", "transforms_test.json"):
            return load_blender(path.parent, **kwargs)
        return load_nerfstudio(path, **kwargs)
    if (path / "transforms_train.json").is_file():
        return load_blender(path, **kwargs)
    if (path / "transforms.json").is_file():
        return load_nerfstudio(path, **kwargs)
    if (path / "poses_bounds.npy").is_file():
        return load_llff(path, **kwargs)
    if find_colmap_model(path) is not None:
        return load_colmap(path, **kwargs)
    raise DataError(f"{path}: no dataset found (expected transforms_train.json, transforms.json, poses_bounds.npy "
                    "or a COLMAP model in sparse/0)")
