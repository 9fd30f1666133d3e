"""The benchmark's fine protocol, scored beside the paper's in every cell of a generated scene.

The paper's protocol (a TSDF voxel of the preset, 0.6 m on city-bench; tau 1.5 x the mean spacing
of the LiDAR thinned to the ground sample distance, 0.44 m there) is set for km-scale sites and
compresses the differences between methods. The fine protocol ties both to what the data can
resolve (docs/benchmarks.md gives the measurements behind the factors):

* voxel = :data:`VOXEL_PER_GSD` x the images' ground sample distance (``gt/meta.json`` ``gsd_m``:
  nadir altitude / focal length in pixels). Finer voxels than half a pixel's footprint tear holes
  into sloped surfaces seen obliquely (one pixel's depth spans more than the truncation band);
* tau = :data:`TAU_PER_SPACING` x the median nearest-neighbour spacing of the LiDAR inside the
  crop (unthinned: the reference's own resolution), but never below the voxel: a tau under the
  voxel would measure the TSDF's discretisation rather than the depth. One spacing is too strict:
  a perfect surface's samples lie about half a spacing from the nearest LiDAR point on average, so
  at tau = 1 spacing even the exact depth's precision is 0.28 on city-bench (recall 0.96);
* the fine mesh is fused only inside the crop box (plus :data:`CROP_MARGIN_M`), so its memory
  follows the scored site, not the terrain the oblique views reach.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

import numpy as np

from stars_gs_ns.evaluation.geometry import crop_points, estimate_tau

VOXEL_PER_GSD = 0.5
TAU_PER_SPACING = 2.0
CROP_MARGIN_M = 2.0


def fine_protocol(scene_path: Path) -> Dict[str, float]:
    """``{"gsd", "lidar_spacing", "voxel", "tau"}`` (metres, rounded to 0.1 mm so they key cells
    stably) of a generated scene's fine protocol."""
    from stars_gs_ns.evaluation.geometry_cli import load_points

    gt = Path(scene_path) / "gt"
    meta = json.loads((gt / "meta.json").read_text())
    lidar = load_points(gt / "lidar.ply")
    inside = crop_points(lidar, np.asarray(meta["crop_polygon"], float), tuple(meta["z_range"]))
    spacing = estimate_tau(lidar[inside], factor=1.0, statistic="median")
    gsd = float(meta["gsd_m"])
    voxel = VOXEL_PER_GSD * gsd
    return {"gsd": round(gsd, 4), "lidar_spacing": round(spacing, 4), "voxel": round(voxel, 4),
            "tau": round(max(TAU_PER_SPACING * spacing, voxel), 4)}


def crop_box(scene_path: Path, margin: float = CROP_MARGIN_M) -> str:
    """The TSDF ``--crop`` box ('xmin,ymin,zmin,xmax,ymax,zmax') of a generated scene's scored
    region: its crop polygon's bounds and z range, widened by `margin`."""
    meta = json.loads((Path(scene_path) / "gt" / "meta.json").read_text())
    poly = np.asarray(meta["crop_polygon"], float)
    lo = [*(poly.min(axis=0) - margin), meta["z_range"][0] - margin]
    hi = [*(poly.max(axis=0) + margin), meta["z_range"][1] + margin]
    return ",".join(f"{v:g}" for v in (*lo, *hi))
