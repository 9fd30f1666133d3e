"""Stars2DGSModel: 2DGS surfels (gsplat's `rasterization_2dgs`) on the stars-gs base, the 3DGS
model's sibling.

`model.base.StarsBaseModel` gives it the device-agnostic, offline set-up (no `.cuda()`, no LPIPS
download, the torch rasterizer on CPU), densification, the neighbourhood organization and L_bin, the
checkpoint and metrics code. `stars-2dgs` (the 2DGS baseline) runs with every STARS-GS addition off: no
graph, no surface regularizer, splatfacto-style random rotations. What is 2DGS's own: surfels
(only the first two scales are used; the third is set tiny and never gets a gradient), the 2DGS
rasterizer, depth distortion and normal consistency losses with gsplat's 2DGS trainer's weights
and start steps, densification from the surfels' pixel-shift gradient (`gradient_2dgs`), and the
2DGS median depth for meshing.

`stars-surfels` (:func:`surfels_config`) is the same model with the neighbourhood graph (normal
alignment, tangent coplanarity, update modulation) and the adaptive L_bin switched on and the
surfels' normals seeded from the SfM features: the paper's Gaussian organization on 2DGS's
representation, beyond the paper. L_var (and its options) belongs to the 3DGS model: it needs the
depth-squared channel of the 3DGS pass, which the 2DGS rasterizer does not render; 2DGS's own depth
distortion plays its part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Literal, Optional, Type

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import get_viewmat

from stars_gs_ns import render
from stars_gs_ns.model.base import StarsBaseModel, StarsBaseModelConfig
from stars_gs_ns.model.schedule import surfel_schedule
from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig
from stars_gs_ns.regularization.two_dgs_losses import distortion_loss, normal_consistency_loss
from stars_gs_ns.regularization.weights import start_weight

# Third log-scale relative to the in-plane ones: the rasterizer ignores it; DefaultStrategy's
# size tests (max scale), split offsets and 3DGS exports read it, so it must be negligible there.
FLAT_LOG_RATIO = math.log(1e-3)

THREE_DGS_OPTIONS = ("geometry_channels_in_training", "surf_alpha_threshold", "surf_var_weight")
"""The 3DGS model's own options. A stars-2dgs / stars-surfels config.yml written while this config
subclassed the 3DGS one holds them too; they never did anything here, and loading drops them."""


@dataclass
class Stars2DGSModelConfig(StarsBaseModelConfig):
    """2DGS surfels with depth distortion and normal consistency (gsplat's 2DGS trainer): the stars-2dgs
    baseline as it stands, stars-surfels with D and E on (`surfels_config`)."""

    _target: Type = field(default_factory=lambda: Stars2DGSModel)
    dist_lambda: float = 0.01
    """Depth distortion weight (gsplat's 2DGS trainer: 1e-2, on its L1 z-depth distortion)."""
    dist_start_step: int = 3000
    normal_lambda: float = 0.05
    """Normal consistency weight (2DGS and gsplat's 2DGS trainer: 0.05)."""
    normal_start_step: int = 7000
    depth_mode: Literal["expected", "median"] = "expected"
    """Depth the surface normals are taken from (2DGS: expected for unbounded scenes, median for objects)."""
    # 2DGS's defaults where they differ from stars-gs / splatfacto (accel stays auto: the sync-free
    # step; with the graph off none of the neighbourhood's CUDA paths run)
    neighbourhood: NeighbourhoodConfig = field(default_factory=lambda: NeighbourhoodConfig(mode="off"))
    surface_reg: Literal["adaptive", "uniform", "none"] = "none"
    align_init_to_normals: bool = False
    use_absgrad: bool = False
    """gsplat's `gradient_2dgs` has no absolute-gradient variant (2DGS trainer: absgrad off)."""
    densify_grad_thresh: float = 0.0002
    """2DGS / gsplat's 2DGS trainer value for the (non-absolute) pixel gradient."""
    refine_every: int = 100
    reset_alpha_every: int = 30
    """2DGS densifies every 100 steps and resets opacities every 3,000 (stars-gs: 250 and 12)."""

    def __setstate__(self, state: Dict) -> None:
        super().__setstate__({k: v for k, v in state.items() if k not in THREE_DGS_OPTIONS})


class Stars2DGSModel(StarsBaseModel):
    """2D Gaussian splatting (surfels): the 2DGS baseline, or with D and E on, stars-surfels."""

    config: Stars2DGSModelConfig
    gradient_key = "gradient_2dgs"  # splatfacto's schedule, the 2D gradient from the surfels' pixel shift
    run_schedule = staticmethod(surfel_schedule)  # 2DGS's rhythm and loss starts, the graph's and L_bin's starts

    def populate_modules(self):
        cfg = self.config
        if cfg.neighbourhood.mode == "depth-normal":
            raise ValueError("surfels have their own depth-normal consistency (--pipeline.model.normal-lambda): "
                             "set --pipeline.model.neighbourhood.mode graph or off")
        if cfg.use_absgrad:
            raise ValueError("stars-2dgs densifies from gradient_2dgs, which has no absgrad: set "
                             "--pipeline.model.use-absgrad False")
        if cfg.use_scale_regularization:
            raise ValueError("use_scale_regularization reads all three scales; surfels have two: turn it off")
        super().populate_modules()
        with torch.no_grad():
            scales = self.gauss_params["scales"]
            scales[:, 2] = scales[:, :2].min(dim=-1).values + FLAT_LOG_RATIO

    # ---------------------------------------------------------------- rendering
    def _render_2dgs(self, params: Dict[str, torch.Tensor], viewmat: torch.Tensor, K: torch.Tensor, W: int, H: int):
        """One `rasterization_2dgs` call (RGB + expected depth) on the given Gaussians; its 7-tuple."""
        features = torch.cat((params["features_dc"][:, None, :], params["features_rest"]), dim=1)
        if self.config.sh_degree > 0:
            colors, sh_degree = features, min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors, sh_degree = torch.sigmoid(features[:, 0, :]), None
        return render.rasterization_2dgs(
            self.backend,
            means=params["means"],
            quats=params["quats"],
            scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]).squeeze(-1),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            near_plane=0.01,
            far_plane=1e10,
            packed=False,
            render_mode="RGB+ED",
            sh_degree=sh_degree,
            absgrad=False,
            distloss=self.training and self.config.dist_lambda > 0,
            depth_mode=self.config.depth_mode,
        )

    def _render(self, params, viewmat, K, W, H):
        render_out, alpha, normals, surf_normals, distort, _, self.info = self._render_2dgs(params, viewmat, K, W, H)
        render_out, alpha, normals, distort = render_out[0], alpha[0], normals[0], distort[0]
        surf_normals = surf_normals.reshape(H, W, 3)  # gsplat squeezes the camera axis of one camera
        depth = render_out[..., 3:4]
        # viewer images: camera-frame normals, as stars-gs shows them, in nerfstudio's (n + 1) / 2 shading
        w2c = viewmat[0, :3, :3]
        own: Dict[str, torch.Tensor] = {
            "depth": torch.where(alpha > 0, depth, depth.detach().max()),
            "normal": (torch.nn.functional.normalize(normals @ w2c.T, dim=-1) + 1.0) / 2.0,
            "surf_normal": (surf_normals @ w2c.T + 1.0) / 2.0,
            "distortion": distort,
        }
        if self.training:  # the losses' inputs: world frame, unnormalized composited normals
            own["render_normals"] = normals
            own["surf_normals"] = surf_normals
        return render_out[..., :3], alpha, own

    @torch.no_grad()
    def get_median_depth(self, camera: Cameras, surface: str = "ray", threshold: float = 0.5) -> torch.Tensor:
        """2DGS median depth [H, W, 1] of one camera at full resolution (0 where no surfel contributes).

        Surfels are intersected with the pixel's ray already, so `surface` changes nothing; the
        depth is gsplat's 2DGS median, read at transmittance 0.5 only."""
        if threshold != 0.5:
            raise ValueError(f"median threshold {threshold}: 2DGS models render gsplat's own median (transmittance "
                             "0.5) only; leave --median-threshold at 0.5 for stars-2dgs and stars-surfels runs")
        assert camera.shape[0] == 1, "one camera at a time"
        camera = camera.to(self.device)
        viewmat = get_viewmat(camera.camera_to_worlds)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        median = self._render_2dgs(self._params(self._crop_ids()), viewmat, K, W, H)[5]
        return median[0]

    # ---------------------------------------------------------------- losses
    def distortion_weight(self, step: Optional[int] = None) -> float:
        cfg = self.config
        return start_weight(self.step if step is None else step, cfg.dist_start_step, cfg.dist_lambda)

    def normal_weight(self, step: Optional[int] = None) -> float:
        cfg = self.config
        return start_weight(self.step if step is None else step, cfg.normal_start_step, cfg.normal_lambda)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss = super().get_loss_dict(outputs, batch, metrics_dict)  # photometric, E's L_bin, D (when on)
        if not self.training or "render_normals" not in outputs:
            return loss
        lam = self.distortion_weight()
        if lam > 0:
            loss["distortion"] = lam * distortion_loss(outputs["distortion"])
        lam = self.normal_weight()
        if lam > 0:
            loss["normal_consistency"] = lam * normal_consistency_loss(
                outputs["render_normals"], outputs["surf_normals"], outputs["accumulation"])
        return loss


def surfels_config(**overrides) -> Stars2DGSModelConfig:
    """`stars-surfels`: 2DGS surfels with the neighbourhood graph, the adaptive L_bin and normal-seeded
    surfels (2DGS's densification rhythm and losses kept); `overrides` as config fields."""
    fields = dict(neighbourhood=NeighbourhoodConfig(mode="graph"), surface_reg="adaptive",
                  align_init_to_normals=True, accel="auto", schedule="run-length")
    fields.update(overrides)
    return Stars2DGSModelConfig(**fields)
