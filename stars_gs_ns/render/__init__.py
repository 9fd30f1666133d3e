"""Rasterizer dispatch: gsplat on CUDA, a pure-torch rasterizer on CPU, one signature.

Both backends implement `gsplat.rendering.rasterization` and `rasterization_2dgs` (gsplat 1.4.0,
pinhole, packed=False) and a median-depth renderer. The model only calls the functions here.
"""

from __future__ import annotations

from typing import Dict, Literal, Optional, Tuple

import torch
from nerfstudio.models.splatfacto import get_viewmat
from torch import Tensor

from stars_gs_ns.render.surface_depth import ray_peak_depth

Backend = Literal["gsplat", "torch"]
BackendChoice = Literal["auto", "gsplat", "torch"]


def resolve_backend(choice: BackendChoice, device: torch.device | str) -> Backend:
    """Pick the rasterizer for tensors on `device`.

    `auto` means gsplat for CUDA tensors and the torch rasterizer otherwise. Asking for gsplat on a
    CPU device is an error, since gsplat 1.4.0 has no CPU kernels.
    """
    dev = torch.device(device)
    if choice == "auto":
        return "gsplat" if dev.type == "cuda" else "torch"
    if choice == "gsplat" and dev.type != "cuda":
        raise ValueError(
            "rasterizer 'gsplat' needs a CUDA device (gsplat 1.4.0 has no CPU kernels); "
            "use --pipeline.model.rasterizer torch (or auto) on this machine"
        )
    if choice not in ("gsplat", "torch"):
        raise ValueError(f"unknown rasterizer {choice!r}; choose auto, gsplat or torch")
    return choice


def model_backend(model) -> Backend:
    """The rasterizer `model` renders with: its own (a stars-gs model's `backend`), else auto for its
    device (nerfstudio's splatfacto has no such choice)."""
    return model.backend if hasattr(model, "backend") else resolve_backend("auto", model.device)


def rasterization(backend: Backend, **kwargs):
    """Render with the chosen backend; arguments and returns as `gsplat.rendering.rasterization`."""
    if backend == "gsplat":
        from gsplat.rendering import rasterization as gsplat_rasterization

        return gsplat_rasterization(**kwargs)
    from stars_gs_ns.render.torch_rasterizer import rasterization as torch_rasterization

    return torch_rasterization(**kwargs)


def rasterization_2dgs(backend: Backend, **kwargs):
    """Render surfels with the chosen backend; arguments and the 7-tuple it returns as
    `gsplat.rendering.rasterization_2dgs` (gsplat 1.4.0)."""
    if backend == "gsplat":
        from gsplat.rendering import rasterization_2dgs as gsplat_rasterization_2dgs

        return gsplat_rasterization_2dgs(**kwargs)
    from stars_gs_ns.render.torch_rasterizer_2dgs import rasterization_2dgs as torch_rasterization_2dgs

    return torch_rasterization_2dgs(**kwargs)


def eval_sh(backend: Backend, degree: int, dirs: Tensor, coeffs: Tensor, masks: Optional[Tensor] = None) -> Tensor:
    """View-dependent colour from SH coefficients (gsplat/3DGS convention, before the +0.5 shift).

    Args:
        dirs: [..., 3] viewing directions (need not be normalized).
        coeffs: [..., K, 3] coefficients, K >= (degree + 1)^2.
        masks: optional [...] bool; gsplat skips masked-out entries (they come back 0).
    Returns:
        [..., 3]
    """
    if backend == "gsplat":
        from gsplat import spherical_harmonics

        return spherical_harmonics(degree, dirs, coeffs, masks=masks)
    from stars_gs_ns.render.sh import eval_sh as torch_eval_sh

    out = torch_eval_sh(degree, dirs, coeffs)
    if masks is not None:
        out = out * masks[..., None].to(out.dtype)
    return out


MedianSurface = Literal["centre", "ray"]


def check_median_threshold(threshold: float, name: str = "median threshold") -> None:
    """ValueError naming `name` unless 0 < threshold < 1 (the transmittance at which a pixel's depth is read)."""
    if not 0.0 < float(threshold) < 1.0:
        raise ValueError(f"{name} must be between 0 and 1 exclusive (the transmittance at which depth is read; "
                         f"0.5: the median), got {threshold}")


def median_depth(backend: Backend, surface: MedianSurface = "centre", threshold: float = 0.5, **kwargs) -> Tensor:
    """Median depth [C, H, W, 1] of the Gaussian that first brings a pixel's transmittance to 0.5
    (`threshold`: another crossing, e.g. 0.7 for the depth where 30 % of the pixel's opacity has
    accumulated, nearer the front of a thick layer).

    surface "centre": that Gaussian's centre depth (camera-space z); "ray": the depth where the
    pixel's ray meets it (its density peak along the ray, its plane when it is flat; see
    `render/surface_depth.py`). Pixels whose transmittance never falls to 0.5 get 0. Keyword
    arguments: means, quats, scales, opacities, viewmats, Ks, width, height and optionally
    near_plane, far_plane, eps2d, rasterize_mode, tile_size.
    """
    if surface not in ("centre", "ray"):
        raise ValueError(f"median surface {surface!r}: choose centre or ray")
    check_median_threshold(threshold)
    if backend == "gsplat":
        from stars_gs_ns.render.gsplat_median import median_depth as backend_median_depth
    else:
        from stars_gs_ns.render.torch_rasterizer import median_depth as backend_median_depth
    if surface == "centre":
        return backend_median_depth(**kwargs, threshold=threshold)
    _, ids = backend_median_depth(**kwargs, return_ids=True, threshold=threshold)
    return ray_peak_depth(ids, kwargs["means"], kwargs["quats"], kwargs["scales"], kwargs["viewmats"], kwargs["Ks"])


def _splat_median_kwargs(model, camera) -> Dict[str, object]:
    """:func:`median_depth`'s keyword arguments for one camera (nerfstudio Cameras, one) of a
    splatfacto-family model."""
    assert camera.shape[0] == 1, "one camera at a time"
    camera = camera.to(model.device)
    return dict(
        means=model.means,
        quats=model.quats,
        scales=torch.exp(model.scales),
        opacities=torch.sigmoid(model.opacities).squeeze(-1),
        viewmats=get_viewmat(camera.camera_to_worlds),
        Ks=camera.get_intrinsics_matrices().to(model.device),
        width=int(camera.width.item()),
        height=int(camera.height.item()),
        rasterize_mode=model.config.rasterize_mode,
    )


@torch.no_grad()
def splat_median_depth(model, camera, backend: Optional[Backend] = None, surface: MedianSurface = "centre",
                       threshold: float = 0.5) -> Tensor:
    """Median depth [H, W, 1] of one camera (nerfstudio Cameras, one) for any splatfacto-family
    model (0 where no surface); `surface` and `threshold` as in :func:`median_depth`.

    Works on nerfstudio's own SplatfactoModel too, so baselines go through the same mesh extraction.
    """
    backend = backend or resolve_backend("auto", model.device)
    return median_depth(backend, surface, threshold, **_splat_median_kwargs(model, camera))[0]


@torch.no_grad()
def splat_median_ids(model, camera, backend: Optional[Backend] = None) -> Tuple[Tensor, Tensor]:
    """(centre median depth [H, W, 1], index [H, W] of the Gaussian that brings each pixel's
    transmittance to 0.5, -1 where none) of one camera, as :func:`splat_median_depth`."""
    backend = backend or resolve_backend("auto", model.device)
    depth, ids = median_depth(backend, "centre", **_splat_median_kwargs(model, camera), return_ids=True)
    return depth[0], ids[0]
