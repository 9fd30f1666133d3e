"""Median depth on the GPU with gsplat 1.4.0, which has no median-depth mode for 3D Gaussians.

One gsplat rasterization pass gives the projected Gaussians and the tile intersections; then
`rasterize_to_indices_in_range` walks each pixel's Gaussians front to back in batches and we find
the first one that brings the transmittance to 0.5 or below. Finished pixels get transmittance 0
so the kernel skips them in later batches.
"""

from __future__ import annotations

import torch
from gsplat import rasterize_to_indices_in_range
from gsplat.rendering import rasterization
from torch import Tensor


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
    rasterize_mode: str = "classic",
    tile_size: int = 16,
    batches_per_call: int = 1,
    return_ids: bool = False,
    threshold: float = 0.5,
):
    """Median depth [C, H, W, 1] (0 where the transmittance never reaches `threshold`, 0.5 for the
    median); with return_ids,
    also that Gaussian's index per pixel [C, H, W] int64 (-1 there).

    Args:
        means [N, 3], quats [N, 4], scales [N, 3] (activated), opacities [N] (activated),
        viewmats [C, 4, 4] world-to-camera, Ks [C, 3, 3].
        batches_per_call: how many 256-Gaussian batches per tile one kernel call walks; small
            values let finished pixels drop out early.
    """
    N = means.shape[0]
    C = viewmats.shape[0]
    _, _, meta = rasterization(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=torch.zeros(N, 1, device=means.device),
        viewmats=viewmats,
        Ks=Ks,
        width=width,
        height=height,
        near_plane=near_plane,
        far_plane=far_plane,
        eps2d=eps2d,
        packed=False,
        tile_size=tile_size,
        render_mode="RGB",
        rasterize_mode=rasterize_mode,
    )
    means2d, conics, opac, depths = meta["means2d"], meta["conics"], meta["opacities"], meta["depths"]
    isect_offsets, flatten_ids = meta["isect_offsets"], meta["flatten_ids"]
    n_isects = flatten_ids.shape[0]
    out = torch.zeros(C * height * width, device=means.device)
    trans = torch.ones(C * height * width, device=means.device)
    ids = torch.full((C * height * width,), -1, dtype=torch.long, device=means.device)

    def result():
        depth = out.view(C, height, width, 1)
        return (depth, ids.view(C, height, width)) if return_ids else depth

    if n_isects == 0:
        return result()
    block = tile_size * tile_size
    offsets = torch.cat([isect_offsets.flatten(), torch.tensor([n_isects], device=means.device)])
    num_batches = int(((offsets[1:] - offsets[:-1]).max().item() + block - 1) // block)
    pix_range = torch.arange(height * width, device=means.device)
    ys, xs = pix_range // width, pix_range % width
    for start in range(0, num_batches, batches_per_call):
        g, pix, cam = rasterize_to_indices_in_range(
            start,
            start + batches_per_call,
            trans.view(C, height, width),
            means2d.contiguous(),
            conics.contiguous(),
            opac.contiguous(),
            width,
            height,
            tile_size,
            isect_offsets,
            flatten_ids,
        )
        if g.numel() == 0:
            break
        gpix = cam.long() * height * width + pix.long()  # pairs come grouped by pixel, front to back
        g = g.long()
        cam = cam.long()
        dx = means2d[cam, g, 0] - (xs[pix.long()] + 0.5)
        dy = means2d[cam, g, 1] - (ys[pix.long()] + 0.5)
        cx, cxy, cy = conics[cam, g, 0], conics[cam, g, 1], conics[cam, g, 2]
        sigma = 0.5 * (cx * dx * dx + cy * dy * dy) + cxy * dx * dy
        alpha = torch.clamp(opac[cam, g] * torch.exp(-sigma), max=0.999)
        log_keep = torch.log1p(-alpha)
        csum = torch.cumsum(log_keep, 0)
        uniq, counts = torch.unique_consecutive(gpix, return_counts=True)
        seg_start = torch.cumsum(counts, 0) - counts
        before = torch.repeat_interleave(csum[seg_start] - log_keep[seg_start], counts)
        t_after = trans[gpix] * torch.exp(csum - before)
        crossed = t_after <= threshold
        # first crossing per pixel = smallest pair index among the crossed pairs of that pixel
        n_pairs = g.numel()
        idx = torch.arange(n_pairs, device=means.device)
        first = torch.full_like(trans, n_pairs, dtype=torch.long)
        first.scatter_reduce_(0, gpix, torch.where(crossed, idx, n_pairs), reduce="amin")
        pix_found = torch.nonzero(first < n_pairs).squeeze(-1)
        pair = first[pix_found]
        out[pix_found] = depths[cam[pair], g[pair]]
        ids[pix_found] = g[pair]
        seg_end = seg_start + counts - 1
        trans[uniq] = trans[uniq] * torch.exp(csum[seg_end] - (csum[seg_start] - log_keep[seg_start]))
        trans[pix_found] = 0.0
        if bool((trans > 0).logical_not().all()):
            break
    return result()
