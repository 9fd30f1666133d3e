"""Differentiable per-Gaussian geometry: rotations and the Gaussian normal."""

from __future__ import annotations

import torch
from torch import Tensor


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices from (w, x, y, z) quaternions.

    Args:
        quats: [N, 4], need not be normalized.
    Returns:
        [N, 3, 3]
    """
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def gaussian_normals(quats: Tensor, scales: Tensor) -> Tensor:
    """World-space normal of each Gaussian: its shortest principal axis.

    The axis choice (argmin of the scales) is discrete; the direction is differentiable in the
    quaternion. The sign is arbitrary; see `orient_towards`.

    Args:
        quats: [N, 4]; scales: [N, 3] (log or linear: only the ordering is used).
    Returns:
        [N, 3] unit vectors.
    """
    # Column k of R(q) is q e_k q*: rotating the one-hot axis (v + 2w u x v + 2u x (u x v)) takes a
    # third of the kernels of building R and gathering a column (the loss and modulation run it every step).
    q = torch.nn.functional.normalize(quats, dim=-1)
    w, u = q[:, :1], q[:, 1:]
    v = torch.nn.functional.one_hot(scales.argmin(dim=-1), 3).to(q.dtype)
    c = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * c + torch.cross(u, c, dim=-1))


def orient_towards(normals: Tensor, means: Tensor, cam_center: Tensor) -> Tensor:
    """Flip normals [N, 3] so that they face the camera centre [3] from the means [N, 3]."""
    facing = ((cam_center[None, :] - means) * normals).sum(-1, keepdim=True)
    return torch.where(facing < 0, -normals, normals)


def quats_from_normals(normals: Tensor) -> Tensor:
    """(w, x, y, z) quaternions [N, 4] whose rotation takes the local z axis to each normal [N, 3].

    Normals are sign-free, so each is first flipped into the z >= 0 hemisphere; the half-angle
    form q = normalize([1 + z.n, z x n]) is then never degenerate.
    """
    n = torch.nn.functional.normalize(normals, dim=-1)
    n = torch.where(n[:, 2:3] < 0, -n, n)
    q = torch.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], torch.zeros_like(n[:, 0])], dim=-1)
    return torch.nn.functional.normalize(q, dim=-1)
