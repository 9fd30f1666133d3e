"""Pure-PyTorch 2D Gaussian (surfel) rasterizer mirroring ``gsplat.rendering.rasterization_2dgs``.

gsplat 1.4.0 has no CPU path; this module re-implements the forward numerics of its 2DGS
kernels (``fully_fused_projection_2dgs_fwd.cu``, ``rasterize_to_pixels_2dgs_fwd.cu``) with plain
torch ops and lets autograd provide the backward pass:

* a surfel is its centre ``p`` and two scaled tangent axes ``s_u t_u``, ``s_v t_v`` (the first two
  columns of its rotation; the third scale is ignored). ``H = K [s_u t_u, s_v t_v, p]`` (camera
  space, only fx, fy, cx, cy of K) maps the splat plane's homogeneous ``(u, v, 1)`` to pixels;
  ``meta["ray_transforms"]`` holds it, rows x, y, w;
* the projected centre and the screen bounding box come from the conic of the unit circle through
  ``H`` (``radius = ceil(3 sqrt(max(1e-4, extent)))``); culled: ``z`` outside ``[near, far]``,
  ``radius <= radius_clip``, boxes off screen;
* per pixel (centre ``(x + 0.5, y + 0.5)``) the ray-plane intersection ``(u, v)`` is the cross
  product of the planes ``x H_w - H_x`` and ``y H_w - H_y``; the Gaussian weight is
  ``min(u^2 + v^2, 2 |mean2d - pixel|^2)`` (the low-pass fallback keeps surfels seen edge-on at
  least a pixel wide), ``alpha = min(0.999, opacity exp(-weight / 2))``, Gaussians with
  ``alpha < 1/255`` or a ray parallel to the plane are skipped, and the walk stops (exclusively)
  at the Gaussian that would bring the transmittance to ``<= 1e-4``;
* normals: each surfel's third axis in camera space, flipped towards the camera, composited with
  the blending weights and returned in world space (gsplat rotates by the inverse view);
  ``surf_normals`` from the rendered depth's central differences (world space, zero border);
* distortion (gsplat's L1 form): ``sum_i sum_{j<i} 2 w_i w_j (d_i - d_j)``, median depth: the
  last contributing Gaussian entered with ``T > 0.5``; both read the last feature channel, which
  is the depth in the ``D``/``ED``/``RGB+D``/``RGB+ED`` modes (as in gsplat).

Tiling, blocking and the compositing walk are the 3DGS reference's (`torch_rasterizer`).
"""

from __future__ import annotations

import math
from typing import Dict, Literal, NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .torch_rasterizer import (_ALPHA_MAX, _ALPHA_MIN, _bin_tiles, _Bins, _Block, _iter_blocks, _make_absgrad_hook,
                               _quat_to_rotmat, composite, view_features)

__all__ = ["rasterization_2dgs", "depth_to_normal"]

_FILTER_INV_SQUARE = 2.0  # gsplat's low-pass filter: 1 / (1/sqrt(2))^2


class _Projection2DGS(NamedTuple):
    radii: Tensor  # [C, N] int32, 0 = culled
    means2d: Tensor  # [C, N, 2]
    depths: Tensor  # [C, N]
    ray_transforms: Tensor  # [C, N, 3, 3] rows: pixel x, pixel y, homogeneous w
    normals: Tensor  # [C, N, 3] camera space, towards the camera


def _project_2dgs(
    means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
    near_plane: float, far_plane: float, radius_clip: float,
) -> _Projection2DGS:
    """Surfel-to-pixel homographies of N surfels in C pinhole cameras (gsplat
    ``fully_fused_projection_2dgs``); culled entries are zero in every output."""
    rot_v = viewmats[:, :3, :3]  # [C, 3, 3]
    mean_c = torch.einsum("cij,nj->cni", rot_v, means) + viewmats[:, None, :3, 3]  # [C, N, 3]
    axes = torch.einsum("cij,njk->cnik", rot_v, _quat_to_rotmat(quats))  # [C, N, 3, 3] columns: t_u, t_v, n
    t_u = axes[..., 0] * scales[None, :, 0:1]
    t_v = axes[..., 1] * scales[None, :, 1:2]
    z = mean_c[..., 2]
    in_depth = (z >= near_plane) & (z <= far_plane)

    fx, fy = Ks[:, 0, 0, None, None], Ks[:, 1, 1, None, None]  # [C, 1, 1]
    cx, cy = Ks[:, 0, 2, None, None], Ks[:, 1, 2, None, None]
    wh = torch.stack([t_u, t_v, mean_c], dim=-1)  # [C, N, 3, 3] columns
    # H = K WH with gsplat's K (no skew): rows x, y, w
    hx = fx * wh[..., 0, :] + cx * wh[..., 2, :]  # [C, N, 3]
    hy = fy * wh[..., 1, :] + cy * wh[..., 2, :]
    hw = wh[..., 2, :]
    ray_transforms = torch.stack([hx, hy, hw], dim=-2)  # [C, N, 3, 3]

    # Centre and extent from the dual conic of the unit circle, diag(1, 1, -1), through H.
    sign = hw.new_tensor([1.0, 1.0, -1.0])
    dist = (sign * hw * hw).sum(-1)
    ok = in_depth & (dist != 0)
    dist = torch.where(ok, dist, torch.ones_like(dist))  # no inf/NaN into the graph
    mx = (sign * hx * hw).sum(-1) / dist
    my = (sign * hy * hw).sum(-1) / dist
    means2d = torch.stack([mx, my], dim=-1)
    with torch.no_grad():
        ext_x = mx * mx - (sign * hx * hx).sum(-1) / dist
        ext_y = my * my - (sign * hy * hy).sum(-1) / dist
        radius = torch.ceil(3.0 * torch.sqrt(torch.clamp_min(torch.maximum(ext_x, ext_y), 1e-4)))
        on_screen = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        valid = ok & (radius > radius_clip) & on_screen
        radii = torch.where(valid, radius, torch.zeros_like(radius)).to(torch.int32)

    normal = axes[..., 2]
    # oriented towards the camera: dot(-n, p) > 0 (no gradient through the sign)
    flip = torch.where((normal * mean_c).sum(-1, keepdim=True) < 0, 1.0, -1.0).to(normal.dtype).detach()
    normal = normal * flip
    zero = torch.zeros((), dtype=means.dtype, device=means.device)
    return _Projection2DGS(
        radii=radii,
        means2d=torch.where(valid[..., None], means2d, zero),
        depths=torch.where(valid, z, zero),
        ray_transforms=torch.where(valid[..., None, None], ray_transforms, zero),
        normals=torch.where(valid[..., None], normal, zero),
    )


def _plane_crossings(ray_transforms: Tensor) -> Tensor:
    """[..., 9] per surfel: ``y x w``, ``w x x``, ``x x y`` of the homography's rows x, y, w.

    gsplat intersects the planes ``px w - x`` and ``py w - y`` by a cross product per pixel;
    expanded, ``cross = px (y x w) + py (w x x) + (x x y)`` (``w x w = 0``): the same numbers with
    two multiply-adds per component and pixel instead of a full cross product.
    """
    x, y, w = ray_transforms[..., 0:3], ray_transforms[..., 3:6], ray_transforms[..., 6:9]
    return torch.cat([torch.linalg.cross(y, w, dim=-1), torch.linalg.cross(w, x, dim=-1),
                      torch.linalg.cross(x, y, dim=-1)], dim=-1)


def _block_2dgs(block: _Block, means2d: Tensor, crossings: Tensor, opacities: Tensor
                ) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Ray-splat intersection and compositing weights of one block (gsplat's 2DGS pixel loop).

    Args:
        means2d: [C*N, 2]; crossings: [C*N, 9] (`_plane_crossings`); opacities: [C*N].

    Returns:
        dx, dy [B, P, K] (centre minus pixel, the fallback's inputs), weights ``alpha_k T_k``,
        T before and T after each Gaussian, all [B, P, K].
    """
    ids = block.gauss_ids
    dtype = means2d.dtype
    zero = torch.zeros((), dtype=dtype, device=ids.device)
    m = crossings[ids][:, None]  # [B, 1, K, 9]
    xy = means2d[ids][:, None]  # [B, 1, K, 2]
    opac = torch.where(block.gauss_valid, opacities[ids], zero)[:, None, :]  # [B, 1, K]
    px = (block.pix_x.to(dtype) + 0.5)[:, :, None]  # [B, P, 1]
    py = (block.pix_y.to(dtype) + 0.5)[:, :, None]
    # homogeneous ray-plane intersection (u, v, 1) * c2 in the splat's frame
    c0, c1, c2 = (px * m[..., i] + py * m[..., 3 + i] + m[..., 6 + i] for i in range(3))  # [B, P, K]
    dx = xy[..., 0] - px
    dy = xy[..., 1] - py
    g2 = _FILTER_INV_SQUARE * (dx * dx + dy * dy)
    with torch.no_grad():
        parallel = c2 == 0
        c2_safe = torch.where(parallel, torch.ones_like(c2), c2)
        # gsplat takes the surfel whenever u^2 + v^2 <= the fallback's weight
        surfel = ~parallel & ((c0 / c2_safe) ** 2 + (c1 / c2_safe) ** 2 <= g2)
    # the other branch gets harmless inputs: rays almost parallel to a plane give u, v near
    # inf, and inf * 0 in the backward of an unselected branch would still be NaN
    c2 = torch.where(surfel, c2, torch.ones_like(c2))
    u = torch.where(surfel, c0, zero) / c2
    v = torch.where(surfel, c1, zero) / c2
    gauss = torch.where(surfel, u * u + v * v, g2)
    sigma = 0.5 * gauss
    alpha = torch.clamp_max(opac * torch.exp(-sigma), _ALPHA_MAX)
    with torch.no_grad():
        skip = parallel | (alpha < _ALPHA_MIN)  # sigma >= 0 here; padded Gaussians have alpha 0
    _, weights, t_before, t_after = composite(alpha, skip)
    return dx, dy, weights, t_before, t_after


def _rasterize_to_pixels_2dgs(
    means2d: Tensor, ray_transforms: Tensor, colors: Tensor, opacities: Tensor, normals: Tensor, bins: _Bins,
    width: int, height: int, tile_size: int, tile_width: int, tile_height: int, absgrad: bool,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Composite surfels (gsplat ``rasterize_to_pixels_2dgs``, packed=False, no background).

    Args:
        means2d: [C, N, 2]; ray_transforms: [C, N, 3, 3]; colors: [C, N, D] (last channel read
        as depth by distortion and median); opacities: [C, N]; normals: [C, N, 3].

    Returns:
        colors [C, H, W, D], alphas, normals [C, H, W, 3] (camera space), distortion, median
        depth ([C, H, W, 1] each).
    """
    C, N, D = colors.shape
    HW = height * width
    dtype, device = colors.dtype, colors.device
    m2d = means2d.reshape(C * N, 2)
    crossings = _plane_crossings(ray_transforms.reshape(C * N, 9))
    opa = opacities.reshape(C * N)
    # one matmul per block: features, normal and (for distortion) depth, weight and depth*weight
    feat = torch.cat([colors, normals], dim=-1).reshape(C * N, D + 3)
    depth = colors[..., -1].reshape(C * N)

    blocks = list(_iter_blocks(bins, C, width, height, tile_size, tile_width, tile_height))
    track_abs = absgrad and means2d.requires_grad and torch.is_grad_enabled()
    if absgrad:
        abs_buffer = torch.zeros(C * N, 2, dtype=means2d.dtype, device=device)
        means2d.absgrad = abs_buffer.view(C, N, 2)
        state = {"calls": 0, "n_hooks": 2 * len(blocks)}

    ids_all, out_all = [], []
    for block in blocks:
        dx, dy, w, t_before, t_after = _block_2dgs(block, m2d, crossings, opa)
        if track_abs:
            dx.register_hook(_make_absgrad_hook(abs_buffer, block.gauss_ids, 0, state))
            dy.register_hook(_make_absgrad_hook(abs_buffer, block.gauss_ids, 1, state))
        d = depth[block.gauss_ids][:, None, :]  # [B, 1, K]
        pix = torch.bmm(w, feat[block.gauss_ids])  # [B, P, D + 3]
        # distortion, L1 form of Mip-NeRF 360's: 2 sum_i w_i (d_i (1 - T_i) - sum_{j<i} w_j d_j)
        wd = w * d
        acc_wd = torch.cumsum(wd, dim=-1) - wd
        distort = 2.0 * (wd * (1.0 - t_before) - w * acc_wd).sum(-1, keepdim=True)
        # median: the last contributing Gaussian entered with T > 0.5 (0 if none contributes)
        with torch.no_grad():
            k = torch.arange(w.shape[-1], device=device)
            pick = torch.where((w > 0) & (t_before > 0.5), k, -1).amax(-1, keepdim=True)  # [B, P, 1]
        median = torch.gather(d.expand_as(w), -1, pick.clamp_min(0))
        median = torch.where(pick >= 0, median, torch.zeros_like(median))
        out_all.append(torch.cat([pix, 1.0 - t_after[..., -1:], distort, median], dim=-1))
        ids_all.append(block.pix_ids)

    # one extra "trash" row receives the padding pixels and is dropped afterwards
    width_out = D + 3 + 3
    out = torch.zeros(C * HW + 1, width_out, dtype=dtype, device=device)
    if ids_all:
        ids = torch.cat([p.reshape(-1) for p in ids_all])
        out = out.index_copy(0, ids, torch.cat([o.reshape(-1, width_out) for o in out_all]))
    out = out[:-1].reshape(C, height, width, width_out)
    return out[..., :D], out[..., D + 3:D + 4], out[..., D:D + 3], out[..., D + 4:D + 5], out[..., D + 5:D + 6]


def depth_to_normal(depths: Tensor, camtoworlds: Tensor, Ks: Tensor) -> Tensor:
    """World-space normals [C, H, W, 3] of z-depth maps [C, H, W, 1] (gsplat ``depth_to_normal``).

    Pixel centres are unprojected to world points; the normal is the cross product of the
    central differences down the rows and along the columns (towards the camera for a surface
    facing it), normalized; the one-pixel border is 0.
    """
    C, H, W, _ = depths.shape
    ys, xs = torch.meshgrid(torch.arange(H, device=depths.device, dtype=depths.dtype),
                            torch.arange(W, device=depths.device, dtype=depths.dtype), indexing="ij")
    fx, fy = Ks[:, 0, 0, None, None], Ks[:, 1, 1, None, None]
    cx, cy = Ks[:, 0, 2, None, None], Ks[:, 1, 2, None, None]
    dirs = torch.stack([(xs - cx + 0.5) / fx, (ys - cy + 0.5) / fy, torch.ones_like(xs).expand(C, H, W)], dim=-1)
    dirs = torch.einsum("cij,chwj->chwi", camtoworlds[:, :3, :3], dirs)
    points = camtoworlds[:, None, None, :3, 3] + depths * dirs  # [C, H, W, 3]
    d_rows = points[:, 2:, 1:-1] - points[:, :-2, 1:-1]
    d_cols = points[:, 1:-1, 2:] - points[:, 1:-1, :-2]
    normals = F.normalize(torch.linalg.cross(d_rows, d_cols, dim=-1), dim=-1)
    return F.pad(normals, (0, 0, 1, 1, 1, 1), value=0.0)


def rasterization_2dgs(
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
    distloss: bool = False,
    depth_mode: Literal["expected", "median"] = "expected",
) -> Tuple[Tensor, Tensor, Tensor, Optional[Tensor], Tensor, Tensor, Dict]:
    """Rasterize N surfels into C pinhole images; drop-in for gsplat 1.4.0 ``rasterization_2dgs``.

    Args:
        means: [N, 3]; quats: [N, 4] wxyz (normalized inside); scales: [N, 3] (the third is
            ignored); opacities: [N].
        colors: [N, D] / [C, N, D] features, or with ``sh_degree`` [N, K, 3] SH coefficients.
        viewmats: [C, 4, 4] world-to-camera; Ks: [C, 3, 3].
        eps2d, sparse_grad, distloss: accepted for compatibility; no effect (in gsplat 1.4.0
            neither changes the forward pass, and the distortion map is always rendered).
        packed: must be False.
        backgrounds: [C, D'] with D' the rendered channels (depth included), as gsplat checks.
        render_mode: as ``rasterization``; depth is the last channel.
        absgrad: after backward, ``meta["means2d"].absgrad`` holds sum_pixels |dL/d means2d| of
            the low-pass branch (the only one that reads means2d, as in gsplat).
        depth_mode: which depth ``surf_normals`` is taken from: the rendered one ("expected")
            or the median.

    Returns:
        render_colors [C, H, W, D'], render_alphas [C, H, W, 1], render_normals [C, H, W, 3]
        (world space), surf_normals (world space; [C, H, W, 3], squeezed to [H, W, 3] for C = 1
        as gsplat does; None without a depth render mode), render_distort [C, H, W, 1],
        render_median [C, H, W, 1], and meta with gsplat's keys (``isect_ids`` None);
        ``meta["gradient_2dgs"]`` [C, N, 2] is a zero leaf whose gradient after backward is
        the loss gradient w.r.t. a pixel shift of each surfel (the densification signal).
    """
    if packed:
        raise NotImplementedError("torch_rasterizer_2dgs: packed=True is not supported, use packed=False")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"unknown render_mode {render_mode!r}; choose RGB, D, ED, RGB+D or RGB+ED")
    if depth_mode not in ("expected", "median"):
        raise ValueError(f"unknown depth_mode {depth_mode!r}; choose expected or median")
    N, C = means.shape[0], viewmats.shape[0]
    dtype = means.dtype
    if means.shape != (N, 3) or quats.shape != (N, 4) or scales.shape != (N, 3) or opacities.shape != (N,):
        raise ValueError(f"means/quats/scales/opacities must be [N, 3]/[N, 4]/[N, 3]/[N], got {tuple(means.shape)}/"
                         f"{tuple(quats.shape)}/{tuple(scales.shape)}/{tuple(opacities.shape)}")
    if viewmats.shape != (C, 4, 4) or Ks.shape != (C, 3, 3):
        raise ValueError(f"viewmats/Ks must be [C, 4, 4]/[C, 3, 3], got {tuple(viewmats.shape)}/{tuple(Ks.shape)}")
    if sh_degree is None:
        if not ((colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))):
            raise ValueError(f"colors must be [N, D] or [C, N, D], got {tuple(colors.shape)}")
    elif not (colors.dim() == 3 and colors.shape[0] == N and colors.shape[2] == 3
              and (sh_degree + 1) ** 2 <= colors.shape[1]):
        raise ValueError(f"SH colors must be [N, K>={(sh_degree + 1) ** 2}, 3], got {tuple(colors.shape)}")
    viewmats, Ks = viewmats.to(dtype), Ks.to(dtype)

    proj = _project_2dgs(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip)
    radii, means2d, depths = proj.radii, proj.means2d, proj.depths
    opacities_c = opacities.to(dtype)[None, :].expand(C, N)
    # gsplat's densification signal: a zero shift added to the homography's translation (in
    # pixels, times z), so its gradient is dL/d(pixel shift) of the rasterization stage alone
    densify = torch.zeros_like(means2d, requires_grad=True)
    shift = F.pad(densify * depths.detach()[..., None], (0, 1))  # [C, N, 3]: rows x, y, w
    rt_used = proj.ray_transforms + F.pad(shift[..., None], (2, 0))  # into the third column

    feats = view_features(colors, sh_degree, means, viewmats, radii).to(dtype)
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depths[..., None]], dim=-1)
    elif render_mode in ("D", "ED"):
        feats = depths[..., None]
    if backgrounds is not None and backgrounds.shape != (C, feats.shape[-1]):
        raise ValueError(f"backgrounds must be [C, {feats.shape[-1]}] (the rendered channels, depth included), "
                         f"got {tuple(backgrounds.shape)}")

    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    bins = _bin_tiles(means2d, radii, depths, tile_size, tile_width, tile_height)
    render_colors, render_alphas, normals_cam, render_distort, render_median = _rasterize_to_pixels_2dgs(
        means2d, rt_used, feats, opacities_c, proj.normals, bins, width, height, tile_size, tile_width, tile_height,
        absgrad,
    )
    if backgrounds is not None:
        render_colors = render_colors + (1.0 - render_alphas) * backgrounds.to(dtype)[:, None, None, :]
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1)

    camtoworlds = torch.linalg.inv(viewmats)
    surf_normals = None
    if render_mode in ("RGB+D", "RGB+ED"):
        depth = render_colors[..., -1:] if depth_mode == "expected" else render_median
        surf_normals = depth_to_normal(depth, camtoworlds, Ks).squeeze(0)  # gsplat squeezes C = 1
    # gsplat rotates every camera's normals by camera 0's inverse view; per camera here (same for C = 1)
    render_normals = torch.einsum("cij,chwj->chwi", camtoworlds[:, :3, :3], normals_cam)

    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "ray_transforms": proj.ray_transforms,
        "opacities": opacities_c,
        "normals": proj.normals,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "tiles_per_gauss": bins.tiles_per_gauss,
        "isect_ids": None,
        "flatten_ids": bins.flatten_ids.to(torch.int32),
        "isect_offsets": bins.tile_offsets.to(torch.int32).reshape(C, tile_height, tile_width),
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
        "render_distort": render_distort,
        "gradient_2dgs": densify,
    }
    return render_colors, render_alphas, render_normals, surf_normals, render_distort, render_median, meta
