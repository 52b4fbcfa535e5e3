"""Image quality metrics: PSNR (per image, then the mean) and SSIM from torchmetrics."""
from __future__ import annotations

import torch


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """PSNR of one image pair [H, W, 3] in [0, 1] (tensor, stays on its device)."""
    mse = torch.mean((pred.clamp(0, 1) - target) ** 2)
    return -10.0 * torch.log10(torch.clamp(mse, min=1e-12))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM of one image pair [H, W, 3] in [0, 1]: 11x11 Gaussian window, sigma 1.5 (torchmetrics)."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    p = pred.clamp(0, 1).permute(2, 0, 1)[None].float()
    t = target.permute(2, 0, 1)[None].float()
    return structural_similarity_index_measure(p, t, gaussian_kernel=True, sigma=1.5, kernel_size=11,
                                               data_range=1.0)
