"""Partition baselines for the ablation (numpy only), with the same output as the structure-aware
partition: labels per point (0..R-1) and, through :func:`stars_gs_ns.partition.rag.regions_from_labels`,
the region list.

* :func:`grid_partition` -- camera-position grid (VastGaussian-like): ``m x n`` equal cells over the XY
  bounding box of the camera centres; a point's label is the cell containing its XY position (points
  outside the camera box go to the nearest border cell). Each cell is then expanded by ``expand`` (20 %)
  of its size on every side; the expanded boxes are ``cell_bounds`` and define the overlap
  (:func:`points_in_bounds`), the labels stay the own cell's.
* :func:`density_partition` -- point-density kd split (BlockGaussian-like): starting from one region,
  repeatedly split the region with the most points (ties: the lower position in the list) along its longer
  XY extent at the median point, until there are ``k`` regions.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["grid_partition", "points_in_bounds", "density_partition"]


def _as_points(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {xyz.shape}")
    return xyz


def grid_partition(
    xyz: np.ndarray, camera_centers: np.ndarray, m: int, n: int, expand: float = 0.2
) -> Tuple[np.ndarray, np.ndarray]:
    """Camera-position grid partition.

    Args:
        xyz: [P, 3] points. camera_centers: [V, 3] camera centres (world frame, z up).
        m, n: number of cells along x and along y (>= 1).
        expand: each cell side moves outwards by ``expand`` x the cell's width (x) / height (y), so an
            expanded cell is ``(1 + 2 expand)`` times as wide. An axis on which the camera centres have
            no extent uses the points' extent instead.
    Returns:
        labels [P] int64: cell ``i * n + j`` for x-column i (0..m-1) and y-row j (0..n-1);
        cell_bounds [m * n, 2, 3]: min / max corners of the expanded cells (z: the points' z range).
    """
    xyz = _as_points(xyz)
    cams = _as_points(camera_centers, "camera_centers")
    if int(m) != m or int(n) != n or m < 1 or n < 1:
        raise ValueError(f"m and n must be integers >= 1, got m={m}, n={n}")
    if len(cams) == 0:
        raise ValueError("camera_centers is empty")
    if expand < 0:
        raise ValueError(f"expand must be >= 0, got {expand}")
    m, n = int(m), int(n)
    lo, hi = cams[:, :2].min(0), cams[:, :2].max(0)
    if len(xyz):
        plo, phi = xyz[:, :2].min(0), xyz[:, :2].max(0)
        flat = hi - lo <= 0
        lo, hi = np.where(flat, np.minimum(lo, plo), lo), np.where(flat, np.maximum(hi, phi), hi)
    size = np.maximum(hi - lo, 1e-12) / np.array([m, n])
    if len(xyz):
        ij = np.floor((xyz[:, :2] - lo) / size).astype(np.int64)
        i = np.clip(ij[:, 0], 0, m - 1)
        j = np.clip(ij[:, 1], 0, n - 1)
        labels = i * n + j
        zlo, zhi = float(xyz[:, 2].min()), float(xyz[:, 2].max())
    else:
        labels = np.zeros(0, np.int64)
        zlo = zhi = 0.0
    ci, cj = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    ci, cj = ci.ravel(), cj.ravel()
    bounds = np.zeros((m * n, 2, 3))
    bounds[:, 0, 0] = lo[0] + (ci - expand) * size[0]
    bounds[:, 1, 0] = lo[0] + (ci + 1 + expand) * size[0]
    bounds[:, 0, 1] = lo[1] + (cj - expand) * size[1]
    bounds[:, 1, 1] = lo[1] + (cj + 1 + expand) * size[1]
    bounds[:, 0, 2], bounds[:, 1, 2] = zlo, zhi
    return labels, bounds


def points_in_bounds(xyz: np.ndarray, bounds: np.ndarray, xy_only: bool = True) -> np.ndarray:
    """Membership [P, C] bool of points xyz [P, 3] in boxes bounds [C, 2, 3] (closed), XY only by default."""
    xyz = _as_points(xyz)
    bounds = np.asarray(bounds, dtype=np.float64)
    d = 2 if xy_only else 3
    p = xyz[:, None, :d]
    return np.all((p >= bounds[None, :, 0, :d]) & (p <= bounds[None, :, 1, :d]), axis=2)


def density_partition(xyz: np.ndarray, k: int) -> np.ndarray:
    """Point-density kd split into ``k`` regions.

    The region with the most points is split along its longer XY extent (ties: x) at the median: the
    ``floor(N / 2)`` points with the smallest coordinate (stable order, so ties at the median go by point
    index) form the first half. Splits replace a region by its two halves in place, so the final labels
    follow the in-order traversal of the kd tree (spatially ordered).

    Args:
        xyz: [P, 3]; k: number of regions, 1 <= k <= P.
    Returns:
        labels [P] int64 in 0..k-1; region sizes differ by at most a factor 2 (+-1 point).
    """
    xyz = _as_points(xyz)
    p = len(xyz)
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    if k > p:
        raise ValueError(f"k={k} exceeds the number of points ({p})")
    leaves = [np.arange(p)]
    while len(leaves) < k:
        sizes = np.array([len(l) for l in leaves])
        t = int(np.argmax(sizes))  # first of the largest
        idx = leaves[t]
        ext = xyz[idx, :2].max(0) - xyz[idx, :2].min(0)
        axis = 0 if ext[0] >= ext[1] else 1
        order = idx[np.argsort(xyz[idx, axis], kind="stable")]
        half = len(order) // 2
        leaves[t : t + 1] = [np.sort(order[:half]), np.sort(order[half:])]
    labels = np.empty(p, np.int64)
    for i, l in enumerate(leaves):
        labels[l] = i
    return labels
