"""Lights for relighting: directional, point and environment (equirectangular .hdr / .png, sampled at
Fibonacci directions), parsed from --light specs; light_orbit for a video."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import GridNerfError


@dataclass
class Light:
    """kind 'dir': `direction` [3] points towards the light; 'point': `position` [3]; 'env': directions
    [K, 3] with radiance [K, 3] (already weighted 4 / K, so the sum over samples of L max(0, n.w) V is
    the irradiance / pi). intensity scales everything (rgb [3])."""

    kind: str
    direction: torch.Tensor | None = None
    position: torch.Tensor | None = None
    env_dirs: torch.Tensor | None = None
    env_radiance: torch.Tensor | None = None
    intensity: torch.Tensor | None = None

    def to(self, device) -> "Light":
        f = lambda t: None if t is None else t.to(device)
        return Light(self.kind, f(self.direction), f(self.position), f(self.env_dirs), f(self.env_radiance),
                     f(self.intensity))


def direction_from_angles(theta_deg: float, phi_deg: float) -> torch.Tensor:
    """Unit vector [3] from polar angle theta (degrees from +Z, the scenes' up) and azimuth phi."""
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return torch.tensor([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def directional_light(theta_deg: float, phi_deg: float, intensity=1.0) -> Light:
    return Light("dir", direction=direction_from_angles(theta_deg, phi_deg), intensity=_rgb(intensity))


def point_light(position, intensity=1.0) -> Light:
    return Light("point", position=torch.as_tensor(position, dtype=torch.float32), intensity=_rgb(intensity))


def _rgb(v) -> torch.Tensor:
    t = torch.as_tensor(v, dtype=torch.float32).reshape(-1)
    return t.expand(3).clone() if t.numel() == 1 else t[:3].clone()


def fibonacci_directions(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt(1.0 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1).float()


def read_hdr(path: Path) -> np.ndarray:
    """A Radiance .hdr (RGBE, flat or new-style RLE) -> float32 [H, W, 3]; a regular file of at most
    IMAGE_LIMIT bytes declaring at most MAX_PIXELS pixels (else GridNerfError, before decoding)."""
    from ..data.blender import IMAGE_LIMIT, MAX_PIXELS
    from ..files import UnsafeFile, read_regular

    try:
        data = read_regular(Path(path), IMAGE_LIMIT)
    except UnsafeFile as e:
        raise GridNerfError(f"{path}: {e} (expected a Radiance .hdr environment map)") from None
    pos = 0
    while True:  # header lines until an empty one
        end = data.index(b"\n", pos)
        line = data[pos:end]
        pos = end + 1
        if not line.strip():
            break
    end = data.index(b"\n", pos)
    dims = data[pos:end].split()
    pos = end + 1
    if len(dims) != 4 or dims[0] not in (b"-Y", b"+Y"):
        raise GridNerfError(f"{path}: unsupported .hdr orientation {dims!r}")
    h, w = int(dims[1]), int(dims[3])
    if h * w > MAX_PIXELS:
        raise GridNerfError(f"{path}: refused: the map declares {w}x{h} = {w * h:,} pixels, over the limit of "
                            f"{MAX_PIXELS:,} (a decompression bomb?)")
    buf = np.frombuffer(data, dtype=np.uint8, offset=pos)
    img = np.zeros((h, w, 4), dtype=np.uint8)
    i = 0
    for y in range(h):
        if w >= 8 and w < 32768 and buf[i] == 2 and buf[i + 1] == 2 and buf[i + 2] < 128:
            i += 4
            for c in range(4):
                x = 0
                while x < w:
                    count = int(buf[i])
                    i += 1
                    if count > 128:
                        count -= 128
                        img[y, x:x + count, c] = buf[i]
                        i += 1
                    else:
                        img[y, x:x + count, c] = buf[i:i + count]
                        i += count
                    x += count
        else:
            img[y] = buf[i:i + 4 * w].reshape(w, 4)
            i += 4 * w
    if dims[0] == b"+Y":
        img = img[::-1]
    e = img[..., 3].astype(np.int32)
    scale = np.where(e > 0, np.ldexp(1.0, e - 136), 0.0).astype(np.float32)
    return img[..., :3].astype(np.float32) * scale[..., None]


def load_env_map(path, n_samples: int = 64, intensity=1.0) -> Light:
    """An equirectangular map (.hdr linear; .png/.jpg sRGB, linearised) sampled at n_samples Fibonacci
    directions (uniform over the sphere). Row 0 is up (+Z); column u maps to azimuth 2 pi u."""
    path = Path(path)
    if not path.is_file():
        raise GridNerfError(f"{path}: environment map not found")
    if n_samples < 1:
        raise GridNerfError(f"{path}: need at least one environment sample, not {n_samples}")
    try:
        if path.suffix.lower() == ".hdr":
            img = read_hdr(path)
        else:
            from ..data.blender import decode_image

            raw = decode_image(path, "environment map")  # colour channels: gray repeated, alpha ignored
            img = raw[..., :3] if raw.shape[2] >= 3 else np.repeat(raw[..., :1], 3, axis=2)
            img = np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4).astype(np.float32)
    except GridNerfError:
        raise
    except Exception as e:  # noqa: BLE001 - imageio and the .hdr parser raise many types for a bad file
        msg = " ".join(str(e).split())[:120]
        raise GridNerfError(f"{path}: not a readable environment map ({type(e).__name__}: {msg})") from None
    if not np.isfinite(img).all() or (img < 0).any():
        raise GridNerfError(f"{path}: environment map has negative or non-finite values")
    dirs = fibonacci_directions(n_samples)
    h, w = img.shape[:2]
    theta = torch.arccos(dirs[:, 2].clamp(-1, 1))
    phi = torch.atan2(dirs[:, 1], dirs[:, 0]) % (2 * math.pi)
    row = (theta / math.pi * h).long().clamp(0, h - 1)
    col = (phi / (2 * math.pi) * w).long().clamp(0, w - 1)
    rad = torch.from_numpy(np.ascontiguousarray(img))[row, col] * (4.0 / n_samples)
    return Light("env", env_dirs=dirs, env_radiance=rad, intensity=_rgb(intensity))


def parse_light(spec: str, intensity=1.0, env_samples: int = 64) -> Light:
    """'dir:THETA,PHI' (degrees) | 'point:X,Y,Z' | 'env:FILE.hdr|png'."""
    kind, _, rest = spec.partition(":")
    kind = kind.strip().lower()
    if kind in ("dir", "point"):
        want = 2 if kind == "dir" else 3
        try:
            vals = [float(v) for v in rest.split(",")]
        except ValueError:
            vals = []
        if len(vals) != want or not all(math.isfinite(v) for v in vals):
            form = "dir:THETA,PHI (degrees)" if kind == "dir" else "point:X,Y,Z"
            raise GridNerfError(f"--light {spec!r}: expected {form} with {want} finite numbers")
        return directional_light(*vals, intensity) if kind == "dir" else point_light(vals, intensity)
    if kind == "env" and rest:
        return load_env_map(rest, env_samples, intensity)
    raise GridNerfError(f"--light {spec!r}: expected dir:THETA,PHI | point:X,Y,Z | env:FILE.hdr|png")


def light_orbit(theta_deg: float, n: int, intensity=1.0) -> list[Light]:
    """n directional lights circling at polar angle theta (an orbit of the light for a video)."""
    return [directional_light(theta_deg, 360.0 * i / n, intensity) for i in range(n)]
