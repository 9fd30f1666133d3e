"""Image metrics of a trained run on its eval split."""

from __future__ import annotations

from pathlib import Path
from typing import Dict


def evaluate_images(config_path: Path) -> Dict[str, float]:
    """Mean PSNR / SSIM (and LPIPS when its weights are on disk) over the eval images."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(Path(config_path), test_mode="test")
    metrics = pipeline.get_average_eval_image_metrics(output_path=None, get_std=False)
    keep = ("psnr", "ssim", "lpips", "num_rays_per_sec", "fps")
    return {k: round(float(v), 4) for k, v in metrics.items() if k in keep}
