"""2DGS's geometric regularizers (Huang et al. 2024, as gsplat's 2DGS trainer applies them).

* Depth distortion: the mean of the rasterizer's per-pixel distortion map
  ``sum_i sum_{j<i} 2 w_i w_j |d_i - d_j|`` (gsplat's L1 form), which pulls the surfels a ray
  crosses together in depth.
* Normal consistency: ``1 - <n_rendered, alpha n_surface>`` per pixel, the composited surfel
  normals against the normals of the rendered depth map (alpha detached, as gsplat's trainer),
  which ties the surfels' orientation to the surface they form.
"""

from __future__ import annotations

from torch import Tensor


def distortion_loss(distortion: Tensor) -> Tensor:
    """Mean depth distortion. distortion: [..., H, W, 1] map from ``rasterization_2dgs``. Returns []."""
    return distortion.mean()


def normal_consistency_loss(render_normals: Tensor, surf_normals: Tensor, alpha: Tensor) -> Tensor:
    """Mean of ``1 - <n_r, alpha n_s>`` over pixels.

    Args:
        render_normals: [H, W, 3] composited surfel normals (not normalized: length ~ alpha).
        surf_normals: [H, W, 3] unit normals of the rendered depth (0 on the border).
        alpha: [H, W, 1] accumulated opacity; detached here.
    Both normal maps in the same frame. Returns [].
    """
    return (1.0 - (render_normals * surf_normals * alpha.detach()).sum(dim=-1)).mean()
