"""Procedural aerial survey scene with ground truth: images, a COLMAP model, the true mesh and an ALS-like cloud.

``make_aerial_scene(out_dir, preset="small", seed=0, **overrides)`` writes a scene that
``ns-train stars-gs --data out_dir`` trains on and that ``eval-geometry`` scores against.
The output is a pure function of ``(preset, seed, overrides)``: the same arguments give byte-identical
files (every random number comes from ``numpy.random.default_rng([seed, stage])``).

Scene (metres; world frame z-up, which is the frame of the written COLMAP model and of ``gt/``)
-------------------------------------------------------------------------------------------------
The site is the square ``[-S/2, S/2]^2`` (``site_size`` S); it is the crop polygon in ``gt/meta.json``.

* **Terrain**: a gently rolling heightfield (three long sinusoids, ``terrain_amplitude``) on a tensor
  grid that is fine inside the site and coarsens outside it, extending as far as any camera looks.
  Grid lines follow road / sidewalk / lot edges so the per-triangle materials have straight borders.
* **Roads**: a street grid (asphalt with dashed centre lines, edge lines and zebra crossings; concrete
  sidewalks with slab joints) running through the whole terrain; **bare ground** lots (soil).
* **Buildings** on lots split out of the street blocks, walls sunk into the terrain, vertical facades
  with windows per floor: ``flat`` (flat roof, rooftop units), ``wing`` (a tall block with a lower wing:
  two roof heights), ``gabled`` (two roof planes with eave / gable overhangs: the roof overlaps the walls
  in plan view) and ``dome`` (a round building with a dome: the curved roof). Every preset has each kind.
* **Overpass**: a 1 m thick deck over one road on abutments and four columns; the road under it is
  only visible obliquely (plan-view overlap; airborne LiDAR misses it).
* **Trees** (park lots and street trees): irregular canopies (noise-perturbed, squashed icospheres:
  low planarity) on trunks. **Slender structures**: street-light poles with lamp arms, bridge columns.

Every triangle carries a label ``instance << 5 | material`` (materials: :data:`MATERIALS`); textures are
procedural functions of world position: multi-octave value noise per material (band-limited by the
pixel footprint, so far-away surfaces do not alias) plus road markings, slab joints, roof tiles,
membrane seams, dome ribs and windows. Shading is a fixed sun (Lambert + ambient, with cast shadows),
identical in every view, so the images are photometrically consistent.

Cameras
-------
One PINHOLE camera (``fx = fy = width * focal_mm / sensor_width_mm``, principal point at the centre).
A **nadir grid** at ``altitude`` (serpentine flight lines along x, image top = heading) with
``forward_overlap`` / ``side_overlap``; nadir footprints stay inside the site. Four **oblique passes**
(cameras tilted ``oblique_tilt_deg`` towards +x, -x, +y, -y) whose principal rays hit the central
part of the site, spaced by ``oblique_overlap``. GPS / attitude jitter is added. ``num_views`` fixes
the total: grid spacings are scaled until the count fits, then surplus obliques are dropped evenly
(``num_views=0``: the count follows from the overlaps alone). The terrain reaches past every image
corner, so every pixel of every view sees geometry (no sky).

Sparse model (``sparse/0``): sampled surface points with visibility-based tracks
-----------------------------------------------------------------------------
"Detections" are random pixels of every view, back-projected onto the true surface by ray casting
(about ``num_points`` in all), so point density follows image coverage as in real SfM: dense on open ground
and roofs, facades mostly from obliques, more points where views overlap, few at the site edge. A point
is observed by a view when it projects into the image, faces the camera (< 80 deg) and a ray cast
from the camera towards it hits it (depth test: not occluded). Each such observation is kept
("matched") with probability ``q * sqrt(angle term) * exp(-(dtheta / 70 deg)^2) * sqrt(scale ratio)``:
``q`` a per-point distinctiveness (lower on canopies, repetitive facades, thin metal), ``dtheta`` and the
scale ratio the viewpoint and distance change from the detecting view (descriptors only match across
moderate viewpoint changes). Observations get Gaussian pixel noise (``pixel_noise_px``); the stored 3D
position gets a 3D jitter (``point_jitter_gsd`` x nadir GSD per axis, norm clipped at 3 sigma:
``gt/meta.json`` ``sparse.jitter_bound_m``). Points seen by fewer than two views are dropped.

Why this instead of running a feature matcher and mapper on the renders: it is deterministic and fast
(no SIFT extraction, matching or bundle adjustment; the poses stay exact), the true positions and
error bounds of the points are known, and since tracks come from real visibility, overlap and viewpoint
change, track lengths vary as on real surveys (``tiny``: mean ~4.5, ~40 % with track >= 5; the real
75-image ``caliterra`` model: mean 6.6, 52 %), so the ``tau_track`` filter behaves as on real data.

Ground truth (``gt/``)
----------------------
* ``mesh.ply``: the true mesh (terrain, with the parts hidden under buildings removed, and all
  objects); ``mesh_materials.npy``: uint8 material per triangle.
* ``lidar.ply``: an airborne laser scan: parallel flight lines at ``lidar_altitude`` with 30 % strip
  overlap, a dense jittered pattern of near-vertical rays (scan angle +-``lidar_scan_deg`` across
  track), first returns only, ``lidar_noise_m`` range noise, points inside the site (+2 m). Facades
  are sparse and the ground under the overpass deck and under canopies is missing, as with real ALS.
  Attributes: normals (towards the sensor) and ``material`` (int).
* ``meta.json``: seed, preset, parameters, units "m", frame "colmap", ``crop_polygon`` (the site),
  ``z_range``, scene statistics, buildings / overpass descriptions, cameras.

The scene is written to a temporary folder next to ``out_dir`` and moved in when complete: a failed
run leaves neither a half-written scene nor damage to an earlier scene in ``out_dir``. Only what the
previous generator wrote (its manifest, ``.stars_gs_scene.json``) is replaced; anything else in
``out_dir`` (a training run, notes) is kept (:mod:`stars_gs_ns.synthetic.scene_dir`).

Where the parts live (this module draws them together and writes the files): ``aerial_params``
(materials, parameters, presets), ``aerial_terrain`` (noise, heightfield, mesh builder),
``aerial_layout`` (streets, buildings, trees, poles, the terrain mesh), ``aerial_flight`` (cameras),
``aerial_shading`` (albedo and sun), ``aerial_scene`` (all of it for one seed), ``aerial_sfm`` (the
sparse model) and ``aerial_lidar`` (the laser scan).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Dict, List, Union

import numpy as np
from tqdm import tqdm

# The generator's parts, one module per stage; their public names are re-exported here, where the
# scene's callers import them from.
from stars_gs_ns.synthetic.aerial_flight import CameraPlan
from stars_gs_ns.synthetic.aerial_layout import Layout, Lot, Road
from stars_gs_ns.synthetic.aerial_lidar import lidar_scan
from stars_gs_ns.synthetic.aerial_params import (AerialParams, CANOPY, CONCRETE, FACADE, GRASS, MATERIALS,
                                                 MATERIAL_BITS, METAL, PAVEMENT, PRESETS, ROAD, ROOF_DOME,
                                                 ROOF_FLAT, ROOF_TILE, SOIL, TRUNK, label, preset_params)
from stars_gs_ns.synthetic.aerial_scene import AerialScene, build_scene
from stars_gs_ns.synthetic.aerial_sfm import VIEWPOINT_SIGMA_DEG, sparse_model
from stars_gs_ns.synthetic.aerial_shading import AMBIENT, SUN, AerialShader
from stars_gs_ns.synthetic.aerial_terrain import MeshBuilder, Terrain, fbm, value_noise2, value_noise3
from stars_gs_ns.synthetic.common import (SKY_RGB, camera_center, render_view, save_image, write_mesh_ply,
                                          write_point_cloud_ply, write_reconstruction)
from stars_gs_ns.synthetic.scene_dir import scene_output_dir

GENERATOR = "stars_gs_ns.synthetic.aerial"
FORMAT_VERSION = 1

__all__ = [
    "AMBIENT", "CANOPY", "CONCRETE", "FACADE", "FORMAT_VERSION", "GENERATOR", "GRASS", "MATERIALS", "MATERIAL_BITS",
    "METAL", "PAVEMENT", "PRESETS", "ROAD", "ROOF_DOME", "ROOF_FLAT", "ROOF_TILE", "SOIL", "SUN", "TRUNK",
    "VIEWPOINT_SIGMA_DEG", "AerialParams", "AerialScene", "AerialShader", "CameraPlan", "Layout", "Lot", "MeshBuilder",
    "Road", "Terrain", "build_scene", "fbm", "label", "make_aerial_scene", "preset_params", "sparse_model",
    "value_noise2", "value_noise3",
]


def _r(x, nd: int = 4):
    """JSON-friendly rounding of floats / arrays (keeps meta.json small and stable)."""
    if isinstance(x, dict):
        return {k: _r(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_r(v, nd) for v in x]
    if isinstance(x, np.ndarray):
        return _r(x.tolist(), nd)
    if isinstance(x, (float, np.floating)):
        return round(float(x), nd)
    if isinstance(x, np.integer):
        return int(x)
    return x


def make_aerial_scene(
    out_dir: Union[str, Path],
    *,
    preset: str = "small",
    seed: int = 0,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """Write the procedural aerial scene (see the module docstring) to ``out_dir`` and return it.

    ``preset``: "tiny" | "small" | "city" | "city-bench" (:data:`PRESETS`); ``overrides``: any :class:`AerialParams`
    field (``num_views``, ``width``, ``height``, ``altitude``, ...; ``None`` values are ignored).
    ``progress``: tqdm progress bars on stderr. Same arguments -> byte-identical files.
    """
    p = preset_params(preset, **overrides)
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    out = Path(out_dir)
    with scene_output_dir(out, GENERATOR, ("images", "sparse", "gt")) as tmp:
        sc = build_scene(p, seed)
        plan, V, T, L = sc.cameras, sc.vertices, sc.triangles, sc.labels
        lay, extent = sc.layout, sc.terrain_extent

        # ---- images ----
        img_dir = tmp / "images"
        img_dir.mkdir()
        names: List[str] = []
        hit_frac: List[float] = []
        bar = tqdm(plan.w2cs, desc=f"aerial[{preset}] rendering", unit="view", disable=not progress, leave=False)
        for k, w2c in enumerate(bar):
            img, frac = render_view(
                sc.raycaster, plan.K, w2c, p.width, p.height, sc.shader, ss=p.supersample, background=SKY_RGB
            )
            name = f"img_{k:04d}_{plan.kinds[k]}.{p.image_format}"
            save_image(img_dir / name, img)
            names.append(name)
            hit_frac.append(frac)
        bar.close()

        # ---- sparse model ----
        rec, sparse_info = sparse_model(sc, names, progress=progress)
        write_reconstruction(rec, tmp / "sparse" / "0")

        # ---- ground truth ----
        gt = tmp / "gt"
        gt.mkdir()
        write_mesh_ply(gt / "mesh.ply", V, T)
        np.save(gt / "mesh_materials.npy", sc.materials.astype(np.uint8))
        lp, ln, lm = lidar_scan(sc.raycaster, p, np.random.default_rng([seed, 5]))
        write_point_cloud_ply(gt / "lidar.ply", lp, ln, {"material": lm})

        S2 = p.site_size / 2
        in_site = (np.abs(V[:, 0]) <= S2) & (np.abs(V[:, 1]) <= S2)
        z_range = [float(np.floor(V[in_site, 2].min() - 1.0)), float(np.ceil(V[in_site, 2].max() + 1.0))]
        by_type: Dict[str, int] = {}
        for b in lay.buildings:
            by_type[b["type"]] = by_type.get(b["type"], 0) + 1
        mat_area = _material_areas(V, T, L, S2)
        meta = {
            "generator": GENERATOR,
            "format_version": FORMAT_VERSION,
            "preset": preset,
            "seed": int(seed),
            "params": dataclasses.asdict(p),
            "units": "m",
            "frame": "colmap",
            "up": [0.0, 0.0, 1.0],
            "crop_polygon": [[-S2, -S2], [S2, -S2], [S2, S2], [-S2, S2]],
            "z_range": z_range,
            "site_size": p.site_size,
            "terrain_extent": extent,
            "image_size": [p.width, p.height],
            "num_cameras": len(plan.w2cs),
            "camera": {"model": "PINHOLE", "width": p.width, "height": p.height,
                       "params": [plan.K[0, 0], plan.K[1, 1], plan.K[0, 2], plan.K[1, 2]]},
            "gsd_m": sparse_info["gsd_m"],
            "sun_direction": SUN.tolist(),
            "materials": {str(k): v for k, v in MATERIALS.items()},
            "stats": {
                "num_buildings": len(lay.buildings),
                "buildings_by_type": dict(sorted(by_type.items())),
                "num_trees": len(lay.trees),
                "num_poles": len(lay.poles),
                "num_overpasses": 1,
                "num_roads": len(lay.roads),
                "num_lots": len(lay.lots),
                "num_triangles": int(len(T)),
                "num_nadir": int(sum(k == "nadir" for k in plan.kinds)),
                "num_oblique": int(sum(k != "nadir" for k in plan.kinds)),
                "num_sparse_points": sparse_info["num_points"],
                "num_sparse_points_track_ge_5": sparse_info["num_track_ge_5"],
                "mean_track_length": sparse_info["mean_track_length"],
                "num_lidar_points": int(len(lp)),
                "min_hit_fraction": float(min(hit_frac)),
                "site_area_by_material_m2": mat_area,
            },
            "sparse": sparse_info,
            "lidar": {"altitude_m": p.lidar_altitude, "scan_angle_deg": p.lidar_scan_deg,
                      "pulse_density_per_line_m2": p.lidar_density, "range_noise_m": p.lidar_noise_m,
                      "returns": "first"},
            "overpass": lay.overpass,
            "buildings": lay.buildings,
            "trees": lay.trees,
            "poles": lay.poles,
            "roads": [dataclasses.asdict(r) for r in lay.roads],
            "cameras": [
                {"name": n, "kind": k, "center": camera_center(w)} for n, k, w in zip(names, plan.kinds, plan.w2cs)
            ],
        }
        (gt / "meta.json").write_text(json.dumps(_r(meta), indent=1))
    return out


def _material_areas(V: np.ndarray, T: np.ndarray, L: np.ndarray, half: float) -> Dict[str, float]:
    tri = V[T]
    cen = tri.mean(1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = (np.abs(cen[:, 0]) <= half) & (np.abs(cen[:, 1]) <= half)
    mat = L & ((1 << MATERIAL_BITS) - 1)
    return {MATERIALS[k]: round(float(area[m & (mat == k)].sum()), 1) for k in MATERIALS}
