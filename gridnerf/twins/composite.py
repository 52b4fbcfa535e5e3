"""Twin of kernels/composite.py (`gridnerf.ops.composite`)."""
from __future__ import annotations

import torch

from ..sampling import sanitize_optical_depth, segment_offsets


def composite_torch(sigma, rgb, t_start, t_end, ray_indices, n_rays, background=None):
    """Twin of `gridnerf.composite`: packed samples sorted by ray -> (rgb [R,3], opacity [R], depth [R]).

    sigma, t_start, t_end: [S]; rgb: [S, 3]; ray_indices: [S] int (non-decreasing);
    background: None, [3] or [R, 3]. Depth is the weighted mean of sample midpoints (not normalised).
    """
    ray_indices = ray_indices.long()
    tau = sanitize_optical_depth(sigma, t_end - t_start)
    # Exclusive optical depth per ray, summed within each ray on a padded [rays, longest ray] layout so
    # no ray's accuracy depends on what precedes it in the batch (the twin may sync; it is the oracle).
    offsets = segment_offsets(ray_indices, n_rays)
    pos = torch.arange(tau.shape[0], device=tau.device) - offsets[:-1][ray_indices]
    longest = int((offsets[1:] - offsets[:-1]).max()) if n_rays > 0 and tau.shape[0] > 0 else 0
    tau64 = tau.double()  # float64 sums: the twin must be at least as exact as the compensated kernel
    padded = tau64.new_zeros(n_rays, longest + 1).index_put((ray_indices, pos + 1), tau64)
    tau_before = torch.cumsum(padded, 1)[ray_indices, pos].to(tau.dtype)
    trans = torch.exp(-tau_before)
    weights = trans * (-torch.expm1(-tau))
    out_rgb = torch.zeros(n_rays, 3, dtype=rgb.dtype, device=rgb.device)
    out_rgb = out_rgb.index_add(0, ray_indices, weights[:, None] * rgb)
    tau_total = torch.zeros(n_rays, dtype=torch.float64, device=tau.device).index_add(0, ray_indices, tau64)
    opacity = -torch.expm1(-tau_total.to(tau.dtype))  # 1 - T_final, as the kernel computes it
    mid = 0.5 * (t_start + t_end)
    depth = torch.zeros(n_rays, dtype=tau.dtype, device=tau.device).index_add(0, ray_indices, weights * mid)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background.to(out_rgb.dtype).expand(n_rays, 3)
    return out_rgb, opacity, depth
