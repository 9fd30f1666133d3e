"""StarsGSModel: STARS-GS on 3D Gaussians, the paper's model.

What both representations share (set-up, structure attributes, densification, the neighbourhood
organization D, L_bin and L_flat of the surface regularization E, losses and metrics) lives in
`model.base.StarsBaseModel`. This model adds what is 3DGS's own: the 3DGS rasterizer (gsplat or the
pure-torch one, `stars_gs_ns.render`) with the geometry channels (depth, depth^2, normal, planarity)
in the colour pass when something reads them, L_var on those channels, and the 3DGS median depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Type

import torch
from nerfstudio.cameras.cameras import Cameras

from stars_gs_ns import render
from stars_gs_ns.model.base import STRUCTURE_ATTRIBUTES, StarsBaseModel, StarsBaseModelConfig
from stars_gs_ns.model.schedule import run_schedule
from stars_gs_ns.regularization.surface import depth_variance_loss
from stars_gs_ns.render.channels import geometry_features, geometry_maps

__all__ = ["STRUCTURE_ATTRIBUTES", "StarsGSModel", "StarsGSModelConfig"]  # STRUCTURE_ATTRIBUTES: its old home


@dataclass
class StarsGSModelConfig(StarsBaseModelConfig):
    """STARS-GS model: splatfacto plus geometry channels and structure attributes."""

    _target: Type = field(default_factory=lambda: StarsGSModel)
    geometry_channels_in_training: bool = False
    """Render depth^2, normal and planarity during training even when no loss uses them
    (evaluation and the viewer always get them). Later losses switch them on as they need them."""
    surf_alpha_threshold: float = 0.5
    """Pixels with more accumulated opacity are surface pixels for the depth-variance term."""
    surf_var_weight: float = 0.0
    """Weight of L_var inside L_surf (0: L_bin alone, the default). L_var counts the depth spread in
    pixel footprints (Var(d) / (d / f)^2), so it does not depend on the scene's scale. Measured on
    city-bench at 10k steps: 0.01 lowers F1 (0.429 against 0.451) and PSNR (-0.4 dB), 0.1 and 1 wreck
    training (PSNR 17.8); docs/method.md."""


class StarsGSModel(StarsBaseModel):
    """Gaussian splatting model of STARS-GS: 3D Gaussians with the neighbourhood organization and the
    surface regularization (docs/method.md)."""

    config: StarsGSModelConfig
    gradient_key = "means2d"
    """The rasterizer's `info` entry whose 2D gradient drives densification."""
    run_schedule = staticmethod(run_schedule)
    """Step options scaled to the run's length (with `schedule` run-length): dotted name -> value."""

    # ---------------------------------------------------------------- rendering
    def _render(self, params, viewmat, K, W, H):
        backend = self.backend
        means, quats, scales = params["means"], params["quats"], torch.exp(params["scales"])
        features = torch.cat((params["features_dc"][:, None, :], params["features_rest"]), dim=1)

        # L_bin reads opacities only: the depth channels cost a wider render only where L_var is on
        geometry = (not self.training or self.config.geometry_channels_in_training
                    or (self.surface_weight() > 0 and self.config.surf_var_weight > 0)
                    or self.strategy.needs_geometry(self.step))
        if geometry:
            # one pass: RGB, z, z^2, camera-space normal, planarity as feature channels
            rgb = self._gaussian_colors(means, features, viewmat, backend)
            colors = geometry_features(rgb, means, quats, scales, params["planarity"], viewmat[0])
            sh_degree, mode = None, "RGB"
        elif self.config.sh_degree > 0:
            # nothing consumes geometry: splatfacto's own path (SH evaluated inside gsplat), same cost
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
            colors, mode = features, "RGB+ED" if self.config.output_depth_during_training else "RGB"
        else:
            colors, sh_degree = torch.sigmoid(features[:, 0, :]), None
            mode = "RGB+ED" if self.config.output_depth_during_training else "RGB"
        render_out, alpha, self.info = render.rasterization(
            backend,
            means=means,
            quats=quats,
            scales=scales,
            opacities=torch.sigmoid(params["opacities"]).squeeze(-1),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
        )
        render_out, alpha = render_out[0], alpha[0]
        own: Dict[str, torch.Tensor] = {}
        if geometry:
            own.update(geometry_maps(render_out, alpha))
        elif mode == "RGB+ED":
            depth = render_out[..., 3:4]
            own["depth"] = torch.where(alpha > 0, depth, depth.detach().max())
        return render_out[..., :3], alpha, own

    # ---------------------------------------------------------------- losses
    def _surface_losses(self, outputs, surf: float) -> Dict[str, torch.Tensor]:
        loss = super()._surface_losses(outputs, surf)
        cfg = self.config
        if cfg.surf_var_weight > 0 and "depth_sq" in outputs:  # the geometry pass renders depth^2
            # depth spread in pixel footprints: the same in every scene scale and frame (the pixel
            # angle stays a tensor: no host sync)
            loss["surf_var"] = surf * cfg.surf_var_weight * depth_variance_loss(
                outputs["depth"], outputs["depth_sq"], outputs["planarity"], outputs["accumulation"],
                cfg.surface_reg, cfg.surf_alpha_threshold, pixel_angle=1.0 / self.last_K[0, 0])
        return loss

    # ---------------------------------------------------------------- exports
    @torch.no_grad()
    def get_median_depth(self, camera: Cameras, surface: render.MedianSurface = "centre",
                         threshold: float = 0.5) -> torch.Tensor:
        """Median depth [H, W, 1] of one camera at full resolution (0 where no surface); `surface`
        and `threshold` as in `render.median_depth`."""
        return render.splat_median_depth(self, camera, self.backend, surface, threshold)
