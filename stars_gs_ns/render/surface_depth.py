"""Where a pixel's ray meets the Gaussian that makes its surface.

The median depth picks, per pixel, the Gaussian whose contribution brings the transmittance to 0.5.
Its *centre* depth is the surface's depth only when the Gaussian is small or faces the camera: a
large or oblique splat reports the same depth for every pixel it covers, one plane through its
centre parallel to the image, metres off the surface it stands for at its edges. The point where
the ray meets the Gaussian is where the Gaussian's density along the ray peaks,

    t* = argmax_t G(o + t r) = (r^T S^-1 (mu - o)) / (r^T S^-1 r),   S = R diag(s^2) R^T,

the midpoint of the ray's chord through every iso-density ellipsoid. For a flat Gaussian
(s_min -> 0) t* is the intersection of the ray with the Gaussian's plane (normal: the shortest
axis), as 2DGS intersects rays with its surfels; for an isotropic one it is the ray's point
closest to the centre. It needs no flatness threshold and no fallback.
"""

from __future__ import annotations

import torch
from torch import Tensor

from stars_gs_ns.geometry.gaussians import quat_to_rotmat


def ray_peak_depth(ids: Tensor, means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor,
                   min_scale: float = 1e-9) -> Tensor:
    """Camera z of the peak of each pixel's Gaussian along the pixel's ray through its centre.

    Args:
        ids: [C, H, W] int64, the Gaussian of each pixel (index into N; < 0 where none).
        means [N, 3], quats [N, 4] (w, x, y, z), scales [N, 3] (activated): world frame.
        viewmats: [C, 4, 4] world-to-camera; Ks: [C, 3, 3] pinhole intrinsics.
        min_scale: scales are clamped to it (relative to the largest) so S^-1 stays finite.
    Returns:
        [C, H, W, 1]; 0 where ids < 0 (as the median depth marks "no surface").
    """
    C, H, W = ids.shape
    dtype = means.dtype
    out = torch.zeros(C, H, W, device=means.device, dtype=dtype)
    cam, pix = torch.nonzero(ids.reshape(C, -1) >= 0, as_tuple=True)
    if cam.numel() == 0:
        return out[..., None]
    g = ids.reshape(C, -1)[cam, pix]
    Ks = Ks.to(dtype)
    viewmats = viewmats.to(dtype)
    u = (pix % W).to(dtype) + 0.5
    v = torch.div(pix, W, rounding_mode="floor").to(dtype) + 0.5
    fx, fy, cx, cy = Ks[cam, 0, 0], Ks[cam, 1, 1], Ks[cam, 0, 2], Ks[cam, 1, 2]
    ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)  # camera frame, z = 1
    Rc, tc = viewmats[cam, :3, :3], viewmats[cam, :3, 3]
    mu = torch.einsum("pij,pj->pi", Rc, means[g]) + tc  # the centre in the camera frame (camera at 0)
    # into the Gaussian's principal frame, each axis divided by its scale: S^-1 becomes the identity
    to_local = torch.einsum("pji,pjk->pik", quat_to_rotmat(quats[g]).to(dtype), Rc.transpose(1, 2))  # R^T Rc^T
    s = scales[g].to(dtype)
    s = torch.maximum(s, s.amax(-1, keepdim=True) * min_scale)
    r_l = torch.einsum("pij,pj->pi", to_local, ray) / s
    m_l = torch.einsum("pij,pj->pi", to_local, mu) / s
    t = (r_l * m_l).sum(-1) / (r_l * r_l).sum(-1)
    out[cam, torch.div(pix, W, rounding_mode="floor"), pix % W] = t.clamp_min(0.0)  # ray z = 1: t is the depth
    return out[..., None]
