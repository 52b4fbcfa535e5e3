"""One viewer frame: what it renders from (FieldView: a trainer's field, or a snapshot of it) and how it is
rendered (FrameJob: the view's rays in slices, each one short device turn, then an 8-bit image).

rgb / depth / opacity come from render_rays with the run's estimator, eval step, chunk and mlp dtype, exactly
as Trainer.render_view (so the viewer's frame of a pose is `gridnerf render`'s image of it); visibility and
relit need a visibility head and use gridnerf.relight as `gridnerf relight` does (a directional light).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field as dc_field

import numpy as np
import torch

from ..rays import camera_rays
from ..render import render_rays

OUTPUTS = ("rgb", "depth", "opacity")
HEAD_OUTPUTS = ("visibility", "relit")  # only with a visibility head


@dataclass
class LightSettings:
    """The viewer's relight light: a direction by polar angle theta (degrees from +Z) and azimuth phi."""

    theta: float = 45.0
    phi: float = 30.0
    intensity: float = 1.0
    ambient: float = 0.1


@dataclass
class FieldView:
    """What frames are rendered from: the field, its estimator (None: uniform marching), the box [2, 3], the
    eval step, the run's background [3], chunk, mlp dtype and an optional visibility head."""

    field: torch.nn.Module
    estimator: object
    aabb: torch.Tensor
    step: float
    background: torch.Tensor
    chunk: int
    mlp_dtype: str
    head: object = None
    step_index: int = 0  # the training step the view shows
    extra: dict = dc_field(default_factory=dict)
    space: object = None  # the trainer's gridnerf.spaces space (None: the box, rays as they are)

    @classmethod
    def of(cls, trainer, head=None, snapshot: bool = False) -> "FieldView":
        """The trainer's own field (snapshot=False: for a loaded run, nothing trains it) or a copy taken now
        (training: call it where the trainer is between steps). The live field's train/eval mode is left as
        it is; the view's field is in eval mode."""
        field, est = trainer.field, trainer.estimator
        if snapshot:
            field = copy.deepcopy(field)  # a Parameter's deepcopy leaves its .grad behind
            field.__dict__.pop("query", None)  # progress.SampleCounter's wrapper counts the live field only
            field.eval()
            est = copy.deepcopy(est) if est is not None else None
            head = copy.deepcopy(head) if head is not None else None
        elif field.training:
            field.eval()
        rc = trainer.cfg.render
        return cls(field, est, trainer.aabb, trainer.eval_step_size, trainer.background, rc.chunk, rc.mlp_dtype,
                   head, int(trainer.global_step), space=getattr(trainer, "space", None))

    @property
    def device(self) -> torch.device:
        return self.aabb.device

    def outputs(self) -> tuple[str, ...]:
        return OUTPUTS + (HEAD_OUTPUTS if self.head is not None else ())


@dataclass
class FrameJob:
    """Render one view (gridnerf Cameras with one camera) of `output` over `background` ([3] in [0, 1], or
    None for the run's) in slices: call step(n_rays) until done, then image() -> uint8 [H, W, 3]."""

    view: FieldView
    cameras: object
    output: str = "rgb"
    background: torch.Tensor | None = None
    light: LightSettings = dc_field(default_factory=LightSettings)
    done_rays: int = 0
    parts: list = dc_field(default_factory=list)

    def __post_init__(self):
        if self.output not in self.view.outputs():
            raise ValueError(f"output {self.output!r}: not one of {self.view.outputs()}")
        cams, dev = self.cameras, self.view.device
        self.rays = camera_rays(cams.c2w[0].to(dev), cams.intrinsics[0].to(dev), cams.width, cams.height)
        self.total = cams.width * cams.height
        bg = self.view.background if self.background is None else self.background
        self.bg = bg.to(dev).float()

    @property
    def done(self) -> bool:
        return self.done_rays >= self.total

    @torch.no_grad()
    def step(self, n_rays: int) -> None:
        """Render the next n_rays rays (the caller holds the device turn)."""
        s, e = self.done_rays, min(self.total, self.done_rays + max(1, int(n_rays)))
        o, d = self.rays[0][s:e], self.rays[1][s:e]
        v = self.view
        if self.output in ("rgb", "depth", "opacity"):
            def fn(o2, d2):
                return render_rays(v.field, o2, d2, v.aabb, v.step, self.bg, v.estimator, chunk=v.chunk,
                                   mlp_dtype=v.mlp_dtype, space=None if v.space is None else v.space.sampling)
            out = fn(o, d) if v.space is None else v.space.render(fn, o, d)  # as Trainer.render_view
            part = {"rgb": out.rgb, "depth": out.depth, "opacity": out.opacity}[self.output]
            if self.output == "depth":
                part = torch.stack([out.depth, out.opacity], -1)
        else:
            part = self._relight(o, d)
        self.parts.append(part.float().cpu())
        self.done_rays = e

    def _relight(self, o, d):
        from ..relight import camera_surface, directional_light, head_visibility, relight_rays

        v, lt = self.view, self.light
        vis = head_visibility(v.head)
        h = float(v.field.voxel_size().max())
        light = directional_light(lt.theta, lt.phi, lt.intensity)
        if self.output == "relit":
            return relight_rays(v.field, o, d, v.aabb, v.step, light, vis, normal_h=h, bias=2.0 * h,
                                ambient=lt.ambient, background=self.bg, estimator=v.estimator, chunk=v.chunk)
        surf = camera_surface(v.field, o, d, v.aabb, v.step, h, v.estimator, v.chunk)
        w = light.direction.to(o).expand_as(o)
        shadow, _ = vis(surf.point + 2.0 * h * surf.normal, w)
        a = surf.opacity[:, None]
        return a * shadow[:, None].expand(-1, 3) + (1.0 - a) * self.bg.to(o)

    def image(self) -> np.ndarray:
        """The finished frame as uint8 [H, W, 3] (depth: turbo-coloured over the covered pixels, the
        background elsewhere; opacity: grey levels)."""
        cams = self.cameras
        x = torch.cat(self.parts).numpy()
        if self.output == "depth":
            x = depth_colours(x[:, 0], x[:, 1], self.bg.cpu().numpy())
        elif self.output == "opacity":
            x = np.repeat(x[:, None], 3, 1)
        return to_uint8(x.reshape(cams.height, cams.width, 3))


def to_uint8(img: np.ndarray) -> np.ndarray:
    """[..., 3] floats in [0, 1] -> uint8 as `gridnerf render` writes them (clamp, * 255, round)."""
    return (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def depth_colours(depth: np.ndarray, opacity: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Expected depth [R] (weighted by opacity [R]) -> turbo colours [R, 3]: the depth given a hit, spread
    over its 2nd..98th percentile of the pixels with opacity > 0.5, mixed with the background by opacity."""
    from matplotlib import colormaps

    hit = depth / np.maximum(opacity, 1e-6)
    solid = opacity > 0.5
    if solid.any():
        lo, hi = np.percentile(hit[solid], [2.0, 98.0])
    else:
        lo, hi = 0.0, 1.0
    t = np.clip((hit - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    rgb = colormaps["turbo"](t)[:, :3]
    a = np.clip(opacity, 0.0, 1.0)[:, None]
    return a * rgb + (1.0 - a) * np.asarray(background, dtype=np.float64)[None]


def frame_size(canvas_w: int, canvas_h: int, max_side: int, scale: float) -> tuple[int, int]:
    """(width, height) to render for a browser canvas: at most max_side pixels on the longer side, times
    scale, at the canvas' aspect (at least 1 x 1)."""
    cw, ch = max(1, int(canvas_w)), max(1, int(canvas_h))
    s = min(1.0, max_side / max(cw, ch)) * max(scale, 1e-3)
    h = max(1, int(round(ch * s)))
    return max(1, int(round(h * cw / ch))), h


def preview_size(width: int, height: int, factor: int = 4, min_side: int = 16) -> tuple[int, int]:
    """A low-resolution size for frames while the camera moves: each side / factor, at least min_side
    pixels on the shorter one (never above the full size)."""
    f = max(1.0, min(float(factor), min(width, height) / min_side))
    return max(1, int(math.ceil(width / f))), max(1, int(math.ceil(height / f)))
