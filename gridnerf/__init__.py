"""gridnerf: a hybrid voxel-grid NeRF with Warp kernels, occupancy-grid skipping and a dense reference.

Importing this package compiles nothing: Warp modules build on their first launch.
"""
from .ops import composite
from .types import RenderOutput

__all__ = ["composite", "RenderOutput", "render_rays"]


def __getattr__(name):
    if name == "render_rays":
        from .render import render_rays

        return render_rays
    raise AttributeError(name)
