"""LPIPS that is built on first use and only from weights already on disk.

torchmetrics' LPIPS pulls torchvision's AlexNet weights from the internet when they are not
cached; offline that fails (or hangs). Here a missing backbone makes LPIPS *unavailable*: one
warning, and `None` instead of a number, never a fake 0.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional

import torch
import torchmetrics.image.lpip as lpip_module
from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity
from torchvision.models import AlexNet_Weights


def alexnet_weights_path() -> Path:
    """Where torchvision keeps the AlexNet weights that LPIPS(alex) needs."""
    name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
    return Path(torch.hub.get_dir()) / "checkpoints" / name


class LazyLPIPS:
    """Callable `(gt [B,3,H,W], pred [B,3,H,W]) -> Optional[Tensor]` in [0, 1] inputs.

    Deliberately not an nn.Module: its weights are not part of model checkpoints.
    """

    def __init__(self) -> None:
        self._metric = None
        self._available: Optional[bool] = None

    @property
    def available(self) -> bool:
        if self._available is None:
            self._available = alexnet_weights_path().exists()
            if not self._available:
                warnings.warn(
                    f"LPIPS unavailable: AlexNet weights not found at {alexnet_weights_path()} "
                    "(no download is attempted); PSNR/SSIM are still reported",
                    stacklevel=2,
                )
        return self._available

    def __call__(self, gt: torch.Tensor, pred: torch.Tensor) -> Optional[torch.Tensor]:
        if not self.available:
            return None
        if self._metric is None:
            self._metric = LearnedPerceptualImagePatchSimilarity(normalize=True)
        self._metric = self._metric.to(pred.device)
        return self._metric(gt.clamp(0, 1), pred.clamp(0, 1))


class _LPIPSUnavailable(torch.nn.Module):
    """Stands in for torchmetrics' LPIPS when its backbone is not on disk: NaN = not measured."""

    def __init__(self, *args, **kwargs):
        super().__init__()

    def forward(self, a, b):
        return torch.tensor(float("nan"))


def offline_lpips_for_splatfacto() -> bool:
    """Make nerfstudio's splatfacto buildable without network.

    splatfacto constructs torchmetrics' LPIPS in `populate_modules`, which downloads AlexNet when
    the weights are not cached and fails offline (e.g. on a GPU machine without network). When the
    weights are missing, torchmetrics' class is replaced by a module that reports NaN (dropped from
    our metric tables as "not measured"). Returns True when the stand-in was installed.
    """
    if alexnet_weights_path().exists():
        return False
    lpip_module.LearnedPerceptualImagePatchSimilarity = _LPIPSUnavailable
    return True
