"""gridnerf: a hybrid voxel-grid NeRF with Warp kernels, occupancy-grid skipping and a dense reference.

Importing this package loads neither Warp nor any kernel: `composite` and `render_rays` are resolved on
first use, and Warp builds each kernel module on its first launch.
"""
from .types import RenderOutput

__all__ = ["composite", "RenderOutput", "render_rays"]


def __getattr__(name):
    if name == "composite":
        from .ops import composite

        return composite
    if name == "render_rays":
        from .render import render_rays

        return render_rays
    raise AttributeError(name)
