"""Adaptive surface regularization (paper section 3.4; docs/method.md): L_surf = L_bin + L_var.

* L_bin pushes the opacities of the Gaussians seen in the current view towards 0 or 1 (their
  binary entropy), more strongly on planar structure (roofs, facades, roads) than on vegetation:
  M_adapt = (1 + c_p) / mean(1 + c_p), c_p the Gaussian's planarity (paper: "higher-planarity
  structured regions are assigned larger weights").
* L_var shrinks the per-pixel depth variance E[d^2] - E[d]^2 (from the same rasterizer pass as the
  colour) on surface pixels, more strongly where the rendered planarity R is high:
  W_adapt = (1 + R) / mean(1 + R).

Both are means over their sets (visible Gaussians S, surface pixels U), so lambda_surf does not
depend on the number of Gaussians or the image size. Weights are detached: they say where to
regularize, they are not themselves optimized.
"""

from __future__ import annotations

from typing import Literal, Union

import torch
from torch import Tensor

Mode = Literal["none", "uniform", "adaptive"]


def opacity_entropy(alpha: Tensor, eps: float = 1e-6) -> Tensor:
    """Phi(alpha) = -[alpha log(alpha + eps) + (1 - alpha) log(1 - alpha + eps)], elementwise [...]."""
    return -(alpha * torch.log(alpha + eps) + (1.0 - alpha) * torch.log(1.0 - alpha + eps))


def adaptive_weights(values: Tensor, mode: Mode) -> Tensor:
    """(1 + v) / mean(1 + v) over the given set [M] (ones for 'uniform'); detached, mean 1."""
    if mode == "uniform" or values.numel() == 0:
        return torch.ones_like(values)
    w = 1.0 + values.detach().clamp_min(0.0)
    return w / w.mean()


def _weighted_set_mean(values: Tensor, weight_source: Tensor, member: Tensor, mode: Mode) -> Tensor:
    """mean over the set {member} of adaptive_weights(weight_source) * values, without indexing.

    Boolean indexing (`x[mask]`) waits for the GPU to count the mask and scatters in backward; the
    masked sums below give the same number with neither (the training step is launch-bound).

    Args:
        values, weight_source: [M]; member: [M] bool.
    Returns:
        scalar, 0 (attached) when the set is empty.
    """
    m = member.to(values.dtype)
    count = m.sum().clamp_min(1.0)
    if mode == "uniform":
        return (m * values).sum() / count
    w = 1.0 + weight_source.detach().clamp_min(0.0)
    w = w / ((m * w).sum() / count).clamp_min(1e-12)
    return (m * w * values).sum() / count


def binarization_loss(opacities: Tensor, visible: Tensor, planarity: Tensor, mode: Mode = "adaptive",
                      eps: float = 1e-6) -> Tensor:
    """L_bin = mean over S of M_adapt(g) Phi(alpha_g), M_adapt = (1 + c_p) / mean_S(1 + c_p).

    Args:
        opacities: [N] activated opacities in (0, 1).
        visible: [N] bool, the Gaussians that contribute to the current view (S).
        planarity: [N] per-Gaussian planarity c_p(g) in [0, 1].
    Returns:
        scalar (0 for mode 'none' or an empty S, still attached to the graph).
    """
    if mode == "none":
        return opacities.sum() * 0.0
    return _weighted_set_mean(opacity_entropy(opacities, eps), planarity, visible, mode)


def depth_variance(depth: Tensor, depth_sq: Tensor) -> Tensor:
    """Var(d) = E[d^2] - E[d]^2 per pixel [H, W, 1] from alpha-normalized E[d] and E[d^2], clamped at 0."""
    return (depth_sq - depth * depth).clamp_min(0.0)


def depth_variance_loss(depth: Tensor, depth_sq: Tensor, planarity: Tensor, accumulation: Tensor,
                        mode: Mode = "adaptive", alpha_threshold: float = 0.5,
                        pixel_angle: Union[None, float, Tensor] = None) -> Tensor:
    """L_var = mean over U of W_adapt(u) Var(d)_u / f_u^2, U = pixels with accumulation > alpha_threshold.

    f_u = pixel_angle * E[d]_u (detached) is the pixel's footprint at its depth, so L_var is the
    depth spread counted in pixel footprints: the same number for a scene in metres, in the
    training frame that `auto_scale_poses` shrinks a few hundred-fold, or scaled by any factor. In
    raw units (pixel_angle None) a 3 m spread on a city-sized site is ~1e-4 in the training frame
    and the term does nothing.

    Args:
        depth, depth_sq: [H, W, 1] alpha-normalized E[d] and E[d^2] (one rasterizer pass).
        planarity: [H, W, 1] alpha-normalized composited planarity R_u.
        accumulation: [H, W, 1] accumulated opacity.
        pixel_angle: 1 / focal length in pixels of the rendered resolution (a float or a scalar
            tensor); None: Var in the depth's own squared units.
    Returns:
        scalar (0 for mode 'none' or no surface pixel).
    """
    if mode == "none":
        return depth.sum() * 0.0
    surface = accumulation.detach().reshape(-1) > alpha_threshold
    var = depth_variance(depth, depth_sq)
    if pixel_angle is not None:
        footprint = pixel_angle * depth.detach().clamp_min(1e-12)
        var = var / (footprint * footprint)
    return _weighted_set_mean(var.reshape(-1), planarity.reshape(-1), surface, mode)


def flatness_loss(scales: Tensor) -> Tensor:
    """L_flat = mean over Gaussians of s_min / s_max (our addition, after PGSR/GOF's scale loss):
    drives each Gaussian towards a disk, so its shortest axis is a well-defined normal and the
    median depth a sharp surface. Dimensionless (the ratio), so its weight does not depend on the
    scene scale; s_max is detached, only the shortest axis is pushed.

    Args:
        scales: [N, 3] activated (positive) scales.
    Returns:
        scalar (0 for N == 0, still attached).
    """
    if scales.shape[0] == 0:
        return scales.sum() * 0.0
    return (scales.amin(-1) / scales.detach().amax(-1).clamp_min(1e-12)).mean()
