"""A function of direction at a point, sampled over the sphere (no pyvista here): `visibility_map(fn, point)`
for the NeRV head or a density march."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class SphereMap:
    """A function of direction at a point: values [n_lat, n_lon] on an equirectangular lattice
    (polar angle 0 .. pi from +Z, longitude -pi .. pi, both ends included), directions [n_lat, n_lon, 3]."""

    point: np.ndarray
    directions: np.ndarray
    values: np.ndarray
    name: str = "visibility"


def sphere_directions(n_lat: int = 65, n_lon: int = 129) -> np.ndarray:
    """Unit directions [n_lat, n_lon, 3] on the vertices of an equirectangular lattice, poles and the
    seam (longitude -pi == pi) included, so that the lattice closes into a sphere."""
    theta = np.linspace(0.0, math.pi, n_lat)                       # polar angle from +Z
    phi = np.linspace(-math.pi, math.pi, n_lon)
    st = np.sin(theta)[:, None]
    return np.stack([st * np.cos(phi)[None], st * np.sin(phi)[None],
                     np.cos(theta)[:, None] * np.ones((1, n_lon))], -1)


@torch.no_grad()
def visibility_map(fn, point, n_lat: int = 65, n_lon: int = 129, device="cpu", name: str = "visibility",
                   chunk: int = 1 << 15) -> SphereMap:
    """fn(x [N, 3], w [N, 3]) -> V [N] (or a tuple whose first item is V), sampled at one point over all
    directions: the NeRV head (`VisibilityHead.forward`) or a density march (`MarchGrid.march`)."""
    p = np.asarray(point, dtype=np.float64).reshape(3)
    dirs = sphere_directions(n_lat, n_lon)
    w = torch.from_numpy(dirs.reshape(-1, 3)).float().to(device)
    x = torch.from_numpy(p).float().to(device).expand_as(w).contiguous()
    outs = []
    for s in range(0, w.shape[0], chunk):
        out = fn(x[s:s + chunk], w[s:s + chunk])
        outs.append((out[0] if isinstance(out, (tuple, list)) else out).float().cpu())
    vals = torch.cat(outs).numpy().reshape(n_lat, n_lon)
    return SphereMap(p, dirs, vals, name)
