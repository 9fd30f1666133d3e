"""SSIM as splatfacto computes it (pytorch_msssim's Gaussian-window SSIM), in fewer kernel launches.

pytorch_msssim filters the five maps SSIM needs (x, y, x^2, y^2, xy) one after the other, two
separable convolutions each: ten convolutions among 47 launches a call (profiled on an H200), about 1.7 ms
of host time in a step that is bound by the host. Stacking the five maps along the channels filters them
in one grouped convolution per axis: 27 launches, 1.1 ms (`benchmarks/bench_step.py`'s profile). Each channel is convolved on its own either way, so the values are pytorch_msssim's to float
rounding (`tests/test_step_speed.py` compares the two, gradients included).
"""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """The normalized 1-D Gaussian [size] pytorch_msssim uses (centred, float32)."""
    coords = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(x: torch.Tensor, y: torch.Tensor, window: torch.Tensor, data_range: float = 1.0,
         k: Tuple[float, float] = (0.01, 0.03)) -> torch.Tensor:
    """Mean SSIM of x, y [B, C, H, W] (valid filtering, no padding, as pytorch_msssim).

    window: [S] 1-D Gaussian (gaussian_window). H and W must be at least S."""
    b, c, h, w = x.shape
    s = window.shape[0]
    if h < s or w < s:
        raise ValueError(f"SSIM needs images of at least {s}x{s} pixels, got {h}x{w}")
    c1, c2 = (k[0] * data_range) ** 2, (k[1] * data_range) ** 2
    maps = torch.cat((x, y, x * x, y * y, x * y), dim=1)  # [B, 5C, H, W]
    win = window.to(device=x.device, dtype=x.dtype)
    n = 5 * c
    maps = F.conv2d(maps, win.view(1, 1, s, 1).expand(n, 1, s, 1), groups=n)
    maps = F.conv2d(maps, win.view(1, 1, 1, s).expand(n, 1, 1, s), groups=n)
    mu1, mu2, xx, yy, xy = maps.split(c, dim=1)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    cs = (2 * (xy - mu12) + c2) / ((xx - mu1_sq) + (yy - mu2_sq) + c2)
    return (((2 * mu12 + c1) / (mu1_sq + mu2_sq + c1)) * cs).mean()


class SSIM(torch.nn.Module):
    """Drop-in for `pytorch_msssim.SSIM(data_range, size_average=True, channel)` (window 11, sigma
    1.5): forward(X, Y [B, C, H, W]) -> scalar mean SSIM. The window is a buffer, so it moves with
    the model and is never copied to the device per call."""

    def __init__(self, data_range: float = 1.0, win_size: int = 11, win_sigma: float = 1.5,
                 k: Tuple[float, float] = (0.01, 0.03)) -> None:
        super().__init__()
        self.data_range, self.k = float(data_range), tuple(k)
        self.register_buffer("window", gaussian_window(win_size, win_sigma), persistent=False)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if x.shape != y.shape or x.dim() != 4:
            raise ValueError(f"SSIM takes two [B, C, H, W] images of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
        return ssim(x, y, self.window, self.data_range, self.k)
