"""Recover the pinhole camera behind a full-image nerfstudio RayBundle.

`ns-export tsdf` / `poisson` render through `get_outputs_for_camera_ray_bundle`, which gives a
Gaussian model rays, not a camera. For a pinhole camera the (unnormalized) ray direction of pixel
centre (x, y) is M [x, y, 1]^T with M = R B, R the camera-to-world rotation (OpenGL axes) and
B = [[1/fx, 0, -cx/fx], [0, -1/fy, cy/fy], [0, 0, -1]]; we fit M linearly (d x M p = 0) and
read R, fx, fy, cx, cy back from its columns.
"""

from __future__ import annotations

import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from torch import Tensor


def fit_pinhole(origins: Tensor, directions: Tensor):
    """Pinhole parameters of a full image of rays.

    Args:
        origins: [H, W, 3] ray origins (all equal for a pinhole camera).
        directions: [H, W, 3] ray directions (any positive scale per ray).
    Returns:
        c2w [3, 4] (OpenGL axes), fx, fy, cx, cy (floats), in the rays' frame.
    """
    H, W = directions.shape[:2]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    p = torch.stack([xs + 0.5, ys + 0.5, torch.ones_like(xs)], -1).reshape(-1, 3)
    d = directions.reshape(-1, 3).double()
    step = max(1, p.shape[0] // 4096)
    p, d = p[::step], d[::step]
    # d x (M p) = 0: three rows per ray, linear in the 9 entries of M (row-major)
    zeros = torch.zeros_like(p)
    rows = torch.cat([
        torch.cat([zeros, -d[:, 2:3] * p, d[:, 1:2] * p], 1),
        torch.cat([d[:, 2:3] * p, zeros, -d[:, 0:1] * p], 1),
        torch.cat([-d[:, 1:2] * p, d[:, 0:1] * p, zeros], 1),
    ], 0)
    M = torch.linalg.svd(rows).Vh[-1].reshape(3, 3)
    col0, col1, col2 = M[:, 0], M[:, 1], M[:, 2]
    a, b = col0 / col0.norm(), -col1 / col1.norm()
    r2 = torch.linalg.cross(a, b)
    s = -(col2 @ r2)
    sign = torch.sign(s)
    r0, r1 = sign * a, sign * b
    fx, fy = float(s.abs() / col0.norm()), float(s.abs() / col1.norm())
    cx = float(-(col2 @ r0) * fx / s)
    cy = float((col2 @ r1) * fy / s)
    c2w = torch.cat([torch.stack([r0, r1, r2], 1), origins.reshape(-1, 3)[0].double()[:, None]], 1)
    return c2w.float(), fx, fy, cx, cy


def camera_from_ray_bundle(bundle):
    """A one-camera nerfstudio `Cameras` reproducing a full-image pinhole `RayBundle` [H, W]."""
    if bundle.origins.dim() != 3:
        raise ValueError("need a full-image ray bundle [H, W, 3] (as ns-export renders), got "
                         f"{tuple(bundle.origins.shape)}")
    H, W = bundle.origins.shape[:2]
    o = bundle.origins.reshape(-1, 3)
    if (o - o[:1]).abs().max() > 1e-4 * max(1.0, float(o[0].abs().max())):
        raise ValueError("stars-gs renders only full-image pinhole ray bundles (one origin); for "
                         "ns-export tsdf use --texture-method tsdf, or use `stars-gs export mesh`")
    c2w, fx, fy, cx, cy = fit_pinhole(bundle.origins.cpu(), bundle.directions.cpu())
    return Cameras(camera_to_worlds=c2w[None], fx=fx, fy=fy, cx=cx, cy=cy, width=W, height=H,
                   camera_type=CameraType.PERSPECTIVE)
