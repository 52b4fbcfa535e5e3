"""Visibility functions (x [N, 3], w [N, 3] unit, t_max [N] | None) -> (V [N], D [N]) for shading: from a
VisibilityHead (one query) or by marching a MarchGrid (brute force)."""
from __future__ import annotations

import torch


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
