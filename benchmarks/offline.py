"""Helpers for benchmark runs on the GPU machine, which has no network."""

import torch


def splatfacto_offline() -> None:
    """splatfacto builds torchmetrics' LPIPS in populate_modules, which downloads AlexNet; the
    device has no network, so stand in a module that reports LPIPS as NaN (= not measured)."""
    import torchmetrics.image.lpip as lpip_module

    class LPIPSUnavailable(torch.nn.Module):
        def __init__(self, *args, **kwargs):
            super().__init__()

        def forward(self, a, b):
            return torch.tensor(float("nan"))

    lpip_module.LearnedPerceptualImagePatchSimilarity = LPIPSUnavailable
