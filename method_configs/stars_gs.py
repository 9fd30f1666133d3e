"""The `stars-gs` method for `ns-train`.

The schedule and learning rates follow splatfacto so that the STARS-GS additions are measured
against the same baseline. Structure attributes (planarity, curvature) ride along in
`gauss_params` without an optimizer; the model carries them through densification itself.
"""

from __future__ import annotations

from typing import Optional

import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from stars_gs_ns.data.datamanager import StarsGSDataManagerConfig
from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
from stars_gs_ns.model.base import StarsBaseModelConfig
from stars_gs_ns.model.stars_gs import StarsGSModelConfig
from stars_gs_ns.training.trainer import StarsTrainerConfig
from stars_gs_ns.utils.checkpoints import allow_nerfstudio_checkpoints

# ns-viewer / ns-eval / ns-export import this module before they load a checkpoint.
allow_nerfstudio_checkpoints()


def _adam(lr: float) -> AdamOptimizerConfig:
    return AdamOptimizerConfig(lr=lr, eps=1e-15)


def stars_gs_optimizers(max_steps: int = 30000) -> dict:
    """Optimizer/scheduler per parameter group (splatfacto's values, plus frozen attributes)."""
    groups = {
        "means": {
            "optimizer": _adam(1.6e-4),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=max_steps),
        },
        "features_dc": {"optimizer": _adam(0.0025), "scheduler": None},
        "features_rest": {"optimizer": _adam(0.0025 / 20), "scheduler": None},
        "opacities": {"optimizer": _adam(0.05), "scheduler": None},
        "scales": {"optimizer": _adam(0.005), "scheduler": None},
        "quats": {"optimizer": _adam(0.001), "scheduler": None},
        "camera_opt": {
            "optimizer": _adam(1e-4),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=5e-7, max_steps=max_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
        "bilateral_grid": {
            "optimizer": _adam(2e-3),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=1e-4, max_steps=max_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
    }
    return groups


def stars_gs_trainer_config(method_name: str = "stars-gs", model: Optional[StarsBaseModelConfig] = None
                            ) -> StarsTrainerConfig:
    """The stars-gs trainer; `method_name` and `model` (any stars model config: the 3DGS one by default)
    let the surfel methods on the same skeleton (stars-2dgs, stars-surfels) share everything else."""
    return StarsTrainerConfig(
        method_name=method_name,
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=30000,
        mixed_precision=False,
        # A CPU-only machine trains through the torch rasterizer without extra flags.
        machine=MachineConfig(device_type="cuda" if torch.cuda.is_available() else "cpu"),
        pipeline=VanillaPipelineConfig(
            datamanager=StarsGSDataManagerConfig(
                dataparser=StarsColmapDataParserConfig(load_3D_points=True),
                cache_images_type="uint8",
            ),
            model=model if model is not None else StarsGSModelConfig(),
        ),
        optimizers=stars_gs_optimizers(),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


stars_gs = MethodSpecification(
    config=stars_gs_trainer_config(),
    description="STARS-GS: structure-aware Gaussian splatting surfaces for aerial scenes",
)
