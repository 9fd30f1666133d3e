"""The exact depth of a generated scene: its true mesh ray cast at the cells' training cameras.

The `gt-depth` benchmark cell writes it as a view archive in the cells' own format (camera z-depth
in COLMAP-frame metres, OpenCV axes, the training split and resolution the trained cells render),
so it is fused and scored exactly like them: the ceiling of what perfect depth gives under the
protocol. The same ray casts are the reference of every cell's per-view depth errors
(:mod:`stars_gs_ns.benchmark.depth_error`). CPU only (open3d's ``RaycastingScene``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, List, Tuple

import numpy as np

from stars_gs_ns.synthetic.common import RayScene, pixel_rays

Camera = Tuple[np.ndarray, np.ndarray, Tuple[int, int]]  # K [3, 3], w2c [4, 4] (COLMAP frame, OpenCV axes), (W, H)


def truth_scene(scene_path: Path) -> RayScene:
    """A ray caster over a generated scene's true mesh (``gt/mesh.ply``, COLMAP frame)."""
    import open3d as o3d

    path = Path(scene_path) / "gt" / "mesh.ply"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the gt-depth method needs a generated scene with its true mesh "
                                "(PRESET:SEED); leave gt-depth out for real scenes")
    mesh = o3d.io.read_triangle_mesh(str(path))
    return RayScene([(np.asarray(mesh.vertices), np.asarray(mesh.triangles), 0)])


def truth_depth(rays: RayScene, K: np.ndarray, w2c: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """[H, W] float32 camera z-depth of the true surface through each pixel centre (0 where no
    surface): the convention of the view archives and of the TSDF fusion."""
    W, H = int(size[0]), int(size[1])
    w2c = np.asarray(w2c, np.float64)[:3]
    origins, dirs = pixel_rays(np.asarray(K, np.float64), w2c, W, H)
    t = rays.cast(np.ascontiguousarray(origins), dirs).t  # along the unit ray
    z = t * (dirs @ w2c[2, :3])  # ray distance -> distance along the optical axis
    z[~np.isfinite(z)] = 0.0
    return z.reshape(H, W).astype(np.float32)


def training_cameras(scene_path: Path, downscale: int = 1) -> List[Camera]:
    """The training cameras every trained cell renders its archive at: the dataparser's train
    split, at 1/downscale resolution, mapped to the COLMAP frame exactly as
    :func:`stars_gs_ns.export.tsdf.model_views` maps them."""
    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
    from stars_gs_ns.export.tsdf import colmap_camera_from_ns

    outputs = StarsColmapDataParserConfig(data=Path(scene_path), load_3D_points=False).setup() \
        .get_dataparser_outputs("train")
    transform, scale = outputs.dataparser_transform.cpu().numpy(), float(outputs.dataparser_scale)
    cams = []
    for i in range(len(outputs.cameras)):
        cam = outputs.cameras[i : i + 1]
        if downscale != 1:
            cam.rescale_output_resolution(1.0 / downscale)
        K = cam.get_intrinsics_matrices()[0].cpu().numpy()
        w2c = colmap_camera_from_ns(cam.camera_to_worlds[0].cpu().numpy(), transform, scale)
        cams.append((K, w2c, (int(cam.width[0, 0]), int(cam.height[0, 0]))))
    return cams


def truth_views(rays: RayScene, cameras: List[Camera]) -> Iterator[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(depth, grey rgb, K, w2c) of every camera: the input of ``write_view_archive``."""
    for K, w2c, size in cameras:
        depth = truth_depth(rays, K, w2c, size)
        yield depth, np.full(depth.shape + (3,), 0.5, np.float32), K, w2c
