"""The photometric loss and PSNR of region training: splatfacto's, restricted to a region's pixels."""

from __future__ import annotations

import torch


def masked_psnr(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """PSNR (data range 1) over the pixels of `mask`. pred, gt: [H, W, 3]; mask: [H, W, 1] bool."""
    m = mask[..., 0]
    mse = ((pred - gt)[m] ** 2).mean() if m.any() else ((pred - gt) ** 2).mean()
    return -10.0 * torch.log10(mse.clamp_min(1e-10))


def masked_photometric_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, ssim, ssim_lambda: float
                            ) -> torch.Tensor:
    """(1 - l) L1 + l (1 - SSIM) over the pixels of `mask`, as a mean over those pixels.

    Args:
        pred, gt: [H, W, 3] images.
        mask: [H, W, 1] bool.
        ssim: an SSIM module returning the mean SSIM (`regularization.ssim.SSIM`).
    Outside pixels are zeroed in both images, so they cannot change the loss; SSIM's windows that
    straddle the mask edge see zeros there. Both terms are divided by the mask's share of pixels,
    so a small region is not down-weighted against a large one.
    """
    m = mask.to(pred.dtype)
    area = m.sum().clamp_min(1.0)
    l1 = ((pred - gt).abs() * m).sum() / (3.0 * area)
    share = area / m.numel()
    pm, gm = (pred * m).permute(2, 0, 1)[None], (gt * m).permute(2, 0, 1)[None]
    sim = (1.0 - ssim(gm, pm)) / share
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * sim

