"""Region adjacency graph and structure-aware merging (step 4 of docs/method.md's chain). numpy / scipy only.

Regions are the nodes; an edge joins two regions A, B when some point of A lies within ``eps`` of some
point of B (:func:`region_adjacency`; exact, found through an eps-cell hash plus KD-tree checks of the
points in touching cells). ``eps`` defaults to ``eps_factor`` (3) times the median nearest-neighbour
spacing (:func:`default_eps`).

Region statistics: size, mean position mu, and an *unsigned* mean normal N: the principal eigenvector of
the normal scatter ``sum_p n_p n_p^T`` (normals are lines, so +n and -n count the same). All are sums
over points, so merged regions' statistics are exact sums, recomputed after every round.

Merge rule for an adjacent pair (A, B): orient N_B to N_A (flip if N_A . N_B < 0) and let d = mu_A - mu_B;

* angle(N_A, N_B) < ``angle_deg`` (10 deg), i.e. ``|N_A . N_B| > cos(angle_deg)``, and
* ``(N_A x d) . (N_B x d) > tol |d|^2`` (``tol = 1e-9``, so exact zeros do not pass through rounding).

What the cross rule tests: ``(N_A x d) . (N_B x d) = (N_A . N_B) |d|^2 - (N_A . d)(N_B . d)``, the dot
product of the normals' components perpendicular to d (up to a common 90 deg turn). Side-by-side
coplanar patches (d in the plane) give ``|d|^2 > 0``: merge. For *parallel* planes it reduces to
``|d_perp|^2``, the squared offset of the centroids across the normal: positive whenever the centroids
are not exactly stacked along the normal. So a roof and the ground below it with parallel normals are
**not** kept apart by this rule unless the roof's centroid lies exactly above the ground's (then it is 0):
what keeps a roof off the ground is adjacency (no roof point within eps of a ground point; the facades
in between have perpendicular normals). With tilted normals (angle t, vertical offset h, horizontal
offset s along the tilt) the product is ``s (s cos t - h sin t)``: it rejects regions stacked more
steeply than the tilt (0 < s < h tan t) -- e.g. a slightly tilted slab right above another.

Order (deterministic): rounds. Each round evaluates every edge with the current statistics, sorts the
qualifying edges by decreasing ``|N_A . N_B|`` (most parallel first), then by (A, B), and merges greedily
a matching (a region takes part in at most one merge per round); statistics and edges are then
recomputed (edges of merged regions are unions) and the next round starts, until no edge qualifies.
Output labels are renumbered 0..R-1 in order of each region's first point.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Set, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from stars_gs_ns.partition.types import Region

__all__ = [
    "default_eps",
    "region_adjacency",
    "region_stats",
    "merge_test",
    "merge_supervoxels",
    "relabel_contiguous",
    "regions_from_labels",
]

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int64)


def _as_points(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape [P, 3], got {xyz.shape}")
    return xyz


def default_eps(xyz: np.ndarray, factor: float = 3.0, sample: int = 100_000) -> float:
    """``factor`` x the median nearest-neighbour distance of ``xyz`` [P, 3] (evenly strided subsample of at
    most ``sample`` query points against all points; duplicates ignored). Returns a float > 0."""
    xyz = _as_points(xyz)
    if len(xyz) < 2:
        return 1.0
    step = max(1, len(xyz) // sample)
    d, _ = cKDTree(xyz).query(xyz[::step], k=min(len(xyz), 4))
    d = d[:, 1:]
    d = np.where(d > 0, d, np.inf).min(1)
    d = d[np.isfinite(d)]
    med = float(np.median(d)) if len(d) else 1.0
    return factor * med if med > 0 else 1.0


def relabel_contiguous(labels: np.ndarray) -> np.ndarray:
    """Labels [P] renumbered 0..R-1 in order of first occurrence (deterministic)."""
    labels = np.asarray(labels).ravel()
    uniq, first, inv = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(uniq), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(uniq))
    return rank[inv.ravel()]


def region_adjacency(xyz: np.ndarray, labels: np.ndarray, eps: float) -> Set[Tuple[int, int]]:
    """Pairs (a, b), a < b (label values), such that some point labelled a is within ``eps`` (<=) of some
    point labelled b.

    Exact: points are hashed into cubes of side eps; only label pairs present in the same or touching
    cubes (a superset) are candidates, and each candidate is checked with a KD-tree on the points of the
    touching cubes. Cost ~ P log P for the hash plus the boundary points.

    Args:
        xyz [P, 3]; labels [P] int (any values); eps > 0.
    Returns:
        set of (int, int).
    """
    xyz = _as_points(xyz)
    labels = np.asarray(labels, dtype=np.int64).ravel()
    if labels.shape != (len(xyz),):
        raise ValueError(f"labels must have shape [{len(xyz)}], got {labels.shape}")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if len(xyz) == 0:
        return set()
    lab_vals, lab = np.unique(labels, return_inverse=True)
    lab = lab.ravel()
    n_lab = len(lab_vals)
    if n_lab < 2:
        return set()
    ijk = np.floor((xyz - xyz.min(0)) / eps).astype(np.int64) + 1
    dims = ijk.max(0) + 2
    if float(np.prod(dims.astype(np.float64))) * n_lab >= 2.0**62:
        raise ValueError(f"eps={eps} is too small for the extent of xyz (cell hash would overflow)")
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    comb = key * n_lab + lab
    ucomb, row_of_point = np.unique(comb, return_inverse=True)
    row_of_point = row_of_point.ravel()
    ukey, ulab = ucomb // n_lab, ucomb % n_lab
    u = len(ukey)
    srcs, dsts = [], []
    for o in _OFFSETS:
        dk = (o[0] * dims[1] + o[1]) * dims[2] + o[2]
        nk = ukey + dk
        lo = np.searchsorted(ukey, nk, "left")
        hi = np.searchsorted(ukey, nk, "right")
        cnt = hi - lo
        tot = int(cnt.sum())
        if tot == 0:
            continue
        src = np.repeat(np.arange(u), cnt)
        dst = lo[src] + (np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        keep = ulab[src] < ulab[dst]
        srcs.append(src[keep])
        dsts.append(dst[keep])
    if not srcs:
        return set()
    src, dst = np.concatenate(srcs), np.concatenate(dsts)
    if len(src) == 0:
        return set()
    pid = ulab[src] * n_lab + ulab[dst]
    order = np.argsort(pid, kind="stable")
    pid, src, dst = pid[order], src[order], dst[order]
    bounds = np.flatnonzero(np.concatenate([[True], pid[1:] != pid[:-1], [True]]))
    # points grouped by (cell, label) row
    pt_order = np.argsort(row_of_point, kind="stable")
    row_start = np.concatenate([[0], np.cumsum(np.bincount(row_of_point, minlength=u))])

    def points_of(rows: np.ndarray) -> np.ndarray:
        rows = np.unique(rows)
        return np.concatenate([pt_order[row_start[r] : row_start[r + 1]] for r in rows])

    out: Set[Tuple[int, int]] = set()
    for g in range(len(bounds) - 1):
        s, e = bounds[g], bounds[g + 1]
        pa, pb = points_of(src[s:e]), points_of(dst[s:e])
        if len(pa) > len(pb):
            pa, pb = pb, pa
        d, _ = cKDTree(xyz[pb]).query(xyz[pa], k=1, distance_upper_bound=eps * (1 + 1e-9))
        if np.any(d <= eps):
            a, b = int(lab_vals[ulab[src[s]]]), int(lab_vals[ulab[dst[s]]])
            out.add((min(a, b), max(a, b)))
    return out


def region_stats(xyz: np.ndarray, normals: np.ndarray, labels: np.ndarray, n_regions: Optional[int] = None):
    """Sufficient statistics per region for labels [P] in 0..R-1.

    Returns dict: ``count [R]``, ``sum_xyz [R, 3]``, ``scatter [R, 3, 3]`` (sum of n n^T of unit normals).
    """
    xyz = _as_points(xyz)
    labels = np.asarray(labels, dtype=np.int64).ravel()
    r = int(labels.max()) + 1 if n_regions is None else int(n_regions)
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    count = np.bincount(labels, minlength=r).astype(np.float64)
    sum_xyz = np.stack([np.bincount(labels, weights=xyz[:, i], minlength=r) for i in range(3)], 1)
    scatter = np.zeros((r, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            scatter[:, i, j] = scatter[:, j, i] = np.bincount(labels, weights=n[:, i] * n[:, j], minlength=r)
    return dict(count=count, sum_xyz=sum_xyz, scatter=scatter)


def _mean_normals(scatter: np.ndarray) -> np.ndarray:
    """Principal eigenvector [R, 3] of each scatter [R, 3, 3], sign fixed (largest |component| positive)."""
    _, vec = np.linalg.eigh(scatter)
    n = vec[:, :, -1]
    big = np.argmax(np.abs(n), axis=1)
    sgn = np.sign(n[np.arange(len(n)), big])
    return n * np.where(sgn == 0, 1.0, sgn)[:, None]


def merge_test(n_a: np.ndarray, mu_a: np.ndarray, n_b: np.ndarray, mu_b: np.ndarray, angle_deg: float = 10.0, tol: float = 1e-9):
    """The merge rule for arrays of pairs: n_a, mu_a, n_b, mu_b [E, 3] (normals unit, unsigned).

    Returns (ok [E] bool, abs_cos [E], cross [E]) with ``cross = (N_A x d) . (N_B x d)`` after orienting
    N_B to N_A, d = mu_A - mu_B; ok = abs_cos > cos(angle_deg) and cross > tol |d|^2.
    """
    n_a, n_b = np.atleast_2d(n_a), np.atleast_2d(n_b)
    mu_a, mu_b = np.atleast_2d(mu_a), np.atleast_2d(mu_b)
    cos = (n_a * n_b).sum(1)
    n_b = n_b * np.where(cos < 0, -1.0, 1.0)[:, None]
    d = mu_a - mu_b
    cross = (np.cross(n_a, d) * np.cross(n_b, d)).sum(1)
    ok = (np.abs(cos) > math.cos(math.radians(angle_deg))) & (cross > tol * (d * d).sum(1))
    return ok, np.abs(cos), cross


def merge_supervoxels(
    xyz: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    angle_deg: float = 10.0,
    eps: Optional[float] = None,
    eps_factor: float = 3.0,
    adjacency: Optional[Set[Tuple[int, int]]] = None,
    max_points: Optional[int] = None,
    return_info: bool = False,
):
    """Merge adjacent regions by the rule and order in the module docstring.

    Args:
        xyz [P, 3]; normals [P, 3] (unsigned); labels [P] int (any values).
        angle_deg: normal angle threshold. eps: adjacency distance (default :func:`default_eps` with
        ``eps_factor``). adjacency: precomputed :func:`region_adjacency` of ``labels`` (skips that step).
        max_points: optional cap (not part of the paper's rule, default off): a pair qualifies only if
            the merged region has at most this many points. Without it the rule, which holds for any two
            side-by-side regions whose mean normals are both near vertical, merges the connected ground of
            an aerial scene (and everything whose mean normal the ground dominates) into one region.
        return_info: also return a dict with ``eps``, ``rounds``, ``merges`` (list of (a, b) input-label
        pairs in merge order) and ``adjacency`` (set of pairs of the output labels).
    Returns:
        labels [P] int64 in 0..R-1 (first-occurrence order); with ``return_info``: (labels, info).
    """
    xyz = _as_points(xyz)
    labels = np.asarray(labels, dtype=np.int64).ravel()
    if labels.shape != (len(xyz),):
        raise ValueError(f"labels must have shape [{len(xyz)}], got {labels.shape}")
    if len(xyz) == 0:
        return (labels.copy(), {}) if return_info else labels.copy()
    vals, lab = np.unique(labels, return_inverse=True)
    lab = lab.ravel()
    r = len(vals)
    if eps is None:
        eps = default_eps(xyz, eps_factor)
    if adjacency is None:
        adjacency = region_adjacency(xyz, lab, eps)
    else:
        pos = {int(v): i for i, v in enumerate(vals)}
        adjacency = {(min(pos[a], pos[b]), max(pos[a], pos[b])) for a, b in adjacency if a in pos and b in pos and a != b}
    st = region_stats(xyz, normals, lab, r)
    count, sum_xyz, scatter = st["count"], st["sum_xyz"], st["scatter"]
    parent = np.arange(r)
    edges = np.array(sorted(adjacency), dtype=np.int64).reshape(-1, 2)
    merges: List[Tuple[int, int]] = []
    rounds = 0
    while len(edges):
        nrm = _mean_normals(scatter[edges.ravel()]).reshape(-1, 2, 3)
        mu = (sum_xyz[edges.ravel()] / count[edges.ravel(), None]).reshape(-1, 2, 3)
        ok, cos, _ = merge_test(nrm[:, 0], mu[:, 0], nrm[:, 1], mu[:, 1], angle_deg)
        if max_points is not None:
            ok &= count[edges[:, 0]] + count[edges[:, 1]] <= max_points
        if not ok.any():
            break
        rounds += 1
        cand = np.flatnonzero(ok)
        cand = cand[np.lexsort((edges[cand, 1], edges[cand, 0], -cos[cand]))]
        used = np.zeros(r, bool)
        for e in cand:
            a, b = edges[e]
            if used[a] or used[b]:
                continue
            used[a] = used[b] = True
            keep, gone = min(a, b), max(a, b)
            parent[parent == gone] = keep
            count[keep] += count[gone]
            sum_xyz[keep] += sum_xyz[gone]
            scatter[keep] += scatter[gone]
            merges.append((int(vals[keep]), int(vals[gone])))
        # map edges to current roots (parent[] of a root is itself), drop self loops and duplicates
        e2 = parent[edges]
        e2 = np.sort(e2, axis=1)
        e2 = e2[e2[:, 0] != e2[:, 1]]
        edges = np.unique(e2, axis=0) if len(e2) else e2.reshape(-1, 2)
    final = relabel_contiguous(parent[lab])
    if not return_info:
        return final
    # adjacency of the output labels: map root pairs through the renumbering
    uroot, first = np.unique(parent[lab], return_index=True)
    root_to_new = {int(a): int(b) for a, b in zip(uroot, final[first])}
    adj_out = {tuple(sorted((root_to_new[int(a)], root_to_new[int(b)]))) for a, b in edges}
    return final, dict(eps=float(eps), rounds=rounds, merges=merges, adjacency=adj_out)


def regions_from_labels(
    xyz: np.ndarray,
    labels: np.ndarray,
    normals: Optional[np.ndarray] = None,
    adjacency: Optional[Set[Tuple[int, int]]] = None,
    eps: Optional[float] = None,
    seeds: Optional[Dict[int, int]] = None,
) -> List[Region]:
    """The region list for labels [P] in 0..R-1: one :class:`Region` per label with ``point_index``,
    unsigned mean ``normal`` [3] (+z when ``normals`` is None), ``bounds`` [2, 3], ``neighbours`` (from
    ``adjacency`` or, when None, :func:`region_adjacency` with ``eps`` / :func:`default_eps`) and
    ``seed_index`` from ``seeds`` {label: point index}. ``views`` is left empty (filled by view assignment).
    """
    xyz = _as_points(xyz)
    labels = np.asarray(labels, dtype=np.int64).ravel()
    r = int(labels.max()) + 1 if len(labels) else 0
    if adjacency is None:
        adjacency = region_adjacency(xyz, labels, default_eps(xyz) if eps is None else eps) if r > 1 else set()
    nbrs: Dict[int, List[int]] = {i: [] for i in range(r)}
    for a, b in sorted(adjacency):
        nbrs[a].append(b)
        nbrs[b].append(a)
    if normals is not None:
        nrm = _mean_normals(region_stats(xyz, normals, labels, r)["scatter"])
    else:
        nrm = np.tile([0.0, 0.0, 1.0], (r, 1))
    order = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(labels, minlength=r))])
    out = []
    for i in range(r):
        idx = np.sort(order[starts[i] : starts[i + 1]])
        bounds = np.stack([xyz[idx].min(0), xyz[idx].max(0)]) if len(idx) else np.zeros((2, 3))
        out.append(
            Region(rid=i, point_index=idx, normal=nrm[i], bounds=bounds, neighbours=sorted(nbrs[i]),
                   seed_index=None if seeds is None else seeds.get(i))
        )
    return out


def surface_segments(xyz: np.ndarray, normals: np.ndarray, eps: Optional[float] = None,
                     smooth_deg: float = 10.0, max_tilt_deg: float = 70.0) -> np.ndarray:
    """Connected surface pieces: components of the graph linking points closer than `eps` whose
    (unsigned) normals differ by less than `smooth_deg` (one smooth surface: a flat roof, a dome)
    or that both face upwards within `max_tilt_deg` of vertical (the two planes of a gable meet at
    the ridge). Facades (steep normals) separate a roof from the ground, so each roof is a piece.

    Args:
        xyz [P, 3]; normals [P, 3] unit, unsigned.
    Returns:
        segment id [P] int64 (components in first-point order).
    """
    xyz = _as_points(xyz)
    n = len(xyz)
    eps = default_eps(xyz) if eps is None else float(eps)
    pairs = cKDTree(xyz).query_pairs(eps, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        smooth = np.abs(np.einsum("ij,ij->i", normals[i], normals[j])) >= math.cos(math.radians(smooth_deg))
        up = np.abs(normals[:, 2]) >= math.cos(math.radians(max_tilt_deg))
        pairs = pairs[smooth | (up[i] & up[j])]
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])) if len(pairs) else
                       (np.zeros(0, np.int8), (np.zeros(0, int), np.zeros(0, int))), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    return relabel_contiguous(comp)


def keep_segments_whole(labels: np.ndarray, segments: np.ndarray, min_points: int = 20,
                        max_fraction: float = 0.25) -> np.ndarray:
    """Give every planar segment of `min_points`..`max_fraction` x P points the region label most of
    its points have, so region borders do not cut a roof plane (an addition to the paper's
    supervoxel + RAG steps: their borders follow normals and colour, but within a flat roof only
    distance decides). Larger segments (the ground) stay split.

    Args:
        labels [P] region ids; segments [P] segment ids (see `surface_segments`).
    Returns:
        labels [P] int64, renumbered 0..R-1 in first-point order.
    """
    labels = np.asarray(labels, np.int64).copy()
    segments = np.asarray(segments, np.int64)
    size = np.bincount(segments)
    cap = max_fraction * len(labels)
    for s in np.flatnonzero((size >= min_points) & (size <= cap)):
        idx = np.flatnonzero(segments == s)
        labels[idx] = np.bincount(labels[idx]).argmax()
    return relabel_contiguous(labels)
