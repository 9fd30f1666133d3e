"""The geometry channels StarsGSModel renders in the colour pass: per-Gaussian features in, per-pixel
maps out. One rasterizer pass then gives RGB, expected depth, depth^2, the camera-space normal
and planarity, each alpha-normalized."""

from __future__ import annotations

from typing import Dict

import torch
from torch import Tensor

from stars_gs_ns.geometry.gaussians import gaussian_normals, orient_towards
from stars_gs_ns.regularization.surface import depth_variance


def geometry_features(rgb: Tensor, means: Tensor, quats: Tensor, scales: Tensor, planarity: Tensor,
                      viewmat: Tensor) -> Tensor:
    """[N, 9] features: RGB [3], z [1], z^2 [1], the normal in camera space (turned towards the
    camera) [3], planarity [1] (detached: no gradient through the structure attributes).

    Args:
        rgb: [N, 3]; means: [N, 3]; quats: [N, 4]; scales: [N, 3] (linear); planarity: [N, 1];
        viewmat: [4, 4] world-to-camera.
    """
    z = (means @ viewmat[2, :3] + viewmat[2, 3])[:, None]
    cam_center = torch.linalg.inv(viewmat)[:3, 3]
    normals = orient_towards(gaussian_normals(quats, scales), means, cam_center)
    return torch.cat([rgb, z, z * z, normals @ viewmat[:3, :3].T, planarity.detach()], dim=-1)


def geometry_maps(render_out: Tensor, alpha: Tensor) -> Dict[str, Tensor]:
    """The maps of a `geometry_features` render: depth, depth_sq, normal_cam (unit), normal
    (nerfstudio's [0, 1] shading), planarity, depth_variance, each [H, W, C].

    Args:
        render_out: [H, W, 9] the rendered features (premultiplied by alpha); alpha: [H, W, 1].
    Pixels without any Gaussian (alpha 0) get the largest depth of the image.
    """
    safe_alpha = alpha.clamp_min(1e-10)
    depth = render_out[..., 3:4] / safe_alpha
    out = {"depth": torch.where(alpha > 0, depth, depth.detach().max())}
    out["depth_sq"] = render_out[..., 4:5] / safe_alpha
    normal_cam = torch.nn.functional.normalize(render_out[..., 5:8], dim=-1)
    out["normal_cam"] = normal_cam
    out["normal"] = (normal_cam + 1.0) / 2.0
    out["planarity"] = render_out[..., 8:9] / safe_alpha
    out["depth_variance"] = depth_variance(out["depth"], out["depth_sq"])
    return out
