"""Seam metrics: how good the surface is inside the overlap bands between regions, as numbers.

The whole-site pipeline trains each region of a partition on its own, refines the overlap band of
every neighbouring pair and merges (:mod:`stars_gs_ns.refine.stage`, :mod:`stars_gs_ns.merge.stage`);
a seam shows up as a surface that is worse -- missing, doubled, raised or sunk -- where two regions
meet. This module scores a mesh *inside each pair's band* and *away from all bands* with the protocol of
:mod:`stars_gs_ns.evaluation.geometry` (same sampling, crop, ``tau / 2`` downsampling and
nearest-neighbour distances; its :func:`~stars_gs_ns.evaluation.geometry.evaluate_geometry` is run
once and its per-point distances are split by where the points lie), plus a height-map (DSM) error
that tells a raised band from a pit.

Frame and "up"
--------------
Mesh, ground truth (``scene/gt/``: ``meta.json`` says ``"frame": "colmap"``, z up) and the
partition's outputs (``regions/*.npz`` xyz, bounds) are all in the COLMAP frame, and
:mod:`~stars_gs_ns.evaluation.geometry` crops in its XY plane with z up. The default ``up="scene"``
does the same (:meth:`SiteFrame.identity`). ``up="partition"`` uses instead the site frame stored in
``partitions.json`` (:mod:`stars_gs_ns.partition.frame`: the thinnest principal axis of the SfM
points, on the cameras' side), for models whose z is not vertical; the metrics are then computed on
``p_site = R (p - origin)``: XY = its first two coordinates, height = the third.

Bands in the ground plane (:func:`band_masks`, :class:`BandMasks`)
------------------------------------------------------------------
A band is given by its SfM points (``partitions.json`` ``bands[i].point_ids``; their xyz are read
from the partition's ``regions/region_NNN.npz``). In XY, a query point is *in pair i's band* when
its XY lies within ``r_i`` of one of the band's points (a ``cKDTree`` over the band points' XY);
where several bands reach a point it goes to the band whose nearest point is closest (ties: the
lower pair). Default radius: ``r_i = 3 x`` the median XY nearest-neighbour spacing of pair i's band
points (zero spacings, i.e. points stacked on a facade, left out), the factor of
``RefineConfig.band_radius_factor`` that picks the band Gaussians for refinement -- dense enough
that the disks close over the SfM points' gaps, narrow enough to follow the band. With
``site_only`` (default when the scene's ``gt/meta.json`` has no ``crop_polygon``), points farther
than ``3 x`` the median XY spacing of *all* partition points from every one of them are "off-site"
and count neither for a band nor for "away" (a GT mesh that extends past the survey). With a crop
polygon (the generated aerial scenes) the polygon is the site, as in ``eval geometry``.

Scores (:func:`group_scores`)
-----------------------------
Precision of a group (a band, all bands, away): the (cropped, downsampled) predicted points lying
in it that are within ``tau`` of the reference; recall: the reference points lying in it that are
within ``tau`` of the prediction; F1 their harmonic mean (geometry.py's ``_prf``). Distances are
computed over the whole site, so a band point may be matched across the band's edge.

Height map (:func:`dsm_stats`, :func:`dsm_map`)
-----------------------------------------------
Seen from above: the XY plane is cut into square cells (side ``tau`` unless given), and per cell
the surface height is the maximum height of the samples in it, separately for the prediction and
for the reference (and separately per group, each group's own samples). Error = predicted - GT on
the cells where both have a sample; per group the mean ``|error|`` (``dsm_abs``) and the mean error
(``dsm_signed``: > 0 a raised band, e.g. a doubled surface or floaters; < 0 a pit or a missing
roof). ``dsm_missing``: reference cells without a prediction (holes; recall sees them too).

This module is numpy / scipy / matplotlib (no nerfstudio, no torch).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Sequence, Tuple, Union

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from scipy.spatial import cKDTree

from stars_gs_ns.evaluation.geometry import (
    SAMPLES_PER_TAU2,
    GeometryResult,
    _mesh_arrays,
    _prf,
    estimate_tau,
    evaluate_geometry,
    sample_mesh,
)
from stars_gs_ns.evaluation.geometry_cli import load_crop, load_mesh_or_points, load_points
from stars_gs_ns.partition.compute import partition_frame
from stars_gs_ns.partition.frame import SiteFrame
from stars_gs_ns.partition.io import check_partition_scene, load_colmap, load_partition, scene_model_dir
from stars_gs_ns.utils.atomic import atomic_file
from stars_gs_ns.utils.errors import StarsDataError

__all__ = [
    "AWAY",
    "BAND_RADIUS_FACTOR",
    "BandMasks",
    "DsmMap",
    "OFF_SITE",
    "band_masks",
    "band_membership",
    "dsm_map",
    "dsm_stats",
    "find_run_layout",
    "group_scores",
    "load_bands",
    "seam_metrics",
    "seam_picture",
    "seam_report",
    "seam_report_for_run",
    "xy_spacing",
]

BAND_RADIUS_FACTOR = 3.0
"""Default band radius in multiples of the band points' median XY spacing (the default
``RefineConfig.band_radius_factor`` that selects the refined band Gaussians)."""

AWAY = -1
"""Label of points in no band (but on the site)."""
OFF_SITE = -2
"""Label of points off the site (``site_only``): in no group."""

MAX_REFERENCE_SAMPLES = 50_000_000
"""Cap of the samples drawn on a GT mesh used as the reference."""

ArrayLike = Union[np.ndarray, Sequence]


# --------------------------------------------------------------------------------------------
# band masks in the ground plane
# --------------------------------------------------------------------------------------------


def xy_spacing(points: ArrayLike) -> float:
    """Median XY nearest-neighbour distance of ``points`` ``[M, >=2]`` (only the first two columns
    are used), over the points whose nearest XY neighbour is not at distance 0 (stacked points).

    Raises:
        ValueError when fewer than two distinct XY positions are given.
    """
    xy = np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2] if len(points) else np.zeros((0, 2))
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) >= 2:
        d, _ = cKDTree(xy).query(xy, k=2)
        d = d[:, 1]
        d = d[np.isfinite(d) & (d > 0)]
        if len(d):
            return float(np.median(d))
    raise ValueError(f"a band needs at least two points at distinct XY positions to set its radius, got {len(xy)}; "
                     "pass an explicit radius (--radius)")


def _query_within(tree: cKDTree, xy: np.ndarray, radius: float) -> np.ndarray:
    """``[Q]`` XY distance of each query to its nearest tree point when ``<= radius``, else inf."""
    if len(xy) == 0:
        return np.zeros(0)
    d, _ = tree.query(xy, k=1, distance_upper_bound=float(np.nextafter(radius, np.inf)), workers=-1)
    d = np.asarray(d, dtype=np.float64)
    d[d > radius] = np.inf
    return d


def band_membership(query_xy: ArrayLike, band_xy: Sequence[ArrayLike], radii: ArrayLike,
                    trees: Optional[Sequence[cKDTree]] = None) -> np.ndarray:
    """Which band each query point falls in, in the XY plane.

    Args:
        query_xy: ``[Q, >=2]`` query points (only XY, the first two columns, is used).
        band_xy: per band ``i``, its points ``[M_i, >=2]`` (XY used).
        radii: ``[B]`` radius per band (or one number for all).
        trees: optional prebuilt ``cKDTree`` per band over ``band_xy[i][:, :2]``.

    Returns:
        ``[Q]`` int64: ``i`` when the nearest point of band ``i`` is within ``radii[i]`` (inclusive)
        and closer than the nearest point of every other band that reaches the query (ties: the
        lower ``i``); :data:`AWAY` (-1) when no band reaches it.
    """
    q = np.asarray(query_xy, dtype=np.float64)
    q = q.reshape(len(q), -1)[:, :2] if len(q) else np.zeros((0, 2))
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(band_xy),))
    label = np.full(len(q), AWAY, dtype=np.int64)
    best = np.full(len(q), np.inf)
    for i, pts in enumerate(band_xy):
        pts = np.asarray(pts, dtype=np.float64)
        if len(pts) == 0:
            continue
        tree = trees[i] if trees is not None else cKDTree(pts[:, :2])
        d = _query_within(tree, q, float(radii[i]))
        closer = d < best
        label[closer] = i
        best[closer] = d[closer]
    return label


def _to_ground(frame: SiteFrame, xyz: ArrayLike) -> np.ndarray:
    """``[N, 3]`` points -> ``frame.to_site`` coordinates (a copy-free pass-through for the identity)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if np.array_equal(frame.rotation, np.eye(3)) and not np.any(frame.origin):
        return xyz
    return frame.to_site(xyz)


@dataclass
class BandMasks:
    """Band regions of a partition in the ground plane (see the module docstring).

    Attributes:
        pairs: ``[(a, b)]`` region ids of each band, ``a < b``, in ``partitions.json`` order sorted
            (as ``refine.stage.band_pairs``).
        points: per band, its points' ground coordinates ``[M_i, 3]`` (XY + height).
        radii: ``[B]`` band radius.
        frame: ground frame: ``p_ground = frame.to_site(p)`` (identity: COLMAP/scene axes, z up).
        site_points: ``[S, 3]`` ground coordinates of all partition points (None: no site limit).
        site_radius: XY radius of the site around ``site_points``.
    """

    pairs: List[Tuple[int, int]]
    points: List[np.ndarray]
    radii: np.ndarray
    frame: SiteFrame = field(default_factory=SiteFrame.identity)
    site_points: Optional[np.ndarray] = None
    site_radius: Optional[float] = None

    def __post_init__(self) -> None:
        self._trees = [cKDTree(np.asarray(p, np.float64)[:, :2]) for p in self.points]
        self._site_tree = None if self.site_points is None else cKDTree(np.asarray(self.site_points)[:, :2])

    def ground(self, xyz: ArrayLike) -> np.ndarray:
        """``[N, 3]`` points (mesh / GT frame) -> ground coordinates (XY, height)."""
        return _to_ground(self.frame, xyz)

    def label_xy(self, xy: ArrayLike) -> np.ndarray:
        """``[Q]`` int64 label of ground-frame XY points ``[Q, >=2]``: band index, :data:`AWAY` or
        :data:`OFF_SITE`."""
        xy = np.asarray(xy, dtype=np.float64)
        xy = xy.reshape(len(xy), -1)[:, :2] if len(xy) else np.zeros((0, 2))
        label = band_membership(xy, self.points, self.radii, self._trees)
        if self._site_tree is not None and self.site_radius is not None:
            off = ~np.isfinite(_query_within(self._site_tree, xy, float(self.site_radius)))
            label[off & (label == AWAY)] = OFF_SITE
        return label

    def label(self, xyz: ArrayLike) -> np.ndarray:
        """``[Q]`` int64 label of points ``[Q, 3]`` in the mesh / GT frame (see :meth:`label_xy`)."""
        return self.label_xy(self.ground(xyz))


def band_masks(
    band_xyz: Sequence[ArrayLike],
    pairs: Sequence[Tuple[int, int]],
    radius: Union[None, float, Sequence[float]] = None,
    factor: float = BAND_RADIUS_FACTOR,
    frame: Optional[SiteFrame] = None,
    site_xyz: Optional[ArrayLike] = None,
    site_radius: Optional[float] = None,
) -> BandMasks:
    """:class:`BandMasks` of bands given by their points.

    Args:
        band_xyz: per pair, its band points ``[M_i, 3]`` (mesh / GT frame).
        pairs: ``[(a, b)]`` per band.
        radius: the radius of every band (a number), one per band, or None: ``factor x``
            :func:`xy_spacing` of each band's points.
        factor: see ``radius``.
        frame: the ground frame (default: identity, z up).
        site_xyz: ``[S, 3]`` all partition points, to mark points away from all of them as
            :data:`OFF_SITE`; None: no site limit.
        site_radius: XY radius of the site; default ``factor x`` :func:`xy_spacing` of ``site_xyz``.
    """
    frame = frame or SiteFrame.identity()
    if len(band_xyz) != len(pairs):
        raise ValueError(f"{len(band_xyz)} point sets for {len(pairs)} pairs")
    if not (float(factor) > 0 and math.isfinite(factor)):
        raise ValueError(f"the band radius factor must be a positive number, got {factor}")
    pts = [_to_ground(frame, p) for p in band_xyz]
    if radius is None:
        radii = np.array([factor * xy_spacing(p) for p in pts], dtype=np.float64)
    else:
        radii = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(pts),)).copy()
    if not (np.isfinite(radii).all() and (radii > 0).all()):
        raise ValueError(f"band radii must be positive numbers, got {radii.tolist()}")
    site = None
    if site_xyz is not None:
        site = _to_ground(frame, site_xyz)
        if site_radius is None:
            site_radius = factor * xy_spacing(site)
    return BandMasks([(int(a), int(b)) for a, b in pairs], pts, radii, frame, site, site_radius)


# --------------------------------------------------------------------------------------------
# scores per group
# --------------------------------------------------------------------------------------------


def group_scores(pred_labels: np.ndarray, pred_dist: np.ndarray, gt_labels: np.ndarray, gt_dist: np.ndarray,
                 tau: float, groups: Dict[str, Sequence[int]]) -> Dict[str, Dict[str, Any]]:
    """P/R/F1 per group of labels.

    Args:
        pred_labels, pred_dist: ``[M]`` label and distance to the nearest reference point of each
            predicted point (``GeometryResult.mesh_dist``).
        gt_labels, gt_dist: ``[R]`` likewise for the reference points (``reference_dist``).
        tau: distance threshold.
        groups: name -> the labels it gathers (e.g. ``{"away": [-1], "bands": [0, 1, 2]}``).

    Returns:
        name -> geometry.py's counts dict: ``precision`` (None without predicted points),
        ``recall`` (None without reference points), ``f1``, ``n_mesh``, ``n_mesh_hit``,
        ``n_reference``, ``n_reference_hit``.
    """
    out = {}
    pred_hit, gt_hit = np.asarray(pred_dist) <= tau, np.asarray(gt_dist) <= tau
    for name, labels in groups.items():
        on_p, on_g = np.isin(pred_labels, list(labels)), np.isin(gt_labels, list(labels))
        out[name] = _prf(int(pred_hit[on_p].sum()), int(on_p.sum()), int(gt_hit[on_g].sum()), int(on_g.sum()))
    return out


# --------------------------------------------------------------------------------------------
# height map (DSM)
# --------------------------------------------------------------------------------------------


def _cell_max(keys: np.ndarray, height: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(unique keys [K], max height per key [K])`` of ``[N]`` integer keys and heights."""
    if len(keys) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    order = np.lexsort((height, keys))
    k, h = keys[order], height[order]
    last = np.r_[k[1:] != k[:-1], True]
    return k[last], h[last]


def _cells(ground: np.ndarray, cell: float, origin: np.ndarray) -> np.ndarray:
    """``[N, 2]`` int64 XY cell index of ground points ``[N, 3]``."""
    return np.floor((ground[:, :2] - origin) / cell).astype(np.int64)


def dsm_stats(pred_ground: np.ndarray, gt_ground: np.ndarray, pred_labels: np.ndarray, gt_labels: np.ndarray,
              cell: float, groups: Dict[str, Sequence[int]], origin: Optional[np.ndarray] = None
              ) -> Dict[str, Dict[str, Any]]:
    """Height-map error per group (see the module docstring).

    Args:
        pred_ground, gt_ground: ``[M, 3]`` / ``[R, 3]`` predicted / reference samples in ground
            coordinates (XY, height).
        pred_labels, gt_labels: ``[M]`` / ``[R]`` their labels.
        cell: cell side of the XY grid.
        groups: name -> labels; a group's map is built from its own samples only.
        origin: ``[2]`` XY of the grid's corner (default: the minimum XY of both clouds).

    Returns:
        name -> ``dsm_abs`` (mean |pred - GT| over the cells where both have a sample; None when
        there is none), ``dsm_signed`` (mean pred - GT), ``dsm_cells`` (cells compared),
        ``dsm_missing`` (cells with reference samples but no prediction), ``dsm_extra`` (the other
        way round).
    """
    cell = float(cell)
    if not (cell > 0 and math.isfinite(cell)):
        raise ValueError(f"the DSM cell must be a positive length, got {cell}")
    both = np.concatenate([pred_ground[:, :2], gt_ground[:, :2]]) if len(pred_ground) + len(gt_ground) else None
    if origin is None:
        origin = both.min(axis=0) if both is not None else np.zeros(2)
    origin = np.asarray(origin, np.float64)
    ij_p, ij_g = _cells(pred_ground, cell, origin), _cells(gt_ground, cell, origin)
    ij_all = np.concatenate([ij_p, ij_g]) if len(ij_p) + len(ij_g) else np.zeros((1, 2), np.int64)
    lo = ij_all.min(axis=0)
    span = int(ij_all[:, 1].max() - lo[1] + 1)

    def keyed(ij: np.ndarray) -> np.ndarray:
        return (ij[:, 0] - lo[0]) * span + (ij[:, 1] - lo[1])

    kp, kg = keyed(ij_p), keyed(ij_g)
    out = {}
    for name, labels in groups.items():
        on_p, on_g = np.isin(pred_labels, list(labels)), np.isin(gt_labels, list(labels))
        cp, hp = _cell_max(kp[on_p], pred_ground[on_p, 2])
        cg, hg = _cell_max(kg[on_g], gt_ground[on_g, 2])
        common, ip, ig = np.intersect1d(cp, cg, assume_unique=True, return_indices=True)
        err = hp[ip] - hg[ig]
        out[name] = dict(
            dsm_abs=float(np.abs(err).mean()) if len(err) else None,
            dsm_signed=float(err.mean()) if len(err) else None,
            dsm_cells=int(len(common)), dsm_missing=int(len(cg) - len(common)), dsm_extra=int(len(cp) - len(common)),
        )
    return out


@dataclass
class DsmMap:
    """Dense height maps seen from above.

    Attributes:
        origin: ``[2]`` XY of the lower-left corner of cell ``(0, 0)``.
        cell: cell side.
        pred, gt: ``[W, H]`` maximum height per cell (NaN: no sample); ``pred[i, j]`` covers
            ``x in [origin_x + i cell, origin_x + (i + 1) cell)``, ``y`` likewise with ``j``.
    """

    origin: np.ndarray
    cell: float
    pred: np.ndarray
    gt: np.ndarray

    @property
    def error(self) -> np.ndarray:
        """``[W, H]`` pred - GT (NaN where either has no sample)."""
        return self.pred - self.gt

    @property
    def extent(self) -> Tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)``."""
        w, h = self.pred.shape
        return (float(self.origin[0]), float(self.origin[0] + w * self.cell),
                float(self.origin[1]), float(self.origin[1] + h * self.cell))

    def centres(self) -> np.ndarray:
        """``[W * H, 2]`` XY of the cell centres, ``i`` major (``reshape(W, H)`` gives the grid)."""
        w, h = self.pred.shape
        xs = self.origin[0] + (np.arange(w) + 0.5) * self.cell
        ys = self.origin[1] + (np.arange(h) + 0.5) * self.cell
        return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


def dsm_map(pred_ground: np.ndarray, gt_ground: np.ndarray, cell: float, max_side: int = 1500) -> DsmMap:
    """:class:`DsmMap` of ``[M, 3]`` predicted and ``[R, 3]`` reference ground samples, cell ``cell``
    (enlarged so that the grid has at most ``max_side`` cells per side; for pictures)."""
    pts = np.concatenate([gt_ground, pred_ground]) if len(pred_ground) else gt_ground
    if len(pts) == 0:
        return DsmMap(np.zeros(2), float(cell), np.full((1, 1), np.nan), np.full((1, 1), np.nan))
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    cell = max(float(cell), float((hi - lo).max()) / max_side * 1.0001)
    shape = tuple(int(s) for s in np.floor((hi - lo) / cell).astype(np.int64) + 1)

    def grid(g: np.ndarray) -> np.ndarray:
        out = np.full(shape, -np.inf)
        if len(g):
            ij = np.minimum(_cells(g, cell, lo), np.array(shape) - 1)
            np.maximum.at(out, (ij[:, 0], ij[:, 1]), g[:, 2])
        out[~np.isfinite(out)] = np.nan
        return out

    return DsmMap(lo, cell, grid(pred_ground), grid(gt_ground))


# --------------------------------------------------------------------------------------------
# the metrics on arrays
# --------------------------------------------------------------------------------------------


@dataclass
class SeamResult:
    """:func:`seam_metrics` output: the report dict and what the picture needs."""

    report: Dict[str, Any]
    geometry: GeometryResult
    masks: BandMasks
    pred_labels: np.ndarray
    """``[M]`` label of each scored predicted point (``geometry.mesh_points``)."""
    gt_labels: np.ndarray
    """``[R]`` label of each scored reference point (``geometry.reference_points``)."""
    dsm_cell: float


_FIELDS = ("f1", "precision", "recall", "dsm_abs", "dsm_signed", "n_pred", "n_gt")


def _group_row(score: Dict[str, Any], dsm: Dict[str, Any]) -> Dict[str, Any]:
    return dict(f1=float(score["f1"]), precision=score["precision"], recall=score["recall"],
                dsm_abs=dsm["dsm_abs"], dsm_signed=dsm["dsm_signed"], n_pred=score["n_mesh"], n_gt=score["n_reference"],
                n_pred_hit=score["n_mesh_hit"], n_gt_hit=score["n_reference_hit"], dsm_cells=dsm["dsm_cells"],
                dsm_missing=dsm["dsm_missing"], dsm_extra=dsm["dsm_extra"])


def seam_metrics(
    prediction: Any,
    reference: ArrayLike,
    masks: BandMasks,
    tau: Optional[float] = None,
    *,
    dsm_cell: Optional[float] = None,
    crop_polygon: Optional[ArrayLike] = None,
    z_range: Optional[Tuple[float, float]] = None,
    seed: int = 0,
    reference_voxel: Optional[float] = None,
    **geometry_kwargs: Any,
) -> SeamResult:
    """Band / away scores of a prediction against a reference cloud.

    Args:
        prediction: ``[N, 3]`` points or a mesh (``(vertices [V, 3], faces [F, 3])``, trimesh,
            open3d), as :func:`~stars_gs_ns.evaluation.geometry.evaluate_geometry` takes it.
        reference: ``[R, 3]`` reference points.
        masks: the bands (:func:`band_masks`).
        tau: distance threshold (default: geometry.py's estimate from the reference, after
            ``reference_voxel`` thinning).
        dsm_cell: DSM cell side (default ``tau``).
        crop_polygon, z_range, seed, reference_voxel, geometry_kwargs: passed to ``evaluate_geometry``.

    Returns:
        a :class:`SeamResult`; ``report`` is :func:`seam_report`'s dict without the file fields:
        ``pairs`` (per band: ``pair``, ``band_f1``, ``band_precision``, ``band_recall``,
        ``band_dsm_abs``, ``band_dsm_signed``, ``n_pred``, ``n_gt`` and counts), ``bands`` (all bands
        together) and ``away`` (unprefixed ``f1``, ``precision``, ``recall``, ``dsm_abs``,
        ``dsm_signed``, ``n_pred``, ``n_gt``, counts), ``band_f1``, ``away_f1``, ``overall``
        (the whole crop, as ``eval geometry``), ``off_site`` counts, ``tau``.
    """
    geo = evaluate_geometry(prediction, reference, tau=tau, crop_polygon=crop_polygon, z_range=z_range, seed=seed,
                            reference_voxel=reference_voxel, **geometry_kwargs)
    tau = float(geo.tau)
    cell = float(dsm_cell) if dsm_cell is not None else tau
    pred_g, gt_g = masks.ground(geo.mesh_points), masks.ground(geo.reference_points)
    pl, gl = masks.label_xy(pred_g), masks.label_xy(gt_g)
    n = len(masks.pairs)
    groups: Dict[str, Sequence[int]] = {str(i): [i] for i in range(n)}
    groups.update(bands=list(range(n)), away=[AWAY], off_site=[OFF_SITE])
    scores = group_scores(pl, geo.mesh_dist, gl, geo.reference_dist, tau, groups)
    origin = gt_g[:, :2].min(axis=0) if len(gt_g) else None  # one grid for both, anchored at the reference
    dsm = dsm_stats(pred_g, gt_g, pl, gl, cell, groups, origin=origin)
    rows = {k: _group_row(scores[k], dsm[k]) for k in groups}
    pairs = []
    for i, (a, b) in enumerate(masks.pairs):
        r = rows[str(i)]
        pairs.append({"pair": [a, b], **{f"band_{k}": r[k] for k in _FIELDS[:5]}, "n_pred": r["n_pred"],
                      "n_gt": r["n_gt"], **{k: r[k] for k in r if k not in _FIELDS},
                      "radius": float(masks.radii[i]), "n_band_points": int(len(masks.points[i]))})
    report = {
        "pairs": pairs,
        "bands": rows["bands"],
        "away": rows["away"],
        "band_f1": rows["bands"]["f1"],
        "away_f1": rows["away"]["f1"],
        "overall": {"precision": geo.precision, "recall": geo.recall, "f1": geo.f1, "n_pred": geo.n_mesh,
                    "n_gt": geo.n_reference},
        "off_site": {"n_pred": rows["off_site"]["n_pred"], "n_gt": rows["off_site"]["n_gt"],
                     "site_radius": None if masks.site_radius is None else float(masks.site_radius)},
        "tau": tau,
        "tau_estimated": bool(geo.tau_estimated),
        "dsm_cell": cell,
        "crop": geo.crop,
    }
    return SeamResult(report, geo, masks, pl, gl, cell)


# --------------------------------------------------------------------------------------------
# picture
# --------------------------------------------------------------------------------------------


def _f3(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def seam_picture(
    dsm: DsmMap,
    masks: BandMasks,
    path: Union[str, Path],
    band_f1: Optional[float] = None,
    away_f1: Optional[float] = None,
    pair_f1: Optional[Sequence[Optional[float]]] = None,
    title: Optional[str] = None,
    vmax: Optional[float] = None,
    axis_labels: Tuple[str, str] = ("x", "y"),
    dpi: int = 110,
) -> Path:
    """Top-down picture of the height-map error with the bands outlined, written atomically (PNG).

    Args:
        dsm: the height maps (:func:`dsm_map`; ground coordinates).
        masks: the bands; each is outlined (its mask on the DSM cells) and labelled ``a-b``
            (with its F1 from ``pair_f1`` when given); the site limit is dashed grey.
        path: the PNG to write (temp file in the same folder, then renamed).
        band_f1, away_f1: for the title.
        title: first title line.
        vmax: colour range ``[-vmax, vmax]`` metres (default: the 98th percentile of |error|).

    Colours: diverging (blue: predicted below GT, a pit; red: above, a raised band), centred at 0;
    cells without both a predicted and a reference sample are grey.
    """
    err = dsm.error
    finite = np.abs(err[np.isfinite(err)])
    if vmax is None:
        vmax = float(np.percentile(finite, 98)) if len(finite) else 1.0
    vmax = max(float(vmax), 1e-6)
    w, h = err.shape
    labels = masks.label_xy(dsm.centres()).reshape(w, h)

    x0, x1, y0, y1 = dsm.extent
    aspect = (y1 - y0) / max(x1 - x0, 1e-12)
    fig = Figure(figsize=(10, float(np.clip(8.2 * aspect + 1.6, 4.0, 11.0))), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="#b0b0b0")
    im = ax.imshow(np.ma.masked_invalid(err.T), origin="lower", extent=dsm.extent, cmap=cmap,
                   norm=TwoSlopeNorm(vcenter=0.0, vmin=-vmax, vmax=vmax), interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, extend="both", shrink=0.85)
    cb.set_label("height-map error, predicted \u2212 GT (m)")
    xs = dsm.origin[0] + (np.arange(w) + 0.5) * dsm.cell
    ys = dsm.origin[1] + (np.arange(h) + 0.5) * dsm.cell
    handles = []
    if w > 1 and h > 1:
        for i, (a, b) in enumerate(masks.pairs):
            inside = labels == i
            if not inside.any():
                continue
            ax.contour(xs, ys, inside.T.astype(float), levels=[0.5], colors="k", linewidths=1.1)
            ii, jj = np.nonzero(inside)
            text = f"{a}-{b}" + (f"\nF1 {_f3(pair_f1[i])}" if pair_f1 is not None else "")
            ax.text(xs[int(np.median(ii))], ys[int(np.median(jj))], text, fontsize=9, ha="center", va="center",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", alpha=0.75, lw=0))
        handles.append(Line2D([], [], color="k", lw=1.1, label="overlap band (pair a-b)"))
        if (labels == OFF_SITE).any():
            ax.contour(xs, ys, (labels != OFF_SITE).T.astype(float), levels=[0.5], colors="#636363",
                       linewidths=0.8, linestyles="--")
            handles.append(Line2D([], [], color="#636363", lw=0.8, ls="--", label="site (partition points)"))
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=9, framealpha=0.8)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    heading = f"band F1 = {_f3(band_f1)}    away F1 = {_f3(away_f1)}    DSM cell {dsm.cell:.3g} m"
    fig.suptitle(f"{title}\n{heading}" if title else heading, fontsize=12)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


# --------------------------------------------------------------------------------------------
# files: partition, ground truth, run layout
# --------------------------------------------------------------------------------------------


def _partition_file(partition_dir: Union[str, Path]) -> Path:
    """partitions.json of a partition folder (or the file itself, or a run / benchmark cell folder)."""
    p = Path(partition_dir).expanduser()
    for cand in (p, p / "partitions.json", p / "partitions" / "partitions.json",
                 p / "run" / "partitions" / "partitions.json"):
        if cand.is_file() and cand.name == "partitions.json":
            return cand
    raise FileNotFoundError(
        f"no partitions.json in {p}; pass the partitions/ folder of a `stars-gs train` output (OUT/partitions) "
        "or of a benchmark region cell (cells/SCENE/METHOD/run/partitions)")


def load_bands(partition_dir: Union[str, Path], scene_dir: Optional[Union[str, Path]] = None
               ) -> Tuple[dict, List[Tuple[int, int]], List[np.ndarray], np.ndarray]:
    """The bands of a partition with their points' coordinates.

    Args:
        partition_dir: folder holding ``partitions.json`` (or the file).
        scene_dir: the COLMAP scene folder, read only when the partition's ``regions/*.npz`` lack
            some point (then ``sparse/0`` etc. via :func:`stars_gs_ns.partition.io.load_colmap`).

    Returns:
        ``(doc, pairs [(a, b)] sorted as refine.stage.band_pairs, band xyz per pair [M_i, 3],
        all partition points [S, 3])``, COLMAP frame.

    Raises:
        FileNotFoundError: no partitions.json. ValueError: another schema, no bands, band point ids
        whose coordinates cannot be found.
    """
    path = _partition_file(partition_dir)
    try:
        doc = load_partition(path)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({' '.join(str(err).split())}); "
                         "re-run `stars-gs partition`") from None
    bands = sorted((min(b["regions"]), max(b["regions"]), b) for b in doc.get("bands") or [])
    if not bands:
        raise ValueError(f"{path} has no overlap bands ({len(doc.get('regions') or [])} region(s)), so there is "
                         "no seam to measure; use a partition with at least two neighbouring regions")
    ids_parts, xyz_parts = [], []
    for r in doc.get("regions") or []:
        npz = path.parent / str(r.get("attributes") or f"regions/region_{int(r['id']):03d}.npz")
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as z:
                ids_parts.append(np.asarray(z["point_ids"], np.int64))
                xyz_parts.append(np.asarray(z["xyz"], np.float64).reshape(-1, 3))
    ids = np.concatenate(ids_parts) if ids_parts else np.zeros(0, np.int64)
    xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    wanted = np.unique(np.concatenate([np.asarray(b["point_ids"], np.int64) for _, _, b in bands]))
    if not np.isin(wanted, ids).all():
        if scene_dir is None:
            raise ValueError(f"the regions/*.npz of {path.parent} lack some band points; pass the scene folder "
                             "(its COLMAP model gives them) or re-run `stars-gs partition`")
        points, _ = load_colmap(Path(scene_dir))
        ids, xyz = points.ids, points.xyz
        if not np.isin(wanted, ids).all():
            missing = int((~np.isin(wanted, ids)).sum())
            raise ValueError(f"{missing} band point ids of {path} are not in the COLMAP model of {scene_dir}; "
                             "the partition is for another model, re-run `stars-gs partition`")
    order = np.argsort(ids, kind="stable")
    ids, xyz = ids[order], xyz[order]
    band_xyz = [xyz[np.searchsorted(ids, np.asarray(b["point_ids"], np.int64))] for _, _, b in bands]
    site = xyz
    region_ids = np.concatenate([np.asarray(r["point_ids"], np.int64) for r in doc.get("regions") or []]
                                or [np.zeros(0, np.int64)])
    if len(region_ids) and np.isin(region_ids, ids).all():
        site = xyz[np.searchsorted(ids, region_ids)]
    return doc, [(a, b) for a, b, _ in bands], band_xyz, site


def _reference(scene_dir: Path, which: str) -> Tuple[Path, str, Optional[dict]]:
    """``(file, "lidar" | "mesh", meta.json or None)`` of a scene's ground truth."""
    gt = Path(scene_dir).expanduser() / "gt"
    meta = None
    if (gt / "meta.json").is_file():
        try:
            meta = json.loads((gt / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise ValueError(f"{gt / 'meta.json'} is not valid JSON; regenerate the scene (`stars-gs synth`)") from None
    options = {"lidar": gt / "lidar.ply", "mesh": gt / "mesh.ply"}
    order = ["lidar", "mesh"] if which == "auto" else [which]
    if which not in ("auto", "lidar", "mesh"):
        raise ValueError(f"reference must be auto, lidar or mesh, got {which!r}")
    for kind in order:
        if options[kind].is_file():
            return options[kind], kind, meta
    raise FileNotFoundError(f"no ground truth in {gt} (looked for {', '.join(options[k].name for k in order)}); "
                            "pass --scene the scene folder holding gt/ (a generated scene: `stars-gs synth`)")


def _faces_near(verts: np.ndarray, faces: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``[F']`` faces ``[F, 3]`` whose XY bounding box meets the box ``[lo, hi]`` (XY)."""
    keep = np.ones(len(faces), bool)
    for k in range(2):
        vk = verts[:, k][faces]
        keep &= (vk.max(axis=1) >= lo[k]) & (vk.min(axis=1) <= hi[k])
    return faces[keep]


def seam_report(
    mesh_path: Union[str, Path],
    scene_dir: Union[str, Path],
    partition_dir: Union[str, Path],
    tau: Optional[float] = None,
    *,
    radius: Optional[float] = None,
    radius_factor: float = BAND_RADIUS_FACTOR,
    dsm_cell: Optional[float] = None,
    up: Literal["scene", "partition"] = "scene",
    reference: Literal["auto", "lidar", "mesh"] = "auto",
    site_only: Optional[bool] = None,
    seed: int = 0,
    picture: Optional[Union[str, Path]] = None,
) -> Dict[str, Any]:
    """Seam metrics of a mesh file against a scene's ground truth at a partition's bands.

    Args:
        mesh_path: predicted mesh (or point cloud), COLMAP frame (``stars-gs train``'s ``mesh.ply``,
            a benchmark cell's ``mesh.ply``).
        scene_dir: the scene folder with ``gt/``: ``gt/lidar.ply`` (the generated scenes' ALS cloud,
            as ``eval geometry`` in the benchmark: ``tau`` estimated after thinning to
            ``meta.json`` ``gsd_m``, crop = ``crop_polygon`` / ``z_range``) or else ``gt/mesh.ply``
            (sampled at geometry.py's 64 points per ``tau^2`` over the crop polygon / site; ``tau``
            defaults to the LiDAR's when the scene has one, else ``1.5 x meta.json gsd_m``, else it
            must be given).
        partition_dir: the partition folder (``partitions.json`` + ``regions/*.npz``).
        tau: distance threshold (see ``scene_dir`` for the default).
        radius: band radius (all pairs); default ``radius_factor x`` each band's XY spacing.
        dsm_cell: DSM cell (default ``tau``).
        up: "scene" (COLMAP z, as geometry.py) or "partition" (partitions.json ``site_frame``).
        reference: "auto" (LiDAR when present, else the GT mesh), "lidar" or "mesh".
        site_only: leave out points away from every partition point (module docstring); default
            (None): only when ``gt/meta.json`` gives no ``crop_polygon`` (with one, the polygon is
            the site, as in ``eval geometry``; the SfM points after the track filter are too
            patchy to outline it).
        seed: seed of the mesh samplings.
        picture: also write the DSM error picture (:func:`seam_picture`) there.

    Returns:
        ``{"pairs": [{"pair": [a, b], "band_f1", "band_precision", "band_recall", "band_dsm_abs",
        "band_dsm_signed", "n_pred", "n_gt", ...counts, "radius", "n_band_points"}, ...],
        "bands": {all bands together: "f1", "precision", "recall", "dsm_abs", "dsm_signed",
        "n_pred", "n_gt", ...}, "away": {same fields}, "band_f1", "away_f1", "overall", "tau",
        ...inputs}``. Precision / recall are None (F1 0) for a group without points, DSM fields
        None without compared cells.

    Raises:
        FileNotFoundError: mesh, partitions.json or ground truth missing. ValueError: no bands,
        an unreadable input, bad numbers, a partition made from another scene's COLMAP model than
        ``scene_dir``'s (one line each).
    """
    mesh_path = Path(mesh_path).expanduser()
    if not mesh_path.is_file():
        raise FileNotFoundError(f"mesh file not found: {mesh_path}; pass the mesh.ply of the run (`stars-gs train` "
                                "writes OUT/mesh.ply, a benchmark cell cells/SCENE/METHOD/mesh.ply)")
    if tau is not None and not (float(tau) > 0 and math.isfinite(float(tau))):
        raise ValueError(f"tau must be a positive distance, got {tau}; omit it to use the default")
    if up not in ("scene", "partition"):
        raise ValueError(f"up must be 'scene' or 'partition', got {up!r}")
    ref_path, ref_kind, meta = _reference(Path(scene_dir), reference)
    doc, pairs, band_xyz, site_xyz = load_bands(partition_dir, scene_dir)
    scene_path = Path(scene_dir).expanduser()
    check_partition_scene(doc, Path(partition_dir), scene_model_dir(scene_path), scene_path)
    polygon = z_range = None
    if meta is not None and (meta.get("crop_polygon") is not None or meta.get("z_range") is not None):
        polygon, z_range = load_crop(Path(scene_dir).expanduser() / "gt" / "meta.json")
    if site_only is None:
        site_only = polygon is None
    frame = partition_frame(doc) if up == "partition" else SiteFrame.identity()
    masks = band_masks(band_xyz, pairs, radius=radius, factor=radius_factor, frame=frame,
                       site_xyz=site_xyz if site_only else None)
    gsd = float(meta["gsd_m"]) if meta and meta.get("gsd_m") else None
    prediction, pred_kind = load_mesh_or_points(mesh_path)
    try:
        if ref_kind == "lidar":
            ref_pts = load_points(ref_path, "reference", "--scene")
            ref_voxel = gsd
        else:
            lidar = Path(scene_dir).expanduser() / "gt" / "lidar.ply"
            if tau is None and gsd is not None and lidar.is_file():  # the LiDAR's tau, as eval geometry's
                tau = estimate_tau(load_points(lidar, "reference", "--scene"), downsample_voxel=gsd)
            elif tau is None:
                if gsd is None:
                    raise ValueError(f"the ground truth of {scene_dir} is a mesh without gt/meta.json 'gsd_m'; "
                                     "pass --tau (the distance threshold in metres)")
                tau = 1.5 * gsd
            gt, _ = load_mesh_or_points(ref_path)
            if isinstance(gt, tuple):
                verts, faces = gt
                # sample only the part of the GT mesh that can be scored (COLMAP XY box)
                if polygon is not None:
                    pad = 2.0 * float(tau)
                    faces = _faces_near(verts, faces, polygon.min(0) - pad, polygon.max(0) + pad)
                elif site_only:
                    pad = 2.0 * float(masks.site_radius or masks.radii.max())
                    faces = _faces_near(verts, faces, site_xyz[:, :2].min(0) - pad, site_xyz[:, :2].max(0) + pad) \
                        if masks.frame.method == "colmap" else faces
                if len(faces) == 0:
                    raise ValueError(f"the GT mesh {ref_path} has no triangle near the site; check that it is in the "
                                     "frame of the partition (COLMAP)")
                _, _, areas = _mesh_arrays(verts, faces)
                n = int(math.ceil(SAMPLES_PER_TAU2 * float(areas.sum()) / float(tau) ** 2))
                if n > MAX_REFERENCE_SAMPLES:
                    warnings.warn(f"GT mesh sampling capped at {MAX_REFERENCE_SAMPLES:,} samples ({n:,} asked)",
                                  RuntimeWarning, stacklevel=2)
                    n = MAX_REFERENCE_SAMPLES
                ref_pts = sample_mesh(verts, faces, n_points=n, seed=seed + 1)
            else:
                ref_pts = gt
            ref_voxel = None
        result = seam_metrics(prediction, ref_pts, masks, tau, dsm_cell=dsm_cell, crop_polygon=polygon,
                              z_range=z_range, seed=seed, reference_voxel=ref_voxel)
    except StarsDataError:
        raise
    except ValueError as err:
        raise StarsDataError(str(err)) from err
    report = result.report
    report.update(
        mesh=str(mesh_path), mesh_input=pred_kind, scene=str(scene_dir), reference=ref_kind,
        reference_path=str(ref_path), partition=str(_partition_file(partition_dir).parent), up=up,
        frame=frame.to_dict(), radius_factor=None if radius is not None else float(radius_factor),
        site_only=bool(site_only), crop_polygon=None if polygon is None else np.asarray(polygon).tolist(),
    )
    report["picture"] = None
    if picture is not None:
        dsm = dsm_map(masks.ground(result.geometry.mesh_points), masks.ground(result.geometry.reference_points),
                      result.dsm_cell)
        labels = ("x", "y") if up == "scene" else ("site axis 1", "site axis 2")
        report["picture"] = str(seam_picture(
            dsm, masks, picture, band_f1=report["band_f1"], away_f1=report["away_f1"],
            pair_f1=[p["band_f1"] for p in report["pairs"]], title=f"seams: {mesh_path.name} vs {ref_path.name}",
            axis_labels=labels))
    return report


def find_run_layout(run_dir: Union[str, Path]) -> Dict[str, Optional[Path]]:
    """Where the partition, the mesh and the cell's geometry score of a run lie.

    Layouts:
        * ``stars-gs train --output-dir OUT``: ``OUT/partitions/partitions.json`` (+ ``regions/*.npz``),
          ``OUT/refine/pair_A_B.pt``, ``OUT/merged/stars-gs/final/``, ``OUT/mesh.ply``;
        * a benchmark region cell ``cells/SCENE/METHOD`` (``full``, ``no-refine``, ``grid``,
          ``density``): the training run in ``run/`` (``run/partitions/partitions.json``, ...; its
          ``mesh=False``), the mesh ``cells/SCENE/METHOD/mesh.ply``, the score
          ``cells/SCENE/METHOD/eval/geometry.json``; ``run_dir`` may be the cell or its ``run/``.

    Returns:
        ``{"partition": folder, "mesh": file or None, "geometry": geometry.json or None}``.
    """
    run = Path(run_dir).expanduser()
    for base in (run, run / "run"):
        part = base / "partitions" / "partitions.json"
        if part.is_file():
            # a benchmark cell's training run is CELL/run (meshed later into CELL/mesh.ply)
            homes = [base.parent, base] if base.name == "run" else [base]
            mesh = next((h / "mesh.ply" for h in homes if (h / "mesh.ply").is_file()), None)
            geo = next((h / "eval" / "geometry.json" for h in homes if (h / "eval" / "geometry.json").is_file()), None)
            return {"partition": part.parent, "mesh": mesh, "geometry": geo}
    raise FileNotFoundError(
        f"no partitions/partitions.json under {run} (or {run / 'run'}); pass a `stars-gs train` output folder or a "
        "benchmark region cell (cells/SCENE/METHOD of full, no-refine, grid or density; single-model cells have no "
        "partition: give their mesh to seam_report with a region cell's partition)")


def seam_report_for_run(run_dir: Union[str, Path], scene_dir: Union[str, Path],
                        partition_dir: Optional[Union[str, Path]] = None, **kwargs: Any) -> Dict[str, Any]:
    """:func:`seam_report` of a run folder (:func:`find_run_layout`): its mesh at its own partition's
    bands (or at ``partition_dir``'s, e.g. to score a single-model cell at a region cell's seams).
    ``tau`` defaults to the cell's ``eval/geometry.json`` ``tau`` when there is one, so band and away
    F1 use the threshold of the cell's F1. Other ``kwargs`` go to :func:`seam_report`."""
    run = Path(run_dir).expanduser()
    layout = None
    try:
        layout = find_run_layout(run)
    except FileNotFoundError:
        if partition_dir is None:
            raise
    mesh = layout["mesh"] if layout else next((m for m in (run / "mesh.ply",) if m.is_file()), None)
    if mesh is None:
        raise FileNotFoundError(f"no mesh.ply in {run}; mesh the run first (`stars-gs train` with its mesh stage, "
                                "or `stars-gs benchmark --stage mesh` for a cell)")
    geo = layout["geometry"] if layout else run / "eval" / "geometry.json"
    geo = geo if geo is not None and Path(geo).is_file() else None
    if kwargs.get("tau") is None and geo is not None:
        try:
            kwargs["tau"] = float(json.loads(Path(geo).read_text())["tau"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return seam_report(mesh, scene_dir, partition_dir if partition_dir is not None else layout["partition"], **kwargs)
