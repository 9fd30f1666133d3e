"""Radius-kNN backends, neighbourhood graph build, its update after densification, interpolation.

References are independent: numpy loops over nodes, written here from the rule in
``stars_gs_ns/neighbourhood/graph.py``, not from the implementation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stars_gs_ns.neighbourhood.graph import (
    build_graph,
    edge_scores,
    interpolate_attributes,
    remap_after_prune,
    update_graph_after_densify,
)
from stars_gs_ns.neighbourhood.knn import knn_bruteforce, knn_grid, open3d_supports, radius_knn, resolve_backend

BACKENDS = ["grid", pytest.param("open3d", marks=pytest.mark.skipif(not open3d_supports(torch.device("cpu")), reason="no open3d"))]


# --------------------------------------------------------------------------------------------- fixtures


def random_points(n: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)


def smooth_surface(n: int, seed: int):
    """Points on a smooth height field z(x, y) in the unit square, analytic normals, smooth planarity."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=torch.float64)
    x, y = xy[:, 0], xy[:, 1]
    z = 0.08 * torch.sin(5 * x) * torch.cos(4 * y)
    dzdx = 0.4 * torch.cos(5 * x) * torch.cos(4 * y)
    dzdy = -0.32 * torch.sin(5 * x) * torch.sin(4 * y)
    normals = torch.nn.functional.normalize(torch.stack([-dzdx, -dzdy, torch.ones_like(x)], 1), dim=1)
    planarity = 0.75 + 0.2 * torch.sin(3 * x + 2 * y)
    return torch.stack([x, y, z], 1).float(), normals.float(), planarity.float()


def median_nn(points: torch.Tensor) -> float:
    d = torch.cdist(points.double(), points.double()).fill_diagonal_(float("inf"))
    return float(d.min(1).values.median())


def edge_set(edges: torch.Tensor) -> set:
    return set(map(tuple, edges.tolist()))


def assert_canonical(edges: torch.Tensor, n: int) -> None:
    assert edges.dtype == torch.int64 and edges.ndim == 2 and edges.shape[1] == 2
    if len(edges):
        assert int(edges.min()) >= 0 and int(edges.max()) < n
        assert bool((edges[:, 0] < edges[:, 1]).all())
        code = edges[:, 0] * n + edges[:, 1]
        assert bool((code[1:] > code[:-1]).all()), "edges must be unique and lexicographically sorted"


# --------------------------------------------------------------------------------------------- kNN


def numpy_radius_knn(p: np.ndarray, k: int, r: float):
    """Loop reference: sorted distances of the k nearest others strictly within r, per point."""
    out = []
    for i in range(len(p)):
        d = np.sqrt(((p - p[i]) ** 2).sum(1))
        d[i] = np.inf
        d = np.sort(d[d < r])[:k]
        out.append(d)
    return out


def assert_same_neighbours(i1, d1, i2, d2, tol=1e-5):
    """Same distances row by row; same index sets except for entries tied with the row's k-th distance."""
    assert i1.shape == i2.shape and d1.shape == d2.shape
    assert torch.equal(torch.isinf(d1), torch.isinf(d2))
    assert torch.equal(i1 < 0, i2 < 0)
    fin = torch.isfinite(d1)
    assert torch.allclose(d1[fin].double(), d2[fin].double(), atol=tol, rtol=0)
    for r in range(i1.shape[0]):
        f = fin[r]
        if not bool(f.any()):
            continue
        last = float(d1[r][f].max())
        sure1 = set(i1[r][f & (d1[r] < last - tol)].tolist())
        sure2 = set(i2[r][f & (d2[r] < last - tol)].tolist())
        assert sure1 == sure2, f"row {r}"


def check_knn_invariants(points, idx, dist, k, r):
    n = points.shape[0]
    assert idx.shape == (n, k) and dist.shape == (n, k) and idx.dtype == torch.int64
    assert dist.dtype == points.dtype and idx.device == points.device
    assert not bool((idx == torch.arange(n)[:, None]).any()), "self listed"
    pad = idx < 0
    assert torch.equal(pad, torch.isinf(dist))
    assert bool((dist[~pad] < r).all())
    # sorted, padding last
    assert bool((dist[:, 1:] >= dist[:, :-1]).all())
    j = idx.clamp(min=0)
    true = (points[j] - points[:, None]).square().sum(-1).sqrt()
    assert torch.allclose(true[~pad].double(), dist[~pad].double(), atol=1e-6)
    # no duplicate neighbours in a row
    s = torch.sort(idx, 1).values
    assert not bool(((s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)).any())


def test_bruteforce_matches_numpy_loops():
    p = random_points(250, 1, torch.float64)
    k, r = 7, 0.18
    idx, dist = knn_bruteforce(p, k, r, chunk=64)
    check_knn_invariants(p, idx, dist, k, r)
    ref = numpy_radius_knn(p.numpy(), k, r)
    for i, d in enumerate(ref):
        got = dist[i][torch.isfinite(dist[i])].numpy()
        np.testing.assert_allclose(got, d, atol=1e-12)
    assert int((idx < 0).any(1).sum()) > 0, "the radius should pad some rows"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k,r", [(8, 0.12), (16, 0.35)])
def test_knn_backend_matches_bruteforce(backend, dtype, k, r):
    p = random_points(700, 2, dtype)
    ib, db = knn_bruteforce(p, k, r)
    i, d = radius_knn(p, k, r, backend=backend)
    check_knn_invariants(p, i, d, k, r)
    assert_same_neighbours(i, d, ib, db)
    full = (ib >= 0).all(1).float().mean()
    assert (0.0 < full < 1.0) if r < 0.2 else full > 0.9  # both padded and complete rows exercised


@pytest.mark.parametrize("kw", [dict(max_candidates=40, query_block=33), dict(max_candidates=1, query_block=5)])
def test_grid_chunking_is_invisible(kw):
    p = random_points(500, 3)
    i0, d0 = knn_grid(p, 10, 0.15)
    i1, d1 = knn_grid(p, 10, 0.15, **kw)
    assert torch.equal(d0, d1)
    assert_same_neighbours(i0, d0, i1, d1)


def test_grid_dense_cluster_uses_ragged_path(monkeypatch):
    # one dense blob next to sparse points: rows of very different length in one chunk
    from stars_gs_ns.neighbourhood import knn

    calls = []
    real = knn.ragged_topk
    monkeypatch.setattr(knn, "ragged_topk", lambda *a: calls.append(1) or real(*a))
    g = torch.Generator().manual_seed(4)
    blob = 0.5 + 0.01 * torch.rand(400, 3, generator=g)
    sparse = torch.rand(300, 3, generator=g)
    p = torch.cat([blob, sparse])
    i, d = knn_grid(p, 6, 0.2, max_candidates=2000)
    ib, db = knn_bruteforce(p, 6, 0.2)
    assert_same_neighbours(i, d, ib, db)
    assert calls, "the uneven chunk should take the ragged path"


@pytest.mark.parametrize("backend", BACKENDS + ["brute"])
def test_self_excluded_with_duplicates(backend):
    p = random_points(100, 5)
    p = torch.cat([p, p[:10], p[:10]])  # points 0..9 appear three times
    i, d = radius_knn(p, 4, 0.3, backend=backend)
    check_knn_invariants(p, i, d, 4, 0.3)
    for a in range(10):
        twins = {a + 100, a + 110}
        assert twins <= set(i[a, :2].tolist()) and float(d[a, 1]) == 0.0


@pytest.mark.parametrize("backend", BACKENDS + ["brute"])
def test_empty_and_tiny_neighbourhoods(backend):
    far = torch.arange(30, dtype=torch.float32)[:, None].repeat(1, 3) * 10.0
    i, d = radius_knn(far, 5, 1.0, backend=backend)
    assert bool((i == -1).all()) and bool(torch.isinf(d).all())
    one = torch.zeros(1, 3)
    i, d = radius_knn(one, 3, 1.0, backend=backend)
    assert i.shape == (1, 3) and bool((i == -1).all())
    i, d = radius_knn(torch.zeros(0, 3), 3, 1.0, backend=backend)
    assert i.shape == (0, 3)
    three = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.3, 0, 0]])
    i, d = radius_knn(three, 5, 0.25, backend=backend)  # k larger than N - 1
    assert i.tolist() == [[1, -1, -1, -1, -1], [0, 2, -1, -1, -1], [1, -1, -1, -1, -1]]
    # radius is strict: a point at exactly r_max is not a neighbour
    i, _ = radius_knn(torch.tensor([[0.0, 0, 0], [0.5, 0, 0]]), 2, 0.5, backend=backend)
    assert bool((i == -1).all())


def test_dispatcher():
    assert resolve_backend(torch.device("cpu"), "grid") == "grid"
    assert resolve_backend(torch.device("cpu"), "auto") == ("open3d" if open3d_supports(torch.device("cpu")) else "grid")
    with pytest.raises(ValueError):
        radius_knn(torch.zeros(4, 3), 2, 1.0, backend="kdtree")


# --------------------------------------------------------------------------------------------- graph build


def numpy_score(n, s, i, j):
    ni, nj = n[i] / np.linalg.norm(n[i]), n[j] / np.linalg.norm(n[j])
    return 0.5 * (abs(ni @ nj) + 1 - 3 * abs(s[i] - s[j]))


def numpy_graph(p, n, s, k, r, f):
    """Loop reference of the graph rule: kNN in r, score, top ceil(f c_i) per node, symmetric union."""
    edges = set()
    for i in range(len(p)):
        d = np.sqrt(((p - p[i]) ** 2).sum(1))
        d[i] = np.inf
        cand = [j for j in np.argsort(d, kind="stable")[:k] if d[j] < r]
        sc = [numpy_score(n, s, i, j) for j in cand]
        order = sorted(range(len(cand)), key=lambda t: (-sc[t], d[cand[t]]))
        for t in order[: math.ceil(f * len(cand))]:
            edges.add((min(i, cand[t]), max(i, cand[t])))
    return edges


def test_edge_scores_formula():
    g = torch.Generator().manual_seed(6)
    n = torch.randn(50, 3, generator=g, dtype=torch.float64) * 3  # unnormalized on purpose
    s = torch.rand(50, generator=g, dtype=torch.float64)
    i, j = torch.randint(0, 50, (200,), generator=g), torch.randint(0, 50, (200,), generator=g)
    got = edge_scores(n, s, i, j).numpy()
    ref = [numpy_score(n.numpy(), s.numpy(), a, b) for a, b in zip(i.tolist(), j.tolist())]
    np.testing.assert_allclose(got, ref, atol=1e-12)
    assert got.min() >= -1 - 1e-12 and got.max() <= 1 + 1e-12


@pytest.mark.parametrize("backend", BACKENDS + ["brute"])
@pytest.mark.parametrize("k,f", [(20, 0.5), (8, 0.3)])
def test_build_graph_matches_numpy_reference(backend, k, f):
    g = torch.Generator().manual_seed(7)
    p = torch.rand(300, 3, generator=g, dtype=torch.float64)
    n = torch.randn(300, 3, generator=g, dtype=torch.float64)
    s = torch.rand(300, generator=g, dtype=torch.float64)
    r = 0.2  # 300 points: ~10 within r on average, so counts vary and some rows saturate k=8
    edges = build_graph(p, n, s, k=k, r_max=r, keep_fraction=f, backend=backend)
    assert_canonical(edges, 300)
    assert edge_set(edges) == numpy_graph(p.numpy(), n.numpy(), s.numpy(), k, r, f)


def test_build_graph_keep_fraction_extremes():
    p, n, s = smooth_surface(400, 8)
    r = 3 * median_nn(p)
    idx, _ = knn_bruteforce(p, 10, r)
    rows = torch.arange(400)[:, None].expand_as(idx)
    ok = idx >= 0
    all_knn = {(min(a, b), max(a, b)) for a, b in zip(rows[ok].tolist(), idx[ok].tolist())}
    assert edge_set(build_graph(p, n, s, k=10, r_max=r, keep_fraction=1.0)) == all_knn
    assert len(build_graph(p, n, s, k=10, r_max=r, keep_fraction=0.0)) == 0


# --------------------------------------------------------------------------------------------- dynamic graph


def densify(points, normals, planarity, n_split, n_clone, n_prune, seed, step):
    """gsplat-like refinement: clones appended, split parents replaced by two children, pruning.

    Children inherit normal and planarity; split children move +-step along a tangent.
    Returns parent [M], new means / normals / planarity, the pruned and split old indices.
    """
    n = points.shape[0]
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g)
    split, clone, prune = perm[:n_split], perm[n_split : n_split + n_clone], perm[n_split + n_clone : n_split + n_clone + n_prune]
    alive = torch.ones(n, dtype=torch.bool)
    alive[split] = False
    alive[prune] = False
    surv = torch.nonzero(alive).squeeze(1)
    t = torch.nn.functional.normalize(torch.cross(normals[split], torch.randn(len(split), 3, generator=g), dim=1), dim=1)
    parent = torch.cat([surv, clone, split, split])
    means = torch.cat([points[surv], points[clone], points[split] + step * t, points[split] - step * t])
    return parent, means, normals[parent], planarity[parent], prune


def numpy_update(edges, parent, means, normals, planarity, k, r, f):
    """Loop reference of the documented dynamic rule (graph.update_graph_after_densify)."""
    parent = parent.tolist()
    copies = {}
    for c, p in enumerate(parent):
        copies.setdefault(p, []).append(c)
    fresh = [len(copies[p]) > 1 for p in parent]
    adj = {}
    for a, b in edges.tolist():
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    X, N, S = means.double().numpy(), normals.double().numpy(), planarity.double().numpy()
    dist = lambda a, b: float(np.sqrt(((X[a] - X[b]) ** 2).sum()))  # noqa: E731
    out = set()
    for a, b in edges.tolist():
        for a2 in copies.get(a, []):
            for b2 in copies.get(b, []):
                if not (fresh[a2] and fresh[b2]) and dist(a2, b2) < r:
                    out.add((min(a2, b2), max(a2, b2)))
    for c in range(len(parent)):
        if not fresh[c]:
            continue
        p = parent[c]
        cand = [q2 for q in adj.get(p, ()) for q2 in copies.get(q, [])] + [s for s in copies[p] if s != c]
        cand = sorted((dist(c, q), q) for q in cand if dist(c, q) < r)[:k]
        sc = [(-numpy_score(N, S, c, q), d, q) for d, q in cand]
        for _, _, q in sorted(sc)[: math.ceil(f * len(cand))]:
            out.add((min(c, q), max(c, q)))
    return out


@pytest.fixture(scope="module")
def surface_case():
    p, n, s = smooth_surface(3000, 9)
    r = 3 * median_nn(p)
    edges = build_graph(p, n, s, k=20, r_max=r)
    parent, means, nn, ss, pruned = densify(p, n, s, 150, 150, 90, seed=10, step=0.1 * r)
    return dict(p=p, n=n, s=s, r=r, edges=edges, parent=parent, means=means, nn=nn, ss=ss, pruned=pruned)


@pytest.mark.parametrize("k,f", [(20, 0.5), (6, 0.3)])
def test_update_after_densify_matches_rule_reference(surface_case, k, f):
    c = surface_case
    new = update_graph_after_densify(c["edges"], c["parent"], c["means"], c["nn"], c["ss"], k=k, r_max=c["r"], keep_fraction=f)
    M = len(c["parent"])
    assert_canonical(new, M)
    # no edge touches a pruned node (pruned old nodes have no copy; check through the parents)
    pruned = set(c["pruned"].tolist())
    assert not any(int(q) in pruned for q in c["parent"][new.reshape(-1)].tolist())
    assert edge_set(new) == numpy_update(c["edges"], c["parent"], c["means"], c["nn"], c["ss"], k, c["r"], f)


def test_update_edges_are_candidates_and_agree_with_rebuild(surface_case):
    c = surface_case
    new = update_graph_after_densify(c["edges"], c["parent"], c["means"], c["nn"], c["ss"], k=20, r_max=c["r"])
    old = edge_set(c["edges"])
    par = c["parent"].tolist()
    X = c["means"].double()
    for a, b in new.tolist():
        pa, pb = par[a], par[b]
        # every edge joins siblings or copies of an old edge's endpoints, and is within the radius
        assert pa == pb or (min(pa, pb), max(pa, pb)) in old
        assert float((X[a] - X[b]).norm()) < c["r"]
    rebuild = edge_set(build_graph(c["means"], c["nn"], c["ss"], k=20, r_max=c["r"]))
    got = edge_set(new)
    jaccard = len(got & rebuild) / len(got | rebuild)
    assert jaccard >= 0.8, jaccard


def test_update_identity_and_prune_only(surface_case):
    c = surface_case
    n = c["p"].shape[0]
    same = update_graph_after_densify(c["edges"], torch.arange(n), c["p"], c["n"], c["s"], k=20, r_max=c["r"])
    assert torch.equal(same, c["edges"])
    keep = torch.ones(n, dtype=torch.bool)
    keep[c["pruned"]] = False
    surv = torch.nonzero(keep).squeeze(1)
    pruned = update_graph_after_densify(
        c["edges"], surv, c["p"][surv], c["n"][surv], c["s"][surv], k=20, r_max=c["r"], keep=keep
    )
    assert torch.equal(pruned, remap_after_prune(c["edges"], keep))
    with pytest.raises(ValueError):
        update_graph_after_densify(c["edges"], surv, c["p"][surv], c["n"][surv], c["s"][surv], k=20, r_max=c["r"],
                                   keep=torch.ones(n, dtype=torch.bool))


def test_remap_after_prune_against_loops():
    g = torch.Generator().manual_seed(11)
    edges = build_graph(torch.rand(200, 3, generator=g), torch.randn(200, 3, generator=g), torch.rand(200, generator=g),
                        k=10, r_max=0.3)
    keep = torch.rand(200, generator=g) > 0.3
    new_of = {o: i for i, o in enumerate(torch.nonzero(keep).squeeze(1).tolist())}
    ref = {(new_of[a], new_of[b]) for a, b in edges.tolist() if a in new_of and b in new_of}
    got = remap_after_prune(edges, keep)
    assert_canonical(got, int(keep.sum()))
    assert edge_set(got) == ref


# --------------------------------------------------------------------------------------------- interpolation


def test_interpolate_attributes_against_numpy():
    g = torch.Generator().manual_seed(12)
    edges = build_graph(torch.rand(150, 3, generator=g), torch.randn(150, 3, generator=g), torch.rand(150, generator=g),
                        k=6, r_max=0.25)
    values = torch.randn(150, 4, generator=g, dtype=torch.float64)
    nodes = torch.tensor([0, 3, 3, 17, 149, 80])
    adj = {i: [] for i in range(150)}
    for a, b in edges.tolist():
        adj[a].append(b)
        adj[b].append(a)
    ref = np.stack([values[adj[i]].numpy().mean(0) if adj[i] else values[i].numpy() for i in nodes.tolist()])
    np.testing.assert_allclose(interpolate_attributes(edges, values, nodes).numpy(), ref, atol=1e-12)
    # 1-D values and an isolated node (no edges at all) keep their own value
    v1 = torch.arange(150, dtype=torch.float64)
    got = interpolate_attributes(torch.empty((0, 2), dtype=torch.long), v1, nodes)
    assert torch.equal(got, v1[nodes])


def test_interpolate_attributes_axial_normals():
    # a node's neighbours with flipped normals still average to the common axis
    edges = torch.tensor([[0, 1], [0, 2], [0, 3]])
    n = torch.tensor([[0.0, 0, 1], [0.0, 0, -1], [0.1, 0, -1], [0.1, 0, 1]])
    got = interpolate_attributes(edges, n, torch.tensor([0]), axial=True)
    np.testing.assert_allclose(got.numpy(), [[0.0, 0.0, 1.0]], atol=1e-6)
