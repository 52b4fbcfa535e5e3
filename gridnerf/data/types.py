"""Plain containers shared by every loader: cameras, image splits and a scene (with depth bounds)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class Cameras:
    """A set of cameras of one image size, pinhole unless a lens distortion model is given.

    c2w: [N, 4, 4] float32 camera-to-world, OpenGL convention (camera looks down -Z, +Y up).
    intrinsics: [N, 4] float32 (fx, fy, cx, cy) in pixels.
    distortion: None (pinhole) or a gridnerf.distortion model, "OPENCV" | "OPENCV_FISHEYE", shared by the set;
    distortion_coeffs: [N, K] float32 in that model's order (OPENCV k1, k2, p1, p2, k3; fisheye k1..k4),
    on normalised image coordinates (unchanged by downscaling).
    """

    c2w: torch.Tensor
    intrinsics: torch.Tensor
    width: int
    height: int
    distortion: str | None = None
    distortion_coeffs: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.c2w.shape[0]

    @property
    def distorted(self) -> bool:
        """Whether rays must go through the distortion model (gridnerf.distortion.CameraRays)."""
        return self.distortion not in (None, "PINHOLE")


@dataclass
class Split:
    """Images of one split with their cameras; images [N, H, W, 3] float32 in [0, 1], already
    composited over the scene background; alpha [N, H, W] float32 their coverage where the source had
    one (RGBA photographs of a train split, rendered scenes), else None. Training over random
    backgrounds needs it."""

    images: torch.Tensor
    cameras: Cameras
    names: list[str] = field(default_factory=list)
    alpha: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.images.shape[0]


@dataclass
class SceneData:
    """A scene ready for training: splits, the bounding box [2, 3] (min, max) and background [3]."""

    name: str
    train: Split
    test: Split
    aabb: torch.Tensor
    background: torch.Tensor
    val: Split | None = None


@dataclass
class LlffScene(SceneData):
    """SceneData plus per-view depth bounds [N, 2] float32 (near, far) of each split's views, in world units
    (LLFF's poses_bounds.npy, a transforms.json's "depth_bounds"), and the similarity world_from_file [4, 4]
    float64 applied to the file's world frame (p_world = world_from_file @ [p_file, 1])."""

    train_bounds: torch.Tensor | None = None
    test_bounds: torch.Tensor | None = None
    world_from_file: torch.Tensor | None = None
