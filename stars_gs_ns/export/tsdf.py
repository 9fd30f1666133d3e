"""Median-depth TSDF mesh of a trained model, in the COLMAP (metric) frame.

Each view's median depth (the T = 0.5 crossing) and colour are fused with open3d's tensor
`VoxelBlockGrid` one view at a time, so memory does not grow with the number of views. open3d
0.20's legacy `ScalableTSDFVolume` returns empty meshes (DESIGN.md), hence the tensor API.
Integration happens directly in the COLMAP frame: nerfstudio's dataparser maps COLMAP points as
p_ns = s (R p + t), so we map the cameras back and divide depths by s; voxel sizes are metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Tuple

import numpy as np
import torch

# OpenGL (nerfstudio) camera axes -> OpenCV (open3d / COLMAP) camera axes
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class TSDFParams:
    voxel_size: float = 1.0
    """Voxel edge in COLMAP-frame units (metres for a metric model)."""
    sdf_trunc: Optional[float] = None
    """Truncation distance; default 4 x voxel_size."""
    depth_trunc: Optional[float] = None
    """Ignore depths beyond this (COLMAP units); default: no limit."""
    alpha_min: float = 0.5
    """Drop pixels whose accumulated opacity is below this."""
    weight_threshold: float = 2.0
    """Keep voxels observed by at least this much integration weight (about this many views);
    1 would mesh every voxel seen once, including one-view floaters."""
    min_cluster_triangles: int = 50
    """Remove connected components with fewer triangles."""
    block_count: int = 200_000


def colmap_camera_from_ns(c2w_ns: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """World-to-camera [4, 4] (OpenCV axes, COLMAP frame) from a nerfstudio camera-to-world [3, 4].

    Args:
        c2w_ns: [3, 4] nerfstudio (OpenGL axes) pose in the dataparser frame.
        transform: [3, 4] dataparser transform (p_ns = scale * (R p + t)).
        scale: dataparser scale factor.
    """
    c2w = np.eye(4)
    c2w[:3, :] = c2w_ns
    c2w = c2w @ _GL_TO_CV
    c2w[:3, 3] /= scale
    T = np.eye(4)
    T[:3, :] = transform
    c2w_colmap = np.linalg.inv(T) @ c2w
    return np.linalg.inv(c2w_colmap)


def fuse_views(
    views: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    params: TSDFParams,
    device: str = "CPU:0",
):
    """Fuse (depth [H, W] float32, rgb [H, W, 3] float32 in [0, 1], K [3, 3], w2c [4, 4]) views.

    Depths are camera z in the frame of `w2c`; 0 marks an invalid pixel. Returns an open3d legacy
    TriangleMesh (vertex colours), small clusters removed.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device(device)
    trunc = params.sdf_trunc if params.sdf_trunc is not None else 4.0 * params.voxel_size
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=params.voxel_size,
        block_resolution=8,
        block_count=params.block_count,
        device=dev,
    )
    depth_max = float(params.depth_trunc) if params.depth_trunc is not None else 1e9
    n = 0
    for depth, rgb, K, w2c in views:
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32))).to(dev)
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, np.float32))).to(dev)
        intr = o3c.Tensor(np.asarray(K, np.float64))
        extr = o3c.Tensor(np.asarray(w2c, np.float64))
        coords = vbg.compute_unique_block_coordinates(
            depth_img, intr, extr, depth_scale=1.0, depth_max=depth_max, trunc_voxel_multiplier=trunc / params.voxel_size
        )
        vbg.integrate(coords, depth_img, color_img, intr, intr, extr, depth_scale=1.0, depth_max=depth_max,
                      trunc_voxel_multiplier=trunc / params.voxel_size)
        n += 1
    if n == 0:
        raise ValueError("no views to fuse; check the camera selection")
    mesh = vbg.extract_triangle_mesh(weight_threshold=params.weight_threshold).to_legacy()
    return remove_small_clusters(mesh, params.min_cluster_triangles)


def remove_small_clusters(mesh, min_triangles: int):
    """Drop connected components with fewer than `min_triangles` triangles (open3d legacy mesh)."""
    if len(mesh.triangles) == 0 or min_triangles <= 1:
        return mesh
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    mesh.remove_triangles_by_mask(counts[clusters] < min_triangles)
    mesh.remove_unreferenced_vertices()
    return mesh


@torch.no_grad()
def model_views(pipeline, params: TSDFParams, transform: np.ndarray, scale: float, split: str = "train",
                downscale: int = 1):
    """Yield fusable views of a trained nerfstudio pipeline: median depth, colour, K, w2c (COLMAP frame).

    `downscale` renders every view at 1/downscale of its resolution (a TSDF voxel usually spans
    several pixels on the ground, so full resolution mostly costs time).
    """
    from tqdm import tqdm

    from stars_gs_ns.model.stars_gs import splat_median_depth

    model = pipeline.model
    dataset = pipeline.datamanager.train_dataset if split == "train" else pipeline.datamanager.eval_dataset
    cameras = dataset.cameras
    model.eval()
    for i in tqdm(range(len(cameras)), desc="median depth", unit="view"):
        cam = cameras[i : i + 1].to(model.device)
        if downscale != 1:
            cam.rescale_output_resolution(1.0 / downscale)
        outputs = model.get_outputs_for_camera(cam)
        median = splat_median_depth(model, cam)[..., 0]
        ok = (outputs["accumulation"][..., 0] >= params.alpha_min) & (median > 0)
        depth = torch.where(ok, median / scale, torch.zeros_like(median)).cpu().numpy()
        rgb = outputs["rgb"].clamp(0, 1).cpu().numpy()
        K = cam.get_intrinsics_matrices()[0].cpu().numpy()
        w2c = colmap_camera_from_ns(cam.camera_to_worlds[0].cpu().numpy(), transform, scale)
        yield depth, rgb, K, w2c
