"""Volume compositing of packed samples (kernels/composite.py), forward and backward."""
from __future__ import annotations

import torch

from ..kernels import composite as composite_kernels
from ..sampling import segment_offsets
from .launch import alloc_output, launch


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, rgb, t_start, t_end, offsets):
        n_rays = offsets.shape[0] - 1
        out_rgb = alloc_output((n_rays, 3), sigma)
        opacity = alloc_output((n_rays,), sigma)
        depth = alloc_output((n_rays,), sigma)
        if n_rays > 0:
            launch(composite_kernels.composite_forward, n_rays, [sigma, rgb, t_start, t_end, offsets],
                   [out_rgb, opacity, depth], sigma.device)
        ctx.save_for_backward(sigma, rgb, t_start, t_end, offsets)
        return out_rgb, opacity, depth

    @staticmethod
    def backward(ctx, g_rgb, g_opacity, g_depth):
        sigma, rgb, t_start, t_end, offsets = ctx.saved_tensors
        n_rays = offsets.shape[0] - 1
        g_rgb = torch.zeros_like(g_rgb) if g_rgb is None else g_rgb.contiguous()
        g_opacity = torch.zeros(n_rays, dtype=sigma.dtype, device=sigma.device) if g_opacity is None \
            else g_opacity.contiguous()
        g_depth = torch.zeros(n_rays, dtype=sigma.dtype, device=sigma.device) if g_depth is None \
            else g_depth.contiguous()
        grad_sigma = alloc_output(sigma.shape, sigma)
        grad_rgb = alloc_output(rgb.shape, rgb)
        if n_rays > 0:
            launch(composite_kernels.composite_backward, n_rays,
                   [sigma, rgb, t_start, t_end, offsets, g_rgb, g_opacity, g_depth],
                   [grad_sigma, grad_rgb], sigma.device)
        # Samples past the last ray's run (padding of ray index >= n_rays) belong to no thread: zero grads.
        tail = torch.arange(sigma.shape[0], device=sigma.device) >= offsets[-1]
        grad_sigma.masked_fill_(tail, 0.0)
        grad_rgb.masked_fill_(tail[:, None], 0.0)
        return grad_sigma, grad_rgb, None, None, None


def composite(sigma, rgb, t_start, t_end, ray_indices, n_rays: int, background=None):
    """Volume-render packed samples sorted by ray (Warp kernels, fwd + bwd).

    sigma, t_start, t_end: [S]; rgb: [S, 3]; ray_indices: [S] int, non-decreasing;
    background: None, [3] or [n_rays, 3]. Returns rgb [n_rays, 3], opacity [n_rays] and depth [n_rays]
    (weighted mean of sample midpoints, not normalised). Differentiable in sigma and rgb.
    Samples must be sorted by ray: this is not checked, as a check would synchronise with the host.
    Trailing samples with ray index >= n_rays (the padding of a fixed-size training buffer) are ignored
    and get zero gradients: no thread walks them, so padding costs nothing.
    """
    offsets = segment_offsets(ray_indices, n_rays).to(torch.int32)
    dt = sigma.dtype
    out_rgb, opacity, depth = _Composite.apply(sigma.contiguous(), rgb.to(dt).contiguous(),
                                               t_start.to(dt).contiguous(), t_end.to(dt).contiguous(),
                                               offsets)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background.to(dt).expand(n_rays, 3)
    return out_rgb, opacity, depth
