"""A training camera's matrices for the rasterizer, built on the camera's device without host syncs.

nerfstudio's own helpers wait on the GPU at every step: `Cameras.get_intrinsics_matrices` fills a
CPU matrix from the camera's GPU tensors and `rescale_output_resolution` copies its factor to the
GPU (each copy is a host sync), `splatfacto.get_viewmat` builds its axis flip from a host list, and
reading `camera.width` as an int is one more. These give the same values from GPU-side ops only.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor


def intrinsics(camera, scale: float = 1.0) -> Tensor:
    """Pinhole intrinsics [C, 3, 3] of `camera` (nerfstudio Cameras, one batch dimension) with fx,
    fy, cx, cy multiplied by `scale` as `rescale_output_resolution(scale)` does; on its device."""
    fx, fy, cx, cy = (getattr(camera, n).reshape(-1) for n in ("fx", "fy", "cx", "cy"))
    if scale != 1.0:
        fx, fy, cx, cy = fx * scale, fy * scale, cx * scale, cy * scale
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack((fx, zero, cx, zero, fy, cy, zero, zero, one), dim=-1).reshape(-1, 3, 3).float()


def world_to_camera(c2w: Tensor) -> Tensor:
    """gsplat's world-to-camera matrices [C, 4, 4] (y and z flipped, OpenCV axes) of nerfstudio's
    camera-to-world [C, 3, 4]: the values of `splatfacto.get_viewmat`."""
    R = torch.cat((c2w[:, :3, :1], -c2w[:, :3, 1:3]), dim=-1)
    R_inv = R.transpose(1, 2)
    T_inv = -torch.bmm(R_inv, c2w[:, :3, 3:4])
    bottom = torch.zeros_like(c2w[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat((torch.cat((R_inv, T_inv), dim=-1), bottom), dim=1)


def image_size(camera, scale: float = 1.0) -> Tuple[int, int]:
    """(width, height) of a one-camera `camera` rescaled by `scale`, with
    `rescale_output_resolution`'s rounding down. Read from the host-side size the stars-gs
    datamanager puts in the camera's metadata when there (reading the camera's GPU tensors waits
    for the GPU), else from the camera."""
    size = (camera.metadata or {}).get("image_size")
    if size is None:
        size = (int(camera.width.reshape(-1)[0].item()), int(camera.height.reshape(-1)[0].item()))
    w, h = (torch.tensor(size) * scale).to(torch.int64).tolist()
    return int(w), int(h)
