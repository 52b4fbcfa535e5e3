"""Dataset loading: NeRF-Synthetic (Blender) and instant-ngp / nerfstudio captures, returned as SceneData.
Imports torch, numpy and imageio only (no Warp, no renderer); built-in scenes are gridnerf.scenes'."""
from __future__ import annotations

from pathlib import Path

from ..errors import DataError
from .blender import load_blender
from .nerfstudio import load_nerfstudio
from .types import Cameras, SceneData, Split

__all__ = ["load_dataset", "load_blender", "load_nerfstudio", "Cameras", "SceneData", "Split"]


def load_dataset(source, scenes=(), **kwargs) -> SceneData:
    """A dataset path, its format detected from the files: transforms_train.json -> Blender,
    transforms.json (folder or the file itself) -> instant-ngp / nerfstudio. kwargs go to the loader;
    `scenes` (the built-in names) only words the not-found message."""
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
    raise DataError(f"{path}: no transforms file (expected transforms_train.json or transforms.json)")
