"""Images people read: 8-bit PNGs (written atomically, the umask honoured), labelled side-by-side
comparisons (ground truth | prediction | error) and colour-mapped depth with its legend. Arrays are
numpy [H, W, 3] uint8 unless named otherwise; PIL draws the text (imageio's own dependency)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

MIN_PANEL = 160  # narrower panels are enlarged (nearest neighbour, whole factors) so their labels fit
ERROR_GAIN = 4.0  # the error panel shows 4 |prediction - truth|
DEPTH_CMAP = "turbo"
CLEAR = (0, 0, 0)  # depth panel colour where the ray stays clear (opacity < 0.5)


def to_u8(img) -> np.ndarray:
    """[H, W, 3] or [H, W] floats in [0, 1] (tensor or array) -> uint8 (rounded, clamped)."""
    if torch.is_tensor(img):
        img = img.detach().float().clamp(0, 1).cpu().numpy()
    return (np.clip(np.asarray(img, dtype=np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> Path:
    """An 8-bit PNG, atomically (gridnerf.files): readers never see half a file."""
    import imageio.v3 as iio

    from .files import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, iio.imwrite("<bytes>", np.ascontiguousarray(image), extension=".png"))
    return path


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def enlarge(image: np.ndarray, factor: int) -> np.ndarray:
    return image if factor == 1 else image.repeat(factor, 0).repeat(factor, 1)


def panel_factor(width: int) -> int:
    """Whole enlargement that makes a panel at least MIN_PANEL pixels wide."""
    return max(1, math.ceil(MIN_PANEL / max(1, width)))


def label_strip(width: int, labels: list[str], panel: int) -> np.ndarray:
    """A white strip [h, width, 3] with labels[i] centred above panel i (panels `panel` pixels wide)."""
    from PIL import Image, ImageDraw

    size = 14
    strip = Image.new("RGB", (width, size + 8), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    font = _font(size)
    for i, text in enumerate(labels):
        w = draw.textlength(text, font=font)
        draw.text((i * panel + max(2, (panel - w) / 2), 3), text, fill=(0, 0, 0), font=font)
    return np.asarray(strip)


def side_by_side(panels: list[np.ndarray], labels: list[str]) -> np.ndarray:
    """Equal-sized uint8 panels in a row, each enlarged to >= MIN_PANEL wide, with a label above each."""
    f = panel_factor(panels[0].shape[1])
    row = np.concatenate([enlarge(p, f) for p in panels], 1)
    return np.concatenate([label_strip(row.shape[1], labels, panels[0].shape[1] * f), row], 0)


def comparison(truth: torch.Tensor, prediction: torch.Tensor) -> np.ndarray:
    """truth | prediction | ERROR_GAIN x |error|, labelled (the view's PSNR on the prediction); inputs
    [H, W, 3] in [0, 1]. Output [22 + H f, 3 W f, 3] for f = panel_factor(W)."""
    from .metrics import psnr

    pred = prediction.detach().float().clamp(0, 1)
    truth = truth.detach().float().to(pred.device)
    error = (ERROR_GAIN * (pred - truth).abs()).clamp(0, 1)
    db = float(psnr(pred, truth))
    return side_by_side([to_u8(truth), to_u8(pred), to_u8(error)],
                        ["ground truth", f"prediction {db:.2f} dB", f"error x{ERROR_GAIN:g}"])


def depth_range(depth: torch.Tensor, opacity: torch.Tensor) -> tuple[float, float]:
    """(near, far): the 1st and 99th percentiles of the depth of opaque pixels (opacity >= 0.5)."""
    d = (depth / opacity.clamp(min=1e-6))[opacity >= 0.5].float()
    if d.numel() == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in torch.quantile(d[:1 << 20].cpu(), torch.tensor([0.01, 0.99])))
    return lo, max(hi, lo + 1e-6)


def depth_image(depth: torch.Tensor, opacity: torch.Tensor, near: float, far: float) -> np.ndarray:
    """Expected depth (depth / opacity, [H, W]) colour-mapped (near: dark blue .. far: dark red, turbo) over
    [near, far], CLEAR where opacity < 0.5, with a colour bar legend on the right labelled in scene units:
    [H, W + 70, 3]."""
    import matplotlib

    d = (depth / opacity.clamp(min=1e-6)).float().cpu().numpy()
    t = np.clip((d - near) / max(far - near, 1e-9), 0, 1)
    cmap = matplotlib.colormaps[DEPTH_CMAP]
    rgb = (cmap(t)[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[opacity.cpu().numpy() < 0.5] = CLEAR
    return np.concatenate([rgb, legend(rgb.shape[0], near, far, cmap)], 1)


def legend(height: int, near: float, far: float, cmap) -> np.ndarray:
    """A [height, 70, 3] colour bar (near at the top) with its ends' values and the unit."""
    from PIL import Image, ImageDraw

    width, bar, pad = 70, 12, 4
    img = Image.new("RGB", (width, height), (255, 255, 255))
    ramp = (cmap(np.linspace(0, 1, max(2, height - 2 * pad)))[:, :3] * 255 + 0.5).astype(np.uint8)
    img.paste(Image.fromarray(np.repeat(ramp[:, None], bar, 1)), (pad, pad))
    draw = ImageDraw.Draw(img)
    font = _font(11)
    draw.text((bar + 2 * pad, pad), f"{near:.3g}", fill=(0, 0, 0), font=font)
    draw.text((bar + 2 * pad, max(pad, height - pad - 12)), f"{far:.3g}", fill=(0, 0, 0), font=font)
    if height > 60:
        draw.text((bar + 2 * pad, height // 2 - 6), "depth", fill=(0, 0, 0), font=font)
    return np.asarray(img)


def opacity_image(opacity: torch.Tensor) -> np.ndarray:
    """Accumulated opacity [H, W] as grey (black = clear, white = opaque) [H, W, 3]."""
    u8 = to_u8(opacity.float())
    return np.repeat(u8[..., None], 3, -1)
