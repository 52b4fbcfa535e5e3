"""Scene loading: NeRF-Synthetic (Blender), instant-ngp / nerfstudio captures and built-in analytic
scenes, all returned as SceneData. Imports torch, numpy and imageio only (no Warp)."""
from __future__ import annotations

from pathlib import Path

from ..errors import DataError
from .blender import load_blender
from .nerfstudio import load_nerfstudio
from .procedural import SCENES, AnalyticScene, analytic_field, make_procedural_scene
from .types import Cameras, SceneData, Split

__all__ = ["load_scene", "load_blender", "load_nerfstudio", "make_procedural_scene", "analytic_field",
           "AnalyticScene", "SCENES", "Cameras", "SceneData", "Split"]


def load_scene(source: str, **kwargs) -> SceneData:
    """A built-in scene name (see SCENES) or a dataset path, its format detected from the files:
    transforms_train.json -> Blender, transforms.json (folder or the file itself) -> instant-ngp /
    nerfstudio. kwargs go to the matching loader."""
    if str(source) in SCENES:
        return make_procedural_scene(str(source), **kwargs)
    path = Path(source)
    if not path.exists():
        raise DataError(f"{path}: dataset folder not found (and not a built-in scene: {', '.join(SCENES)})")
    if path.is_file():
        if path.name in ("transforms_train.json", "transforms_val.json", "transforms_test.json"):
            return load_blender(path.parent, **kwargs)
        return load_nerfstudio(path, **kwargs)
    if (path / "transforms_train.json").is_file():
        return load_blender(path, **kwargs)
    if (path / "transforms.json").is_file():
        return load_nerfstudio(path, **kwargs)
    raise DataError(f"{path}: no transforms file (expected transforms_train.json or transforms.json)")
