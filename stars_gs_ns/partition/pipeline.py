"""The partition stage end to end: COLMAP folder -> `partitions/` (DESIGN.md steps 1-5, 7).

Stages: load + track filter -> joint features -> regions (structure: seeds, supervoxels, RAG
merge; or a baseline: camera grid / density kd split) -> view assignment + hull masks -> overlap
bands -> outputs. Each stage is timed; `partitions/` is written into a temporary folder and swapped
in at the end, so a failed run never leaves a half-written or mixed partition behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import numpy as np

from stars_gs_ns.partition.types import Features, PointSet, Views

SCHEMA = "stars-gs-partitions"
SCHEMA_VERSION = 1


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


def fingerprint(model_dir: Path, config: PartitionConfig) -> Dict[str, str]:
    """Hashes of the COLMAP model files and of the parameters (stale-partition detection)."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(model_dir)):
        if name.split(".")[0] in ("cameras", "images", "points3D"):
            h.update(name.encode())
            h.update((model_dir / name).read_bytes())
    params = hashlib.sha256(json.dumps(asdict(config), sort_keys=True, default=str).encode()).hexdigest()
    return {"model_sha256": h.hexdigest(), "params_sha256": params}


def compute_partition(data_dir: Path, config: PartitionConfig, progress: bool = True,
                      loaded: Optional[Tuple[PointSet, Views]] = None) -> PartitionResult:
    """Run every stage in memory; `write_partition` puts the result on disk.

    `loaded` skips reading the COLMAP model (benchmarks pass synthetic points and views).
    """
    from tqdm import tqdm

    from stars_gs_ns.partition import baselines, features, io, rag, supervoxel, views as views_mod

    stages = ["load", "features", "regions", "views", "bands"]
    bar = tqdm(total=len(stages), desc="partition", unit="stage", disable=not progress)
    timings: Dict[str, float] = {}

    def tick(name, t0):
        timings[name] = time.perf_counter() - t0
        bar.set_postfix_str(f"{name} {timings[name]:.1f}s")
        bar.update(1)

    try:
        t0 = time.perf_counter()
        points, views = loaded if loaded is not None else io.load_colmap(Path(data_dir))
        points = io.filter_by_track(points, config.tau_track)
        if len(points) < max(3 * config.k_total, 20):
            raise ValueError(
                f"only {len(points)} points have track length >= {config.tau_track}; "
                f"lower --tau-track or --k-total (needs >= {max(3 * config.k_total, 20)})"
            )
        tick("load", t0)

        t0 = time.perf_counter()
        diag = io.scene_diagonal(points.xyz)
        feats = features.joint_features(points, views, k=config.knn, r_max=config.r_max_fraction * diag,
                                        normal_source=config.normal_source, images_dir=Path(data_dir) / "images")
        tick("features", t0)

        t0 = time.perf_counter()
        seeds = np.zeros(0, np.int64)
        if config.method == "structure":
            seeds = supervoxel.place_seeds(points.xyz, feats.curvature, config.k_total, normals=feats.normal,
                                           lab=feats.lab, seed=config.seed)
            seeds = supervoxel.relocate_seeds(points.xyz, feats.normal, feats.lab, seeds)
            labels = supervoxel.assign_supervoxels(points.xyz, feats.normal, feats.lab, seeds, beta_z=config.beta_z)
            cap = int(np.ceil(config.max_region_fraction * len(points))) if config.max_region_fraction < 1 else None
            labels = rag.merge_regions(points.xyz, feats.normal, labels, angle_deg=config.merge_angle_deg,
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
    return PartitionResult(points, views, feats, labels, region_views, bands, seeds, timings)


def write_partition(result: PartitionResult, data_dir: Path, config: PartitionConfig,
                    out_dir: Optional[Path] = None, progress: bool = True) -> Path:
    """Write partitions.json, masks/, regions/*.npz, regions.ply and preview.png atomically."""
    import cv2
    from tqdm import tqdm

    from stars_gs_ns.partition import io
    from stars_gs_ns.partition.preview import write_preview, write_regions_ply
    from stars_gs_ns.partition.views import band_neighbours, hull_mask, project_region
    from stars_gs_ns.utils.atomic import atomic_output_dir

    data_dir = Path(data_dir)
    out_dir = Path(out_dir) if out_dir is not None else data_dir / "partitions"
    with atomic_output_dir(out_dir, lambda d: (d / "partitions.json").exists()) as tmp:
        (tmp / "masks").mkdir()
        (tmp / "regions").mkdir()

        pts, views, feats, labels = result.points, result.views, result.features, result.labels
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
                name = f"r{rid:03d}_{Path(views.names[v]).stem}.png"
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
            "method": config.method,
            "params": asdict(config),
            "fingerprint": fingerprint(io.find_model_dir(data_dir), config),
            "n_points": int(len(pts)),
            "regions": regions,
            "bands": [
                {"regions": [b.a, b.b], "n_points": int(len(b.point_index)), "point_ids": pts.ids[b.point_index].tolist(),
                 "views": [views.names[v] for v in b.views]}
                for b in result.bands
            ],
        }
        (tmp / "partitions.json").write_text(json.dumps(doc, indent=1))
        write_regions_ply(tmp / "regions.ply", pts.xyz, labels)
        write_preview(tmp / "preview.png", pts.xyz, labels, pts.xyz[result.seeds] if len(result.seeds) else None,
                      [pts.xyz[b.point_index] for b in result.bands], views.centers, title=f"{config.method} partition")
    return out_dir


def load_partition(path: Path) -> dict:
    """Read partitions.json, refusing other schemas/versions with the fix in the message."""
    path = Path(path)
    if path.is_dir():
        path = path / "partitions.json"
    doc = json.loads(path.read_text())
    if doc.get("schema") != SCHEMA or doc.get("version") != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema {doc.get('schema')!r} v{doc.get('version')} is not {SCHEMA!r} v{SCHEMA_VERSION}; "
            "re-run `stars-gs partition` to regenerate it"
        )
    return doc
