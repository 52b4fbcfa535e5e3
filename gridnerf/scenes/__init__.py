"""Scenes by name or path: the built-in analytic scenes (rendered by the dense reference renderer) and
datasets on disk (gridnerf.data's loaders), all returned as SceneData."""
from __future__ import annotations

from ..data import SceneData, load_dataset
from .analytic import SCENES, AnalyticScene, analytic_field
from .procedural import make_procedural_scene

__all__ = ["load_scene", "SCENES", "AnalyticScene", "analytic_field", "make_procedural_scene"]


def load_scene(source: str, **kwargs) -> SceneData:
    """A built-in scene name (see SCENES) or a dataset path (see gridnerf.data.load_dataset); kwargs go to
    the matching loader."""
    if str(source) == "unbounded":
        from .unbounded import make_unbounded_scene

        return make_unbounded_scene(**kwargs)
    if str(source) in SCENES:
        return make_procedural_scene(str(source), **kwargs)
    return load_dataset(source, scenes=SCENES, **kwargs)
