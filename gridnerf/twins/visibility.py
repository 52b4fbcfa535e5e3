"""PyTorch twins of kernels/visibility.py (the target march and the visibility head's MLP inputs), a dense
march of any density function, and closed forms.

Conventions (shared with the kernel): for a point x and unit direction w the ray x + t w is marched over
[near, far] (its part inside the box, near >= 0, far cut at t_max) at a fixed step;
V = exp(-sum tau_i) and D = sum_i T_i (1 - exp(-tau_i)) t_mid_i, the discrete int T sigma t dt: D is NOT
normalised by the opacity 1 - V (the hit depth, given a hit, is D / (1 - V)).
"""
from __future__ import annotations

import math

import torch

from ..rays import ray_aabb_intersect
from ..sampling import sanitize_optical_depth
from .trilinear import trilinear_torch

def _segments(x, w, aabb, step, t_max):
    near, far = ray_aabb_intersect(x, w, aabb.to(x))
    if t_max is not None:
        far = torch.maximum(torch.minimum(far, t_max.to(x)), near)
    n_steps = torch.ceil((far - near) / step)
    k = max(1, int(n_steps.max())) if x.shape[0] else 1
    i = torch.arange(k, device=x.device, dtype=x.dtype)
    t0 = near[:, None] + i[None, :] * step
    t1 = torch.minimum(t0 + step, far[:, None])
    valid = i[None, :] < n_steps[:, None]
    return t0, t1, valid


def visibility_march_torch(density: torch.Tensor, aabb: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
                           step: float, occupancy: torch.Tensor | None = None, eps: float = 1e-4,
                           t_max: torch.Tensor | None = None):
    """Twin of `gridnerf.ops.visibility.visibility_march`.

    density: vertex grid [X, Y, Z] over aabb [2, 3]; x, w: [N, 3] (w unit); occupancy: None or cells
    [Ox, Oy, Oz] (bool / uint8, 0 = empty, samples there are skipped); eps: stop after the sample that
    takes the transmittance below eps (0 = never); t_max: None or [N] (march at most this far).
    Returns V [N], D [N] and the number of samples evaluated [N] (int32).
    """
    dt = x.dtype
    aabb = aabb.to(device=x.device, dtype=dt)
    lo, hi = aabb[0], aabb[1]
    t0, t1, valid = _segments(x, w, aabb, step, t_max)
    mid = 0.5 * (t0 + t1)
    p = x[:, None, :] + mid[..., None] * w[:, None, :]
    res = torch.tensor(density.shape, dtype=dt, device=x.device)
    coords = (p - lo) * ((res - 1) / (hi - lo))
    sigma = trilinear_torch(density.to(dt)[..., None], coords.reshape(-1, 3))[:, 0].reshape(mid.shape)
    tau = sanitize_optical_depth(sigma, t1 - t0)
    live = valid
    if occupancy is not None:
        q = torch.tensor(occupancy.shape, device=x.device)
        cell = torch.floor((p - lo) / (hi - lo) * q.to(dt)).long()
        cell = torch.minimum(torch.clamp(cell, min=0), q - 1)
        occ = occupancy.to(x.device)[cell[..., 0], cell[..., 1], cell[..., 2]] != 0
        live = live & occ
    tau = torch.where(live, tau, torch.zeros_like(tau))
    before = (torch.cumsum(tau.double(), -1) - tau.double()).clamp(min=0.0).to(dt)
    trans = torch.exp(-before)
    taken = live & (trans >= eps)
    tau = torch.where(taken, tau, torch.zeros_like(tau))
    vis = torch.exp(-tau.double().sum(-1).to(dt))
    weights = torch.where(taken, trans * (-torch.expm1(-tau)), torch.zeros_like(tau))
    depth = (weights * mid).sum(-1)
    return vis, depth, taken.sum(-1).to(torch.int32)


def march_density_fn(density_fn, x: torch.Tensor, w: torch.Tensor, aabb: torch.Tensor, step: float,
                     t_max: torch.Tensor | None = None, chunk: int = 1 << 12):
    """Brute-force V, D [N] for any density function (density_fn(p [M, 3]) -> sigma [M]): every sample
    of every ray across the box, no skipping, no early stop (the ground truth for analytic scenes)."""
    vs, ds = [], []
    for s in range(0, x.shape[0], chunk):
        xs, ws = x[s:s + chunk], w[s:s + chunk]
        t0, t1, valid = _segments(xs, ws, aabb, step, None if t_max is None else t_max[s:s + chunk])
        mid = 0.5 * (t0 + t1)
        p = xs[:, None, :] + mid[..., None] * ws[:, None, :]
        sigma = density_fn(p.reshape(-1, 3)).to(xs.dtype).reshape(mid.shape)
        tau = torch.where(valid, sanitize_optical_depth(sigma, t1 - t0), torch.zeros_like(mid))
        before = (torch.cumsum(tau, -1) - tau).clamp(min=0.0)
        vs.append(torch.exp(-tau.sum(-1)))
        ds.append((torch.exp(-before) * (-torch.expm1(-tau)) * mid).sum(-1))
    if not vs:
        return x.new_zeros(0), x.new_zeros(0)
    return torch.cat(vs), torch.cat(ds)


def constant_chord_closed_form(t_in: torch.Tensor, t_out: torch.Tensor, sigma: float):
    """V and D for density sigma on [t_in, t_out] of a ray and 0 elsewhere (t_in <= t_out):
    with L = t_out - t_in, V = exp(-sigma L) and
    D = int_{t_in}^{t_out} sigma e^{-sigma (t - t_in)} t dt = t_in (1 - e^{-sigma L}) + (1 - (1 + sigma L) e^{-sigma L}) / sigma."""
    length = (t_out - t_in).clamp(min=0.0)
    e = torch.exp(-sigma * length)
    return e, t_in * (1.0 - e) + (1.0 - (1.0 + sigma * length) * e) / sigma


def sphere_chord(x: torch.Tensor, w: torch.Tensor, centre, radius: float):
    """Part [t_in, t_out] (t_in >= 0) of the ray x + t w (w unit) inside a sphere; empty = (0, 0)."""
    c = torch.as_tensor(centre, dtype=x.dtype, device=x.device)
    oc = x - c
    b = (oc * w).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius * radius)
    root = torch.sqrt(disc.clamp(min=0.0))
    t_in = (-b - root).clamp(min=0.0)
    t_out = (-b + root).clamp(min=0.0)
    hit = (disc > 0) & (t_out > t_in)
    zero = torch.zeros_like(t_in)
    return torch.where(hit, t_in, zero), torch.where(hit, t_out, zero)


def box_chord(x: torch.Tensor, w: torch.Tensor, box: torch.Tensor):
    """Part [t_in, t_out] of the ray inside an axis-aligned box [2, 3] (the slab test)."""
    return ray_aabb_intersect(x, w, box.to(x))


# ----------------------------------------------------------------------------------------- the head's inputs

def fourier_encode(v: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """[N, C] -> [N, C * (1 + 2 n_freqs)]: v, sin(2^k pi v), cos(2^k pi v)."""
    if n_freqs <= 0:
        return v
    freqs = (2.0 ** torch.arange(n_freqs, device=v.device, dtype=v.dtype)) * math.pi
    ang = (v[..., None] * freqs).flatten(-2)
    return torch.cat([v, torch.sin(ang), torch.cos(ang)], -1)


def box_exit(x: torch.Tensor, w: torch.Tensor, aabb: torch.Tensor) -> torch.Tensor:
    """Distance from x along w to the exit of the box [N] (0 for rays that miss it)."""
    return ray_aabb_intersect(x, w, aabb)[1]


def head_probe_torch(head, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """[N, K]: log(1 + sigma(x + k h w) h) for k = 1..K from the head's probe grid (points clamped to the box)."""
    lo, hi = head.aabb[0], head.aabb[1]
    k = torch.arange(1, head.probe_samples + 1, device=x.device, dtype=x.dtype)
    pts = x[:, None, :] + (head.probe_step * k)[None, :, None] * w[:, None, :]      # [N, K, 3]
    pts = torch.minimum(torch.maximum(pts, lo), hi).reshape(-1, 3)
    sigma = trilinear_torch(head.probe_density, ((pts - lo) / head.probe_voxel).contiguous())
    return torch.log1p(sigma.reshape(x.shape[0], -1).clamp(min=0.0) * head.probe_step)


def head_inputs_torch(head, x: torch.Tensor, w: torch.Tensor):
    """Twin of `gridnerf.ops.visibility.head_inputs` for a VisibilityHead: x, w [N, 3] in the head's dtype ->
    (MLP input [N, n_in], t_exit [N]); differentiable in head.grid."""
    lo, hi = head.aabb[0], head.aabb[1]
    unit = (x - lo) / (hi - lo)  # 0..1 across the box
    scale = torch.tensor(head.grid.shape[:3], dtype=x.dtype, device=x.device) - 1  # voxels across the box
    feats = trilinear_torch(head.grid, (unit * scale).contiguous())
    inputs = [feats, fourier_encode(w, head.dir_freqs), fourier_encode(2.0 * unit - 1.0, head.pos_freqs)]
    if head.probe_samples:
        inputs.append(head_probe_torch(head, x, w))
    return torch.cat(inputs, -1), box_exit(x, w, head.aabb)


def head_forward_torch(head, x: torch.Tensor, w: torch.Tensor):
    """Twin of VisibilityHead.forward built on head_inputs_torch: x, w [N, 3] -> (V [N], D [N])."""
    in_dtype = x.dtype
    dt = head.grid.dtype
    inputs, t_exit = head_inputs_torch(head, x.to(dt), w.to(dt))
    h = head.mlp(inputs)
    return torch.sigmoid(h[:, 0]).to(in_dtype), (t_exit * torch.sigmoid(h[:, 1])).to(in_dtype)
