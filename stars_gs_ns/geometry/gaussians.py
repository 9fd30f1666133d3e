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


def _unit_quats_and_axes(quats: Tensor, scales: Tensor):
    """(q [N, 4] normalized as F.normalize does, |q| [N, 1] clamped, v [N, 3] one-hot shortest axis)."""
    length = quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # F.normalize's eps
    return quats / length, length, shortest_axis(scales).to(quats.dtype)


def shortest_axis(scales: Tensor) -> Tensor:
    """One-hot [N, 3] bool of argmin(scales, -1), ties to the lower index as argmin breaks them.

    Written as comparisons because Inductor turns a 3-wide argmin into a reduction kernel that
    took 0.3 ms at 1M Gaussians on an H100 (two per step); comparisons fuse into the pointwise work.

    Args:
        scales: [N, 3].
    """
    s0, s1, s2 = scales.unbind(-1)
    a0 = (s0 <= s1) & (s0 <= s2)
    a1 = ~a0 & (s1 <= s2)
    return torch.stack([a0, a1, ~(a0 | a1)], dim=-1)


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
    q, _, v = _unit_quats_and_axes(quats, scales)
    w, u = q[:, :1], q[:, 1:]
    c = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * c + torch.cross(u, c, dim=-1))


def gaussian_normals_vjp(quats: Tensor, scales: Tensor, grad_normals: Tensor) -> Tensor:
    """Gradient with respect to the quaternions of <grad_normals, gaussian_normals(quats, scales)>,
    without autograd (the graph losses compute their gradients in their own pass, `graph_losses_and_grads`).

    With q = (w, u) the normalized quaternion, v the one-hot shortest axis and g the incoming
    gradient, n = v + 2w (u x v) + 2u (u . v) - 2v |u|^2, so
    dn/dw . g = 2 g . (u x v) and dn/du . g = 2w (v x g) + 2(u . v) g + 2(g . u) v - 4(g . v) u;
    normalization then projects out the radial part and divides by |q|.

    Args:
        quats: [N, 4] (w, x, y, z), unnormalized; scales: [N, 3] (only the order is read);
        grad_normals: [N, 3].
    Returns:
        [N, 4]
    """
    q, length, v = _unit_quats_and_axes(quats, scales)
    w, u = q[:, :1], q[:, 1:]
    g = grad_normals
    dot = lambda a, b: (a * b).sum(-1, keepdim=True)  # noqa: E731
    g_w = 2.0 * dot(g, torch.cross(u, v, dim=-1))
    g_u = 2.0 * (w * torch.cross(v, g, dim=-1) + dot(u, v) * g + dot(g, u) * v) - 4.0 * dot(g, v) * u
    g_q = torch.cat([g_w, g_u], dim=-1)
    return (g_q - q * dot(q, g_q)) / length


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
