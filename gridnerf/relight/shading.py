"""Relighting a trained field: deferred shading of the expected surface with shadows from the visibility
head (one query) or from brute-force marching of the density grid.

Image model (shared with the ground truth of gridnerf/scenes/relightable.py):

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

import torch

from ..render import render_rays
from ..types import Surface
from .lights import Light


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
    from ..rays import camera_rays

    o, d = camera_rays(c2w, intrinsics, width, height)
    return relight_rays(field, o, d, aabb, step, light, visibility, **kwargs).reshape(height, width, 3).clamp(0, 1)
