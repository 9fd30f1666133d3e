"""The partition stage end to end: COLMAP folder -> `partitions/` (steps 1-5 of docs/method.md's chain).

Stages: load + track filter -> joint features -> regions (structure: seeds, supervoxels, RAG
merge; or a baseline: camera grid / density kd split) -> view assignment + hull masks -> overlap
bands -> outputs.

Frame: everything from the features on is computed in the site frame (:mod:`stars_gs_ns.partition.frame`:
"up" is the track-filtered points' thinnest principal axis on the cameras' side; ``--frame colmap``
keeps COLMAP's z for georeferenced models), so a rotated copy of a model gives the same partition.
Every output stays in COLMAP coordinates (bounds, regions/*.npz, regions.ply, normals; masks are
image space); partitions.json records the frame (``site_frame``, with each region's ``site_bounds``)
and preview.png is drawn top-down in it. Both fields are optional: files without them were
computed with COLMAP's z up, which :func:`partition_frame` returns for them.

Parameters are checked in :meth:`PartitionConfig.__post_init__`, before any work. Each stage is timed; `partitions/` is written into a temporary folder and swapped
in at the end, so a failed run never leaves a half-written or mixed partition behind.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import cv2
import numpy as np
from tqdm import tqdm

from stars_gs_ns.partition import baselines, features, io, rag, supervoxel, view_assignment as views_mod
from stars_gs_ns.partition.frame import SiteFrame
from stars_gs_ns.partition.io import SCHEMA, SCHEMA_VERSION
from stars_gs_ns.partition.normals import parse_source
from stars_gs_ns.partition.preview import write_preview, write_regions_ply
from stars_gs_ns.partition.types import Features, PointSet, Views
from stars_gs_ns.partition.view_assignment import band_neighbours, hull_mask, mask_filename, project_region
from stars_gs_ns.utils.atomic import atomic_output_dir
from stars_gs_ns.utils.fingerprint import colmap_model_sha256, json_sha256



@dataclass
class PartitionConfig:
    method: Literal["structure", "grid", "density"] = "structure"
    tau_track: int = 5
    k_total: int = 12
    """Number of supervoxel seeds (structure) or regions (density)."""
    knn: int = 20
    r_max_fraction: float = 0.005
    """r_max = this x scene diagonal for the feature neighbourhoods."""
    normal_source: str = "view-direction"
    """view-direction | normal-maps:DIR | depth-anything-v2:CHECKPOINT"""
    beta_z: float = 2.0
    merge_angle_deg: float = 10.0
    max_region_fraction: float = 0.25
    """Merge cap (our addition): the RAG merge never makes a region larger than this share of the
    points. Without it the paper's rule joins nearly all of an aerial scene (see rag.py)."""
    keep_roofs_whole: bool = True
    """Our addition: surface pieces (roofs) smaller than max_region_fraction go whole to the region
    holding most of their points, so no border cuts a roof."""
    grid: Tuple[int, int] = (2, 2)
    """m x n cells of the camera-position grid baseline."""
    view_threshold: float = 0.3
    """A view is assigned to a region when this share of the region's points projects into it."""
    band_grow: float = 0.2
    seed: int = 0
    offsite_in_every_region: bool = True
    """Our addition: pixels outside the convex hull of *all* SfM points (e.g. ground beyond the site
    in oblique views) join every region's mask. With hull masks alone no region ever fits them and the
    merged model leaves them empty (several dB of whole-image PSNR on oblique views); the Gaussians
    the regions grow there are split by the merge's ownership rule like any others."""
    frame: Literal["auto", "colmap"] = "auto"
    """Where "up" is. auto: the SfM points' thinnest principal axis, on the cameras' side (any COLMAP
    frame); colmap: COLMAP's z axis (a georeferenced, z-up model)."""

    def __post_init__(self) -> None:
        for msg in config_errors(self):
            raise ValueError(msg)


def config_errors(c: PartitionConfig) -> List[str]:
    """One-line messages for the parameters of ``c`` that are out of range (flag names as on the
    command line); empty when all are valid."""

    def num(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)

    checks = [
        (c.method in ("structure", "grid", "density"), f"--method must be structure, grid or density, got {c.method!r}"),
        (num(c.tau_track) and c.tau_track >= 0, f"--tau-track must be >= 0 (0 or 1 keeps every point), got {c.tau_track}"),
        (num(c.k_total) and int(c.k_total) == c.k_total and c.k_total >= 1, f"--k-total must be an integer >= 1, got {c.k_total}"),
        (num(c.knn) and int(c.knn) == c.knn and c.knn >= 3,
         f"--knn must be an integer >= 3 (a local plane needs 3 points; default 20), got {c.knn}"),
        (num(c.r_max_fraction) and c.r_max_fraction > 0,
         f"--r-max-fraction must be > 0 (a share of the scene diagonal; default 0.005), got {c.r_max_fraction}"),
        (num(c.beta_z) and c.beta_z >= 0, f"--beta-z must be >= 0 (vertical weight; default 2), got {c.beta_z}"),
        (num(c.merge_angle_deg) and 0 <= c.merge_angle_deg <= 90,
         f"--merge-angle-deg must be in [0, 90] degrees, got {c.merge_angle_deg}"),
        (num(c.max_region_fraction) and 0 < c.max_region_fraction <= 1,
         f"--max-region-fraction must be in (0, 1] (1 turns the cap off; default 0.25), got {c.max_region_fraction}"),
        (len(c.grid) == 2 and all(num(g) and int(g) == g and g >= 1 for g in c.grid),
         f"--grid must be two integers >= 1 (cells along x and y), got {tuple(c.grid)}"),
        (num(c.view_threshold) and 0 <= c.view_threshold <= 1,
         f"--view-threshold must be in [0, 1] (a share of the region's points), got {c.view_threshold}"),
        (num(c.band_grow) and c.band_grow >= 0, f"--band-grow must be >= 0 (default 0.2), got {c.band_grow}"),
        (c.frame in ("auto", "colmap"), f"--frame must be auto or colmap, got {c.frame!r}"),
    ]
    out = [msg for ok, msg in checks if not ok]
    try:
        parse_source(c.normal_source)
    except ValueError as err:
        out.append(f"--normal-source: {err}")
    return out


@dataclass
class PartitionResult:
    points: PointSet
    views: Views
    features: Features
    labels: np.ndarray
    region_views: Dict[int, List[int]]
    bands: list
    seeds: np.ndarray
    timings: Dict[str, float] = field(default_factory=dict)
    frame: Optional[SiteFrame] = None
    """The site frame the regions were computed in (points, views and features are in COLMAP's)."""


def fingerprint(model_dir: Path, config: PartitionConfig) -> Dict[str, str]:
    """Hashes of the COLMAP model files and of the parameters (stale-partition detection)."""
    return {"model_sha256": colmap_model_sha256(model_dir), "params_sha256": json_sha256(asdict(config))}


def compute_partition(data_dir: Path, config: PartitionConfig, progress: bool = True,
                      loaded: Optional[Tuple[PointSet, Views]] = None) -> PartitionResult:
    """Run every stage in memory; `write_partition` puts the result on disk.

    `loaded` skips reading the COLMAP model (benchmarks pass synthetic points and views).
    """
    stages = ["load", "features", "regions", "views", "bands"]
    bar = tqdm(total=len(stages), desc="partition", unit="stage", disable=not progress)
    timings: Dict[str, float] = {}

    def tick(name, t0):
        timings[name] = time.perf_counter() - t0
        bar.set_postfix_str(f"{name} {timings[name]:.1f}s")
        bar.update(1)

    try:
        t0 = time.perf_counter()
        if loaded is None:
            points, views = io.load_colmap(Path(data_dir))
            io.check_view_images(Path(data_dir) / "images", views)
        else:
            points, views = loaded
        points = io.filter_by_track(points, config.tau_track)
        if len(points) < max(3 * config.k_total, 20):
            raise ValueError(
                f"only {len(points)} points have track length >= {config.tau_track}; "
                f"lower --tau-track or --k-total (needs >= {max(3 * config.k_total, 20)})"
            )
        colmap_points, colmap_views = points, views
        tick("load", t0)

        t0 = time.perf_counter()
        # from here on: the site frame
        feats, frame, points, views = site_features(points, views, knn=config.knn,
                                                    r_max_fraction=config.r_max_fraction,
                                                    normal_source=config.normal_source,
                                                    images_dir=Path(data_dir) / "images", frame=config.frame)
        tick("features", t0)

        t0 = time.perf_counter()
        seeds = np.zeros(0, np.int64)
        if config.method == "structure":
            seeds = supervoxel.place_seeds(points.xyz, feats.curvature, config.k_total, normals=feats.normal,
                                           lab=feats.lab, seed=config.seed)
            seeds = supervoxel.relocate_seeds(points.xyz, feats.normal, feats.lab, seeds)
            labels = supervoxel.assign_supervoxels(points.xyz, feats.normal, feats.lab, seeds, beta_z=config.beta_z)
            cap = int(np.ceil(config.max_region_fraction * len(points))) if config.max_region_fraction < 1 else None
            labels = rag.merge_supervoxels(points.xyz, feats.normal, labels, angle_deg=config.merge_angle_deg,
                                       max_points=cap)
            if config.keep_roofs_whole:
                segments = rag.surface_segments(points.xyz, feats.normal)
                labels = rag.keep_segments_whole(labels, segments, max_fraction=config.max_region_fraction)
        elif config.method == "grid":
            labels, _ = baselines.grid_partition(points.xyz, views.centers, config.grid[0], config.grid[1])
        elif config.method == "density":
            labels = baselines.density_partition(points.xyz, config.k_total)
        else:
            raise ValueError(f"unknown --method {config.method!r}; choose structure, grid or density")
        labels = rag.relabel_contiguous(labels)
        tick("regions", t0)

        t0 = time.perf_counter()
        region_views = views_mod.assign_views(points, views, labels, threshold=config.view_threshold)
        empty = [r for r, vs in region_views.items() if not vs]
        if empty:
            raise ValueError(
                f"region(s) {empty} got no views at --view-threshold {config.view_threshold}; "
                "lower it or use fewer regions (--k-total)"
            )
        tick("views", t0)

        t0 = time.perf_counter()
        bands = views_mod.overlap_bands(points, labels, grow=config.band_grow)
        tick("bands", t0)
    finally:
        bar.close()
    return PartitionResult(colmap_points, colmap_views, features_to_colmap(feats, frame), labels, region_views, bands,
                           seeds, timings, frame)


def site_features(points: PointSet, views: Views, knn: int = 20, r_max_fraction: float = 0.005,
                  normal_source: str = "view-direction", images_dir: Optional[Path] = None,
                  frame: str = "auto") -> Tuple[Features, SiteFrame, PointSet, Views]:
    """The paper's per-point features (k = ``knn`` within ``r_max_fraction`` x the scene diagonal,
    widened where sparse; robust normals) of track-filtered COLMAP points and views.

    They are computed in the site frame (:func:`estimate_frame` with ``frame``), so they do not
    depend on how the COLMAP model is rotated. Returns (features in the site frame, the frame, the
    points and views in the site frame); :func:`features_to_colmap` turns the features' directions
    back into COLMAP's frame."""
    site = estimate_frame(points, views, frame)
    points, views = site.points_to_site(points), site.views_to_site(views)
    diag = io.scene_diagonal(points.xyz)
    feats = features.joint_features(points, views, k=knn, r_max=r_max_fraction * diag, normal_source=normal_source,
                                    images_dir=images_dir)
    return feats, site, points, views


def seed_point_features(model_dir: Path, point_ids: np.ndarray, knn: int = 20, r_max_fraction: float = 0.005,
                        frame: str = "auto") -> Dict[str, np.ndarray]:
    """The partition's features of the SfM points ``point_ids`` [M] (the seeds of a run, i.e. the
    track-filtered points) in the COLMAP model folder ``model_dir``, computed over exactly those
    points as `stars-gs partition` does with its default view-direction normal prior.

    Returns "normal" [M, 3] (robust normals, COLMAP frame), "planarity" [M] and "curvature" [M], in
    the order of ``point_ids``; ``ValueError`` when an id is not in the model."""
    points, views = io.load_colmap(Path(model_dir), Path(model_dir))
    point_ids = np.asarray(point_ids, np.int64)
    keep = np.isin(points.ids, point_ids)
    if int(keep.sum()) != len(np.unique(point_ids)):
        raise ValueError(f"{len(np.unique(point_ids)) - int(keep.sum())} seed point ids are not in the COLMAP model "
                         f"in {model_dir}; train on the model the seeds came from")
    points = io.subset_points(points, keep)
    feats, site, _, _ = site_features(points, views, knn=knn, r_max_fraction=r_max_fraction, frame=frame)
    feats = features_to_colmap(feats, site)
    rows = np.searchsorted(points.ids, point_ids)  # ids are ascending
    return {"normal": feats.normal[rows], "planarity": feats.planarity[rows], "curvature": feats.curvature[rows]}


def estimate_frame(points: PointSet, views: Views, how: str = "auto") -> SiteFrame:
    """The site frame of a model: :meth:`SiteFrame.estimate` from the points [P] and camera centres
    (``how="auto"``) or COLMAP's axes (``"colmap"``)."""
    if how == "colmap":
        return SiteFrame.identity()
    return SiteFrame.estimate(points.xyz, views.centers)


def features_to_colmap(feats: Features, frame: SiteFrame) -> Features:
    """Features with their direction fields (e3, normal, view_normal [P, 3]) rotated from the site
    frame back to COLMAP's."""
    return replace(feats, e3=frame.directions_to_colmap(feats.e3), normal=frame.directions_to_colmap(feats.normal),
                   view_normal=frame.directions_to_colmap(feats.view_normal))


def partition_frame(doc: dict) -> SiteFrame:
    """The site frame a partitions.json was computed in (COLMAP's axes for files without ``site_frame``)."""
    return SiteFrame.from_dict(doc.get("site_frame"))


def write_partition(result: PartitionResult, data_dir: Path, config: PartitionConfig,
                    out_dir: Optional[Path] = None, progress: bool = True) -> Path:
    """Write partitions.json, masks/, regions/*.npz, regions.ply and preview.png atomically."""
    data_dir = Path(data_dir)
    out_dir = Path(out_dir) if out_dir is not None else data_dir / "partitions"
    with atomic_output_dir(out_dir, lambda d: (d / "partitions.json").exists()) as tmp:
        (tmp / "masks").mkdir()
        (tmp / "regions").mkdir()

        pts, views, feats, labels = result.points, result.views, result.features, result.labels
        frame = result.frame if result.frame is not None else SiteFrame.identity()
        site_xyz = frame.to_site(pts.xyz)
        regions = []
        rids = sorted(result.region_views)
        neighbours = {r: band_neighbours(result.bands, r) for r in rids}
        site_masks: Dict[int, np.ndarray] = {}

        def site_mask(v: int) -> np.ndarray:
            if v not in site_masks:
                uv, _ = project_region(views, v, pts.xyz)
                site_masks[v] = hull_mask(uv, int(views.width[v]), int(views.height[v]))
            return site_masks[v]

        for rid in tqdm(rids, desc="masks", unit="region", disable=not progress):
            idx = np.flatnonzero(labels == rid)
            xyz = pts.xyz[idx]
            normal = feats.normal[idx].mean(0)
            normal = normal / max(np.linalg.norm(normal), 1e-12)
            masks = {}
            for v in result.region_views[rid]:
                uv, _ = project_region(views, v, xyz)
                name = mask_filename(rid, views.names[v])
                mask = hull_mask(uv, int(views.width[v]), int(views.height[v]))
                if config.offsite_in_every_region:
                    mask = np.maximum(mask, 255 - site_mask(v))
                cv2.imwrite(str(tmp / "masks" / name), mask)
                masks[views.names[v]] = f"masks/{name}"
            np.savez_compressed(
                tmp / "regions" / f"region_{rid:03d}.npz",
                point_ids=pts.ids[idx], xyz=xyz, planarity=feats.planarity[idx], curvature=feats.curvature[idx],
                normal=feats.normal[idx],
            )
            seed = [int(pts.ids[s]) for s in result.seeds if labels[s] == rid]
            regions.append({
                "id": int(rid),
                "n_points": int(len(idx)),
                "point_ids": pts.ids[idx].tolist(),
                "bounds": [xyz.min(0).tolist(), xyz.max(0).tolist()],
                "site_bounds": [site_xyz[idx].min(0).tolist(), site_xyz[idx].max(0).tolist()],
                "normal": normal.tolist(),
                "views": [views.names[v] for v in result.region_views[rid]],
                "masks": masks,
                "neighbours": neighbours[rid],
                "seed_point_ids": seed,
                "attributes": f"regions/region_{rid:03d}.npz",
            })
        doc = {
            "schema": SCHEMA,
            "version": SCHEMA_VERSION,
            "frame": "colmap",
            "site_frame": frame.to_dict(),
            "method": config.method,
            "params": asdict(config),
            "fingerprint": fingerprint(io.find_model_dir(data_dir), config),
            "data_dir": str(data_dir.resolve()),
            "n_points": int(len(pts)),
            "images": list(views.names),
            "regions": regions,
            "bands": [
                {"regions": [b.a, b.b], "n_points": int(len(b.point_index)), "point_ids": pts.ids[b.point_index].tolist(),
                 "views": [views.names[v] for v in b.views]}
                for b in result.bands
            ],
        }
        (tmp / "partitions.json").write_text(json.dumps(doc, indent=1))
        write_regions_ply(tmp / "regions.ply", pts.xyz, labels)
        write_preview(tmp / "preview.png", site_xyz, labels, site_xyz[result.seeds] if len(result.seeds) else None,
                      [site_xyz[b.point_index] for b in result.bands], frame.to_site(views.centers),
                      title=f"{config.method} partition", axis_labels=_axis_labels(frame))
    return out_dir


def _axis_labels(frame: SiteFrame) -> Tuple[str, str]:
    return ("x", "y") if frame.method == "colmap" else ("site axis 1", "site axis 2")
