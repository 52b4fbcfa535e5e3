"""NeRF-Synthetic (Blender) loader: transforms_{train,val,test}.json with camera_angle_x and 4x4
OpenGL camera-to-world matrices, RGBA PNGs composited over a white or black background.

The file helpers here (JSON, safe image paths, image decoding, camera checks, area downscaling) are
shared with the nerfstudio loader. Every problem raises DataError with one line naming the file.
"""
from __future__ import annotations

import json
import math
import os
import re
import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from ..errors import DataError
from ..files import UnsafeFile, check_regular, read_regular
from .types import Cameras, SceneData, Split

BLENDER_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
IMAGE_EXTENSIONS = (".png", ".PNG", ".jpg", ".JPG", ".jpeg", ".JPEG", ".exr", ".EXR")
JSON_LIMIT = 256 << 20  # bytes of a transforms JSON file
IMAGE_LIMIT = 2 << 30  # bytes of an image file
MAX_PIXELS = 1 << 27  # pixels of an image (134 M, e.g. 11585 x 11585): above, a decompression bomb is refused
ORTHONORMAL_TOL = 1e-3  # max |R^T R - I| of a camera's rotation
FLOAT32_MAX = float(np.finfo(np.float32).max)


def data_error(path, message: str) -> DataError:
    """DataError with one line "<path>: <message>"."""
    return DataError(f"{path}: {' '.join(str(message).split())}")


def background_colour(background: str) -> torch.Tensor:
    """'white' | 'black' -> [3] float32; 'auto' (scene.background's default) composites over white."""
    if background not in ("auto", "white", "black"):
        raise DataError(f"background must be 'auto', 'white' or 'black', not {background!r}")
    return torch.full((3,), 0.0 if background == "black" else 1.0)


def read_json(path: Path) -> dict:
    """A JSON object from path; missing, unreadable or malformed files raise DataError, and so does anything
    but a regular file of at most JSON_LIMIT bytes (a FIFO or /dev/zero is refused, never read)."""
    try:
        text = read_regular(path, JSON_LIMIT).decode("utf-8")
    except FileNotFoundError:
        raise data_error(path, "file not found") from None
    except UnsafeFile as e:
        raise data_error(path, f"{e} (a transforms JSON file is at most 256 MB)") from None
    except UnicodeDecodeError:
        raise data_error(path, "cannot read: not UTF-8 text (expected a transforms JSON file)") from None
    except OSError as e:
        raise data_error(path, f"cannot read ({e.strerror or e})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise data_error(path, f"malformed JSON at line {e.lineno} column {e.colno} (char {e.pos}): {e.msg}") from None
    if not isinstance(meta, dict):
        raise data_error(path, f"expected a JSON object at the top level, got {type(meta).__name__}")
    return meta


def require(meta: dict, key: str, path: Path, where: str = ""):
    """meta[key], or DataError naming the file (and `where`, e.g. 'frame 3') when it is missing."""
    if key not in meta:
        raise data_error(path, f"{where + ': ' if where else ''}missing key {key!r}")
    return meta[key]


def frames_of(meta: dict, path: Path) -> list[dict]:
    """The non-empty list of frame objects of a transforms file."""
    frames = require(meta, "frames", path)
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise data_error(path, "'frames' must be a list of objects")
    if not frames:
        raise data_error(path, "no frames (empty split)")
    return frames


def resolve_image(root: Path, file_path, json_path: Path, where: str) -> Path:
    """The image file for a frame's file_path, relative to root, trying common extensions when it has none.

    Paths are normalised lexically (symlinks placed inside the dataset are followed when reading) and
    must stay inside root: '../' escapes and absolute paths are refused.
    """
    if not isinstance(file_path, str) or not file_path:
        raise data_error(json_path, f"{where}: 'file_path' must be a non-empty string")
    base = os.path.abspath(root)
    full = os.path.abspath(os.path.join(base, file_path))
    if os.path.commonpath([base, full]) != base:
        raise data_error(json_path, f"{where}: image path {file_path!r} escapes the dataset folder {base}")
    candidates = [full] + [full + ext for ext in IMAGE_EXTENSIONS]
    for c in candidates:
        if os.path.isfile(c):
            return Path(c)
        if os.path.exists(c) and not os.path.isdir(c):  # a FIFO, a device: refused, never opened
            raise data_error(c, f"not a regular file ({where} of {json_path.name}): expected an image file")
    raise data_error(full, f"image not found ({where} of {json_path.name})")


def decode_image(path: Path, where: str) -> np.ndarray:
    """[H, W, C] float32 (C = 1..4: gray, gray + alpha, RGB, RGBA) as stored: integer formats scaled to
    [0, 1], float formats (EXR, ...) untouched. DataError with one line for an unreadable, empty or
    non-regular file, one over IMAGE_LIMIT bytes or MAX_PIXELS pixels (checked from the header, before
    decoding), or a bad shape."""
    expected = "expected a PNG, JPEG or EXR image"
    try:
        if check_regular(path, IMAGE_LIMIT) == 0:
            raise data_error(path, f"empty file (0 bytes; {where}): {expected}")
    except UnsafeFile as e:
        raise data_error(path, f"{e} ({where}): {expected}") from None
    except OSError as e:
        raise data_error(path, f"cannot read ({e.strerror or e}; {where})") from None
    check_pixels(path, where)
    try:
        with warnings.catch_warnings():  # imageio's plugin probing warns about legacy formats
            warnings.simplefilter("ignore")
            img = iio.imread(path)
    except Exception as e:  # imageio/pillow raise many types for unreadable files
        first_sentence = re.split(r"\.\s", str(e))[0][:200]
        raise data_error(path, f"cannot read image ({where}; {expected}): {first_sentence}") from None
    if np.issubdtype(img.dtype, np.integer):
        img = img.astype(np.float32) / np.iinfo(img.dtype).max
    else:
        img = img.astype(np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4) or img.shape[0] == 0 or img.shape[1] == 0:
        raise data_error(path, f"unsupported image shape {tuple(img.shape)} ({where})")
    return img


def check_pixels(path: Path, where: str) -> None:
    """Refuse an image whose header declares more than MAX_PIXELS pixels (a small file can decompress to
    gigabytes). Formats Pillow cannot open lazily are left to the decoder."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - imageio without Pillow
        return
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # DecompressionBombWarning: the limit below decides
            with Image.open(path) as im:
                w, h = im.size
    except Image.DecompressionBombError as e:
        raise data_error(path, f"refused: {' '.join(str(e).split())[:120]} ({where}; at most {MAX_PIXELS:,} "
                               f"pixels: a decompression bomb?)") from None
    except Exception:  # noqa: BLE001 - not a format Pillow opens: the decoder reports it
        return
    if w * h > MAX_PIXELS:
        raise data_error(path, f"refused: the image declares {w}x{h} = {w * h:,} pixels, over the limit of "
                               f"{MAX_PIXELS:,} ({where}; a decompression bomb?)")


def read_image(path: Path, background: torch.Tensor, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """-> (rgb [H, W, 3], alpha [H, W, 1] or None) float32 in [0, 1]; an alpha channel is composited over
    background (straight alpha)."""
    img = decode_image(path, where)
    if not np.isfinite(img).all():  # float formats: must be finite, clipped to [0, 1]
        raise data_error(path, f"image has non-finite pixel values ({where})")
    img = np.clip(img, 0.0, 1.0)
    alpha = img[..., -1:] if img.shape[-1] in (2, 4) else None
    rgb = img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, -1)
    if alpha is not None:
        rgb = rgb * alpha + background.numpy() * (1.0 - alpha)
    return rgb, alpha


def train_alpha(alpha: np.ndarray | None, split: str, downscale: int) -> np.ndarray | None:
    """A frame's coverage [H', W'] as a split keeps it: only for the train split (random backgrounds),
    area-filtered and copied out of the RGBA frame it views; else None."""
    if alpha is None or split != "train":
        return None
    return np.ascontiguousarray(area_downscale(alpha, downscale)[..., 0])


def stack_alpha(alphas: list) -> torch.Tensor | None:
    """[N, H, W] from the frames' alphas, only where every frame had one (a mixed split trains over its
    own background), else None."""
    return torch.from_numpy(np.stack(alphas)) if alphas and all(a is not None for a in alphas) else None


def area_downscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks: [H, W, C] -> [H // f, W // f, C] (a ragged edge is cropped)."""
    if factor == 1:
        return img
    h, w = img.shape[0] // factor, img.shape[1] // factor
    blocks = img[:h * factor, :w * factor].reshape(h, factor, w, factor, -1)
    return blocks.mean((1, 3), dtype=np.float64).astype(np.float32)


def check_downscale(downscale) -> int:
    """downscale as a positive int, or DataError."""
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise DataError(f"downscale must be a positive integer, not {downscale!r}")
    return downscale


def evenly_spaced(n: int, max_images: int | None) -> list[int]:
    """Indices of at most max_images frames spread evenly over n (first and last included)."""
    if max_images is None or max_images >= n:
        return list(range(n))
    if max_images < 1:
        raise DataError(f"max_images must be at least 1, not {max_images}")
    if max_images == 1:
        return [0]
    return sorted({round(i * (n - 1) / (max_images - 1)) for i in range(max_images)})


def parse_c2w(matrix, path: Path, where: str) -> torch.Tensor:
    """A 4x4 (or 3x4) camera-to-world list -> [4, 4] float32; non-finite or singular ones raise."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise data_error(path, f"{where}: 'transform_matrix' is not a numeric matrix") from None
    if m.shape not in ((4, 4), (3, 4)):
        raise data_error(path, f"{where}: 'transform_matrix' must be 4x4 or 3x4, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise data_error(path, f"{where}: 'transform_matrix' has non-finite entries")
    if np.abs(m).max() > FLOAT32_MAX:  # finite in float64, inf once cast to the float32 the renderer uses
        raise data_error(path, f"{where}: 'transform_matrix' has entries beyond float32's range "
                               f"(|x| up to {np.abs(m).max():.3g} > {FLOAT32_MAX:.3g})")
    if abs(np.linalg.det(m[:3, :3])) < 1e-6:
        raise data_error(path, f"{where}: 'transform_matrix' rotation is singular (det ~ 0)")
    rot = m[:3, :3]
    err = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise data_error(path, f"{where}: 'transform_matrix' rotation is not orthonormal (max |R^T R - I| = "
                               f"{err:.3g}, tolerance {ORTHONORMAL_TOL:g}; a scaled or sheared camera)")
    c2w = np.eye(4)
    c2w[:3] = m[:3]
    return torch.from_numpy(c2w).float()


def check_intrinsics(intr: torch.Tensor, names: list, path: Path) -> None:
    """[N, 4] float32 (fx, fy, cx, cy) of a split's frames: finite, focal lengths > 0; DataError naming the
    frame's file (names[i]) otherwise, e.g. a focal length of 1e300 that became inf in float32."""
    bad = ~torch.isfinite(intr).all(-1) | (intr[:, 0] <= 0) | (intr[:, 1] <= 0)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        fx, fy, cx, cy = (float(v) for v in intr[i])
        raise data_error(path, f"frame {names[i] if i < len(names) else i}: intrinsics fx={fx:g} fy={fy:g} cx={cx:g} "
                               f"cy={cy:g} in float32: expected finite values with focal lengths > 0")


def positive_number(value, key: str, path: Path, where: str = "") -> float:
    """A finite number > 0 from a JSON value, or DataError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if not ok or value > FLOAT32_MAX:
        prefix = f"{where}: " if where else ""
        raise data_error(path, f"{prefix}{key!r} must be a finite positive number (float32: below "
                               f"{FLOAT32_MAX:.3g}), not {value!r}")
    return float(value)


def check_size(img: np.ndarray, path: Path, first: tuple | None, split: str) -> tuple:
    """Images of a split share one size: returns (w, h, path) of the split's first image (img [H, W, C]
    when first is None) and raises when img differs from it."""
    if first is None:
        return img.shape[1], img.shape[0], path
    if (img.shape[1], img.shape[0]) != first[:2]:
        raise data_error(path, f"image is {img.shape[1]}x{img.shape[0]} but the first image of split {split!r} "
                               f"({first[2].name}) is {first[0]}x{first[1]}; images of a split must share one size")
    return first


def box_tensor(aabb, default) -> torch.Tensor:
    """[2, 3] float32 (min, max) from aabb, or default when aabb is None."""
    box = torch.as_tensor(default if aabb is None else aabb, dtype=torch.float32)
    if box.shape != (2, 3) or not bool(torch.isfinite(box).all() and (box[1] > box[0]).all()):
        raise DataError(f"aabb must be finite [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max, "
                        f"got {box.tolist()}")
    return box


def _load_split(root: Path, split: str, bg: torch.Tensor, downscale: int, max_images: int | None) -> Split:
    path = root / f"transforms_{split}.json"
    meta = read_json(path)
    angle = positive_number(require(meta, "camera_angle_x", path), "camera_angle_x", path)
    if angle >= math.pi:
        raise data_error(path, f"'camera_angle_x' must be below pi radians, not {angle}")
    frames = frames_of(meta, path)
    images, alphas, c2ws, names, first = [], [], [], [], None
    for i in evenly_spaced(len(frames), max_images):
        where = f"frame {i}"
        fp = require(frames[i], "file_path", path, where)
        c2ws.append(parse_c2w(require(frames[i], "transform_matrix", path, where), path, f"{where} ({fp})"))
        img_path = resolve_image(root, fp, path, where)
        img, alpha = read_image(img_path, bg, f"{where} of {path.name}")
        first = check_size(img, img_path, first, split)
        images.append(area_downscale(img, downscale))
        alphas.append(train_alpha(alpha, split, downscale))
        names.append(fp)
    w, h = first[:2]
    focal = 0.5 * w / math.tan(0.5 * angle)
    hd, wd = images[0].shape[:2]
    if hd == 0 or wd == 0:
        raise data_error(first[2], f"downscale {downscale} leaves no pixels of a {w}x{h} image")
    intr = torch.tensor([focal, focal, 0.5 * w, 0.5 * h], dtype=torch.float32) / downscale
    check_intrinsics(intr[None], names, path)
    cams = Cameras(torch.stack(c2ws), intr.repeat(len(images), 1), wd, hd)
    return Split(torch.from_numpy(np.stack(images)), cams, names, stack_alpha(alphas))


def load_blender(root, *, background: str = "white", downscale: int = 1, max_images: int | None = None,
                 aabb=None, load_val: bool = True) -> SceneData:
    """Load a NeRF-Synthetic scene folder.

    root: folder with transforms_train.json and transforms_test.json (transforms_val.json optional);
    downscale: integer area-filter factor (intrinsics divided by it); max_images: evenly spaced frames
    kept per split; aabb: [2, 3] box override (default [-1.5, 1.5]^3). Images [N, H, W, 3] float32.
    """
    root = Path(root)
    if not root.is_dir():
        raise data_error(root, "dataset folder not found")
    bg = background_colour(background)
    downscale = check_downscale(downscale)
    train = _load_split(root, "train", bg, downscale, max_images)
    test = _load_split(root, "test", bg, downscale, max_images)
    val = None
    if load_val and (root / "transforms_val.json").exists():
        val = _load_split(root, "val", bg, downscale, max_images)
    return SceneData(name=root.resolve().name, train=train, test=test, aabb=box_tensor(aabb, BLENDER_AABB),
                     background=bg, val=val)
