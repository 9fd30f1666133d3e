"""The `stars-2dgs` and `stars-surfels` methods for `ns-train`: 2DGS surfels on the stars-gs skeleton.

Same trainer, dataparser, optimizers and schedule as `stars-gs` (splatfacto's values, which are also
2DGS's learning rates); the model is `Stars2DGSModel` (2DGS rasterizer, distortion and normal losses).
`stars-2dgs` is the 2DGS baseline; `stars-surfels` adds the neighbourhood graph and L_bin (beyond
the paper: its Gaussian organization on surfels).
"""

from __future__ import annotations

from nerfstudio.plugins.types import MethodSpecification

from method_configs.stars_gs import stars_gs_trainer_config
from stars_gs_ns.model.two_dgs import Stars2DGSModelConfig, surfels_config
from stars_gs_ns.utils.checkpoints import allow_nerfstudio_checkpoints

# ns-viewer / ns-eval / ns-export import this module before they load a checkpoint.
allow_nerfstudio_checkpoints()


def stars_2dgs_trainer_config():
    # the 2DGS baseline keeps its own schedule (`two_dgs_schedule` where it is scaled)
    return stars_gs_trainer_config(method_name="stars-2dgs", model=Stars2DGSModelConfig(schedule="fixed"))


stars_2dgs = MethodSpecification(
    config=stars_2dgs_trainer_config(),
    description="2DGS baseline: 2D Gaussian surfels with depth distortion and normal consistency (gsplat)",
)


def stars_surfels_trainer_config():
    return stars_gs_trainer_config(method_name="stars-surfels", model=surfels_config())


stars_surfels = MethodSpecification(
    config=stars_surfels_trainer_config(),
    description="2DGS surfels with the STARS-GS neighbourhood graph and adaptive opacity binarization",
)
