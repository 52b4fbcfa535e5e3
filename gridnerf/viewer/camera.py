"""Cameras between the browser (viser) and gridnerf, and nerfstudio's camera_path.json (numpy only: no viser
import, so `gridnerf render --path` works without the viewer extra).

viser reports a camera as wxyz (R_world_camera) and position in the OpenCV convention (+Z forward, +Y down)
with a vertical field of view in radians; gridnerf's c2w is OpenGL (looks down -Z, +Y up): the two differ by
diag(1, -1, -1) on the camera axes. A view of W x H pixels with vertical fov has fx = fy = H / 2 / tan(fov / 2)
and its principal point at the centre, as nerfstudio's camera paths and the built-in scenes' cameras.

camera_path.json (nerfstudio's layout): render_width/height, fps, seconds, camera_path: [{camera_to_world:
16 floats, an OpenGL c2w row-major; fov: vertical degrees; aspect}], keyframes: [{matrix: 16 floats, the
viewer's (OpenCV) pose row-major; fov; aspect; ...}]. `gridnerf render --path` renders camera_path.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError

GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # flips camera y and z: OpenCV <-> OpenGL (its own inverse)


def quat_to_matrix(wxyz) -> np.ndarray:
    """Unit quaternion (w, x, y, z) [4] -> rotation [3, 3] (normalised first)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r) -> np.ndarray:
    """Rotation [3, 3] -> unit quaternion (w, x, y, z) [4] with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def c2w_from_viser(wxyz, position) -> np.ndarray:
    """A viser camera (OpenCV wxyz, position [3]) -> OpenGL c2w [4, 4] float64."""
    c2w = np.eye(4)
    c2w[:3, :3] = quat_to_matrix(wxyz) @ GL_FROM_CV
    c2w[:3, 3] = np.asarray(position, dtype=np.float64)
    return c2w


def viser_from_c2w(c2w) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL c2w [4, 4] (or [3, 4]) -> viser's (wxyz [4], position [3]) in OpenCV."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return matrix_to_quat(c2w[:3, :3] @ GL_FROM_CV), c2w[:3, 3].copy()


def focal_from_fov(fov_y: float, height: int) -> float:
    """Vertical fov (radians) and image height -> focal length in pixels."""
    return 0.5 * height / math.tan(0.5 * fov_y)


def fov_from_focal(fy: float, height: int) -> float:
    """Focal length (pixels) and image height -> vertical fov in radians."""
    return 2.0 * math.atan(0.5 * height / fy)


def view_size(aspect: float, height: int) -> tuple[int, int]:
    """(width, height) of a view `height` pixels tall with `aspect` = width / height (both >= 1)."""
    height = max(1, int(height))
    return max(1, int(round(aspect * height))), height


def make_cameras(c2w, fov_y, width: int, height: int):
    """OpenGL c2w [N, 4, 4] (or [4, 4]) and vertical fovs [N] (radians; a float for all) -> gridnerf Cameras
    of width x height pixels, principal point at the centre."""
    import torch

    from ..data.types import Cameras

    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    fov = np.broadcast_to(np.asarray(fov_y, dtype=np.float64), (c2w.shape[0],))
    f = 0.5 * height / np.tan(0.5 * fov)
    intr = np.stack([f, f, np.full_like(f, 0.5 * width), np.full_like(f, 0.5 * height)], -1)
    return Cameras(torch.from_numpy(c2w).float(), torch.from_numpy(intr).float(), int(width), int(height))


@dataclass
class Keyframe:
    """A camera path keyframe: OpenGL c2w [4, 4], vertical fov (radians) and aspect (width / height)."""

    c2w: np.ndarray
    fov: float
    aspect: float


def slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (the short way round)."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    a = math.acos(d)
    return (math.sin((1 - t) * a) * q0 + math.sin(t * a) * q1) / math.sin(a)


def interpolate(keyframes: list[Keyframe], frames: int) -> list[Keyframe]:
    """`frames` cameras spread evenly in time over the keyframes (equal time per transition): positions and
    fovs linearly, rotations by slerp. One keyframe -> `frames` copies of it."""
    if not keyframes:
        raise ConfigError("a camera path needs at least one keyframe")
    frames = max(1, int(frames))
    if len(keyframes) == 1:
        return [keyframes[0]] * frames
    out = []
    spans = len(keyframes) - 1
    for i in range(frames):
        s = spans * i / max(1, frames - 1)
        k = min(int(s), spans - 1)
        t = s - k
        a, b = keyframes[k], keyframes[k + 1]
        c2w = np.eye(4)
        c2w[:3, :3] = quat_to_matrix(slerp(matrix_to_quat(a.c2w[:3, :3]), matrix_to_quat(b.c2w[:3, :3]), t))
        c2w[:3, 3] = (1 - t) * a.c2w[:3, 3] + t * b.c2w[:3, 3]
        out.append(Keyframe(c2w, (1 - t) * a.fov + t * b.fov, (1 - t) * a.aspect + t * b.aspect))
    return out


def camera_path_dict(keyframes: list[Keyframe], width: int, height: int, fps: int = 24,
                     seconds_per_transition: float = 2.0) -> dict:
    """nerfstudio's camera_path.json for the keyframes: keyframes plus camera_path interpolated at fps."""
    seconds = seconds_per_transition * max(1, len(keyframes) - 1)
    frames = max(1, int(round(fps * seconds))) if len(keyframes) > 1 else 1
    path = interpolate(keyframes, frames)
    return {
        "camera_type": "perspective",
        "render_width": int(width), "render_height": int(height),
        "fps": int(fps), "seconds": seconds if len(keyframes) > 1 else 1.0 / fps,
        "is_cycle": False, "smoothness_value": 0.0,
        "default_fov": math.degrees(keyframes[0].fov), "default_transition_sec": seconds_per_transition,
        "keyframes": [{"matrix": _cv_pose(k.c2w).reshape(-1).tolist(), "fov": math.degrees(k.fov),
                       "aspect": k.aspect, "override_transition_enabled": False, "override_transition_sec": None}
                      for k in keyframes],
        "camera_path": [{"camera_to_world": k.c2w.reshape(-1).tolist(), "fov": math.degrees(k.fov),
                         "aspect": k.aspect} for k in path],
    }


def _cv_pose(c2w: np.ndarray) -> np.ndarray:
    pose = np.array(c2w, dtype=np.float64)
    pose[:3, :3] = pose[:3, :3] @ GL_FROM_CV
    return pose


def read_camera_path(path) -> tuple[object, int]:
    """camera_path.json -> (gridnerf Cameras of its camera_path at render_width x render_height, fps).
    A missing file, bad JSON or a missing or malformed key -> ConfigError naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such camera path file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable camera path JSON ({type(e).__name__})") from None
    try:
        width, height = int(data["render_width"]), int(data["render_height"])
        fps = int(round(float(data.get("fps", 24))))
        cams = data["camera_path"]
        c2w = np.array([np.asarray(c["camera_to_world"], dtype=np.float64).reshape(4, 4) for c in cams])
        fov = np.radians(np.array([float(c["fov"]) for c in cams]))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path}: not a nerfstudio camera_path.json ({type(e).__name__}: {e}); expected "
                          f"render_width, render_height and camera_path[].camera_to_world / fov") from None
    if not cams:
        raise ConfigError(f"{path}: camera_path is empty")
    if width < 1 or height < 1 or fps < 1:
        raise ConfigError(f"{path}: render_width, render_height and fps must be >= 1")
    if not (np.isfinite(c2w).all() and np.isfinite(fov).all() and ((fov > 0) & (fov < math.pi)).all()):
        raise ConfigError(f"{path}: camera_path holds a non-finite pose or a fov outside (0, 180) degrees")
    return make_cameras(c2w, fov, width, height), fps


def camera_path_split(path):
    """camera_path.json -> (a gridnerf Split of its cameras without images, named path_NNN; fps)."""
    import torch

    from ..data.types import Split

    cams, fps = read_camera_path(path)
    return Split(torch.zeros(len(cams), 0, 0, 3), cams, [f"path_{i:03d}" for i in range(len(cams))]), fps
