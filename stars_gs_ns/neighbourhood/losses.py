"""Neighbourhood losses of STARS-GS (docs/method.md, "Losses") and the per-pixel depth-normal baseline.

Graph losses act on a Gaussian graph given as ``edges`` [E, 2] (int64, i < j, unique):

- L_nor = mean over edges of (1 - |n_i . n_j|): neighbouring normals should be parallel
  (sign-invariant).
- L_tan = mean over edges of ((mu_j - mu_i) . n_avg)^2 / L^2, n_avg = (n_i + s n_j) / 2 with
  s = sign(n_i . n_j): a neighbour should lie in the pair's mean tangent plane. n_j is flipped to
  agree with n_i first (n and -n are the same plane; the plain average of opposite-signed coplanar
  normals would vanish); n_avg is not renormalized, as in the paper.

One reference form, ``graph_losses`` (autograd). Training runs ``graph_losses_and_grads`` (the same
values with analytic gradients, no autograd) or its Triton kernel (`kernels`); both are tested
against the reference.

Normalization (a decision, not in the paper's notation)
--------------------------------------------------------
The paper writes both losses as sums over edges. A literal sum grows linearly with the number of
edges E, which changes by orders of magnitude during densification (thousands -> millions of
Gaussians) and between scenes and regions of different size. The photometric loss it is weighed
against is a *mean* over pixels, so with a sum the effective weight of lambda_nbr would grow with
the Gaussian count and lambda_nbr_max = 0.01 could only be right for one scene size. We therefore
take the **mean over edges**: the loss then measures the typical per-edge disagreement, its value
is independent of E for statistically identical geometry, and lambda_nbr_max = 0.01 keeps one
meaning at any size. (Per-Gaussian gradients then scale like 1/E, matching how the per-Gaussian
photometric gradient of a mean-over-pixels loss shrinks as Gaussians multiply.)

L_nor is dimensionless. L_tan is a squared length, so in raw scene units its size depends on the
unit and on how finely the scene is sampled (nerfstudio rescales scenes into a unit box, so an
aerial city and a single building give residuals orders of magnitude apart). By default we divide
it by the squared **median edge length** (detached): the residual becomes "out-of-plane offset
relative to neighbour spacing", about sin^2 of the angle an edge makes with the tangent plane,
which is the same order as L_nor (1 - cos t ~ t^2 / 2). One lambda then serves both terms, in any
unit. The median is detached so the loss cannot be lowered by spreading the graph apart, and it
is robust to a few long edges. Pass ``length_scale`` to use a fixed length instead (1.0 = raw units).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor

# Keeps divisions finite for degenerate inputs (coincident means, empty masks).
_EPS = 1e-12


def _empty_edge_loss(*tensors: Tensor) -> Tensor:
    """Zero that stays attached to the inputs' autograd graph (mean over no edges would be NaN)."""
    return sum((t * 0).sum() for t in tensors)


def align_signs(reference: Tensor, vectors: Tensor) -> Tensor:
    """Rows of `vectors` [M, C] flipped where their dot product with `reference` [M, C] is negative
    (n and -n are the same plane). The sign is piecewise constant: it carries no gradient."""
    dot = (reference * vectors).sum(-1, keepdim=True)
    return torch.where(dot < 0, -vectors, vectors)


def paper_sum_factor(n_edges: int) -> int:
    """The factor from the mean over unique edges to the paper's sum over i and j in N(i): every
    edge {i, j} of the symmetric graph appears as j in N(i) and as i in N(j), and both terms are
    symmetric in i and j (n_avg only changes sign), so the double sum is 2 E x the mean."""
    return 2 * int(n_edges)


def median_edge_length(means: Tensor, edges: Tensor) -> Tensor:
    """Median Euclidean length of the edges, detached, clamped away from zero.

    Args:
        means: [N, 3]; edges: [E, 2] with E > 0.
    Returns:
        scalar tensor.
    """
    lengths = (means[edges[:, 1]] - means[edges[:, 0]]).detach().norm(dim=-1)
    return lengths.median().clamp_min(_EPS)


class _EdgePairs(NamedTuple):
    """Both ends of every edge and the quantities L_nor and L_tan share ([E] or [E, k])."""

    i: Tensor
    j: Tensor
    n_i: Tensor
    n_j: Tensor
    dot: Tensor
    """[E, 1] n_i . n_j"""
    s: Tensor
    """[E, 1] sign(n_i . n_j), +1 at 0"""
    a: Tensor
    """[E, 3] (n_i + s n_j) / 2, the pair's mean normal"""
    d: Tensor
    """[E, 3] mu_j - mu_i"""
    o: Tensor
    """[E, 1] d . a, the out-of-plane offset"""


def _edge_pairs(means: Tensor, normals: Tensor, edges: Tensor) -> _EdgePairs:
    """Gather both edge ends from one [N, 6] table of means [N, 3] and normals [N, 3] (used as
    given) with index_select: its backward is an index_add, whereas `table[idx]` backpropagates
    through a sorting index_put (several ms at millions of edges). edges: [E, 2] int64 or int32."""
    i, j = edges[:, 0].contiguous(), edges[:, 1].contiguous()
    table = torch.cat([means, normals], dim=-1)
    end_i, end_j = table.index_select(0, i), table.index_select(0, j)
    n_i, n_j = end_i[:, 3:], end_j[:, 3:]
    dot = (n_i * n_j).sum(-1, keepdim=True)
    s = torch.where(dot < 0, -1.0, 1.0).to(dot.dtype)
    a = 0.5 * (n_i + s * n_j)
    d = end_j[:, :3] - end_i[:, :3]
    return _EdgePairs(i, j, n_i, n_j, dot, s, a, d, (d * a).sum(-1, keepdim=True))


def graph_losses(means: Tensor, normals: Tensor, edges: Tensor,
                 length_scale: Optional[Union[float, Tensor]] = None) -> tuple[Tensor, Tensor]:
    """(L_nor, L_tan), the reference form: one pass over the edges, through autograd (the two
    losses share the normalized, gathered and sign-aligned edge normals).

    Args:
        means: [N, 3]; normals: [N, 3] (any sign or length; normalized here); edges: [E, 2] int64.
        length_scale: L_tan's length L; None: the median edge length (detached, see the module
            docstring); 1.0 gives raw squared scene units.
    Returns:
        two scalar tensors (0 when E == 0, still attached to the inputs' graph).
    """
    if edges.numel() == 0:
        zero = _empty_edge_loss(means, normals)
        return zero, zero
    scale = median_edge_length(means, edges) if length_scale is None else length_scale
    e = _edge_pairs(means, F.normalize(normals, dim=-1), edges)
    return (1.0 - e.dot.abs()).mean(), (e.o**2).mean() / (scale**2)


def graph_losses_and_grads(means: Tensor, normals: Tensor, edges: Tensor, length_scale: Tensor
                           ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`graph_losses` with the gradients of their sum L_nor + L_tan, computed without autograd.

    Training runs this ahead of the render on a second CUDA stream (`overlap.SideStream`), so the
    gradients must exist before the backward pass does. With s = sign(n_i . n_j) (+1 at 0),
    a = (n_i + s n_j) / 2, d = mu_j - mu_i, o = d . a, E edges and c = 2 o / (E L^2):

        dL_nor/dn_i = -s n_j / E                   dL_nor/dn_j = -s n_i / E
        dL_tan/dmu_i = -c a = -dL_tan/dmu_j        dL_tan/dn_i = c d / 2,  dL_tan/dn_j = s c d / 2

    At exactly perpendicular normals L_nor's subgradient uses s = +1 where autograd's |.| gives 0;
    elsewhere the two agree to rounding.

    Args:
        means: [N, 3]; normals: [N, 3] unit normals (not renormalized: the gradient is with respect
            to these vectors); edges: [E, 2] int64, E > 0; length_scale: scalar tensor (no gradient).
    Returns:
        l_nor, l_tan: scalars; grad_means [N, 3]; grad_normals [N, 3].
    """
    e = _edge_pairs(means, normals, edges)
    inv_e = 1.0 / edges.shape[0]
    inv_l2 = 1.0 / (length_scale * length_scale)
    l_nor = (1.0 - e.dot.abs()).mean()
    l_tan = (e.o * e.o).mean() * inv_l2
    c = (2.0 * inv_e) * inv_l2 * e.o
    ca, half_cd = c * e.a, (0.5 * c) * e.d
    acc = torch.zeros(means.shape[0], 6, dtype=means.dtype, device=means.device)
    acc = acc.index_add(0, e.i, torch.cat([-ca, half_cd - inv_e * e.s * e.n_j], dim=-1))
    acc = acc.index_add(0, e.j, torch.cat([ca, e.s * half_cd - inv_e * e.s * e.n_i], dim=-1))
    return l_nor, l_tan, acc[:, :3], acc[:, 3:]


def backproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points of a z-depth map (OpenCV camera: x right, y down, z forward).

    Pixel (u, v) has its centre at (u + 0.5, v + 0.5), as in gsplat's rasterizer.

    Args:
        depth: [H, W, 1] z-depth; K: [3, 3] pinhole intrinsics (no skew).
    Returns:
        [H, W, 3] points.
    """
    H, W = depth.shape[:2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = torch.arange(W, device=depth.device, dtype=depth.dtype) + 0.5
    v = torch.arange(H, device=depth.device, dtype=depth.dtype) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([(uu - cx) / fx, (vv - cy) / fy, torch.ones_like(uu)], dim=-1)
    return depth * rays


def depth_normals(depth: Tensor, K: Tensor) -> Tensor:
    """Normals of the surface a depth map describes, by central finite differences.

    Defined on interior pixels only (each needs its four neighbours).

    Args:
        depth: [H, W, 1] z-depth; K: [3, 3].
    Returns:
        [H - 2, W - 2, 3] unit normals, facing the camera.
    """
    points = backproject_depth(depth, K)
    d_u = points[1:-1, 2:] - points[1:-1, :-2]
    d_v = points[2:, 1:-1] - points[:-2, 1:-1]
    # d_v x d_u (not d_u x d_v) so that the normal faces the camera (-z for a fronto-parallel plane).
    return F.normalize(torch.cross(d_v, d_u, dim=-1), dim=-1)


def depth_normal_consistency_loss(
    depth: Tensor,
    normal_cam: Tensor,
    K: Tensor,
    alpha: Optional[Tensor] = None,
) -> Tensor:
    """Per-pixel depth-normal consistency (the 2DGS/PGSR-style baseline for the ablation).

    Normal from the rendered depth (back-projection + central differences) against the rendered
    normal: mean of (1 - |cos|) over interior pixels, weighted by alpha. |cos| because rendered
    Gaussian normals have arbitrary sign. Alpha is detached: the loss must not be lowered by
    making pixels transparent. A pixel counts only if it and its four neighbours have positive depth
    (a difference across an empty pixel is no surface).

    Args:
        depth: [H, W, 1] rendered z-depth (camera frame, OpenCV convention).
        normal_cam: [H, W, 3] rendered normal in the same camera frame (any length; normalized).
        K: [3, 3] intrinsics of the render.
        alpha: [H, W, 1] accumulated opacity, or None for all ones.
    Returns:
        scalar tensor.
    """
    n_depth = depth_normals(depth, K)
    n_render = F.normalize(normal_cam[1:-1, 1:-1], dim=-1)
    error = 1.0 - (n_depth * n_render).sum(-1, keepdim=True).abs()
    filled = depth[..., 0] > 0
    valid = (
        filled[1:-1, 1:-1] & filled[1:-1, 2:] & filled[1:-1, :-2] & filled[2:, 1:-1] & filled[:-2, 1:-1]
    )[..., None].to(depth.dtype)
    weight = valid if alpha is None else valid * alpha[1:-1, 1:-1].detach()
    return (weight * error).sum() / weight.sum().clamp_min(_EPS)
