"""Neighbourhood graph of Gaussians (docs/method.md, "The graph") and its update after densification.

Pure, vectorized functions on the input device; no Python loop runs over nodes or edges.

Graph rule
----------
For every node i, its *candidates* are its ``k`` nearest other Gaussians with distance strictly
below ``r_max`` (:func:`~stars_gs_ns.neighbourhood.knn.radius_knn`). Each candidate edge is scored
(:func:`edge_scores`)::

    s_ij = 0.5 * (|n_i . n_j| + 1 - 3 |sigma_i - sigma_j|)

with n the unit normals (normalized here, so callers may pass unnormalized axes) and sigma the
curvature l3 / (l1 + l2 + l3) (the paper's "normal and curvature similarity"; used as given, in
[0, 1/3] for covariance eigenvalues, so s_ij lies in [0, 1]). Node i keeps the
``ceil(keep_fraction * c_i)`` best-scored of its own ``c_i`` candidates (a node with no candidate
keeps none; score ties go to the nearer candidate). The edge set is the symmetric union (an edge
exists when either endpoint keeps it), stored once as ``[E, 2]`` int64 with ``i < j``, unique,
sorted lexicographically.

Dynamic rule (:func:`update_graph_after_densify`)
------------------------------------------------
After a refinement step every new Gaussian ``n`` has a parent ``parent[n]`` (old index, as
:mod:`stars_gs_ns.model.densify` tracks it through the densification). ``copies(p)`` are the new nodes with parent p; an
old node with no copy was pruned. A node is *fresh* when its parent has two or more copies
(both split children; for a clone, the copy and the original), otherwise *stable*.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from stars_gs_ns.neighbourhood.knn import pair_distances, radius_knn, ragged_topk
from stars_gs_ns.neighbourhood.losses import align_signs

# --------------------------------------------------------------------------------------------- scoring


def edge_scores(normals: Tensor, sigma: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """Edge score s_ij = 0.5 * (|n_i . n_j| + 1 - 3 |sigma_i - sigma_j|).

    Normals are normalized first (a zero normal gives |n_i . n_j| = 0), so |n_i . n_j| is the
    cosine of the (sign-free) angle between the two normals; sigma is used as given.

    Args:
        normals: [N, 3]; sigma: [N] per-Gaussian curvature; i, j: [E] int64 node indices.
    Returns:
        [E] scores, dtype of normals; in [0, 1] for sigma in [0, 1/3].
    """
    n = F.normalize(normals, dim=-1, eps=1e-12)
    cos = (n[i] * n[j]).sum(-1).abs()
    sig = sigma.reshape(-1).to(n.dtype)
    return 0.5 * (cos + 1.0 - 3.0 * (sig[i] - sig[j]).abs())


def _n_keep(count: Tensor, keep_fraction: float) -> Tensor:
    """ceil(keep_fraction * count) per node, robust to float error (0.3 * 10 keeps 3, not 4)."""
    return torch.ceil(count.double() * keep_fraction - 1e-9).clamp(min=0).long()


def select_edges(
    rows: Tensor, nbr: Tensor, normals: Tensor, sigma: Tensor, keep_fraction: float
) -> Tuple[Tensor, Tensor]:
    """Directed edges kept by each row node: the top ``keep_fraction`` of its own candidates.

    Args:
        rows: [R] int64 node of each row; nbr: [R, K] int64 its candidates, nearest first, -1
        padded (a :func:`radius_knn` table); normals: [N, 3]; sigma: [N] curvature.
    Returns:
        src [E'], dst [E'] int64: row node -> kept candidate.
    """
    R, K = nbr.shape
    valid = nbr >= 0
    src = rows[:, None].expand(R, K)
    dst = nbr.clamp(min=0)
    s = edge_scores(normals, sigma, src.reshape(-1), dst.reshape(-1)).reshape(R, K)
    s = s.masked_fill(~valid, -float("inf"))
    # stable descending sort on a distance-sorted row: equal scores keep the nearer candidate
    order = torch.argsort(s, dim=1, descending=True, stable=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(K, device=nbr.device).expand(R, K))
    kept = valid & (rank < _n_keep(valid.sum(1), keep_fraction)[:, None])
    return src[kept], dst[kept]


def canonical_edges(src: Tensor, dst: Tensor, n_nodes: int) -> Tensor:
    """Undirected edge set of directed pairs: ``[E, 2]`` int64, i < j, unique, lexicographic.

    Self-pairs are dropped.

    Args:
        src, dst: [L] int64 in [0, n_nodes).
    Returns:
        [E, 2] int64.
    """
    a, b = torch.minimum(src, dst), torch.maximum(src, dst)
    keep = a != b
    code = torch.unique(a[keep] * n_nodes + b[keep])  # sorted, so lexicographic in (i, j)
    return torch.stack([code // n_nodes, code % n_nodes], dim=1)


# --------------------------------------------------------------------------------------------- build


@torch.no_grad()
def build_graph(
    means: Tensor,
    normals: Tensor,
    sigma: Tensor,
    k: int = 20,
    r_max: float = 1.0,
    keep_fraction: float = 0.5,
    backend: str = "auto",
) -> Tensor:
    """Neighbourhood graph from scratch (module docstring, "Graph rule").

    Args:
        means: [N, 3] Gaussian centres; normals: [N, 3]; sigma: [N] curvature (:func:`edge_scores`).
        k: candidates per node (nearest first); r_max: strict radius bound on candidates.
        keep_fraction: fraction of its own candidates each node keeps (rounded up).
        backend: kNN backend (see :func:`~stars_gs_ns.neighbourhood.knn.radius_knn`).
    Returns:
        edges [E, 2] int64 on means.device, i < j, unique, sorted lexicographically.
    """
    n = means.shape[0]
    idx, _ = radius_knn(means.detach(), k, r_max, backend=backend)
    src, dst = select_edges(torch.arange(n, device=means.device), idx, normals.detach(), sigma.detach(), keep_fraction)
    return canonical_edges(src, dst, n)


# --------------------------------------------------------------------------------------------- prune / densify


def remap_after_prune(edges: Tensor, keep_mask: Tensor) -> Tensor:
    """Edges after deleting the nodes where ``keep_mask`` is False (survivors keep their order).

    Args:
        edges: [E, 2] int64 over the old nodes; keep_mask: [N_old] bool.
    Returns:
        [E', 2] int64 over the survivors (new index = rank among survivors); edges touching a
        pruned node are dropped; order and i < j are preserved (the map is monotone).
    """
    new_index = torch.cumsum(keep_mask.long(), 0) - 1
    ok = keep_mask[edges[:, 0]] & keep_mask[edges[:, 1]]
    return new_index[edges[ok]]


def _expand(counts: Tensor) -> Tuple[Tensor, Tensor]:
    """For a ragged layout with ``counts`` [L] items per entry: entry id and offset of each item.

    Returns:
        owner [sum(counts)] int64, offset [sum(counts)] int64 (0 .. counts[owner] - 1).
    """
    total = int(counts.sum())
    owner = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts, output_size=total)
    offset = torch.arange(total, device=counts.device) - (torch.cumsum(counts, 0) - counts)[owner]
    return owner, offset


def _copies_layout(parent: Tensor, n_old: int) -> Tuple[Tensor, Tensor, Tensor]:
    """CSR of copies: copies(p) = order[start[p] : start[p] + count[p]].

    Returns:
        count [n_old], start [n_old], order [M] (new indices grouped by parent).
    """
    count = torch.bincount(parent, minlength=n_old)
    start = torch.cumsum(count, 0) - count
    order = torch.argsort(parent, stable=True)
    return count, start, order


@torch.no_grad()
def update_graph_after_densify(
    edges: Tensor,
    parent: Tensor,
    means: Tensor,
    normals: Tensor,
    sigma: Tensor,
    k: int = 20,
    r_max: float = 1.0,
    keep_fraction: float = 0.5,
    keep: Optional[Tensor] = None,
) -> Tensor:
    """Graph over the new Gaussians from the old graph and each new Gaussian's parent.

    Rule (``copies``, fresh and stable as in the module docstring; attributes are the *new*
    ones, i.e. children carry their inherited normal / curvature):

    1. **Stable nodes keep their decisions.** Every old edge (a, b) becomes the edges
       copies(a) x copies(b), except those joining two fresh nodes. So edges between survivors
       carry over, and a stable node linked to a split/cloned parent is linked to each copy.
    2. **Fresh nodes re-select.** The candidates of a fresh node c with parent p are
       copies(q) for every old neighbour q of p (in the old edge set), plus copies(p) minus c
       (the parent's surviving copy and the siblings). Of those, the ``k`` nearest with
       distance < ``r_max`` are scored by :func:`edge_scores` and c keeps the top
       ``ceil(keep_fraction * count)`` exactly as :func:`build_graph` does.
    3. Symmetric union of 1 and 2, restricted to pairs closer than ``r_max`` (the Gaussians moved
       since the old graph was built), deduplicated; pruned nodes have no copies, so no edge can
       name them and every index is in [0, M).

    Where this differs from ``build_graph`` on the new Gaussians (a full rebuild):

    * A fresh node only sees its parent's *graph* neighbours (already the kept top fraction of the
      parent's k nearest, plus the neighbours that kept the parent) and its siblings, not its own
      k nearest: it cannot link to Gaussians its parent had no edge to, and it keeps the top
      fraction of this shorter list, so its own selections are fewer than a rebuild's.
    * Stable nodes are not re-ranked: the new Gaussians do not push out their previous choices,
      and an old edge (u, p) is inherited by all copies of p whichever endpoint kept it (the edge
      set does not record who kept an edge). Stable nodes never gain edges to Gaussians their
      old graph had no edge to (except through fresh nodes selecting them).
    * Moved Gaussians: old edges are re-checked against ``r_max`` only, not against the k-nearest
      or the score ranking at the new positions.
    With ``parent = arange(N)`` and unmoved means the result equals ``edges``; a prune-only
    ``parent`` gives :func:`remap_after_prune`.

    Args:
        edges: [E, 2] int64 over the N_old old nodes.
        parent: [M] int64, old index of each new Gaussian (identity-like for survivors; an old
            index appearing twice or more was split/cloned; one never appearing was pruned).
        means: [M, 3], normals: [M, 3], sigma: [M] (curvature) of the new Gaussians.
        k, r_max, keep_fraction: as in :func:`build_graph`.
        keep: optional [N_old] bool, the old nodes still alive. Only used to size N_old (trailing
            isolated nodes) and checked against ``parent`` (every parent alive, every alive node
            present); pruning itself is read from ``parent``.
    Returns:
        edges [E', 2] int64 over the M new nodes, i < j, unique, sorted lexicographically.
    """
    dev = means.device
    M = parent.numel()
    means, normals, sigma = means.detach(), normals.detach(), sigma.detach()
    if keep is not None:
        n_old = keep.numel()
        present = torch.bincount(parent, minlength=n_old) > 0
        if not torch.equal(present, keep.to(dev).bool()):
            raise ValueError("keep disagrees with parent: alive old nodes must be exactly the parents")
    else:
        n_old = int(max(int(parent.max()) + 1 if M else 0, int(edges.max()) + 1 if edges.numel() else 0))
    if M == 0:
        return torch.empty((0, 2), dtype=torch.long, device=dev)
    count, start, order = _copies_layout(parent, n_old)
    fresh = count[parent] > 1  # [M]

    # 1. inherited edges: copies(a) x copies(b) for every old edge, unless both ends are fresh
    a, b = edges[:, 0], edges[:, 1]
    e, o = _expand(count[a] * count[b])
    nb = count[b][e]
    ia = order[start[a][e] + o // nb]
    ib = order[start[b][e] + o % nb]
    inherit = ~(fresh[ia] & fresh[ib])
    src1, dst1 = ia[inherit], ib[inherit]

    # 2. fresh re-selection; pool(p) = copies of p's old neighbours and of p itself, for split p
    src_old = torch.cat([a, b])
    dst_old = torch.cat([b, a])
    split = torch.nonzero(count > 1).squeeze(1)
    hub = count[src_old] > 1
    pool_p = torch.cat([src_old[hub], split])
    pool_q = torch.cat([dst_old[hub], split])
    w, o = _expand(count[pool_q])
    pool_p, pool_new = pool_p[w], order[start[pool_q[w]] + o]
    # group the pool by parent p (CSR) so that each fresh node can expand its parent's pool
    by_p = torch.argsort(pool_p, stable=True)
    pool_new = pool_new[by_p]
    pool_count = torch.bincount(pool_p, minlength=n_old)
    pool_start = torch.cumsum(pool_count, 0) - pool_count
    fresh_nodes = torch.nonzero(fresh).squeeze(1)
    f, o = _expand(pool_count[parent[fresh_nodes]])
    c = fresh_nodes[f]
    cand = pool_new[pool_start[parent[c]] + o]
    d = pair_distances(means, c, cand)
    ok = (cand != c) & (d < r_max)
    # candidate table of the fresh nodes, k nearest first, then the same selection as build_graph
    nbr, _ = ragged_topk(f[ok], cand[ok], d[ok], fresh_nodes.numel(), k)
    src2, dst2 = select_edges(fresh_nodes, nbr, normals, sigma, keep_fraction)

    # 3. union, radius re-check (the inherited pairs may have drifted apart), dedup
    src = torch.cat([src1, src2])
    dst = torch.cat([dst1, dst2])
    near = pair_distances(means, src, dst) < r_max
    return canonical_edges(src[near], dst[near], M)


# --------------------------------------------------------------------------------------------- attributes


def interpolate_attributes(edges: Tensor, values: Tensor, nodes: Tensor, axial: bool = False) -> Tensor:
    """Mean of the graph neighbours' values at ``nodes`` (the node's own value excluded).

    Used after densification to re-estimate inherited attributes (planarity, curvature, normals)
    from the new neighbourhood. A node without neighbours keeps its own value.

    Args:
        edges: [E, 2] int64 undirected edges over N nodes.
        values: [N, C] (or [N]) per-node values.
        nodes: [M] int64 nodes to interpolate (duplicates allowed).
        axial: treat rows as sign-free axes (normals): each neighbour's vector is flipped to agree
            with the node's own value before averaging and the mean is normalized.
    Returns:
        [M, C] (or [M]) interpolated values, dtype of values.
    """
    squeeze = values.ndim == 1
    v = values[:, None] if squeeze else values
    n = v.shape[0]
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    contrib = v[dst]
    if axial:
        contrib = align_signs(v[src], contrib)
    acc = torch.zeros_like(v).index_add_(0, src, contrib)
    deg = torch.bincount(src, minlength=n).to(v.dtype)
    mean = acc[nodes] / deg[nodes].clamp(min=1)[:, None]
    if axial:
        mean = F.normalize(mean, dim=-1, eps=1e-12)
    out = torch.where((deg[nodes] > 0)[:, None], mean, v[nodes])
    return out[:, 0] if squeeze else out
