"""Image metrics of a trained run on its eval split."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Dict

from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto
from stars_gs_ns.utils.checkpoints import load_trained_pipeline


def evaluate_images(config_path: Path, trust: bool = False) -> Dict[str, float]:
    """Mean PSNR / SSIM (and LPIPS when its weights are on disk) over the eval images. The config is
    read without running code unless `trust` (see :func:`load_trained_pipeline`)."""
    offline_lpips_for_splatfacto()  # a splatfacto run must load without network
    pipeline = load_trained_pipeline(config_path, test_mode="test", trust=trust)
    metrics = pipeline.get_average_eval_image_metrics(output_path=None, get_std=False)
    keep = ("psnr", "ssim", "lpips", "num_rays_per_sec", "fps")
    # NaN = not measured (LPIPS offline): left out rather than reported
    return {k: round(float(v), 4) for k, v in metrics.items() if k in keep and not math.isnan(float(v))}
