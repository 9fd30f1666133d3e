"""Structure-aware supervoxels (step 3 of docs/method.md's chain): seed allocation, seed placement,
relocation, assignment.

Pure numpy / scipy functions on plain arrays (no nerfstudio, no dependency on the feature module):
``xyz [P, 3]`` positions, ``normals [P, 3]`` the robust normals N_P (unsigned: only the line matters,
they need not be unit length), ``lab [P, 3]`` CIELab colours, ``curvature [P]`` l3 / (l1 + l2 + l3).

Pipeline::

    seeds = place_seeds(xyz, curvature, 12, normals=normals, lab=lab)  # allocate_seeds + FPS / Lloyd
    seeds = relocate_seeds(xyz, normals, lab, seeds)                   # lowest-gradient nearby point
    labels = assign_supervoxels(xyz, normals, lab, seeds)              # [P] in 0..K-1
    # then stars_gs_ns.partition.rag.merge_supervoxels(xyz, normals, labels)

Interpretation choices (the method text leaves them open)
-----------------------------------------------------------
* **Seed voxels.** The voxels used for seed allocation are the non-empty cells of a coarse *XY* grid
  (vertical columns: aerial scenes are 2.5D, a column holds a roof together with the ground around
  it). The square cell side is chosen so that the number of non-empty columns is closest to
  ``round(0.75 * k_total)`` (ties: the larger cell). With ``M ~ 0.75 K`` voxels the quotas
  ``K (1 + r_i) / sum_j (1 + r_j)`` lie in about [0.9, 1.8]: every column receives one seed and the
  most curved ones a second -- coverage first, the curvature bias second. (With ``M >> K`` all
  quotas are below one and the largest-remainder rule would hand single seeds to the ``K`` most
  curved voxels only, leaving most of the scene seedless.) ``cells=`` overrides the target.
* **Seeds inside a voxel.** ``K_i`` seeds in a column start by farthest-point sampling of its points
  in XY, beginning at the point nearest the column's XY centroid, then a few Lloyd (k-means)
  iterations in XY spread them evenly (plain farthest-point sampling pushes seeds to the column
  corners, next to the seeds of the neighbouring columns). Each centre snaps to a point of its cluster:
  the nearest in XY, or -- given normals / Lab -- the point best matching the cluster's dominant normal
  and median colour near the centre (see :func:`place_seeds`).
* **Gradients for relocation.** For a point with kNN neighbourhood N(p) (``k_grad`` neighbours):
  ``|grad N|^2 = mean_j (1 - (n_p . n_j)^2)`` (squared sine of the unsigned normal angle) and
  ``|grad C|^2 = mean_j |Lab_p - Lab_j|^2 / lab_scale^2``; G is their sum. Differences are not divided
  by the neighbour distance (that would favour sparse areas). A seed moves to the point of lowest G
  among the points within ``0.2 R_grid`` of it (at least its ``k`` nearest: a neighbourhood of a few
  points could not get a seed off a tree canopy); candidates within 1e-9 of the lowest G count as
  equal and the one nearest the original seed wins (exactly flat synthetic data has many G = 0
  points). Seeds stay distinct (processed in order; a taken point is skipped).
* **Normalization in D.** ``D^2 = (d_z / (2 R_grid))^2 + d_n^2 + (d_c / lab_scale)^2`` with
  ``d_z = sqrt(|dxy|^2 + beta_z dz^2)``, ``d_n = 1 - |N_P . N_S|`` (already in [0, 1]) and
  ``d_c = |Lab_P - Lab_S|`` with ``lab_scale = 100`` (the L* range). d_z / (2 R_grid) is in [0, 1]
  on every point a seed may claim. Optional weights ``w_z, w_n, w_c`` multiply the three terms.
  R_grid = cbrt(V / K), V the volume of the axis-aligned bounding box (each extent floored at
  1e-9 of the diagonal); ``radius=`` overrides R_grid.
* **Unreached points.** A point with no seed within ``d_z <= 2 R_grid`` takes the label of its nearest
  (Euclidean) reached point: labels propagate outwards from the reached area, so a region grows into
  the empty space next to it instead of a far seed claiming an isolated patch. Seeds always reach
  themselves, so there is always a reached point.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "percentile_rank",
    "allocate_seeds",
    "choose_seed_grid",
    "place_seeds",
    "seed_gradient",
    "relocate_seeds",
    "grid_radius",
    "assign_supervoxels",
]


# ----------------------------------------------------------------------------------------- helpers
def _as_points(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{name} must have shape [P, 3], got {xyz.shape}")
    return xyz


def _unit(v: np.ndarray) -> np.ndarray:
    """Rows of v [N, 3] scaled to unit length (zero rows stay zero)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _check_k_total(k_total, n_points: int) -> int:
    if isinstance(k_total, bool) or int(k_total) != k_total:
        raise ValueError(f"k_total must be an integer, got {k_total!r}")
    k_total = int(k_total)
    if k_total < 1:
        raise ValueError(f"k_total must be >= 1, got {k_total}")
    if k_total > n_points:
        raise ValueError(f"k_total={k_total} exceeds the number of points ({n_points})")
    return k_total


def _first_min(values: np.ndarray, rel_tol: float = 1e-9) -> int:
    """Index of the first entry of ``values`` [N] within ``rel_tol`` (relative to the largest |value|, at
    least 1e-300) of the minimum. Exact ties (e.g. two points equidistant from their centroid) would
    otherwise go by rounding noise, which differs between frames; this makes them go by position."""
    values = np.asarray(values, np.float64)
    finite = values[np.isfinite(values)]
    if len(finite) == 0:
        return int(np.argmin(values))
    tol = rel_tol * max(float(np.abs(finite).max()), 1e-300)
    return int(np.flatnonzero(values <= finite.min() + tol)[0])


def percentile_rank(values: np.ndarray) -> np.ndarray:
    """Percentile rank in [0, 1] of each entry of ``values`` [M]: (rank - 1) / (M - 1) with ranks
    1..M ascending and ties sharing their average rank (so equal values get equal ranks). M = 1 gives 0."""
    values = np.asarray(values, dtype=np.float64).ravel()
    m = values.size
    if m <= 1:
        return np.zeros(m)
    order = np.argsort(values, kind="stable")
    sv = values[order]
    ranks = np.empty(m)
    # average rank over runs of equal values
    starts = np.flatnonzero(np.concatenate([[True], sv[1:] != sv[:-1]]))
    ends = np.concatenate([starts[1:], [m]])
    avg = 0.5 * (starts + ends - 1)  # 0-based average position of each run
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks / (m - 1)


# ----------------------------------------------------------------------------------------- allocation
def allocate_seeds(
    voxel_curvature: np.ndarray, k_total: int = 12, voxel_sizes: Optional[np.ndarray] = None
) -> np.ndarray:
    """Seeds per voxel from curvature ranks.

    Quota ``q_i = k_total (1 + r_i) / sum_j (1 + r_j)`` with r_i the percentile rank
    (:func:`percentile_rank`) of voxel i's mean curvature; counts are ``floor(q_i)`` plus one for the
    ``k_total - sum floor(q)`` voxels with the largest remainders ``q_i - floor(q_i)`` (ties: higher
    rank first, then lower index). Higher rank never gets fewer seeds.

    Args:
        voxel_curvature: [M] mean curvature of each non-empty voxel (NaN counts as the lowest).
        k_total: total number of seeds (>= 1).
        voxel_sizes: optional [M] number of points per voxel. When given, a voxel never gets more seeds
            than points: the excess goes to the voxels with room, again by largest remainder (this cap
            can break the monotonicity above), and ``k_total`` may not exceed ``sum(voxel_sizes)``.
    Returns:
        counts [M] int64, summing exactly to ``k_total``.
    Raises:
        ValueError: ``k_total`` < 1 or not an integer; ``k_total`` > ``sum(voxel_sizes)`` (the number of
            points) when sizes are given; no voxels.
    """
    curv = np.asarray(voxel_curvature, dtype=np.float64).ravel()
    m = curv.size
    if m == 0:
        raise ValueError("voxel_curvature is empty: no voxels to put seeds in")
    if voxel_sizes is not None:
        sizes = np.asarray(voxel_sizes, dtype=np.int64).ravel()
        if sizes.shape != (m,):
            raise ValueError(f"voxel_sizes must have shape [{m}], got {sizes.shape}")
        if (sizes < 0).any():
            raise ValueError("voxel_sizes must be non-negative")
        _check_k_total(k_total, int(sizes.sum()))
    else:
        sizes = None
        _check_k_total(k_total, np.iinfo(np.int64).max)
    k_total = int(k_total)
    curv = np.where(np.isfinite(curv), curv, -np.inf)
    r = percentile_rank(curv)
    w = 1.0 + r
    quota = k_total * w / w.sum()
    counts = np.floor(quota + 1e-12).astype(np.int64)
    counts = np.minimum(counts, k_total)
    if sizes is not None:
        counts = np.minimum(counts, sizes)
    rem = quota - counts
    left = k_total - int(counts.sum())
    idx = np.arange(m)
    while left > 0:
        room = np.ones(m, bool) if sizes is None else counts < sizes
        # largest remainder first, then higher rank, then lower index
        order = np.lexsort((idx, -r, -rem))
        order = order[room[order]]
        take = order[:left]
        counts[take] += 1
        rem[take] -= 1.0
        left = k_total - int(counts.sum())
    return counts


# ----------------------------------------------------------------------------------------- placement
def _grid_cells(xy: np.ndarray, lo: np.ndarray, side: float) -> np.ndarray:
    ij = np.floor((xy - lo) / side).astype(np.int64)
    return ij[:, 0] * (int(ij[:, 1].max()) + 1 if len(ij) else 1) + ij[:, 1]


def choose_seed_grid(xyz: np.ndarray, k_total: int, cells: Optional[int] = None, sample: int = 100_000) -> float:
    """Side (m) of the square XY cells used as seed voxels: the candidate side whose number of non-empty
    cells is closest to ``cells`` (default ``round(0.75 k_total)``, at least 1); ties go to the larger side.
    Candidates: 64 sides in geometric progression from the larger XY extent down to 1/(2 sqrt(4 K) + 2)
    of it. Counted on an evenly strided subsample of at most ``sample`` points.

    Args:
        xyz: [P, 3]. Returns: cell side (float, > 0).
    """
    xyz = _as_points(xyz)
    target = max(1, int(round(0.75 * k_total))) if cells is None else max(1, int(cells))
    step = max(1, len(xyz) // sample)
    xy = xyz[::step, :2]
    lo = xy.min(0)
    ext = float(max((xy.max(0) - lo).max(), 1e-12))
    ext_full = float(max((xyz[:, :2].max(0) - xyz[:, :2].min(0)).max(), 1e-12))
    smallest = ext / (2.0 * math.sqrt(4.0 * max(target, k_total)) + 2.0)
    sides = np.geomspace(ext_full * (1 + 1e-9), smallest, 64)
    best, best_err = sides[0], None
    for s in sides:
        n = np.unique(_grid_cells(xy, lo, s)).size
        err = abs(n - target)
        if best_err is None or err < best_err:
            best, best_err = s, err
    return float(best)


def _spread_in_voxel(xy: np.ndarray, count: int, iters: int) -> Tuple[np.ndarray, np.ndarray]:
    """``count`` well-spread centres in a voxel with points xy [N, 2]: farthest-point sampling from the
    point nearest the centroid, then Lloyd iterations (on an evenly strided subsample of <= 20k points).
    Returns (centres [count, 2], cluster [N] int: nearest centre of each point)."""
    n = len(xy)
    first = _first_min(((xy - xy.mean(0)) ** 2).sum(1))
    chosen = [first]
    d2 = ((xy - xy[first]) ** 2).sum(1)
    for _ in range(count - 1):
        nxt = _first_min(-d2)
        chosen.append(nxt)
        d2 = np.minimum(d2, ((xy - xy[nxt]) ** 2).sum(1))
    centres = xy[chosen].copy()
    if count > 1:
        sub = xy[:: max(1, n // 20_000)]
        for _ in range(iters):
            a = np.argmin(((sub[:, None, :] - centres[None]) ** 2).sum(2), axis=1)
            for c in range(count):
                m = a == c
                if m.any():
                    centres[c] = sub[m].mean(0)
    if count == 1:
        return centres, np.zeros(n, np.int64)
    cluster = np.empty(n, np.int64)
    for a0 in range(0, n, 65536):
        a1 = min(n, a0 + 65536)
        cluster[a0:a1] = np.argmin(((xy[a0:a1, None, :] - centres[None]) ** 2).sum(2), axis=1)
    return centres, cluster


def _dominant_normal(n: np.ndarray) -> np.ndarray:
    """Principal eigenvector [3] of the scatter of unit normals n [N, 3] (unsigned mean normal)."""
    _, vec = np.linalg.eigh(n.T @ n)
    return vec[:, -1]


def place_seeds(
    xyz: np.ndarray,
    curvature: np.ndarray,
    k_total: int = 12,
    cells: Optional[int] = None,
    lloyd_iters: int = 5,
    normals: Optional[np.ndarray] = None,
    lab: Optional[np.ndarray] = None,
    lab_scale: float = 100.0,
    return_voxels: bool = False,
    seed: Optional[int] = None,
):
    """Initial seeds: coarse XY voxels (:func:`choose_seed_grid`), counts by :func:`allocate_seeds` on
    the voxels' mean curvature, ``K_i`` centres spread inside each voxel (see the module docstring).

    Each centre snaps to a point of its cluster (the voxel points nearest it in XY). Without ``normals``
    / ``lab`` that is the point nearest the centre in XY. With them, the point minimizing
    ``(dxy / (2 R_grid))^2 + (1 - |n . N_c|)^2 + (|Lab - Lab_c| / lab_scale)^2``, N_c the cluster's
    unsigned mean normal and Lab_c its median colour (each term optional): the seed is a point typical
    of the cluster's dominant surface near its centre, not whatever stands there (in a column of an
    aerial scene the point nearest the XY centre is often a facade or a tree). Seeds are distinct.

    Args:
        xyz: [P, 3] positions. curvature: [P] per-point curvature (NaN ignored in the voxel means).
        k_total: number of seeds K (1 <= K <= P). cells: target number of non-empty voxels.
        lloyd_iters: Lloyd iterations spreading several seeds of one voxel.
        normals: optional [P, 3] (unsigned). lab: optional [P, 3] CIELab.
        return_voxels: also return ``voxel_of_point [P]`` (voxel index 0..M-1) and ``counts [M]``.
        seed: accepted for callers that pass a random seed; unused (placement draws no random numbers,
            the result is a function of the inputs alone).
    Returns:
        seed_idx [K] int64 distinct point indices, grouped by voxel (voxels in cell-key order);
        with ``return_voxels``: ``(seed_idx, voxel_of_point, counts)``.
    Raises:
        ValueError: k_total < 1 or > P; curvature of the wrong length.
    """
    xyz = _as_points(xyz)
    p = len(xyz)
    k_total = _check_k_total(k_total, p)
    curvature = np.asarray(curvature, dtype=np.float64).ravel()
    if curvature.shape != (p,):
        raise ValueError(f"curvature must have shape [{p}], got {curvature.shape}")
    nrm = _unit(normals) if normals is not None else None
    labv = np.asarray(lab, dtype=np.float64) if lab is not None else None
    reach = 2.0 * grid_radius(xyz, k_total)
    side = choose_seed_grid(xyz, k_total, cells)
    lo = xyz[:, :2].min(0)
    keys = _grid_cells(xyz[:, :2], lo, side)
    _, vox = np.unique(keys, return_inverse=True)
    vox = vox.ravel()
    m = int(vox.max()) + 1
    sizes = np.bincount(vox, minlength=m)
    finite = np.isfinite(curvature)
    csum = np.bincount(vox[finite], weights=curvature[finite], minlength=m)
    cnum = np.bincount(vox[finite], minlength=m)
    vcurv = np.where(cnum > 0, csum / np.maximum(cnum, 1), np.nan)
    counts = allocate_seeds(vcurv, k_total, voxel_sizes=sizes)
    order = np.argsort(vox, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    seeds = []
    taken = np.zeros(p, bool)
    for v in np.flatnonzero(counts):
        members = order[starts[v] : starts[v + 1]]
        centres, cluster = _spread_in_voxel(xyz[members, :2], int(counts[v]), lloyd_iters)
        for c in range(len(centres)):
            pts = members[cluster == c]
            if len(pts) == 0:
                pts = members
            score = ((xyz[pts, :2] - centres[c]) ** 2).sum(1) / reach**2
            if nrm is not None:
                score = score + (1.0 - np.abs(nrm[pts] @ _dominant_normal(nrm[pts]))) ** 2
            if labv is not None:
                score = score + ((labv[pts] - np.median(labv[pts], axis=0)) ** 2).sum(1) / lab_scale**2
            score = np.where(taken[pts], np.inf, score)
            if not np.isfinite(score).any():  # whole cluster taken: any free voxel point
                pts = members[~taken[members]]
                score = ((xyz[pts, :2] - centres[c]) ** 2).sum(1)
            j = int(pts[_first_min(score)])
            taken[j] = True
            seeds.append(j)
    seed_idx = np.asarray(seeds, dtype=np.int64)
    if return_voxels:
        return seed_idx, vox.astype(np.int64), counts
    return seed_idx


# ----------------------------------------------------------------------------------------- relocation
def seed_gradient(
    xyz: np.ndarray,
    normals: np.ndarray,
    lab: np.ndarray,
    index: np.ndarray,
    k_grad: int = 8,
    lab_scale: float = 100.0,
    tree: Optional[cKDTree] = None,
) -> np.ndarray:
    """G = |grad N|^2 + |grad C|^2 at the points ``index`` [Q], from their ``k_grad`` nearest neighbours:
    ``mean_j (1 - (n_p . n_j)^2) + mean_j |Lab_p - Lab_j|^2 / lab_scale^2``.

    Args:
        xyz [P, 3], normals [P, 3] (unsigned), lab [P, 3], index [Q] int. Returns: G [Q] float64.
    """
    xyz = _as_points(xyz)
    nrm = _unit(normals)
    lab = np.asarray(lab, dtype=np.float64)
    index = np.asarray(index, dtype=np.int64).ravel()
    if len(xyz) < 2 or len(index) == 0:
        return np.zeros(len(index))
    tree = cKDTree(xyz) if tree is None else tree
    kk = min(int(k_grad) + 1, len(xyz))
    _, nb = tree.query(xyz[index], k=kk)
    nb = nb[:, 1:]  # drop the point itself
    dots = np.einsum("qd,qkd->qk", nrm[index], nrm[nb])
    g_n = (1.0 - dots**2).clip(min=0).mean(1)
    g_c = (((lab[nb] - lab[index][:, None, :]) ** 2).sum(2)).mean(1) / float(lab_scale) ** 2
    return g_n + g_c


def relocate_seeds(
    xyz: np.ndarray,
    normals: np.ndarray,
    lab: np.ndarray,
    seed_idx: np.ndarray,
    k: int = 32,
    radius: Optional[float] = None,
    k_grad: int = 8,
    lab_scale: float = 100.0,
    tol: float = 1e-9,
    max_candidates: int = 4096,
) -> np.ndarray:
    """Move each seed to the lowest-gradient point of its neighbourhood.

    Neighbourhood: the points within ``radius`` of the seed (default ``0.2 R_grid``, see
    :func:`grid_radius` with K = len(seed_idx); 0 disables it), but at least the ``k`` nearest points
    (the seed included) and at most the ``max_candidates`` nearest. The radius is what lets a seed that
    starts on a small curved object (a tree canopy: G > 0 everywhere on it) leave it; ``k`` guarantees a
    neighbourhood in sparse areas. G from :func:`seed_gradient`. Candidates with G <= min G + ``tol``
    count as tied; the tied candidate nearest the original seed wins (then the lower index). Seeds are
    processed in order and stay distinct: a point already taken by an earlier seed is skipped.

    Args:
        xyz [P, 3], normals [P, 3], lab [P, 3], seed_idx [K] int.
    Returns:
        seed_idx [K] int64 (same order as the input).
    """
    xyz = _as_points(xyz)
    seed_idx = np.asarray(seed_idx, dtype=np.int64).ravel()
    p = len(xyz)
    if len(seed_idx) == 0:
        return seed_idx.copy()
    if radius is None:
        radius = 0.2 * grid_radius(xyz, len(seed_idx))
    tree = cKDTree(xyz)
    kk = min(max(int(k), 1), p)
    if radius > 0:
        cap = min(max(int(max_candidates), kk), p)
        dist, cand = tree.query(xyz[seed_idx], k=cap)
        dist, cand = dist.reshape(len(seed_idx), cap), cand.reshape(len(seed_idx), cap)
        width = max(kk, int((dist <= radius).sum(1).max()))
        dist, cand = dist[:, :width], cand[:, :width]
        # beyond each seed's own neighbourhood: mark as unusable (inf distance)
        outside = (dist > radius) & (np.arange(width)[None, :] >= kk)
    else:
        dist, cand = tree.query(xyz[seed_idx], k=kk)
        dist, cand = dist.reshape(len(seed_idx), kk), cand.reshape(len(seed_idx), kk)
        outside = np.zeros(cand.shape, bool)
    uniq, inv = np.unique(cand, return_inverse=True)
    g = seed_gradient(xyz, normals, lab, uniq, k_grad=k_grad, lab_scale=lab_scale, tree=tree)[inv.reshape(cand.shape)]
    out = np.empty_like(seed_idx)
    taken = set()
    for s in range(len(seed_idx)):
        free = np.array([int(c) not in taken for c in cand[s]]) & ~outside[s]
        if not free.any():  # every candidate taken: keep the original point if free, else the first free point
            rest = np.setdiff1d(np.arange(p), np.fromiter(taken, np.int64))
            choice = int(seed_idx[s]) if int(seed_idx[s]) not in taken else int(rest[0])
        else:
            gs = np.where(free, g[s], np.inf)
            tied = gs <= gs.min() + tol
            order = np.lexsort((cand[s], dist[s], ~tied))
            choice = int(cand[s][order[0]])
        taken.add(choice)
        out[s] = choice
    return out


# ----------------------------------------------------------------------------------------- assignment
def grid_radius(xyz: np.ndarray, k_total: int) -> float:
    """R_grid = cbrt(V / k_total), V the axis-aligned bounding-box volume of ``xyz`` [P, 3]
    (each extent floored at 1e-9 of the box diagonal so flat scenes do not give 0)."""
    xyz = _as_points(xyz)
    ext = xyz.max(0) - xyz.min(0)
    diag = float(np.linalg.norm(ext))
    ext = np.maximum(ext, max(diag, 1e-12) * 1e-9)
    return float(np.cbrt(np.prod(ext) / max(int(k_total), 1)))


def assign_supervoxels(
    xyz: np.ndarray,
    normals: np.ndarray,
    lab: np.ndarray,
    seed_idx: np.ndarray,
    beta_z: float = 2.0,
    radius: Optional[float] = None,
    lab_scale: float = 100.0,
    w_z: float = 1.0,
    w_n: float = 1.0,
    w_c: float = 1.0,
    chunk: int = 131_072,
    max_candidates: int = 64,
    return_distance: bool = False,
):
    """Label every point with the seed minimizing D (see the module docstring for the normalization).

    A seed may claim a point only if ``d_z = sqrt(|dxy|^2 + beta_z dz^2) <= 2 R_grid``; unreached points
    take the label of their nearest reached point. Chunked over points; with more than
    ``max_candidates`` seeds only the ``max_candidates`` nearest seeds in d_z are compared (exact for
    K <= max_candidates). Ties go to the lower seed index, so a seed always labels its own point
    (unless two seeds share a position).

    Args:
        xyz [P, 3], normals [P, 3] (unsigned), lab [P, 3], seed_idx [K] int point indices.
        beta_z: vertical weight in d_z. radius: R_grid override (default :func:`grid_radius`).
        return_distance: also return D [P] (inf for unreached points).
    Returns:
        labels [P] int64 in 0..K-1 (index into ``seed_idx``); with ``return_distance``: (labels, D).
    """
    xyz = _as_points(xyz)
    p = len(xyz)
    seed_idx = np.asarray(seed_idx, dtype=np.int64).ravel()
    k = len(seed_idx)
    if k < 1:
        raise ValueError("seed_idx is empty: need at least one seed")
    if seed_idx.min() < 0 or seed_idx.max() >= p:
        raise ValueError("seed_idx holds indices outside 0..P-1")
    nrm = _unit(normals)
    lab = np.asarray(lab, dtype=np.float64)
    r_grid = grid_radius(xyz, k) if radius is None else float(radius)
    reach = 2.0 * r_grid
    sq = math.sqrt(float(beta_z))
    scale = np.array([1.0, 1.0, sq])
    s_xyz, s_n, s_c = xyz[seed_idx] * scale, nrm[seed_idx], lab[seed_idx]
    labels = np.full(p, -1, dtype=np.int64)
    dmin = np.full(p, np.inf)
    inv_reach2 = (w_z / reach) ** 2 if reach > 0 else np.inf
    inv_lab2 = (w_c / float(lab_scale)) ** 2
    tree = cKDTree(s_xyz) if k > max_candidates else None
    kc = k if tree is None else max_candidates
    chunk = max(1024, min(int(chunk), 4_000_000 // max(kc, 1)))  # bounded [chunk, K, 3] temporaries
    for a in range(0, p, chunk):
        b = min(p, a + chunk)
        q = xyz[a:b] * scale
        if tree is None:
            cand = np.broadcast_to(np.arange(k), (b - a, k))
            dz2 = ((q[:, None, :] - s_xyz[None]) ** 2).sum(2)
        else:
            dz, cand = tree.query(q, k=max_candidates)
            dz2 = dz**2
        within = dz2 <= reach * reach * (1 + 1e-12)
        dn = w_n * (1.0 - np.abs(np.einsum("pd,pkd->pk", nrm[a:b], s_n[cand]) if tree is not None else nrm[a:b] @ s_n.T))
        dc2 = ((lab[a:b, None, :] - s_c[cand]) ** 2).sum(2)
        d2 = dz2 * inv_reach2 + dn**2 + dc2 * inv_lab2
        d2 = np.where(within, d2, np.inf)
        j = np.argmin(d2, axis=1)
        best = d2[np.arange(b - a), j]
        ok = np.isfinite(best)
        labels[a:b] = np.where(ok, np.asarray(cand)[np.arange(b - a), j], -1)
        dmin[a:b] = np.sqrt(best)
    # every seed labels its own point (D = 0 up to rounding); with repeated seed indices the first wins
    for s in range(k - 1, -1, -1):
        labels[seed_idx[s]] = s
        dmin[seed_idx[s]] = 0.0
    miss = labels < 0
    if miss.any():
        reached = np.flatnonzero(~miss)
        _, nn = cKDTree(xyz[reached]).query(xyz[miss], k=1)
        labels[miss] = labels[reached[nn]]
    if return_distance:
        return labels, dmin
    return labels
