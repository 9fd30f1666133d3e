"""Pure-PyTorch 3D Gaussian splatting rasterizer mirroring ``gsplat.rendering.rasterization``.

gsplat 1.4.0 has no CPU code path, so this module re-implements its forward numerics with
plain torch ops and lets autograd provide the backward pass.  It follows the CUDA kernels
of gsplat 1.4.0 (``fully_fused_projection_fwd.cu``, ``isect_tiles.cu``,
``rasterize_to_pixels_fwd.cu``):

* EWA projection with the pinhole Jacobian, ``x/z`` and ``y/z`` clamped to 1.3x the
  field of view, ``eps2d`` added to the 2D covariance diagonal, optional anti-aliasing
  compensation ``sqrt(det(S) / det(S + eps2d I))``;
* culling: ``z < near``, ``z > far``, non positive-definite 2D covariance,
  ``radius <= radius_clip`` and footprints entirely off screen get ``radii == 0``;
  ``radius = ceil(3 sqrt(lambda_max))``;
* tile binning: a Gaussian only touches the pixels of the tiles in its
  ``[floor((x - r) / ts), ceil((x + r) / ts))`` tile rectangle, sorted front to back by
  camera-space depth (ties by Gaussian index, like gsplat's stable radix sort);
* per pixel (centre at ``(x + 0.5, y + 0.5)``):
  ``alpha = min(0.999, opacity * exp(-sigma))``, Gaussians with ``sigma < 0`` or
  ``alpha < 1/255`` are skipped, and the walk stops (exclusively) at the first Gaussian
  that would bring the transmittance to ``<= 1e-4``.

Tiles are evaluated in batches of padded ``[items, pixels, Gaussians]`` blocks with a
cumulative-product transmittance, so the cost is bounded by ``_BLOCK_BUDGET`` elements
per block.
"""

from __future__ import annotations

import math
from typing import Dict, Iterator, Literal, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .sh import eval_sh

__all__ = ["rasterization", "median_depth"]

# Max number of (pixel, Gaussian) pairs evaluated in one block; bounds peak memory
# (autograd keeps ~10 tensors of this size alive per block).
_BLOCK_BUDGET = 1 << 21

_ALPHA_MIN = 1.0 / 255.0  # gsplat skips Gaussians below this alpha
_ALPHA_MAX = 0.999  # gsplat clamps alpha to keep 1 - alpha > 0
_T_MIN = 1e-4  # gsplat stops a pixel once the transmittance would drop to this


class _Projection(NamedTuple):
    radii: Tensor  # [C, N] int32, 0 = culled
    means2d: Tensor  # [C, N, 2]
    depths: Tensor  # [C, N]
    conics: Tensor  # [C, N, 3] upper triangle of the inverse 2D covariance
    compensations: Optional[Tensor]  # [C, N] or None


class _Bins(NamedTuple):
    flatten_ids: Tensor  # [M] int64 index into C*N, sorted by (camera, tile, depth)
    tile_offsets: Tensor  # [C*TH*TW] int64 start of each tile's run in flatten_ids
    tile_counts: Tensor  # [C*TH*TW] int64 number of Gaussians per tile
    tiles_per_gauss: Tensor  # [C, N] int32


class _Block(NamedTuple):
    gauss_ids: Tensor  # [B, K] int64 index into C*N (0 where padded)
    gauss_valid: Tensor  # [B, K] bool
    pix_x: Tensor  # [B, P] pixel-centre x
    pix_y: Tensor  # [B, P] pixel-centre y
    pix_ids: Tensor  # [B, P] int64 index into C*H*W, == C*H*W for padding pixels


def _quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [N, 3, 3] from (not necessarily unit) wxyz quaternions [N, 4]."""
    w, x, y, z = (quats / torch.linalg.vector_norm(quats, dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(quats.shape[:-1] + (3, 3))


def _world_covars(quats: Optional[Tensor], scales: Optional[Tensor], covars: Optional[Tensor]) -> Tensor:
    """World-space 3D covariances [N, 3, 3].

    With ``covars`` given only its upper triangle is read (like gsplat, which packs it to
    6 values), so the gradient lands on the upper-triangle entries only.
    """
    if covars is not None:
        upper = torch.triu(covars)
        return upper + upper.transpose(-1, -2) - torch.diag_embed(torch.diagonal(covars, dim1=-2, dim2=-1))
    rot_scaled = _quat_to_rotmat(quats) * scales[:, None, :]  # R @ diag(s)
    return rot_scaled @ rot_scaled.transpose(-1, -2)


def _project(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    covars: Optional[Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    calc_compensations: bool,
) -> _Projection:
    """EWA projection of N Gaussians into C pinhole cameras (gsplat ``fully_fused_projection``).

    Args:
        means: [N, 3]; quats [N, 4] + scales [N, 3], or covars [N, 3, 3].
        viewmats: world-to-camera [C, 4, 4]; Ks: intrinsics [C, 3, 3].

    Returns:
        _Projection with culled entries (radii == 0) set to zero in every output.
    """
    rot = viewmats[:, :3, :3]  # [C, 3, 3]
    trans = viewmats[:, :3, 3]  # [C, 3]
    mean_c = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]  # [C, N, 3]
    cov_w = _world_covars(quats, scales, covars)  # [N, 3, 3]
    cov_c = torch.einsum("cij,njk,clk->cnil", rot, cov_w, rot)  # [C, N, 3, 3]

    x, y, z = mean_c.unbind(-1)
    in_depth = (z >= near_plane) & (z <= far_plane)
    # Culled Gaussians are replaced by harmless values *before* dividing so that no
    # inf/NaN enters the graph (a NaN there would poison gradients through torch.where).
    z = torch.where(in_depth, z, torch.ones_like(z))

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    # The Jacobian is evaluated at a point clamped to 1.3x the FOV (as in 3DGS / gsplat) so
    # that Gaussians far outside the view do not get extremely stretched footprints.
    tx = z * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x / z))
    ty = z * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y / z))
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], dim=-1
    ).reshape(z.shape + (2, 3))  # [C, N, 2, 3]
    cov2d = jac @ cov_c @ jac.transpose(-1, -2)  # [C, N, 2, 2]
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)  # [C, N, 2]

    a, b, c = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det_orig = a * c - b * b
    a = a + eps2d
    c = c + eps2d
    det = a * c - b * b
    valid = in_depth & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)  # [C, N, 3]

    compensations = None
    if calc_compensations:
        ratio = det_orig / det
        pos = valid & (ratio > 0)
        # sqrt'(0) is infinite: keep the clamped branch out of sqrt for finite gradients.
        compensations = torch.where(pos, torch.sqrt(torch.where(pos, ratio, torch.ones_like(ratio))), zeros)

    with torch.no_grad():
        # 3-sigma radius of the larger eigenvalue (not differentiable, as in gsplat).
        half_tr = 0.5 * (a + c)
        lam_max = half_tr + torch.sqrt(torch.clamp_min(half_tr * half_tr - det, 0.01))
        radius = torch.ceil(3.0 * torch.sqrt(lam_max))
        mx, my = means2d[..., 0], means2d[..., 1]
        on_screen = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        valid = valid & (radius > radius_clip) & on_screen
        radii = torch.where(valid, radius, torch.zeros_like(radius)).to(torch.int32)

    means2d = torch.where(valid[..., None], means2d, torch.zeros_like(means2d))
    depths = torch.where(valid, mean_c[..., 2], zeros)
    conics = torch.where(valid[..., None], conics, torch.zeros_like(conics))
    if compensations is not None:
        compensations = torch.where(valid, compensations, zeros)
    return _Projection(radii, means2d, depths, conics, compensations)


@torch.no_grad()
def _bin_tiles(
    means2d: Tensor, radii: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int
) -> _Bins:
    """Build the sorted (tile, Gaussian) intersection list (gsplat ``isect_tiles``).

    Args:
        means2d: [C, N, 2]; radii: [C, N] int; depths: [C, N].

    Returns:
        _Bins where, for every tile of every camera, the Gaussians touching it are listed
        front to back (depth ascending, ties broken by Gaussian index).
    """
    C, N = radii.shape
    device = radii.device
    n_tiles = tile_width * tile_height
    vis = torch.nonzero(radii.reshape(-1) > 0).squeeze(-1)  # [V] flat ids into C*N
    xy = means2d.detach().reshape(-1, 2)[vis]
    rad = radii.reshape(-1)[vis].to(xy.dtype) / tile_size
    tx, ty = xy[:, 0] / tile_size, xy[:, 1] / tile_size
    # tile_min inclusive, tile_max exclusive, clamped to the tile grid
    x0 = torch.floor(tx - rad).clamp(0, tile_width).long()
    x1 = torch.ceil(tx + rad).clamp(0, tile_width).long()
    y0 = torch.floor(ty - rad).clamp(0, tile_height).long()
    y1 = torch.ceil(ty + rad).clamp(0, tile_height).long()
    w = x1 - x0
    counts = w * (y1 - y0)  # [V]
    tiles_per_gauss = torch.zeros(C * N, dtype=torch.int32, device=device)
    tiles_per_gauss[vis] = counts.to(torch.int32)

    owner = torch.repeat_interleave(torch.arange(vis.numel(), device=device), counts)  # [M]
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(owner.numel(), device=device) - first[owner]
    w_own = w[owner]
    tile = (vis[owner] // N) * n_tiles + (y0[owner] + local // w_own) * tile_width + x0[owner] + local % w_own

    # rank of each visible Gaussian by (depth, flat id); `vis` is ascending so a stable
    # sort on depth reproduces gsplat's stable radix sort tie-breaking.
    order = torch.sort(depths.detach().reshape(-1)[vis], stable=True).indices
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)
    perm = torch.argsort(tile * max(vis.numel(), 1) + rank[owner])
    flatten_ids = vis[owner[perm]]

    tile_counts = torch.bincount(tile, minlength=C * n_tiles)
    tile_offsets = torch.cumsum(tile_counts, 0) - tile_counts
    return _Bins(flatten_ids, tile_offsets, tile_counts, tiles_per_gauss.reshape(C, N))


@torch.no_grad()
def _iter_blocks(
    bins: _Bins, n_cameras: int, width: int, height: int, tile_size: int, tile_width: int, tile_height: int
) -> Iterator[_Block]:
    """Yield padded blocks of (tile or part of a tile) x (its Gaussians).

    Tiles are grouped by decreasing Gaussian count so padding stays small; a tile whose
    pixels x Gaussians exceed the budget is split into pixel sub-blocks.  Every image
    pixel appears in exactly one block; padding pixels point at index C*H*W.
    """
    device = bins.tile_counts.device
    n_tiles = tile_width * tile_height
    P = tile_size * tile_size
    trash = n_cameras * height * width
    nonempty = torch.nonzero(bins.tile_counts > 0).squeeze(-1)
    if nonempty.numel() == 0:
        return
    cnt = bins.tile_counts[nonempty]
    cnt, order = torch.sort(cnt, descending=True)
    tiles = nonempty[order]
    cnt_list = cnt.tolist()
    start = 0
    while start < len(cnt_list):
        K = cnt_list[start]
        pp = min(P, max(1, _BLOCK_BUDGET // K))  # pixels per item
        n_sub = -(-P // pp)  # items per tile
        n_fit = max(1, _BLOCK_BUDGET // (n_sub * pp * K))
        t = tiles[start : start + n_fit]
        start += n_fit
        B = t.numel()

        k = torch.arange(K, device=device)
        gvalid = k[None, :] < bins.tile_counts[t][:, None]  # [B, K]
        pos = torch.where(gvalid, bins.tile_offsets[t][:, None] + k[None, :], torch.zeros_like(gvalid, dtype=torch.long))
        gids = bins.flatten_ids[pos]

        cam = t // n_tiles
        tyx = t % n_tiles
        l = torch.arange(n_sub * pp, device=device).reshape(n_sub, pp)  # local pixel ids
        py = (tyx // tile_width)[:, None, None] * tile_size + (l // tile_size)[None]
        px = (tyx % tile_width)[:, None, None] * tile_size + (l % tile_size)[None]
        inside = (l[None] < P) & (py < height) & (px < width)  # [B, n_sub, pp]
        pids = torch.where(inside, cam[:, None, None] * (height * width) + py * width + px, trash)

        yield _Block(
            gauss_ids=gids.repeat_interleave(n_sub, 0),
            gauss_valid=gvalid.repeat_interleave(n_sub, 0),
            pix_x=px.reshape(B * n_sub, pp),
            pix_y=py.reshape(B * n_sub, pp),
            pix_ids=pids.reshape(B * n_sub, pp),
        )


def _block_weights(
    block: _Block, means2d: Tensor, conics: Tensor, opacities: Tensor
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Front-to-back alpha compositing weights of one block (gsplat pixel loop).

    Args:
        means2d: [C*N, 2]; conics: [C*N, 3]; opacities: [C*N].

    Returns:
        dx, dy: [B, P, K] Gaussian centre minus pixel centre (autograd leaves of means2d);
        weights: [B, P, K] ``alpha_k * T_k`` (0 for skipped / stopped Gaussians);
        trans: [B, P, K] transmittance after each Gaussian (inclusive cumulative product).
    """
    dtype = means2d.dtype
    ids = block.gauss_ids
    xy = means2d[ids]  # [B, K, 2]
    con = conics[ids]  # [B, K, 3]
    opac = torch.where(block.gauss_valid, opacities[ids], torch.zeros((), dtype=dtype, device=ids.device))
    dx = xy[:, None, :, 0] - (block.pix_x.to(dtype) + 0.5)[:, :, None]  # [B, P, K]
    dy = xy[:, None, :, 1] - (block.pix_y.to(dtype) + 0.5)[:, :, None]
    sigma = 0.5 * (con[:, None, :, 0] * dx * dx + con[:, None, :, 2] * dy * dy) + con[:, None, :, 1] * dx * dy
    alpha = torch.clamp_max(opac[:, None, :] * torch.exp(-sigma), _ALPHA_MAX)
    with torch.no_grad():
        skip = (sigma < 0) | (alpha < _ALPHA_MIN)  # padded Gaussians have alpha 0
    _, weights, _, trans = composite(alpha, skip)
    return dx, dy, weights, trans


def composite(alpha: Tensor, skip: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """gsplat's front-to-back walk over depth-sorted alphas [..., K] (shared by the 2DGS rasterizer).

    Skipped entries (``skip`` [..., K] bool) contribute nothing; the walk stops (exclusively)
    at the first entry that would bring T to <= 1e-4.

    Returns:
        alpha with skipped / stopped entries zeroed, weights ``alpha_k * T_k``, T before and
        T after each entry, all [..., K].
    """
    with torch.no_grad():
        # Stop rule: the entry that would bring T to <= 1e-4 and all behind it are dropped.
        # T is non-increasing, so this is a prefix mask.
        t_try = torch.cumprod(1.0 - alpha.masked_fill(skip, 0.0), dim=-1)
        drop = skip | (t_try <= _T_MIN)
    alpha = torch.where(drop, torch.zeros((), dtype=alpha.dtype, device=alpha.device), alpha)
    trans = torch.cumprod(1.0 - alpha, dim=-1)  # T after each Gaussian
    trans_before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], dim=-1)
    return alpha, alpha * trans_before, trans_before, trans


def _make_absgrad_hook(buffer: Tensor, ids: Tensor, axis: int, state: Dict[str, int]):
    """Hook on a per-(pixel, Gaussian) offset tensor [B, P, K]: adds sum_p |dL/d offset|
    per Gaussian into ``buffer[:, axis]`` ([C*N, 2] view of ``means2d.absgrad``).

    ``state`` counts hook calls so the buffer is reset at the start of every backward pass
    (gsplat overwrites ``absgrad`` on each backward)."""

    def hook(grad: Tensor) -> None:
        with torch.no_grad():
            if state["calls"] % state["n_hooks"] == 0:
                buffer.zero_()
            state["calls"] += 1
            buffer[:, axis].index_add_(0, ids.reshape(-1), grad.abs().sum(dim=1).reshape(-1).to(buffer.dtype))

    return hook


def _rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    backgrounds: Optional[Tensor],
    bins: _Bins,
    width: int,
    height: int,
    tile_size: int,
    tile_width: int,
    tile_height: int,
    absgrad: bool,
) -> Tuple[Tensor, Tensor]:
    """Alpha-composite projected Gaussians (gsplat ``rasterize_to_pixels``, packed=False).

    Args:
        means2d: [C, N, 2]; conics: [C, N, 3]; colors: [C, N, D]; opacities: [C, N];
        backgrounds: [C, D] or None.

    Returns:
        render_colors [C, H, W, D] and render_alphas [C, H, W, 1].
    """
    C, N, D = colors.shape
    HW = height * width
    dtype, device = colors.dtype, colors.device
    m2d = means2d.reshape(C * N, 2)
    con = conics.reshape(C * N, 3)
    col = colors.reshape(C * N, D)
    opa = opacities.reshape(C * N)

    blocks = list(_iter_blocks(bins, C, width, height, tile_size, tile_width, tile_height))
    track_abs = absgrad and means2d.requires_grad and torch.is_grad_enabled()
    if absgrad:
        abs_buffer = torch.zeros(C * N, 2, dtype=means2d.dtype, device=device)
        means2d.absgrad = abs_buffer.view(C, N, 2)
        state = {"calls": 0, "n_hooks": 2 * len(blocks)}

    pix_ids, pix_cols, pix_trans = [], [], []
    for block in blocks:
        dx, dy, weights, trans = _block_weights(block, m2d, con, opa)
        if track_abs:
            dx.register_hook(_make_absgrad_hook(abs_buffer, block.gauss_ids, 0, state))
            dy.register_hook(_make_absgrad_hook(abs_buffer, block.gauss_ids, 1, state))
        pix_cols.append(torch.bmm(weights, col[block.gauss_ids]))  # [B, P, D]
        pix_trans.append(trans[..., -1])  # [B, P] final transmittance
        pix_ids.append(block.pix_ids)

    # One extra "trash" row receives the padding pixels and is dropped afterwards.
    out_cols = torch.zeros(C * HW + 1, D, dtype=dtype, device=device)
    out_trans = torch.ones(C * HW + 1, dtype=dtype, device=device)
    if pix_ids:
        ids = torch.cat([p.reshape(-1) for p in pix_ids])
        out_cols = out_cols.index_copy(0, ids, torch.cat([c.reshape(-1, D) for c in pix_cols]))
        out_trans = out_trans.index_copy(0, ids, torch.cat([t.reshape(-1) for t in pix_trans]))
    out_cols = out_cols[:-1].reshape(C, height, width, D)
    out_trans = out_trans[:-1].reshape(C, height, width, 1)
    if backgrounds is not None:
        out_cols = out_cols + out_trans * backgrounds[:, None, None, :]
    return out_cols, 1.0 - out_trans


def view_features(colors: Tensor, sh_degree: Optional[int], means: Tensor, viewmats: Tensor, radii: Tensor) -> Tensor:
    """Per-camera features [C, N, D] as gsplat feeds its rasterizer (shared by the 2DGS rasterizer).

    Args:
        colors: [N, D] / [C, N, D] features, or with ``sh_degree`` [N, K, 3] / [C, N, K, 3] SH.
        means: [N, 3]; viewmats: [C, 4, 4]; radii: [C, N] (0 = culled).
    """
    C, N = radii.shape
    if sh_degree is None:
        return colors if colors.dim() == 3 else colors[None].expand(C, N, colors.shape[-1])
    campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
    dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
    shs = colors if colors.dim() == 4 else colors[None].expand((C,) + colors.shape)
    feats = eval_sh(sh_degree, dirs, shs)
    # gsplat leaves culled Gaussians at 0 before the +0.5 offset (masked SH kernel)
    feats = torch.where((radii > 0)[..., None], feats, torch.zeros_like(feats))
    return torch.clamp_min(feats + 0.5, 0.0)  # same offset/clamp as Inria's 3DGS


def _check_supported(packed: bool, distributed: bool, camera_model: str, rasterize_mode: str) -> None:
    if packed:
        raise NotImplementedError("torch_rasterizer: packed=True is not supported, use packed=False")
    if distributed:
        raise NotImplementedError("torch_rasterizer: distributed rendering is not supported")
    if camera_model != "pinhole":
        raise NotImplementedError(f"torch_rasterizer: camera_model={camera_model!r} is not supported (pinhole only)")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"unknown rasterize_mode {rasterize_mode!r}")


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"] = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: Literal["pinhole", "ortho", "fisheye"] = "pinhole",
    covars: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """Rasterize N 3D Gaussians into C pinhole images; drop-in for gsplat 1.4.0 ``rasterization``.

    Args:
        means: [N, 3] world-space centres.
        quats: [N, 4] wxyz rotations (normalised inside); ignored if ``covars`` is given.
        scales: [N, 3] (post-activation) scales; ignored if ``covars`` is given.
        opacities: [N] (post-activation) opacities.
        colors: [N, D] or [C, N, D] features, or with ``sh_degree`` set [N, K, 3] /
            [C, N, K, 3] SH coefficients (colour = clamp_min(SH(dir) + 0.5, 0) with
            dir = mean - camera centre).
        viewmats: [C, 4, 4] world-to-camera; Ks: [C, 3, 3] intrinsics.
        width, height: image size in pixels.
        near_plane, far_plane: Gaussians with camera z outside [near, far] are culled.
        radius_clip: Gaussians with pixel radius <= this are culled.
        eps2d: added to the 2D covariance diagonal.
        sh_degree: SH degree to evaluate, or None for plain features.
        packed: must be False (packed mode is not implemented).
        tile_size: tile size in pixels; defines which pixels each Gaussian touches.
        backgrounds: [C, D] colours composited behind the Gaussians.
        render_mode: "RGB", "D", "ED", "RGB+D" or "RGB+ED" (depth is the last channel;
            D = sum_i w_i z_i, ED = D / max(alpha, 1e-10)).
        sparse_grad: accepted for compatibility; no effect (as in gsplat with packed=False).
        absgrad: after backward, ``meta["means2d"].absgrad`` [C, N, 2] holds the sum over
            pixels of |d loss / d means2d| per pixel (AbsGS).
        rasterize_mode: "classic" or "antialiased" (opacity *= compensation).
        channel_chunk: accepted for compatibility; all channels are rendered in one pass.
        distributed: must be False.
        camera_model: must be "pinhole".
        covars: optional [N, 3, 3] world covariances replacing quats/scales.

    Returns:
        render_colors [C, H, W, D'] (D' = D, 1 or D+1 depending on render_mode),
        render_alphas [C, H, W, 1], and a meta dict with gsplat's keys: radii [C, N] int32,
        means2d [C, N, 2] (non-leaf, supports ``retain_grad``), depths [C, N],
        conics [C, N, 3], opacities [C, N], camera_ids / gaussian_ids (None),
        tiles_per_gauss [C, N], flatten_ids [M], isect_offsets [C, TH, TW],
        width, height, n_cameras, tile_size, tile_width, tile_height.
    """
    _check_supported(packed, distributed, camera_model, rasterize_mode)
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"unknown render_mode {render_mode!r}")
    N = means.shape[0]
    C = viewmats.shape[0]
    dtype = means.dtype
    if means.shape != (N, 3):
        raise ValueError(f"means must be [N, 3], got {tuple(means.shape)}")
    if covars is None:
        if quats.shape != (N, 4) or scales.shape != (N, 3):
            raise ValueError(f"quats/scales must be [N, 4]/[N, 3], got {tuple(quats.shape)}/{tuple(scales.shape)}")
        quats_, scales_ = quats, scales
    else:
        if covars.shape != (N, 3, 3):
            raise ValueError(f"covars must be [N, 3, 3], got {tuple(covars.shape)}")
        quats_, scales_ = None, None
    if opacities.shape != (N,):
        raise ValueError(f"opacities must be [N], got {tuple(opacities.shape)}")
    if viewmats.shape != (C, 4, 4) or Ks.shape != (C, 3, 3):
        raise ValueError(f"viewmats/Ks must be [C, 4, 4]/[C, 3, 3], got {tuple(viewmats.shape)}/{tuple(Ks.shape)}")
    if sh_degree is None:
        if not ((colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))):
            raise ValueError(f"colors must be [N, D] or [C, N, D], got {tuple(colors.shape)}")
    else:
        ok = (colors.dim() == 3 and colors.shape[0] == N) or (colors.dim() == 4 and colors.shape[:2] == (C, N))
        if not ok or colors.shape[-1] != 3 or (sh_degree + 1) ** 2 > colors.shape[-2]:
            raise ValueError(f"SH colors must be [(C,) N, K>={(sh_degree + 1) ** 2}, 3], got {tuple(colors.shape)}")
    viewmats = viewmats.to(dtype)
    Ks = Ks.to(dtype)

    proj = _project(
        means, quats_, scales_, covars, viewmats, Ks, width, height,
        eps2d, near_plane, far_plane, radius_clip, rasterize_mode == "antialiased",
    )
    radii, means2d, depths, conics = proj.radii, proj.means2d, proj.depths, proj.conics
    opacities_c = opacities.to(dtype)[None, :].expand(C, N)
    if proj.compensations is not None:
        opacities_c = opacities_c * proj.compensations

    feats = view_features(colors, sh_degree, means, viewmats, radii).to(dtype)

    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        feats = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(C, 1)
    if backgrounds is not None:
        backgrounds = backgrounds.to(dtype)

    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    bins = _bin_tiles(means2d, radii, depths, tile_size, tile_width, tile_height)
    render_colors, render_alphas = _rasterize_to_pixels(
        means2d, conics, feats, opacities_c, backgrounds, bins,
        width, height, tile_size, tile_width, tile_height, absgrad,
    )
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )

    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opacities_c,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "tiles_per_gauss": bins.tiles_per_gauss,
        "flatten_ids": bins.flatten_ids.to(torch.int32),
        "isect_offsets": bins.tile_offsets.to(torch.int32).reshape(C, tile_height, tile_width),
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    return render_colors, render_alphas, meta


@torch.no_grad()
def median_depth(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    tile_size: int = 16,
    return_ids: bool = False,
    threshold: float = 0.5,
):
    """Per-pixel median depth: camera z of the first Gaussian (front to back, same
    alpha / skip / stop rules as :func:`rasterization`) after which T <= `threshold` (0.5: the median).

    Args:
        means [N, 3], quats [N, 4], scales [N, 3], opacities [N], viewmats [C, 4, 4],
        Ks [C, 3, 3]: as in :func:`rasterization`.
        return_ids: also return that Gaussian's index per pixel.

    Returns:
        [C, H, W, 1]; 0 where the transmittance never reaches 0.5. With return_ids, also
        [C, H, W] int64 Gaussian indices into N (-1 there).
    """
    _check_supported(False, False, "pinhole", rasterize_mode)
    C, N = viewmats.shape[0], means.shape[0]
    dtype = means.dtype
    viewmats, Ks = viewmats.to(dtype), Ks.to(dtype)
    proj = _project(
        means, quats, scales, None, viewmats, Ks, width, height,
        eps2d, near_plane, far_plane, 0.0, rasterize_mode == "antialiased",
    )
    opac = opacities.to(dtype)[None, :].expand(C, N)
    if proj.compensations is not None:
        opac = opac * proj.compensations
    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    bins = _bin_tiles(proj.means2d, proj.radii, proj.depths, tile_size, tile_width, tile_height)

    out = torch.zeros(C * height * width + 1, dtype=dtype, device=means.device)
    ids = torch.full((C * height * width + 1,), -1, dtype=torch.long, device=means.device)
    depth_flat = proj.depths.reshape(-1)
    for block in _iter_blocks(bins, C, width, height, tile_size, tile_width, tile_height):
        _, _, _, trans = _block_weights(block, proj.means2d.reshape(-1, 2), proj.conics.reshape(-1, 3), opac.reshape(-1))
        crossed = trans <= threshold  # [B, P, K]; monotone in K, so argmax finds the first True
        first = torch.argmax(crossed.to(torch.uint8), dim=-1)  # [B, P]
        hit = crossed.any(dim=-1)
        z = torch.gather(depth_flat[block.gauss_ids], 1, first)  # [B, P]
        z = torch.where(hit, z, torch.zeros_like(z))
        out.index_copy_(0, block.pix_ids.reshape(-1), z.reshape(-1))
        if return_ids:
            gid = torch.gather(block.gauss_ids, 1, first) % N  # index into C*N -> into N
            ids.index_copy_(0, block.pix_ids.reshape(-1), torch.where(hit, gid, -1).reshape(-1))
    depth = out[:-1].reshape(C, height, width, 1)
    if return_ids:
        return depth, ids[:-1].reshape(C, height, width)
    return depth
