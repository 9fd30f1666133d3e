"""Geometric evaluation of a surface against a reference point cloud (CityGaussianV2 protocol).

Aerial reconstructions are judged by how well a surface mesh agrees with a LiDAR-like reference
cloud, using the Tanks-and-Temples style scores that CityGaussianV2 reports:

* **Precision** -- share of (sampled) mesh points that lie within ``tau`` of the reference
  (is what the mesh shows really there?);
* **Recall** -- share of reference points that lie within ``tau`` of the mesh
  (is everything that is there shown by the mesh?);
* **F1** -- their harmonic mean (0 when both are 0).

Protocol implemented by :func:`evaluate_geometry`:

1. ``tau`` = 1.5 x mean nearest-neighbour spacing of the reference (:func:`estimate_tau`) unless given;
2. the mesh is sampled evenly over its surface (:func:`sample_mesh`; skipped when points are given).
   The default count is set by area, not by tessellation: :data:`SAMPLES_PER_TAU2` (64) samples per
   ``tau^2`` of the mesh area that can reach the crop region (16 per ``(tau/2)^2`` downsampling
   cell, so nearly every voxel the surface crosses gets a sample and the scores no longer change
   with the sample count), at most ``max_samples`` (a warning says when the cap applies). Samples
   are drawn in chunks that are cropped and downsampled as they come, so memory follows the
   downsampled cloud, not the sample count;
3. both clouds are cropped to the common region: the given XY polygon (and z range) or, when no
   polygon is given, the XY footprint of the reference (:func:`reference_footprint`);
4. both clouds are voxel-downsampled at ``tau / 2`` (:func:`voxel_downsample`, one grid anchored at
   the cropped reference's minimum corner) so that density differences do not bias the shares;
5. optional point-to-point ICP (open3d) aligns the mesh points to the reference;
6. nearest-neighbour distances both ways (scipy ``cKDTree``, all cores) give precision and recall.

Crop / footprint rule (when no polygon is given)
------------------------------------------------
The footprint is a *rasterised concave hull* of the reference in XY: the XY plane is cut into square
cells of side ``alpha`` (default ``2 * tau``); a cell belongs to the footprint when it holds at least
one reference point, and the occupancy mask is morphologically closed (one 3x3 dilation + erosion)
to bridge single-cell gaps. Concave outlines (L-shaped blocks, coast lines) are kept, unlike a
convex hull, and enclosed holes wider than about ``alpha`` (water, LiDAR shadows) stay *outside*,
so the mesh is neither rewarded nor penalised where the reference has no data. A point is inside
when its XY cell is in the mask. For very large extents the cell is enlarged so the mask has at
most ``max_cells`` cells (the chosen cell is stored on the :class:`Footprint`). Every reference
point lies in its own footprint, so this crop only removes mesh geometry.

Per-class scores (:func:`split_by_class`)
-----------------------------------------
When the reference points carry a material id (the generated scenes' ``gt/lidar.ply`` property
``material``; names in ``gt/meta.json`` ``"materials"``), the scores are also split by class. A
material name maps to a class by :func:`material_class`; for the generator's materials:

* ``roof``: roof_flat, roof_tiles, roof_dome;
* ``facade``: facade;
* ``ground``: road, pavement (sidewalks), grass, bare_soil (fields, empty lots): the terrain;
* ``tree``: tree_canopy, tree_trunk;
* ``other``: metal (poles, rooftop units), concrete (the overpass), and any unknown name.

Recall of a class: its (cropped, downsampled) reference points within ``tau`` of the mesh.
Precision of a class: the mesh samples whose nearest reference point is of that class, within
``tau``. The per-class counts add up to the overall ones.

This module is pure numpy / scipy / open3d / matplotlib (no nerfstudio), so it can run anywhere.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.path import Path as MplPath
from scipy import ndimage
from scipy.spatial import cKDTree

from stars_gs_ns.partition.features import covariance_features
from stars_gs_ns.utils.atomic import atomic_file

try:  # optional: exact polygon crops; matplotlib's point-in-polygon test otherwise
    import shapely
except ImportError:
    shapely = None

__all__ = [
    "CLASSES",
    "DISTANCE_QUANTILES",
    "Footprint",
    "GeometryResult",
    "SAMPLES_PER_TAU2",
    "SCORING_VERSION",
    "crop_points",
    "estimate_tau",
    "evaluate_geometry",
    "material_class",
    "point_classes",
    "reference_footprint",
    "sample_mesh",
    "save_result_json",
    "split_by_class",
    "voxel_downsample",
    "write_report_png",
]

ArrayLike = Union[np.ndarray, Sequence]

SCORING_VERSION = 2
"""Bumped whenever the scores of one mesh change (2: area-density sampling, one voxel grid for both
clouds, per-class scores); stored in ``geometry.json`` and part of the benchmark's scoring key."""

SAMPLES_PER_TAU2 = 64.0
"""Default mesh samples per ``tau^2`` of surface area: 16 per ``(tau/2)^2`` downsampling cell."""

MAX_SAMPLES = 200_000_000
"""Default cap of the area-density sample count (time, not memory: samples are streamed)."""

SAMPLE_CHUNK = 2_000_000
"""Samples drawn, cropped and downsampled at a time."""

DISTANCE_QUANTILES = (50, 90, 95)
"""Percentiles of the scored distances that :meth:`GeometryResult.distance_quantiles` reports."""

CLASSES = ("roof", "facade", "ground", "tree", "other")
"""The classes of :func:`split_by_class`, in table order."""


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _as_points(points: ArrayLike, name: str = "points", drop_nonfinite: bool = True) -> np.ndarray:
    """``points`` as a float64 ``[N, 3]`` array; rows with NaN / inf are dropped when asked."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        if pts.size == 0:
            return np.zeros((0, 3), dtype=np.float64)
        raise ValueError(f"{name} must be an [N, 3] array of xyz coordinates, got shape {pts.shape}")
    pts = pts[:, :3]
    if drop_nonfinite:
        ok = np.isfinite(pts).all(axis=1)
        if not ok.all():
            pts = pts[ok]
    return np.ascontiguousarray(pts)


def _kdtree(points: np.ndarray) -> cKDTree:
    # balanced_tree=False / compact_nodes=False: several times faster to build on millions of
    # points, queries are as fast.
    return cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=False)


def _nn_distance(queries: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``[Q]`` distance of each query point ``[Q, 3]`` to its nearest target ``[T, 3]`` (inf if T == 0)."""
    return _nn_query(queries, targets)[0]


def _nn_query(queries: np.ndarray, targets: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``([Q] distance, [Q] index)`` of each query's nearest target (inf / -1 if T == 0)."""
    if len(queries) == 0:
        return np.zeros(0, dtype=np.float64), np.zeros(0, dtype=np.int64)
    if len(targets) == 0:
        return np.full(len(queries), np.inf), np.full(len(queries), -1, dtype=np.int64)
    dist, idx = _kdtree(targets).query(queries, k=1, workers=-1)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# sampling, tau, downsampling
# --------------------------------------------------------------------------------------------


def _mesh_arrays(vertices: ArrayLike, faces: ArrayLike) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated ``(vertices [V, 3] float64, faces [F, 3] int64, areas [F])``."""
    verts = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices must be [V, 3], got shape {verts.shape}")
    if tris.size == 0:
        raise ValueError("the mesh has no faces; pass the points directly or export a mesh with triangles")
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ValueError(f"faces must be [F, 3] triangle indices, got shape {tris.shape}")
    tris = tris.astype(np.int64, copy=False)
    if tris.min() < 0 or tris.max() >= len(verts):
        raise ValueError("faces index vertices that do not exist; the mesh file is corrupt")
    areas = np.empty(len(tris))
    step = 1_000_000  # bounded temporaries on meshes of tens of millions of faces
    for s in range(0, len(tris), step):
        t = tris[s:s + step]
        a = verts[t[:, 0]]
        areas[s:s + step] = 0.5 * np.linalg.norm(np.cross(verts[t[:, 1]] - a, verts[t[:, 2]] - a), axis=1)
    bad_vertex = ~np.isfinite(verts).all(axis=1)
    if bad_vertex.any():
        bad_faces = int(bad_vertex[tris].any(axis=1).sum())
        warnings.warn(f"the mesh has {int(bad_vertex.sum()):,} vertices with NaN / inf coordinates; "
                      f"{bad_faces:,} of {len(tris):,} faces use them and are left out of the sampling "
                      "(precision and recall are over the rest)", RuntimeWarning, stacklevel=3)
    areas[~np.isfinite(areas)] = 0.0
    return verts, tris, areas


def _face_counts(areas: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``[F]`` stratified sample count per face: ``floor(n a_i / A)`` plus the remainder drawn by
    the fractional parts."""
    total = float(areas.sum())
    expected = areas * (n / total)
    counts = np.floor(expected).astype(np.int64)
    remainder = n - int(counts.sum())
    if remainder > 0:
        frac = expected - counts
        # `remainder` < F distinct triangles, chosen by their fractional parts
        extra = rng.choice(len(areas), size=remainder, replace=False, p=frac / frac.sum())
        counts[extra] += 1
    return counts


def _iter_samples(verts: np.ndarray, tris: np.ndarray, counts: np.ndarray, rng: np.random.Generator,
                  chunk: int = SAMPLE_CHUNK):
    """Yield ``[m, 3]`` samples, about ``chunk`` at a time (whole faces per chunk), uniform inside
    each face (the ``sqrt`` barycentric rule), ``counts[i]`` on face ``i``."""
    ends = np.cumsum(counts)
    n = int(ends[-1]) if len(ends) else 0
    start_face, done = 0, 0
    while done < n:
        stop_face = int(np.searchsorted(ends, done + max(int(chunk), 1), side="left")) + 1
        stop_face = min(stop_face, len(tris))
        face_idx = start_face + np.repeat(np.arange(stop_face - start_face), counts[start_face:stop_face])
        m = len(face_idx)
        t = tris[face_idx]
        r1 = np.sqrt(rng.random(m))
        r2 = rng.random(m)
        wb = r1 * (1.0 - r2)
        wc = r1 * r2
        wa = 1.0 - r1
        yield wa[:, None] * verts[t[:, 0]] + wb[:, None] * verts[t[:, 1]] + wc[:, None] * verts[t[:, 2]]
        done += m
        start_face = stop_face


def sample_mesh(
    vertices: ArrayLike, faces: ArrayLike, n_points: Optional[int] = None, seed: int = 0,
    *, density: Optional[float] = None,
) -> np.ndarray:
    """Sample points evenly over the surface of a triangle mesh.

    Args:
        vertices: ``[V, 3]`` vertex positions.
        faces: ``[F, 3]`` integer vertex indices per triangle.
        n_points: number of samples ``n``; default ``V + F`` (or from ``density``).
        seed: seed of the random generator; the same inputs and seed give identical samples.
        density: samples per unit of area (``n = round(density * area)``), used when ``n_points``
            is None; independent of the tessellation, unlike ``V + F``.

    Returns:
        ``[n, 3]`` float64 points on the surface.

    Each triangle receives a share of the samples proportional to its area (stratified: triangle
    ``i`` gets ``floor(n * a_i / A)`` samples, the remaining few are drawn with probability
    proportional to the fractional parts), and samples are uniform inside each triangle (the
    ``sqrt`` barycentric rule). Degenerate (zero-area) triangles get none.
    """
    verts, tris, areas = _mesh_arrays(vertices, faces)
    if n_points is not None:
        n = int(n_points)
    elif density is not None:
        n = int(round(float(density) * float(areas.sum())))
    else:
        n = int(len(verts) + len(tris))
    if n < 0:
        raise ValueError(f"n_points must be >= 0, got {n}")
    if not float(areas.sum()) > 0.0:
        raise ValueError("the mesh has zero surface area (all triangles degenerate); check the mesh file")
    rng = np.random.default_rng(seed)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float64)
    counts = _face_counts(areas, n, rng)
    parts = list(_iter_samples(verts, tris, counts, rng))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of ``x`` (uint64) so that two zero bits follow each (Morton helper)."""
    x = x & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


def voxel_downsample(
    points: ArrayLike, voxel: float, anchor: Optional[ArrayLike] = None, return_index: bool = False
) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
    """Keep one point per occupied voxel.

    Args:
        points: ``[N, 3]`` points.
        voxel: voxel edge length (> 0), same units as the points.
        anchor: ``[3]`` a corner of the voxel grid (any point of the lattice); default the minimum
            corner of ``points``. Clouds downsampled with one anchor share one grid, so
            downsampling chunks and then their concatenation gives the same points as
            downsampling everything at once.
        return_index: also return the ``[M]`` indices of the kept points in ``points`` (after
            non-finite rows are dropped).

    Returns:
        ``[M, 3]`` points, ``M <= N``: for each voxel, its first point in input order (an actual
        input point, not a centroid, so samples stay on the surface). Deterministic. The output is
        ordered along the Z-order (Morton) curve of the voxels when the occupied grid has at most
        2^21 voxels per axis (row-major otherwise): spatially coherent order makes the KD-tree
        queries that follow several times faster than on randomly ordered points.
    """
    pts = _as_points(points)
    voxel = float(voxel)
    if not (voxel > 0.0 and math.isfinite(voxel)):
        raise ValueError(f"voxel size must be a positive number, got {voxel}")
    if len(pts) <= 1:
        first = np.arange(len(pts))
        return (pts.copy(), first) if return_index else pts.copy()
    origin = pts.min(axis=0) if anchor is None else np.asarray(anchor, dtype=np.float64).reshape(3)
    idx = np.floor((pts - origin) / voxel).astype(np.int64)
    if anchor is not None:
        idx -= idx.min(axis=0)
    dims = idx.max(axis=0) + 1
    if int(dims.max()) <= 1 << 21:
        u = idx.astype(np.uint64)
        key = _spread_bits(u[:, 0]) | (_spread_bits(u[:, 1]) << np.uint64(1)) | (_spread_bits(u[:, 2]) << np.uint64(2))
        _, first = np.unique(key, return_index=True)
    elif float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
        _, first = np.unique(key, return_index=True)
    else:  # astronomically fine grid: fall back to row-wise unique
        _, first = np.unique(idx, axis=0, return_index=True)
    return (pts[first], first) if return_index else pts[first]


def estimate_tau(
    reference: ArrayLike,
    downsample_voxel: Optional[float] = None,
    factor: float = 1.5,
    max_queries: int = 200_000,
    seed: int = 0,
    statistic: str = "mean",
) -> float:
    """Distance threshold ``tau`` = ``factor`` (1.5) x mean nearest-neighbour distance of the reference.

    Args:
        reference: ``[R, 3]`` reference points.
        downsample_voxel: voxel-downsample the reference at this size first (None: use as is).
        factor: multiplier of the mean spacing (1.5 in the protocol).
        max_queries: above this many points the mean is taken over a seeded random subset of
            ``max_queries`` query points (the KD-tree still holds every point), which keeps the
            estimate unbiased and the cost bounded on tens of millions of points.
        seed: seed of that subset.
        statistic: "mean" (the protocol) or "median" of the nearest-neighbour distances (with
            ``factor`` 1: the reference's typical point spacing, robust to sparse strips).

    Returns:
        ``tau`` as a float. Exactly coincident points (zero NN distance, e.g. duplicated LiDAR
        returns) are left out of the mean so they do not shrink ``tau``.
    """
    if statistic not in ("mean", "median"):
        raise ValueError(f"statistic must be 'mean' or 'median', got {statistic!r}")
    pts = _as_points(reference, "reference")
    if downsample_voxel is not None:
        pts = voxel_downsample(pts, downsample_voxel)
    if len(pts) < 2:
        raise ValueError("cannot estimate tau from fewer than 2 reference points; pass tau explicitly")
    queries = pts
    if max_queries and len(pts) > max_queries:
        sel = np.random.default_rng(seed).choice(len(pts), size=int(max_queries), replace=False)
        queries = pts[np.sort(sel)]
    dist, _ = _kdtree(pts).query(queries, k=2, workers=-1)
    nn = dist[:, 1]
    nn = nn[np.isfinite(nn) & (nn > 0)]
    if len(nn) == 0:
        raise ValueError("all reference points coincide, tau cannot be estimated; pass tau explicitly")
    return float(factor * (nn.mean() if statistic == "mean" else np.median(nn)))


# --------------------------------------------------------------------------------------------
# cropping
# --------------------------------------------------------------------------------------------


@dataclass
class Footprint:
    """Rasterised XY footprint of a point cloud (a concave hull at resolution ``cell``).

    Attributes:
        origin: ``[2]`` XY of the lower-left corner of cell ``(0, 0)``.
        cell: cell edge length.
        mask: ``[W, H]`` bool occupancy; ``mask[i, j]`` covers
            ``x in [origin_x + i*cell, origin_x + (i+1)*cell)``, ``y`` likewise with ``j``.
    """

    origin: np.ndarray
    cell: float
    mask: np.ndarray

    def contains(self, xy: ArrayLike) -> np.ndarray:
        """``[N]`` bool: whether each XY (``[N, 2]``, or ``[N, 3]`` -- z ignored) is inside."""
        xy = np.asarray(xy, dtype=np.float64)
        if len(xy) == 0:
            return np.zeros(0, dtype=bool)
        ij = np.floor((xy[:, :2] - self.origin) / self.cell)
        w, h = self.mask.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        out = np.zeros(len(xy), dtype=bool)
        ii = ij[ok].astype(np.int64)
        out[ok] = self.mask[ii[:, 0], ii[:, 1]]
        return out

    @property
    def area(self) -> float:
        """Area covered by the footprint (number of cells x cell^2)."""
        return float(self.mask.sum()) * self.cell**2

    @property
    def extent(self) -> Tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the raster."""
        w, h = self.mask.shape
        x0, y0 = float(self.origin[0]), float(self.origin[1])
        return x0, x0 + w * self.cell, y0, y0 + h * self.cell


def reference_footprint(
    reference: ArrayLike,
    alpha: Optional[float] = None,
    tau: Optional[float] = None,
    closing: int = 1,
    max_cells: int = 20_000_000,
) -> Footprint:
    """XY footprint of the reference: occupied cells of side ``alpha``, closed by ``closing`` cells.

    Args:
        reference: ``[R, 3]`` (or ``[R, 2]``) reference points.
        alpha: cell size; gaps in the reference wider than about ``alpha`` stay outside.
            Default ``2 * tau`` (``tau`` estimated from the reference when not given).
        tau: the evaluation threshold, only used for the default ``alpha``.
        closing: iterations of the 3x3 morphological closing (0: raw occupancy).
        max_cells: the cell is enlarged, if needed, so the raster has at most this many cells.

    Returns:
        a :class:`Footprint`; see the module docstring for the rule.
    """
    pts = np.asarray(reference, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2 or len(pts) == 0:
        raise ValueError("the reference is empty; a footprint needs reference points")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise ValueError("the reference has no finite points; a footprint needs reference points")
    xy = pts[:, :2]
    if alpha is None:
        if tau is None:
            full = pts if pts.shape[1] >= 3 else np.c_[xy, np.zeros(len(xy))]
            tau = estimate_tau(full)
        alpha = 2.0 * float(tau)
    cell = float(alpha)
    if not (cell > 0.0 and math.isfinite(cell)):
        raise ValueError(f"footprint cell size must be positive, got {cell}")
    pad = int(closing) + 1
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = np.maximum(hi - lo, 0.0)
    n_cells = float(np.prod(span / cell + 2 * pad + 1))
    if n_cells > max_cells:
        cell *= math.sqrt(n_cells / max_cells) * 1.01
    origin = lo - pad * cell
    ij = np.floor((xy - origin) / cell).astype(np.int64)
    shape = tuple(int(s) for s in ij.max(axis=0) + pad + 1)
    mask = np.zeros(shape, dtype=bool)
    mask[ij[:, 0], ij[:, 1]] = True
    if closing > 0:
        mask = ndimage.binary_closing(mask, structure=np.ones((3, 3), bool), iterations=int(closing))
        mask[ij[:, 0], ij[:, 1]] = True  # closing never removes occupied cells, but be explicit
    return Footprint(origin=origin, cell=cell, mask=mask)


def crop_points(
    points: ArrayLike,
    polygon_xy: Union[ArrayLike, Footprint, None] = None,
    z_range: Optional[Tuple[float, float]] = None,
) -> np.ndarray:
    """``[N]`` bool mask of the points inside the XY region and the z range.

    Args:
        points: ``[N, 3]`` points.
        polygon_xy: ``[K, 2]`` polygon vertices (closed implicitly, K >= 3; points on the boundary
            count as inside), a :class:`Footprint`, or None (no XY limit).
        z_range: ``(zmin, zmax)`` inclusive, or None (no z limit).

    Point-in-polygon uses shapely's vectorised ``intersects_xy`` when shapely is installed and
    ``matplotlib.path.Path.contains_points`` otherwise.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    mask = np.ones(len(pts), dtype=bool)
    if z_range is not None:
        zmin, zmax = float(z_range[0]), float(z_range[1])
        if zmin > zmax:
            raise ValueError(f"z_range must be (zmin, zmax) with zmin <= zmax, got {tuple(z_range)}")
        mask &= (pts[:, 2] >= zmin) & (pts[:, 2] <= zmax)
    if polygon_xy is None:
        return mask
    if isinstance(polygon_xy, Footprint):
        mask[mask] = polygon_xy.contains(pts[mask, :2])
        return mask
    poly = np.asarray(polygon_xy, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise ValueError(f"crop polygon must be [K, 2] finite XY vertices with K >= 3, got shape {poly.shape}")
    sub = pts[mask]
    if shapely is not None:
        geom = shapely.Polygon(poly)
        if not geom.is_valid:
            geom = shapely.make_valid(geom)
        shapely.prepare(geom)
        inside = shapely.intersects_xy(geom, sub[:, 0], sub[:, 1])
    else:
        # a tiny positive radius makes boundary points count as inside for CCW polygons
        path = MplPath(poly, closed=False)
        scale = float(np.abs(poly).max()) or 1.0
        inside = path.contains_points(sub[:, :2], radius=1e-9 * scale) | path.contains_points(
            sub[:, :2], radius=-1e-9 * scale
        )
    mask[mask] = np.asarray(inside, dtype=bool)
    return mask


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------


@dataclass
class GeometryResult:
    """Scores and the per-point data behind them.

    ``mesh_points`` ``[M, 3]`` / ``mesh_dist`` ``[M]``: the evaluated (cropped, downsampled,
    ICP-aligned if asked) mesh samples and their distance to the nearest reference point;
    ``reference_points`` ``[R, 3]`` / ``reference_dist`` ``[R]``: likewise for the reference.
    ``precision = mean(mesh_dist <= tau)``, ``recall = mean(reference_dist <= tau)``.
    """

    precision: float
    recall: float
    f1: float
    tau: float
    n_mesh: int
    n_reference: int
    mesh_points: np.ndarray
    mesh_dist: np.ndarray
    reference_points: np.ndarray
    reference_dist: np.ndarray
    n_mesh_input: int = 0
    n_reference_input: int = 0
    n_mesh_cropped: int = 0
    n_reference_cropped: int = 0
    tau_estimated: bool = False
    crop: str = "footprint"
    """'polygon' (a given polygon), 'footprint' (reference footprint) or 'none'."""
    crop_polygon: Optional[np.ndarray] = None
    footprint: Optional[Footprint] = None
    z_range: Optional[Tuple[float, float]] = None
    voxel: float = 0.0
    icp: bool = False
    transform: Optional[np.ndarray] = None
    """``[4, 4]`` rigid transform applied to the mesh points by ICP (None without ICP)."""
    seed: int = 0
    seconds: Dict[str, float] = field(default_factory=dict)
    by_planarity: Optional[Dict[str, Dict[str, float]]] = None
    """Filled by :func:`split_by_planarity` when asked for (``eval geometry --split-by-planarity``)."""
    mesh_nearest: Optional[np.ndarray] = None
    """``[M]`` index into ``reference_points`` of each mesh point's nearest reference point."""
    reference_labels: Optional[np.ndarray] = None
    """``[R]`` material id of each scored reference point (None when the reference has none)."""
    material_names: Optional[Dict[int, str]] = None
    """Material id -> name for ``reference_labels`` (e.g. ``gt/meta.json`` ``"materials"``)."""
    by_class: Optional[Dict[str, Any]] = None
    """Filled by :func:`split_by_class` (``eval geometry`` does when the reference has materials)."""
    sampling: Dict[str, Any] = field(default_factory=dict)
    """How the mesh was sampled: mode ('density' | 'count' | 'points'), samples, area, capped."""

    def distance_quantiles(self, quantiles: Sequence[int] = DISTANCE_QUANTILES) -> Dict[str, Optional[float]]:
        """``mesh_to_ref_pQ`` / ``ref_to_mesh_pQ``: percentiles of the scored distances both ways
        (precision's and recall's distances): a far tail of mesh_to_ref shows floaters and thick
        surfaces, one of ref_to_mesh shows holes."""
        out: Dict[str, Optional[float]] = {}
        for name, d in (("mesh_to_ref", self.mesh_dist), ("ref_to_mesh", self.reference_dist)):
            d = np.asarray(d)[np.isfinite(d)]
            values = np.percentile(d, list(quantiles)) if len(d) else [None] * len(quantiles)
            out.update({f"{name}_p{q}": None if v is None else float(v) for q, v in zip(quantiles, values)})
        return out

    def to_dict(self) -> Dict[str, Any]:
        """JSON-ready summary (scalars, crop and distance statistics; no per-point arrays)."""

        def stats(d: np.ndarray) -> Dict[str, Optional[float]]:
            d = d[np.isfinite(d)]
            if len(d) == 0:
                return {"mean": None, "median": None, "p90": None, "p95": None}
            p90, p95 = np.percentile(d, [90, 95])
            return {"mean": float(d.mean()), "median": float(np.median(d)), "p90": float(p90), "p95": float(p95)}

        return {
            "precision": float(self.precision),
            "recall": float(self.recall),
            "f1": float(self.f1),
            "tau": float(self.tau),
            "tau_estimated": bool(self.tau_estimated),
            "n_mesh": int(self.n_mesh),
            "n_reference": int(self.n_reference),
            "n_mesh_input": int(self.n_mesh_input),
            "n_reference_input": int(self.n_reference_input),
            "n_mesh_cropped": int(self.n_mesh_cropped),
            "n_reference_cropped": int(self.n_reference_cropped),
            "voxel": float(self.voxel),
            "crop": self.crop,
            "crop_polygon": None if self.crop_polygon is None else np.asarray(self.crop_polygon).tolist(),
            "footprint_cell": None if self.footprint is None else float(self.footprint.cell),
            "footprint_area": None if self.footprint is None else self.footprint.area,
            "z_range": None if self.z_range is None else [float(v) for v in self.z_range],
            "accuracy": stats(self.mesh_dist),
            "completeness": stats(self.reference_dist),
            "icp": bool(self.icp),
            "transform": None if self.transform is None else np.asarray(self.transform).tolist(),
            "seed": int(self.seed),
            "sampling": self.sampling,
            "scoring_version": SCORING_VERSION,
            "seconds": {k: round(float(v), 3) for k, v in self.seconds.items()},
            "by_planarity": self.by_planarity,
            "by_class": self.by_class,
        }


def _mesh_input(mesh: Any) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
    """``[N, 3]`` points, or ``(vertices, faces)`` of a mesh (pair, trimesh, open3d mesh)."""
    if isinstance(mesh, np.ndarray):
        return _as_points(mesh, "mesh points")
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        return mesh[0], mesh[1]
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):  # trimesh.Trimesh
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):  # open3d TriangleMesh
        return np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if hasattr(mesh, "points"):  # open3d PointCloud
        return _as_points(np.asarray(mesh.points), "mesh points")
    return _as_points(mesh, "mesh points")


def _region_box(region: Union[np.ndarray, Footprint, None],
                z_range: Optional[Tuple[float, float]]) -> Tuple[np.ndarray, np.ndarray]:
    """``(lo [3], hi [3])`` bounding box of the crop region (infinite where unbounded)."""
    lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
    if isinstance(region, Footprint):
        x0, x1, y0, y1 = region.extent
        lo[:2], hi[:2] = (x0, y0), (x1, y1)
    elif region is not None:
        lo[:2], hi[:2] = region.min(axis=0), region.max(axis=0)
    if z_range is not None:
        lo[2], hi[2] = z_range
    return lo, hi


def _icp(source: np.ndarray, target: np.ndarray, max_distance: float, iterations: int = 50) -> np.ndarray:
    """``[4, 4]`` point-to-point ICP transform (open3d) taking ``source`` ``[N, 3]`` onto ``target``."""
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    reg = o3d.pipelines.registration.registration_icp(
        src,
        dst,
        max_distance,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    return np.asarray(reg.transformation, dtype=np.float64)


def evaluate_geometry(
    mesh_points_or_mesh: Any,
    reference: ArrayLike,
    tau: Optional[float] = None,
    crop_polygon: Optional[ArrayLike] = None,
    z_range: Optional[Tuple[float, float]] = None,
    icp: bool = False,
    seed: int = 0,
    *,
    n_samples: Optional[int] = None,
    sample_density: float = SAMPLES_PER_TAU2,
    max_samples: int = MAX_SAMPLES,
    use_footprint: bool = True,
    footprint_alpha: Optional[float] = None,
    downsample: bool = True,
    icp_max_distance: Optional[float] = None,
    reference_voxel: Optional[float] = None,
    reference_labels: Optional[ArrayLike] = None,
    material_names: Optional[Dict[int, str]] = None,
) -> GeometryResult:
    """Precision / Recall / F1 of a surface against a reference cloud (see the module docstring).

    Args:
        mesh_points_or_mesh: ``[N, 3]`` points, a ``(vertices [V, 3], faces [F, 3])`` pair, a
            ``trimesh.Trimesh`` or an open3d ``TriangleMesh`` / ``PointCloud``. Meshes are sampled
            with :func:`sample_mesh`.
        reference: ``[R, 3]`` reference points (LiDAR-like).
        tau: distance threshold; default :func:`estimate_tau` of the reference.
        crop_polygon: ``[K, 2]`` XY polygon of the evaluated region; None: the reference footprint
            (:func:`reference_footprint`, cell ``footprint_alpha``, default ``2 * tau``) unless
            ``use_footprint`` is False (then no XY crop).
        z_range: ``(zmin, zmax)`` applied on top of the XY crop, or None.
        icp: align the mesh points to the reference with point-to-point ICP (open3d, max
            correspondence distance ``icp_max_distance``, default ``3 * tau``) before scoring.
        seed: seed of the mesh sampling.
        n_samples: explicit number of samples over the whole mesh. Default (None): by area,
            ``sample_density`` samples per ``tau^2`` of the faces whose bounding box meets the
            crop region's, at most ``max_samples`` (with a warning).
        downsample: voxel-downsample both clouds at ``tau / 2`` (protocol default True).
        reference_labels: ``[R]`` integer material id per reference point (row-aligned with
            ``reference``); kept through crop and downsampling for :func:`split_by_class`.
        material_names: id -> name of those materials (stored on the result).

    Returns:
        a :class:`GeometryResult`.

    Raises:
        ValueError (one line) when an input is empty or nothing is left after cropping.
    """
    seconds: Dict[str, float] = {}
    t0 = t = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        seconds[name] = seconds.get(name, 0.0) + now - t
        t = now

    ref_all = np.asarray(reference, dtype=np.float64)
    labels: Optional[np.ndarray] = None
    if reference_labels is not None:
        labels = np.asarray(reference_labels).reshape(-1).astype(np.int64)
        if ref_all.ndim != 2 or len(labels) != len(ref_all):
            raise ValueError(f"reference_labels has {len(labels)} entries for {len(ref_all)} reference points")
        if ref_all.ndim == 2 and ref_all.shape[1] >= 3:
            labels = labels[np.isfinite(ref_all[:, :3]).all(axis=1)]
    ref = _as_points(reference, "reference")
    if len(ref) == 0:
        raise ValueError("the reference point cloud is empty; check the reference file")
    n_ref_input = len(ref)
    mesh_in = _mesh_input(mesh_points_or_mesh)
    is_points = isinstance(mesh_in, np.ndarray)
    if is_points and len(mesh_in) == 0:
        raise ValueError("the mesh gives no points (empty mesh or n_samples=0); check the mesh file")
    if not is_points:
        verts, tris, areas = _mesh_arrays(*mesh_in)
        if not float(areas.sum()) > 0.0:
            raise ValueError("the mesh has zero surface area (all triangles degenerate); check the mesh file")
        if n_samples is not None and int(n_samples) <= 0:
            raise ValueError("the mesh gives no points (empty mesh or n_samples=0); check the mesh file")

    tau_estimated = tau is None
    if tau is None:
        tau = estimate_tau(ref, downsample_voxel=reference_voxel)
    tau = float(tau)
    if not (tau > 0.0 and math.isfinite(tau)):
        raise ValueError(f"tau must be a positive distance, got {tau}")
    lap("tau")

    footprint: Optional[Footprint] = None
    poly_arr: Optional[np.ndarray] = None
    if crop_polygon is not None:
        poly_arr = np.asarray(crop_polygon, dtype=np.float64)
        region: Union[np.ndarray, Footprint, None] = poly_arr
        crop = "polygon"
    elif use_footprint:
        footprint = reference_footprint(ref, alpha=footprint_alpha, tau=tau)
        region = footprint
        crop = "footprint"
    else:
        region = None
        crop = "none"
    zr = None if z_range is None else (float(z_range[0]), float(z_range[1]))
    keep_ref = crop_points(ref, region, zr)
    ref = ref[keep_ref]
    if labels is not None:
        labels = labels[keep_ref]
    n_ref_cropped = len(ref)
    voxel = tau / 2.0 if downsample else 0.0
    anchor = ref.min(axis=0) if n_ref_cropped else None  # one voxel grid for both clouds
    if downsample:
        ref, kept = voxel_downsample(ref, voxel, anchor=anchor, return_index=True)
        if labels is not None:
            labels = labels[kept]
    lap("crop")

    # mesh: sample (in chunks), crop, downsample
    def reduce(pts: np.ndarray) -> np.ndarray:
        pts = pts[crop_points(pts, region, zr)]
        return voxel_downsample(pts, voxel, anchor=anchor) if downsample and len(pts) else pts

    if is_points:
        sampling: Dict[str, Any] = {"mode": "points"}
        n_mesh_input = len(mesh_in)
        keep = crop_points(mesh_in, region, zr)
        n_mesh_cropped = int(keep.sum())
        mesh_pts = mesh_in[keep]
        if downsample and len(mesh_pts):
            mesh_pts = voxel_downsample(mesh_pts, voxel, anchor=anchor)
    else:
        rng = np.random.default_rng(seed)
        if n_samples is not None:
            faces_used = np.arange(len(tris))
            n = int(n_samples)
            sampling = {"mode": "count", "samples": n}
        else:
            lo, hi = _region_box(region, zr)
            meets = areas > 0
            for k in range(3):  # faces whose bounding box meets the region's
                if np.isfinite(lo[k]) or np.isfinite(hi[k]):
                    vk = verts[:, k][tris]  # [F, 3]
                    meets &= (vk.max(axis=1) >= lo[k]) & (vk.min(axis=1) <= hi[k])
                    del vk
            faces_used = np.flatnonzero(meets)
            area = float(areas[faces_used].sum())
            n = int(math.ceil(float(sample_density) * area / tau**2))
            capped = n > int(max_samples)
            if capped:
                warnings.warn(
                    f"mesh sampling capped at {int(max_samples):,} samples ({n:,} for {sample_density:g} per tau^2 "
                    f"over {area:.4g} area units); the scores may depend on the sample count, pass n_samples "
                    "(--samples) or a larger max_samples", RuntimeWarning, stacklevel=2)
                n = int(max_samples)
            sampling = {"mode": "density", "samples": n, "density_per_tau2": float(sample_density),
                        "area": round(area, 6), "faces": int(len(faces_used)), "capped": bool(capped)}
        parts, n_mesh_input, n_mesh_cropped = [], 0, 0
        if n > 0 and len(faces_used):
            counts = _face_counts(areas[faces_used], n, rng)
            for chunk in _iter_samples(verts, tris[faces_used], counts, rng):
                n_mesh_input += len(chunk)
                chunk = chunk[np.isfinite(chunk).all(axis=1)]
                chunk = chunk[crop_points(chunk, region, zr)]
                n_mesh_cropped += len(chunk)
                if downsample and len(chunk):
                    chunk = voxel_downsample(chunk, voxel, anchor=anchor)
                parts.append(chunk)
        mesh_pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        if downsample and len(parts) > 1:
            mesh_pts = voxel_downsample(mesh_pts, voxel, anchor=anchor)
    if n_mesh_cropped == 0:
        raise ValueError(
            f"no mesh points left inside the crop region ({n_mesh_input} before cropping, crop={crop}); "
            "check that mesh and reference share one coordinate frame or widen the crop polygon / z_range"
        )
    if n_ref_cropped == 0:
        raise ValueError(
            f"no reference points left inside the crop region ({n_ref_input} before cropping, crop={crop}); "
            "check the crop polygon / z_range against the reference coordinates"
        )
    lap("sample")

    transform = None
    if icp:
        max_d = float(icp_max_distance) if icp_max_distance is not None else 3.0 * tau
        transform = _icp(mesh_pts, ref, max_d)
        mesh_pts = mesh_pts @ transform[:3, :3].T + transform[:3, 3]
        lap("icp")

    mesh_dist, mesh_nearest = _nn_query(mesh_pts, ref)
    ref_dist = _nn_distance(ref, mesh_pts)
    lap("distances")
    precision = float(np.mean(mesh_dist <= tau))
    recall = float(np.mean(ref_dist <= tau))
    f1 = 0.0 if precision + recall == 0.0 else 2.0 * precision * recall / (precision + recall)
    seconds["total"] = time.perf_counter() - t0
    return GeometryResult(
        precision=precision,
        recall=recall,
        f1=float(f1),
        tau=tau,
        n_mesh=len(mesh_pts),
        n_reference=len(ref),
        mesh_points=mesh_pts,
        mesh_dist=mesh_dist,
        reference_points=ref,
        reference_dist=ref_dist,
        n_mesh_input=n_mesh_input,
        n_reference_input=n_ref_input,
        n_mesh_cropped=n_mesh_cropped,
        n_reference_cropped=n_ref_cropped,
        tau_estimated=tau_estimated,
        crop=crop,
        crop_polygon=poly_arr,
        footprint=footprint,
        z_range=zr,
        voxel=voxel,
        icp=bool(icp),
        transform=transform,
        seed=int(seed),
        seconds=seconds,
        mesh_nearest=mesh_nearest,
        reference_labels=labels,
        material_names=None if material_names is None else {int(k): str(v) for k, v in material_names.items()},
        sampling=sampling,
    )


_CLASS_KEYWORDS = (
    ("roof", ("roof",)),
    ("facade", ("facade", "wall")),
    ("tree", ("tree", "canopy", "trunk", "veget", "shrub", "bush")),
    ("ground", ("ground", "terrain", "grass", "soil", "road", "pavement", "sidewalk", "lot", "parking", "street")),
)


def material_class(name: str) -> str:
    """The class (one of :data:`CLASSES`) of a material name: the first class whose keyword the
    lower-cased name contains (roof: "roof"; facade: "facade", "wall"; tree: "tree", "canopy",
    "trunk", "veget", "shrub", "bush"; ground: "ground", "terrain", "grass", "soil", "road",
    "pavement", "sidewalk", "lot", "parking", "street"), else "other" (poles and rooftop units
    ("metal"), the overpass ("concrete"), unknown names)."""
    low = str(name).lower()
    for cls, words in _CLASS_KEYWORDS:
        if any(w in low for w in words):
            return cls
    return "other"


def _prf(mesh_hit: int, n_mesh: int, ref_hit: int, n_ref: int) -> Dict[str, Any]:
    p = mesh_hit / n_mesh if n_mesh else None
    r = ref_hit / n_ref if n_ref else None
    f1 = 0.0 if not p or not r else 2.0 * p * r / (p + r)
    return dict(precision=p, recall=r, f1=f1, n_reference=int(n_ref), n_reference_hit=int(ref_hit),
                n_mesh=int(n_mesh), n_mesh_hit=int(mesh_hit))


def split_by_class(result: GeometryResult, material_names: Optional[Dict[int, str]] = None) -> Optional[Dict[str, Any]]:
    """P/R/F1 per class and per material of the scored reference (None when it has no materials).

    Recall of a class: its reference points (cropped, downsampled) within tau of the mesh.
    Precision of a class: the mesh points whose nearest reference point is of that class, within
    tau. Counts (``n_reference``, ``n_reference_hit``, ``n_mesh``, ``n_mesh_hit``) add up to the
    overall ones. Precision is None for a class no mesh point is assigned to (its F1 is then 0).
    Classes / materials without reference points in the crop are left out.

    Returns:
        {"classes": {class: {...}}, "materials": {name: {...}}, "grouping": {class: [names]}}.
    """
    labels = result.reference_labels
    if labels is None:
        return None
    names = dict(result.material_names or {})
    if material_names:
        names.update({int(k): str(v) for k, v in material_names.items()})
    tau = float(result.tau)
    ref_hit = np.asarray(result.reference_dist) <= tau
    mesh_hit = np.asarray(result.mesh_dist) <= tau
    nearest = result.mesh_nearest
    if nearest is None:
        _, nearest = _kdtree(result.reference_points).query(result.mesh_points, k=1, workers=-1)
    mesh_labels = labels[np.asarray(nearest, dtype=np.int64)] if len(labels) else np.zeros(0, np.int64)
    ids = np.unique(labels)
    materials: Dict[str, Dict[str, Any]] = {}
    tally: Dict[str, list] = {c: [0, 0, 0, 0] for c in CLASSES}
    grouping: Dict[str, list] = {c: [] for c in CLASSES}
    for mid in ids.tolist():
        name = names.get(int(mid), f"material_{int(mid)}")
        on_ref, on_mesh = labels == mid, mesh_labels == mid
        counts = [int(mesh_hit[on_mesh].sum()), int(on_mesh.sum()), int(ref_hit[on_ref].sum()), int(on_ref.sum())]
        materials[name] = dict(_prf(*counts), id=int(mid), **{"class": material_class(name)})
        cls = material_class(name)
        grouping[cls].append(name)
        tally[cls] = [a + b for a, b in zip(tally[cls], counts)]
    classes = {c: _prf(*tally[c]) for c in CLASSES if tally[c][3] > 0}
    return {"classes": classes, "materials": materials, "grouping": {c: v for c, v in grouping.items() if v}}


def point_classes(result: GeometryResult) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """``([M] mesh, [R] reference)`` class name per scored point (None without materials)."""
    labels = result.reference_labels
    if labels is None:
        return None
    names = result.material_names or {}
    ids = np.unique(labels)
    lut = {int(m): material_class(names.get(int(m), f"material_{int(m)}")) for m in ids.tolist()}
    ref_cls = np.array([lut[int(m)] for m in ids.tolist()], dtype=object)[np.searchsorted(ids, labels)] \
        if len(labels) else np.zeros(0, dtype=object)
    nearest = result.mesh_nearest
    if nearest is None:
        _, nearest = _kdtree(result.reference_points).query(result.mesh_points, k=1, workers=-1)
    return ref_cls[np.asarray(nearest, dtype=np.int64)], ref_cls


def split_by_planarity(result: GeometryResult, k: int = 16) -> Dict[str, Dict[str, float]]:
    """P/R/F1 on the low- and high-planarity halves of the scored reference (the paper's regional table).

    The reference points of ``result`` (cropped, downsampled) get their k-NN planarity; the median
    splits them. Recall of a half: its reference points within tau of the mesh. Precision of a half:
    the mesh points whose nearest reference point lies in it, within tau of the reference.

    Returns:
        {"low": {...}, "high": {...}} with precision, recall, f1, planarity_median, n_reference, n_mesh.
    """
    ref = result.reference_points
    planarity = covariance_features(ref, k=min(k, len(ref)))["planarity"]
    median = float(np.median(planarity))
    high = planarity >= median
    nearest = result.mesh_nearest
    if nearest is None:
        _, nearest = _kdtree(ref).query(result.mesh_points, k=1, workers=-1)
    out = {}
    for name, mask in (("low", ~high), ("high", high)):
        mesh_in = mask[nearest]
        p = float(np.mean(result.mesh_dist[mesh_in] <= result.tau)) if mesh_in.any() else 0.0
        r = float(np.mean(result.reference_dist[mask] <= result.tau)) if mask.any() else 0.0
        out[name] = dict(precision=p, recall=r, f1=0.0 if p + r == 0 else 2 * p * r / (p + r),
                         planarity_median=median, n_reference=int(mask.sum()), n_mesh=int(mesh_in.sum()))
    return out


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------


def save_result_json(result: GeometryResult, path: Union[str, Path], extra: Optional[Dict[str, Any]] = None) -> Path:
    """Write ``result.to_dict()`` (plus ``extra`` entries) as JSON, atomically (temp file + os.replace)."""
    data = result.to_dict()
    if extra:
        data.update(extra)
    text = json.dumps(data, indent=2, allow_nan=False, default=str)
    with atomic_file(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def _f3(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def _display_subset(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def write_report_png(
    result: GeometryResult,
    path: Union[str, Path],
    title: Optional[str] = None,
    max_points: int = 300_000,
    dpi: int = 110,
    only_class: Optional[str] = None,
) -> Path:
    """Top-down (XY) picture of where the surface is right and wrong, written atomically.

    ``only_class`` (one of :data:`CLASSES`; needs a result with reference materials): draw only
    that class's points -- mesh points whose nearest reference point is of the class, and the
    class's reference points -- with the class's P / R / F1 in the title.

    Left: mesh points coloured by distance to the reference (greens within ``tau``, orange to red
    beyond, saturating at ``3 tau``; the far points are drawn last so precision errors stay visible).
    Right: reference points, hits (within ``tau`` of the mesh) in grey and misses in red on top
    (recall errors). The crop region is outlined; P / R / F1 / tau are in the title. At most
    ``max_points`` points per panel are drawn (seeded random subset).
    """
    tau = float(result.tau)
    rng = np.random.default_rng(result.seed)
    mp, md = np.asarray(result.mesh_points), np.asarray(result.mesh_dist)
    rp, rd = np.asarray(result.reference_points), np.asarray(result.reference_dist)
    scores = (result.precision, result.recall, result.f1)
    if only_class is not None:
        per_point = point_classes(result)
        if per_point is None:
            raise ValueError(f"only_class={only_class!r} needs a reference with per-point materials")
        on_mesh, on_ref = per_point[0] == only_class, per_point[1] == only_class
        mp, md, rp, rd = mp[on_mesh], md[on_mesh], rp[on_ref], rd[on_ref]
        stats = (result.by_class or {}).get("classes", {}).get(only_class) or _prf(
            int(np.sum(md <= tau)), len(md), int(np.sum(rd <= tau)), len(rd))
        scores = (stats["precision"], stats["recall"], stats["f1"])
        title = f"{title}  [{only_class}]" if title else f"class: {only_class}"

    fig = Figure(figsize=(15, 8), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, height_ratios=[1.0, 0.045])
    ax_m = fig.add_subplot(grid[0, 0])
    ax_r = fig.add_subplot(grid[0, 1], sharex=ax_m, sharey=ax_m)
    ax_cb = fig.add_subplot(grid[1, 0])
    ax_leg = fig.add_subplot(grid[1, 1])
    ax_leg.set_axis_off()
    heading = (
        f"P = {_f3(scores[0])}    R = {_f3(scores[1])}    F1 = {_f3(scores[2])}    "
        f"\u03c4 = {tau:.4g}"
    )
    fig.suptitle(f"{title}\n{heading}" if title else heading, fontsize=13)

    def marker_size(n: int) -> float:
        return float(np.clip(40_000.0 / max(n, 1), 0.05, 8.0))

    # left: precision
    cmap = LinearSegmentedColormap.from_list(
        "precision",
        [(0.0, "#006d2c"), (1 / 3 - 1e-6, "#a1d99b"), (1 / 3, "#fdae61"), (2 / 3, "#f46d43"), (1.0, "#a50026")],
    )
    norm = Normalize(vmin=0.0, vmax=3.0 * tau)
    sel = _display_subset(len(mp), max_points, rng)
    if len(sel):
        order = sel[np.argsort(np.nan_to_num(md[sel], posinf=1e300), kind="stable")]
        sc = ax_m.scatter(
            mp[order, 0], mp[order, 1], c=np.minimum(md[order], 3.0 * tau), cmap=cmap, norm=norm,
            s=marker_size(len(order)), linewidths=0, rasterized=True,
        )
        cb = fig.colorbar(sc, cax=ax_cb, orientation="horizontal", extend="max")
        cb.set_ticks([0.0, tau, 2 * tau, 3 * tau])
        cb.set_ticklabels(["0", "\u03c4", "2\u03c4", "\u22653\u03c4"])
        cb.set_label("distance to reference")
    else:
        ax_m.text(0.5, 0.5, "no mesh points", ha="center", va="center", transform=ax_m.transAxes)
        ax_cb.set_axis_off()
    n_bad = int(np.sum(~(md <= tau)))
    ax_m.set_title(f"precision: mesh \u2192 reference  ({len(mp):,} pts, {n_bad:,} beyond \u03c4)")

    # right: recall
    sel = _display_subset(len(rp), max_points, rng)
    hit = rd[sel] <= tau
    s = marker_size(len(sel))
    if len(sel):
        ax_r.scatter(rp[sel][hit, 0], rp[sel][hit, 1], c="#bdbdbd", s=s, linewidths=0, rasterized=True)
        ax_r.scatter(rp[sel][~hit, 0], rp[sel][~hit, 1], c="#d7191c", s=max(1.5 * s, 0.3), linewidths=0,
                     rasterized=True)
    else:
        ax_r.text(0.5, 0.5, "no reference points", ha="center", va="center", transform=ax_r.transAxes)
    n_hit = int(np.sum(rd <= tau))
    n_miss = len(rd) - n_hit
    handles = [
        Line2D([], [], ls="", marker="o", color="#bdbdbd", label=f"covered (\u2264 \u03c4): {n_hit:,}"),
        Line2D([], [], ls="", marker="o", color="#d7191c", label=f"missed (> \u03c4): {n_miss:,}"),
    ]
    ax_r.set_title(f"recall: reference \u2192 mesh  ({len(rp):,} pts)")

    # crop outline on both panels
    for ax in (ax_m, ax_r):
        if result.crop_polygon is not None:
            poly = np.asarray(result.crop_polygon)
            closed = np.vstack([poly, poly[:1]])
            ax.plot(closed[:, 0], closed[:, 1], color="#2b83ba", lw=1.0, ls="--")
        elif result.footprint is not None and result.footprint.mask.any():
            fp = result.footprint
            x0, x1, y0, y1 = fp.extent
            w, h = fp.mask.shape
            xs = x0 + (np.arange(w) + 0.5) * fp.cell
            ys = y0 + (np.arange(h) + 0.5) * fp.cell
            if w > 1 and h > 1:
                ax.contour(xs, ys, fp.mask.T.astype(float), levels=[0.5], colors="#2b83ba",
                           linewidths=0.8, linestyles="--")
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    crop_label = {"polygon": "crop polygon", "footprint": "reference footprint"}.get(result.crop)
    if crop_label:
        handles.append(Line2D([], [], color="#2b83ba", ls="--", label=crop_label))
    ax_leg.legend(handles=handles, loc="center", ncol=len(handles), fontsize=10, frameon=False)
    ax_r.set_ylabel("")

    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)
