"""View assignment, per-view convex-hull loss masks and overlap bands (step 5 of docs/method.md's chain)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Dict, List, Tuple
from urllib.parse import quote

import cv2
import numpy as np
from scipy.spatial import cKDTree

from stars_gs_ns.partition.types import PointSet, Views


def project_region(views: Views, v: int, xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] of the points of `xyz` [N, 3] that lie in front of view v and inside its frame,
    and the in-frame mask [N]."""
    uv, z = views.project(v, xyz)
    w, h = float(views.width[v]), float(views.height[v])
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return uv[inside], inside


def assign_views(points: PointSet, views: Views, labels: np.ndarray, threshold: float = 0.3,
                 min_points: int = 10) -> Dict[int, List[int]]:
    """Views of each region: those in which at least `threshold` of the region's points project
    into the frame (in front of the camera) and at least `min_points` of them do.

    Args:
        labels: [P] region id per point.
    Returns:
        region id -> sorted list of view indices.
    """
    out: Dict[int, List[int]] = {}
    for rid in np.unique(labels):
        xyz = points.xyz[labels == rid]
        keep = []
        for v in range(len(views)):
            _, inside = project_region(views, v, xyz)
            n_in = int(inside.sum())
            if n_in >= min_points and n_in >= threshold * len(xyz):
                keep.append(v)
        out[int(rid)] = keep
    return out


def mask_filename(region_id: int, image_name: str, max_len: int = 200) -> str:
    """File name of region ``region_id``'s mask of the image ``image_name`` (its COLMAP name, relative to
    the images folder): the whole name, percent-encoded (``cam1/x.png`` -> ``r000_cam1%2Fx.png.png``),
    so distinct images never share a mask, whatever their folders or extensions. Names too long for
    a file system keep their first characters and a hash of the whole name."""
    encoded = quote(image_name, safe="")
    if len(encoded) > max_len:
        digest = hashlib.sha256(image_name.encode()).hexdigest()[:16]
        encoded = f"{encoded[:max_len - 17]}~{digest}"
    return f"r{int(region_id):03d}_{encoded}.png"


def hull_mask(uv: np.ndarray, width: int, height: int, dilate_px: int = 0) -> np.ndarray:
    """Filled convex hull [H, W] uint8 (255 inside) of pixel points `uv` [N, 2] (N >= 1)."""
    mask = np.zeros((height, width), np.uint8)
    if len(uv) == 0:
        return mask
    pts = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
    hull = cv2.convexHull(pts)
    cv2.fillConvexPoly(mask, hull, 255)
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        mask = cv2.dilate(mask, kernel)
    return mask


@dataclass
class Band:
    """Overlap band between regions a < b: points (indices into the PointSet) and co-visible views."""

    a: int
    b: int
    point_index: np.ndarray
    views: List[int]


def region_radius(xyz: np.ndarray) -> float:
    """Half the XY diagonal of a region's bounding box, the scale the 20 % growth refers to."""
    ext = xyz[:, :2].max(0) - xyz[:, :2].min(0)
    return 0.5 * float(np.hypot(*ext))


def overlap_bands(points: PointSet, labels: np.ndarray, grow: float = 0.2, min_band_points: int = 5,
                  min_observations: int = 3) -> List[Band]:
    """Bands between neighbouring regions.

    Each region is grown by `grow` x its radius (`region_radius`); a point of region A belongs to
    band (A, B) when it lies within B's growth distance of B's points, and symmetrically; so the
    band is the intersection of the two grown regions. Regions whose band has fewer than
    `min_band_points` points are not neighbours. Co-visible views: views (from the SfM tracks)
    that observe at least `min_observations` band points.
    """
    rids = [int(r) for r in np.unique(labels)]
    trees, growth, members = {}, {}, {}
    for r in rids:
        members[r] = np.flatnonzero(labels == r)
        trees[r] = cKDTree(points.xyz[members[r]])
        growth[r] = grow * region_radius(points.xyz[members[r]])
    bands: List[Band] = []
    for i, a in enumerate(rids):
        lo_a, hi_a = points.xyz[members[a]].min(0), points.xyz[members[a]].max(0)
        for b in rids[i + 1:]:
            lo_b, hi_b = points.xyz[members[b]].min(0), points.xyz[members[b]].max(0)
            g = max(growth[a], growth[b])
            if np.any(lo_a - g > hi_b) or np.any(lo_b - g > hi_a):
                continue  # bounding boxes too far apart
            da, _ = trees[b].query(points.xyz[members[a]], distance_upper_bound=growth[b] + 1e-12)
            db, _ = trees[a].query(points.xyz[members[b]], distance_upper_bound=growth[a] + 1e-12)
            idx = np.concatenate([members[a][np.isfinite(da)], members[b][np.isfinite(db)]])
            if len(idx) < min_band_points:
                continue
            bands.append(Band(a, b, np.sort(idx), covisible_views(points, idx, min_observations)))
    return bands


def band_neighbours(bands: List[Band], rid: int) -> List[int]:
    """Sorted ids of the regions that share an overlap band with region `rid`."""
    return sorted({b.b for b in bands if b.a == rid} | {b.a for b in bands if b.b == rid})


def covisible_views(points: PointSet, index: np.ndarray, min_observations: int = 3) -> List[int]:
    """Views observing at least `min_observations` of the points `index` in the SfM tracks."""
    vids = points.track_views[points.observation_rows(index)]
    if len(vids) == 0:
        return []
    counts = np.bincount(vids)
    return [int(v) for v in np.flatnonzero(counts >= min_observations)]
