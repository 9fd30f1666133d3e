"""Radius-bounded k-nearest neighbours of 3D points, on the points' own device.

All backends return the same thing for ``points`` [N, 3] (float, any device):

* ``idx`` [N, K] int64: the (at most) K nearest *other* points with distance strictly below
  ``r_max``, nearest first; ``-1`` pads a row holding fewer than K such points. The query point
  itself is never listed (a duplicate of it at distance 0 is).
* ``dist`` [N, K] (dtype of ``points``): Euclidean distances, ``inf`` where ``idx`` is ``-1``.

Every backend recomputes the final distances with the same torch expression
(:func:`pair_distances`), so backends agree bit for bit on the distance of a pair; they may order
exact ties differently and may disagree on which of two pairs at (numerically) equal distance is
the K-th.

Backends (:func:`radius_knn` picks with ``backend="auto"``):

* ``"open3d"``: ``open3d.core.nns.NearestNeighborSearch`` hybrid search (CPU; CUDA where open3d
  is a CUDA build). Chosen by ``auto`` when open3d imports and supports the tensor's device.
* ``"grid"``: exact pure torch. Uniform grid of cell size ``r_max``; every neighbour of a point
  lies in its own cell or one of the 26 around it. Candidates are gathered per query in chunks of
  at most ``max_candidates`` pairs, so memory stays bounded for millions of points.
* ``"brute"``: chunked all-pairs distances; the reference for tests (O(N^2)).
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import torch
from torch import Tensor

BACKENDS = ("auto", "open3d", "grid", "brute")


# --------------------------------------------------------------------------------------------- helpers


def pair_distances(points: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """Euclidean distance of point pairs.

    Args:
        points: [N, 3]; i, j: [...] int64 indices into points (no -1).
    Returns:
        [...] distances, dtype of points.
    """
    return (points[i] - points[j]).square().sum(-1).sqrt()


def _empty(n: int, k: int, points: Tensor) -> Tuple[Tensor, Tensor]:
    """All-padding result: idx [n, k] = -1, dist [n, k] = inf."""
    idx = torch.full((n, k), -1, dtype=torch.long, device=points.device)
    dist = torch.full((n, k), float("inf"), dtype=points.dtype, device=points.device)
    return idx, dist


def segment_rank(seg: Tensor, *keys: Tensor) -> Tensor:
    """Rank of each element inside its segment, ordered by ``keys`` (first key most significant).

    Ties in all keys keep input order (stable sorts), so callers can encode a final tie-break by
    the order they pass elements in.

    Args:
        seg: [L] int64 segment id of each element (any order, ids >= 0).
        keys: each [L], sortable.
    Returns:
        [L] int64, 0 for the first element of each segment.
    """
    L = seg.numel()
    perm = torch.arange(L, device=seg.device)
    # numpy.lexsort style: stable sorts from the least significant key up to the segment id
    for key in reversed(keys):
        perm = perm[torch.argsort(key[perm], stable=True)]
    perm = perm[torch.argsort(seg[perm], stable=True)]
    seg_sorted = seg[perm]
    n_seg = int(seg_sorted[-1]) + 1 if L else 0
    counts = torch.bincount(seg_sorted, minlength=n_seg)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(perm)
    rank[perm] = torch.arange(L, device=seg.device) - first[seg_sorted]
    return rank


def ragged_topk(seg: Tensor, cand: Tensor, dist: Tensor, n_seg: int, k: int) -> Tuple[Tensor, Tensor]:
    """K nearest candidates per segment from a flat candidate list, as a padded table.

    Args:
        seg: [L] int64 row (segment) of each candidate, in [0, n_seg).
        cand: [L] int64 candidate index.
        dist: [L] candidate distance (ties keep input order).
        n_seg: number of rows; k: columns.
    Returns:
        idx [n_seg, k] int64 (-1 padded), dist [n_seg, k] (inf padded), nearest first.
    """
    idx = torch.full((n_seg, k), -1, dtype=torch.long, device=cand.device)
    out = torch.full((n_seg, k), float("inf"), dtype=dist.dtype, device=cand.device)
    if seg.numel() == 0 or k == 0:
        return idx, out
    rank = segment_rank(seg, dist)
    sel = rank < k
    idx[seg[sel], rank[sel]] = cand[sel]
    out[seg[sel], rank[sel]] = dist[sel]
    return idx, out


def _finalize(points: Tensor, query: Tensor, idx: Tensor, k: int, r_max: float) -> Tuple[Tensor, Tensor]:
    """Drop self / padding / out-of-radius entries, recompute distances, sort, keep K.

    Args:
        points: [N, 3]; query: [Q] int64 index of each row's query point; idx: [Q, C] raw
        neighbour indices (-1 allowed, self allowed, any order).
    Returns:
        idx [Q, k], dist [Q, k] as in the module docstring.
    """
    bad = (idx < 0) | (idx == query[:, None])
    safe = idx.clamp(min=0)
    d = pair_distances(points, query[:, None].expand_as(safe), safe)
    bad |= ~(d < r_max)  # strict radius, as open3d's hybrid search; also drops NaN
    d = d.masked_fill(bad, float("inf"))
    d, order = torch.sort(d, dim=1, stable=True)
    idx = torch.gather(safe, 1, order).masked_fill(torch.isinf(d), -1)
    if idx.shape[1] < k:  # fewer columns than asked (tiny N): pad
        pad_i, pad_d = _empty(idx.shape[0], k - idx.shape[1], points)
        idx, d = torch.cat([idx, pad_i], 1), torch.cat([d, pad_d], 1)
    return idx[:, :k].contiguous(), d[:, :k].contiguous()


def _check(points: Tensor, k: int, r_max: float) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError("points must be a floating point tensor")
    if k < 0 or not r_max > 0:
        raise ValueError(f"need k >= 0 and r_max > 0 (got k={k}, r_max={r_max})")


# --------------------------------------------------------------------------------------------- brute


@torch.no_grad()
def knn_bruteforce(points: Tensor, k: int, r_max: float, chunk: int = 1024) -> Tuple[Tensor, Tensor]:
    """Reference radius-kNN by all-pairs distances, ``chunk`` queries at a time.

    Memory ~ chunk * N distances. O(N^2) time: meant for tests and small N.

    Args:
        points: [N, 3]; k: neighbours per point; r_max: strict radius bound.
    Returns:
        idx [N, k] int64 (-1 padded), dist [N, k] (inf padded), nearest first, self excluded.
    """
    _check(points, k, r_max)
    n = points.shape[0]
    if n < 2 or k == 0:
        return _empty(n, k, points)
    kk = min(k + 1, n)  # +1: self is among the nearest and is removed in _finalize
    rows_i, rows_d = [], []
    for s in range(0, n, chunk):
        q = torch.arange(s, min(s + chunk, n), device=points.device)
        # mm-free cdist: the matmul expansion loses ~1e-4 relative precision in float32
        d = torch.cdist(points[q], points, compute_mode="donot_use_mm_for_euclid_dist")
        d[torch.arange(len(q), device=points.device), q] = float("inf")
        top = torch.topk(d, kk, dim=1, largest=False).indices
        i, dd = _finalize(points, q, top, k, r_max)
        rows_i.append(i)
        rows_d.append(dd)
    return torch.cat(rows_i), torch.cat(rows_d)


# --------------------------------------------------------------------------------------------- grid


def _cell_keys(points: Tensor, cell: float) -> Tuple[Tensor, Tensor]:
    """Linear key of each point's grid cell (z fastest) and the key offsets of the 9 (x, y) columns.

    Cells are shifted by one so every neighbouring cell has non-negative coordinates. Because z
    varies fastest, the three cells (x+dx, y+dy, z-1..z+1) have consecutive keys: in key-sorted
    order their points form one contiguous run, so 9 runs cover all 27 neighbouring cells.

    Returns:
        key [N] int64, offsets [9] int64 (key of the (dx, dy, 0) neighbour minus the point's key).
    """
    c = torch.floor((points - points.min(0).values) / cell).long() + 1
    d = [int(x) for x in (c.max(0).values + 2).tolist()]
    if d[0] * d[1] * d[2] >= 2**62:
        raise ValueError("grid too fine for int64 cell keys: increase r_max or use another backend")
    key = (c[:, 0] * d[1] + c[:, 1]) * d[2] + c[:, 2]
    r = torch.arange(-1, 2, device=points.device)
    ox, oy = torch.meshgrid(r, r, indexing="ij")
    offsets = ((ox * d[1] + oy) * d[2]).reshape(-1)
    return key, offsets


@torch.no_grad()
def knn_grid(
    points: Tensor,
    k: int,
    r_max: float,
    max_candidates: int = 1 << 22,
    query_block: int = 1 << 16,
) -> Tuple[Tensor, Tensor]:
    """Exact radius-kNN on a uniform grid of cell size ``r_max``, in pure torch.

    Points are sorted by cell key. For each query, the points of the 27 cells around its own
    (9 contiguous runs of the sorted array, see :func:`_cell_keys`) are its candidates; every
    point closer than ``r_max`` is among them. Queries are taken in sorted order (spatially
    coherent blocks of ``query_block``) and split so that a chunk holds about ``max_candidates``
    candidate pairs (or one query, if that alone exceeds it): peak memory is
    O(N + max_candidates), never O(N^2).

    Args:
        points: [N, 3] on any device; k: neighbours per point; r_max: strict radius bound.
        max_candidates: candidate pairs per chunk (each costs a few tens of bytes of temporaries).
        query_block: queries per run-lookup block.
    Returns:
        idx [N, k] int64 (-1 padded), dist [N, k] (inf padded), nearest first, self excluded.
    """
    _check(points, k, r_max)
    n = points.shape[0]
    idx, dist = _empty(n, k, points)
    if n < 2 or k == 0:
        return idx, dist
    key, offsets = _cell_keys(points, r_max)
    key_sorted, order = torch.sort(key)
    ps = points[order].contiguous()  # sorted copy: a cell's points are contiguous, gathers stay local
    for b0 in range(0, n, query_block):
        b1 = min(b0 + query_block, n)
        base = key_sorted[b0:b1, None] + offsets[None, :]  # [B, 9] (dx, dy, 0) neighbour keys
        lo = torch.searchsorted(key_sorted, base - 1)  # first point of cell z-1 (or later)
        hi = torch.searchsorted(key_sorted, base + 1, right=True)  # one past cell z+1
        tot = (hi - lo).sum(1)
        # chunk boundaries so that each chunk's candidate total stays near max_candidates
        chunk_id = ((torch.cumsum(tot, 0) - tot) // max_candidates).cpu()
        a = 0
        for b in torch.cumsum(torch.bincount(chunk_id), 0).tolist():
            if b > a:
                i, d = _grid_chunk(ps, b0 + a, lo[a:b], hi[a:b], k, r_max, max_candidates)
                rows = order[b0 + a : b0 + b]
                idx[rows] = torch.where(i >= 0, order[i.clamp(min=0)], -1)
                dist[rows] = d
            a = b
    return idx, dist


def _grid_chunk(
    ps: Tensor, q0: int, lo: Tensor, hi: Tensor, k: int, r_max: float, max_candidates: int
) -> Tuple[Tensor, Tensor]:
    """Nearest ``k`` of each query's candidate runs, in sorted-array positions.

    Args:
        ps: [N, 3] key-sorted points; q0: sorted position of the first query (queries are the Q
        consecutive positions q0..q0+Q-1); lo, hi: [Q, R] candidate runs [lo, hi) per query.
    Returns:
        pos [Q, k] sorted positions (-1 padded), dist [Q, k] (inf padded), nearest first.
    """
    Q = lo.shape[0]
    length = (hi - lo).reshape(-1)
    row_len = (hi - lo).sum(1)
    total = int(row_len.sum())
    if total == 0:
        return _empty(Q, k, ps)
    run = torch.repeat_interleave(torch.arange(length.numel(), device=ps.device), length, output_size=total)
    flat = torch.arange(total, device=ps.device)
    pos = lo.reshape(-1)[run] + flat - (torch.cumsum(length, 0) - length)[run]
    row = run // lo.shape[1]
    qpos = row + q0
    d = pair_distances(ps, qpos, pos)
    d = d.masked_fill(~(d < r_max) | (pos == qpos), float("inf"))
    width = int(row_len.max())
    if Q * width <= 4 * max_candidates:
        # rows are contiguous in the flat list: scatter into a padded table and take topk
        col = flat - (torch.cumsum(row_len, 0) - row_len)[row]
        table = torch.full((Q, width), float("inf"), dtype=d.dtype, device=d.device)
        table[row, col] = d
        kk = min(k, width)
        dd, c = torch.topk(table, kk, dim=1, largest=False, sorted=True)
        p = torch.gather(torch.full((Q, width), -1, dtype=torch.long, device=d.device).index_put_((row, col), pos), 1, c)
        p = p.masked_fill(torch.isinf(dd), -1)
        if kk < k:
            pad_i, pad_d = _empty(Q, k - kk, ps)
            p, dd = torch.cat([p, pad_i], 1), torch.cat([dd, pad_d], 1)
        return p, dd
    # very uneven rows (a dense cluster next to sparse queries): ragged sort instead of padding
    ok = torch.isfinite(d)
    return ragged_topk(row[ok], pos[ok], d[ok], Q, k)


# --------------------------------------------------------------------------------------------- open3d


@functools.lru_cache(maxsize=None)
def _open3d_core():
    """``open3d.core`` or None when open3d does not import (missing, or a missing system lib)."""
    try:
        import open3d.core as o3c  # noqa: PLC0415 (slow import: only when asked)
    except (ImportError, OSError):
        return None
    return o3c


def open3d_supports(device: torch.device) -> bool:
    """Whether open3d imports here and can search tensors on ``device`` (CPU, or CUDA builds)."""
    o3c = _open3d_core()
    if o3c is None:
        return False
    device = torch.device(device)
    if device.type == "cpu":
        return True
    if device.type == "cuda":
        try:
            return bool(o3c.cuda.is_available())
        except Exception:  # noqa: BLE001 (older builds lack the query)
            return False
    return False


def _to_open3d(x: Tensor):
    o3c = _open3d_core()
    x = x.detach().contiguous()
    if x.device.type == "cpu":
        return o3c.Tensor.from_numpy(x.numpy())
    return o3c.Tensor.from_dlpack(torch.utils.dlpack.to_dlpack(x))


def _from_open3d(t, device: torch.device) -> Tensor:
    if device.type == "cpu":
        return torch.from_numpy(t.numpy())
    return torch.utils.dlpack.from_dlpack(t.to_dlpack())


@torch.no_grad()
def knn_open3d(points: Tensor, k: int, r_max: float, chunk: Optional[int] = None) -> Tuple[Tensor, Tensor]:
    """Radius-kNN by open3d's hybrid search (``hybrid_index(r_max)``, ``hybrid_search(q, r_max, k+1)``).

    open3d returns squared float32/64 distances with -1 / 0 padding and may list the query itself
    anywhere among zero-distance duplicates; we ask for k+1, drop self and recompute distances.

    Args:
        points: [N, 3] on CPU, or CUDA with a CUDA build of open3d; k; r_max: strict radius.
        chunk: queries per search call (None: all at once; open3d's output is [chunk, k+1]).
    Returns:
        idx [N, k] int64 (-1 padded), dist [N, k] (inf padded), nearest first, self excluded.
    """
    _check(points, k, r_max)
    if not open3d_supports(points.device):
        raise RuntimeError(f"open3d is not available for device {points.device}")
    n = points.shape[0]
    if n < 2 or k == 0:
        return _empty(n, k, points)
    o3c = _open3d_core()
    pts = points if points.dtype in (torch.float32, torch.float64) else points.float()
    data = _to_open3d(pts)
    nns = o3c.nns.NearestNeighborSearch(data, o3c.Dtype.Int64)
    if not nns.hybrid_index(float(r_max)):
        raise RuntimeError("open3d hybrid_index failed")
    chunk = chunk or n
    rows_i, rows_d = [], []
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        raw, _, _ = nns.hybrid_search(_to_open3d(pts[s:e]), float(r_max), k + 1)
        raw = _from_open3d(raw, points.device).long()
        q = torch.arange(s, e, device=points.device)
        i, d = _finalize(points, q, raw, k, r_max)
        rows_i.append(i)
        rows_d.append(d)
    return torch.cat(rows_i), torch.cat(rows_d)


# --------------------------------------------------------------------------------------------- dispatch


def resolve_backend(device: torch.device, backend: str = "auto") -> str:
    """The backend ``radius_knn`` would use: ``auto`` -> open3d where supported, else grid."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    if backend == "auto":
        return "open3d" if open3d_supports(device) else "grid"
    return backend


def radius_knn(points: Tensor, k: int, r_max: float, backend: str = "auto") -> Tuple[Tensor, Tensor]:
    """Up to ``k`` nearest other points within ``r_max`` (strict) of every point.

    Args:
        points: [N, 3] float on any device.
        k: neighbours per point.
        r_max: radius bound; points at distance >= r_max are never neighbours.
        backend: "auto" (open3d if it supports the device, else grid), "open3d", "grid", "brute".
    Returns:
        idx [N, k] int64 (-1 padded), dist [N, k] (inf padded), nearest first, self excluded,
        both on ``points.device``.
    """
    name = resolve_backend(points.device, backend)
    fn = {"open3d": knn_open3d, "grid": knn_grid, "brute": knn_bruteforce}[name]
    return fn(points, k, float(r_max))
