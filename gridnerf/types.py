"""Result types shared by the accelerated and the reference renderers (and relighting's Surface)."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """Per-ray render results: rgb [R, 3], opacity [R], depth [R] (weighted mean of sample
    midpoints, not normalised by opacity) and samples_per_ray [R] (samples actually evaluated).
    aux_rgb [R, 3]: another estimate of the same pixels that training fits with the same photometric loss
    (NeRF's coarse network); None for the grid and outside training."""

    rgb: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    samples_per_ray: torch.Tensor
    aux_rgb: torch.Tensor | None = None

    @staticmethod
    def cat(parts: list["RenderOutput"]) -> "RenderOutput":
        return RenderOutput(*(torch.cat([getattr(p, k) for p in parts]) for k in
                              ("rgb", "opacity", "depth", "samples_per_ray")))


@dataclass
class Surface:
    """Per camera ray: albedo (premultiplied by opacity) [R, 3], opacity [R], point [R, 3], normal [R, 3]."""

    albedo: torch.Tensor
    opacity: torch.Tensor
    point: torch.Tensor
    normal: torch.Tensor


def as_resolution(resolution) -> tuple[int, int, int]:
    """An int or a triple -> a triple of ints (a grid's cells or vertices per axis)."""
    if isinstance(resolution, int):
        return (resolution,) * 3
    res = tuple(int(r) for r in resolution)
    if len(res) != 3:
        raise ValueError(f"resolution needs 3 entries, got {resolution}")
    return res
