"""Relighting a trained field: deferred shading of the expected surface with shadows from the visibility
head (one query) or from brute-force marching of the density grid.

Image model (shared with the ground truth of gridnerf/data/relightable.py):

    C = A * (ambient + sum_lights E_l max(0, n . l) V(x + bias n, l)) [+ indirect] + (1 - alpha) * bg

A: the composited colour of the camera ray with no background (premultiplied by the opacity alpha);
x = o + d * depth / alpha (expected termination point); n = -grad sigma / |grad sigma| by central finite
differences of the density; V from the head or the march; E_l the light's intensity (times 1/r^2 for a
point light; an environment map is a sum over K direction samples, each 4 pi / K of the sphere, / pi).
The optional one-bounce indirect term follows NeRV: for K cosine-distributed directions w_k about n the
hit point is y_k = x + w_k D / (1 - V) and its direct outgoing light A(y) E max(0, n_y . l) V(y, l) is
averaged, weighted by the hit probability 1 - V.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import GridNerfError
from .render import render_rays
from .types import Surface


# ----------------------------------------------------------------------------------------- lights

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
    """A Radiance .hdr (RGBE, flat or new-style RLE) -> float32 [H, W, 3]."""
    data = Path(path).read_bytes()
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
            from .data.blender import decode_image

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


# ----------------------------------------------------------------------------------------- geometry

def density_normals(density_fn, x: torch.Tensor, h: float, fallback: torch.Tensor | None = None,
                    chunk: int = 1 << 16) -> torch.Tensor:
    """n = -grad sigma / |grad sigma| by central differences of step h; fallback [N, 3] where the
    gradient vanishes (e.g. -view direction)."""
    outs = []
    eye = torch.eye(3, dtype=x.dtype, device=x.device) * h
    for s in range(0, x.shape[0], chunk):
        xs = x[s:s + chunk]
        m = xs.shape[0]
        pts = torch.cat([xs[None] + eye[:, None], xs[None] - eye[:, None]]).reshape(-1, 3)
        sig = density_fn(pts).to(x.dtype).reshape(2, 3, m)
        outs.append(-(sig[0] - sig[1]).t() / (2 * h))
    g = torch.cat(outs) if outs else x.new_zeros(0, 3)
    norm = torch.linalg.norm(g, dim=-1, keepdim=True)
    n = g / norm.clamp(min=1e-12)
    if fallback is not None:
        n = torch.where(norm > 1e-6, n, fallback)
    return n


@torch.no_grad()
def camera_surface(field, rays_o, rays_d, aabb, step: float, normal_h: float, estimator=None,
                   chunk: int = 1 << 14, density_fn=None) -> Surface:
    """Render camera rays with no background and derive the expected surface per ray."""
    out = render_rays(field, rays_o, rays_d, aabb, step, None, estimator, chunk=chunk)
    alpha = out.opacity
    t = out.depth / alpha.clamp(min=1e-6)
    x = rays_o + t[:, None] * rays_d
    n = density_normals(density_fn or field.density, x, normal_h, fallback=-rays_d)
    return Surface(out.rgb, alpha, x, n)


# ----------------------------------------------------------------------------------------- shading

def head_visibility(head, chunk: int = 1 << 16):
    """A visibility function (x, w, t_max) -> (V, D) from a VisibilityHead (t_max is ignored: the head
    answers to the box exit)."""
    def fn(x, w, t_max=None):
        vs, ds = [], []
        for s in range(0, x.shape[0], chunk):
            v, d = head(x[s:s + chunk], w[s:s + chunk])
            vs.append(v)
            ds.append(d)
        if not vs:
            return x.new_zeros(0), x.new_zeros(0)
        return torch.cat(vs).to(x.dtype), torch.cat(ds).to(x.dtype)
    return fn


def march_visibility(grid):
    """A visibility function (x, w, t_max) -> (V, D) marching a MarchGrid (brute force, with skipping)."""
    def fn(x, w, t_max=None):
        v, d = grid.march(x, w, t_max)
        return v.to(x.dtype), d.to(x.dtype)
    return fn


def _light_terms(light: Light, x: torch.Tensor):
    """Directions [K, N, 3] towards the light, radiance [K, N, 3] and t_max [K, N] (or None)."""
    n = x.shape[0]
    inten = light.intensity.to(x)
    if light.kind == "dir":
        l = light.direction.to(x)
        return l.expand(1, n, 3), inten.expand(1, n, 3), None
    if light.kind == "point":
        v = light.position.to(x) - x
        r2 = (v * v).sum(-1).clamp(min=1e-8)
        r = torch.sqrt(r2)
        return (v / r[:, None])[None], (inten / r2[:, None])[None], r[None]
    dirs = light.env_dirs.to(x)
    rad = light.env_radiance.to(x) * inten
    k = dirs.shape[0]
    return dirs[:, None].expand(k, n, 3), rad[:, None].expand(k, n, 3), None


def direct_light(light: Light, x: torch.Tensor, normal: torch.Tensor, visibility, bias: float):
    """Irradiance-like factor [N, 3]: sum over light samples of E max(0, n.l) V(x + bias n, l)."""
    dirs, rad, t_max = _light_terms(light, x)
    k, n = dirs.shape[:2]
    cos = (dirs * normal[None]).sum(-1).clamp(min=0.0)  # [K, N]
    origin = (x + bias * normal)[None].expand(k, n, 3).reshape(-1, 3)
    tm = None if t_max is None else (t_max - bias).clamp(min=0.0).reshape(-1)
    vis = visibility(origin.contiguous(), dirs.reshape(-1, 3).contiguous(), tm)[0].reshape(k, n)
    return ((cos * vis)[..., None] * rad).sum(0)


def cosine_directions(normal: torch.Tensor, k: int, generator=None) -> torch.Tensor:
    """k cosine-distributed directions about each normal: [k, N, 3]."""
    n = normal.shape[0]
    u1 = torch.rand(k, n, device=normal.device, generator=generator, dtype=normal.dtype)
    u2 = torch.rand(k, n, device=normal.device, generator=generator, dtype=normal.dtype)
    r = torch.sqrt(u1)
    phi = 2 * math.pi * u2
    local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt((1 - u1).clamp(min=0))], -1)
    helper = torch.where(normal[:, 2:].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0], device=normal.device,
                                                                  dtype=normal.dtype),
                         torch.tensor([1.0, 0.0, 0.0], device=normal.device, dtype=normal.dtype))
    t = torch.linalg.cross(helper, normal)
    t = t / torch.linalg.norm(t, dim=-1, keepdim=True)
    b = torch.linalg.cross(normal, t)
    return local[..., :1] * t + local[..., 1:2] * b + local[..., 2:] * normal


@torch.no_grad()
def shade(surface: Surface, light: Light, visibility, bias: float, ambient: float = 0.0, background=None,
          indirect_samples: int = 0, field=None, density_fn=None, normal_h: float = 0.0, generator=None,
          min_opacity: float = 0.0):
    """The image model of this module's docstring -> rgb [R, 3]. With min_opacity > 0, rays below it (their
    albedo is ~0) get the ambient term only and skip the shadow march (a host sync: evaluation only)."""
    x, n = surface.point, surface.normal
    light = light.to(x.device)
    if min_opacity > 0:
        live = surface.opacity >= min_opacity
        e = torch.full_like(surface.albedo, ambient)
        if bool(live.any()):
            e[live] = e[live] + direct_light(light, x[live], n[live], visibility, bias)
    else:
        e = direct_light(light, x, n, visibility, bias) + ambient
    rgb = surface.albedo * e
    if indirect_samples > 0 and field is not None:
        rgb = rgb + surface.albedo * indirect_light(light, x, n, visibility, bias, field, density_fn,
                                                    normal_h, indirect_samples, generator)
    if background is not None:
        rgb = rgb + (1.0 - surface.opacity)[:, None] * background.to(rgb)
    return rgb


def indirect_light(light, x, n, visibility, bias, field, density_fn, normal_h, k, generator=None):
    """NeRV's one bounce: mean over k cosine directions of (1 - V) A(y) E(y) at y = x' + w D / (1 - V)."""
    dirs = cosine_directions(n, k, generator)  # [k, N, 3]
    m = x.shape[0]
    origin = (x + bias * n)[None].expand(k, m, 3).reshape(-1, 3).contiguous()
    w = dirs.reshape(-1, 3).contiguous()
    v, d = visibility(origin, w, None)
    hit = (1.0 - v).clamp(min=0.0)
    y = origin + (d / hit.clamp(min=1e-3))[:, None] * w
    _, albedo_y = field.query(y, -w)
    n_y = density_normals(density_fn or field.density, y, normal_h, fallback=-w)
    e_y = direct_light(light, y, n_y, visibility, bias)
    return ((hit[:, None] * albedo_y.to(x) * e_y).reshape(k, m, 3)).mean(0)


@torch.no_grad()
def relight_rays(field, rays_o, rays_d, aabb, step: float, light: Light, visibility, *, normal_h: float,
                 bias: float, ambient: float = 0.0, background=None, estimator=None, indirect_samples: int = 0,
                 chunk: int = 1 << 14, density_fn=None, generator=None):
    """Camera rays [R, 3] -> relit rgb [R, 3] (chunked)."""
    outs = []
    for s in range(0, rays_o.shape[0], chunk):
        surf = camera_surface(field, rays_o[s:s + chunk], rays_d[s:s + chunk], aabb, step, normal_h, estimator,
                              chunk, density_fn)
        outs.append(shade(surf, light, visibility, bias, ambient, background, indirect_samples, field,
                          density_fn, normal_h, generator))
    return torch.cat(outs)


@torch.no_grad()
def relight_view(field, c2w, intrinsics, width: int, height: int, aabb, step: float, light: Light, visibility,
                 **kwargs) -> torch.Tensor:
    """One camera -> image [H, W, 3] in [0, 1]."""
    from .rays import camera_rays

    o, d = camera_rays(c2w, intrinsics, width, height)
    return relight_rays(field, o, d, aabb, step, light, visibility, **kwargs).reshape(height, width, 3).clamp(0, 1)


def light_orbit(theta_deg: float, n: int, intensity=1.0) -> list[Light]:
    """n directional lights circling at polar angle theta (an orbit of the light for a video)."""
    return [directional_light(theta_deg, 360.0 * i / n, intensity) for i in range(n)]
