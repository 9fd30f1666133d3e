"""Supervoxels, RAG merge and partition baselines (method steps 3, 4 and the ablation baselines). CPU only."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from stars_gs_ns.partition.baselines import density_partition, grid_partition, points_in_bounds
from stars_gs_ns.partition.rag import (
    default_eps,
    keep_segments_whole,
    merge_supervoxels,
    merge_test,
    region_adjacency,
    regions_from_labels,
    relabel_contiguous,
    surface_segments,
)
from stars_gs_ns.partition.supervoxel import (
    allocate_seeds,
    assign_supervoxels,
    grid_radius,
    percentile_rank,
    place_seeds,
    relocate_seeds,
    seed_gradient,
)

UP = np.array([0.0, 0.0, 1.0])


def patch(x0, x1, y0, y1, z, step=0.1):
    """Horizontal grid patch [N, 3] at height z."""
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, float(z))])


# ------------------------------------------------------------------------------------- seed allocation
def test_allocation_sums_exactly_and_is_monotone():
    rng = np.random.default_rng(0)
    for trial in range(300):
        m = int(rng.integers(1, 60))
        k = int(rng.integers(1, 150))
        curv = rng.random(m) if trial % 3 else rng.integers(0, 4, m).astype(float)  # with ties
        counts = allocate_seeds(curv, k)
        assert counts.dtype.kind == "i" and counts.shape == (m,)
        assert counts.sum() == k and (counts >= 0).all()
        r = percentile_rank(curv)
        hi, lo = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        higher = r[hi] > r[lo]
        assert (counts[hi][higher] >= counts[lo][higher]).all(), (curv, counts)
        # integer rounding of the quota: every count within 1 of it
        quota = k * (1 + r) / (1 + r).sum()
        assert np.all(np.abs(counts - quota) < 1)


def test_allocation_favours_curvature():
    # quotas 12 * [1, 1.5, 2] / 4.5 = [2.67, 4, 5.33] -> floors [2, 4, 5], remainder to the first
    assert allocate_seeds(np.array([0.0, 0.5, 1.0]), 12).tolist() == [3, 4, 5]
    c = allocate_seeds(np.array([0.9, 0.1, 0.5, 0.3]), 20)
    assert c.sum() == 20 and c[0] == c.max() and c[1] == c.min() and c[0] > c[1]
    # more voxels than seeds: the single seeds go to the most curved voxels
    c = allocate_seeds(np.arange(10.0), 3)
    assert c.tolist() == [0] * 7 + [1, 1, 1]


def test_allocation_errors_and_caps():
    with pytest.raises(ValueError, match="k_total"):
        allocate_seeds(np.ones(3), 0)
    with pytest.raises(ValueError, match="k_total"):
        allocate_seeds(np.ones(2), 6, voxel_sizes=np.array([2, 3]))  # 6 seeds, 5 points
    c = allocate_seeds(np.array([0.0, 1.0]), 5, voxel_sizes=np.array([4, 1]))
    assert c.tolist() == [4, 1]
    xyz = np.random.default_rng(1).random((5, 3))
    with pytest.raises(ValueError, match="k_total"):
        place_seeds(xyz, np.zeros(5), 6)
    with pytest.raises(ValueError, match="k_total"):
        place_seeds(xyz, np.zeros(5), 0)


def test_place_seeds_distinct_spread_and_deterministic():
    rng = np.random.default_rng(2)
    xyz = np.column_stack([rng.uniform(0, 100, 20000), rng.uniform(0, 60, 20000), rng.normal(0, 0.1, 20000)])
    curv = np.where(xyz[:, 0] > 80, 0.2, 0.01)  # a curved strip on the right
    s1, vox, counts = place_seeds(xyz, curv, 12, return_voxels=True)
    s2 = place_seeds(xyz, curv, 12)
    assert np.array_equal(s1, s2) and len(s1) == 12 and len(np.unique(s1)) == 12
    assert counts.sum() == 12 and (counts >= 1).all()  # every coarse voxel gets a seed
    # seeds spread over the whole area: every point within ~ one voxel diagonal of a seed
    d, _ = cKDTree(xyz[s1, :2]).query(xyz[:, :2])
    assert d.max() < 40
    # the curved voxels have the most seeds per voxel
    vc = np.bincount(vox, weights=curv) / np.bincount(vox)
    assert counts[np.argmax(vc)] == counts.max()


# ------------------------------------------------------------------------------------- relocation
def ridge(pitch_deg=35.0, step=0.1, half=3.0, length=3.0):
    """Gabled ridge along y at x = 0: two planes z = -tan(pitch)|x|, normals per side, colour per side."""
    xs = np.arange(-round(half / step), round(half / step) + 1) * step  # x = 0 exactly on the ridge
    ys = np.arange(0, round(length / step) + 1) * step
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    x, y = X.ravel(), Y.ravel()
    t = math.tan(math.radians(pitch_deg))
    z = -t * np.abs(x)
    side = np.sign(x)
    nrm = np.column_stack([side * math.sin(math.radians(pitch_deg)), np.zeros_like(x), np.full_like(x, math.cos(math.radians(pitch_deg)))])
    nrm[side == 0] = UP
    lab = np.where((x < 0)[:, None], [50.0, 20.0, 10.0], [60.0, -10.0, 30.0])
    return np.column_stack([x, y, z]), nrm, lab


def test_relocation_moves_seed_off_the_edge():
    xyz, nrm, lab = ridge()
    on_edge = int(np.argmin(np.abs(xyz[:, 0]) + np.abs(xyz[:, 1] - 1.5)))
    assert abs(xyz[on_edge, 0]) < 1e-9
    g_before = seed_gradient(xyz, nrm, lab, [on_edge])[0]
    new = relocate_seeds(xyz, nrm, lab, np.array([on_edge]), radius=1.0)[0]
    g_after = seed_gradient(xyz, nrm, lab, [new])[0]
    assert g_before > 0.1 and g_after < 1e-9
    assert new != on_edge and abs(xyz[new, 0]) > 0.15  # off the ridge: its whole neighbourhood on one plane
    assert np.linalg.norm(xyz[new] - xyz[on_edge]) <= 1.0 + 1e-9  # stayed in the neighbourhood
    # seeds stay distinct even when they start on the same spot
    two = relocate_seeds(xyz, nrm, lab, np.array([on_edge, on_edge]), radius=1.0)
    assert two[0] != two[1]
    # a flat interior seed does not move
    interior = int(np.argmin(np.abs(xyz[:, 0] + 2.0) + np.abs(xyz[:, 1] - 1.5)))
    assert relocate_seeds(xyz, nrm, lab, np.array([interior]))[0] == interior


# ------------------------------------------------------------------------------------- assignment
def test_assignment_splits_gabled_roof_along_the_ridge():
    xyz, nrm, lab = ridge(pitch_deg=40.0, half=5.0, length=10.0, step=0.2)
    lab[:] = [55.0, 0.0, 5.0]  # one colour: only the normal separates the planes
    left = int(np.argmin(np.abs(xyz[:, 0] + 4.6) + np.abs(xyz[:, 1] - 5)))
    right = int(np.argmin(np.abs(xyz[:, 0] - 0.6) + np.abs(xyz[:, 1] - 5)))  # right seed near the ridge
    labels = assign_supervoxels(xyz, nrm, lab, np.array([left, right]))
    off = np.abs(xyz[:, 0]) > 1e-9
    assert np.all(labels[off & (xyz[:, 0] < 0)] == 0)
    assert np.all(labels[off & (xyz[:, 0] > 0)] == 1)
    # by position alone the boundary would cut the left plane (nearest seed in d_z)
    nearest = assign_supervoxels(xyz, nrm, lab, np.array([left, right]), w_n=0.0)
    assert np.any(nearest[xyz[:, 0] < -0.5] == 1)


def test_assignment_vertical_separation_weighs_more():
    # query q at the origin; seed A 1.0 above it, seed B 1.1 beside it (same normal and colour)
    pts = np.array([[0, 0, 0], [0, 0, 1.0], [1.1, 0, 0], [-3, -3, -3], [3, 3, 3]], float)
    nrm = np.tile(UP, (5, 1))
    lab = np.full((5, 3), 50.0)
    seeds = np.array([1, 2])
    assert assign_supervoxels(pts, nrm, lab, seeds, beta_z=2.0)[0] == 1  # sqrt(2) * 1.0 > 1.1
    assert assign_supervoxels(pts, nrm, lab, seeds, beta_z=1.0)[0] == 0  # Euclidean: A is nearer
    # a stack of two layers with a seed per layer column: with beta_z the layers split before columns
    lower, upper = patch(0, 4, 0, 4, 0.0, 0.25), patch(0, 4, 0, 4, 2.6, 0.25)
    xyz = np.vstack([lower, upper])
    n2, l2 = np.tile(UP, (len(xyz), 1)), np.full((len(xyz), 3), 50.0)
    s_lo = int(np.argmin(np.linalg.norm(xyz - [0, 2, 0], axis=1)))
    s_hi = int(np.argmin(np.linalg.norm(xyz - [2, 2, 2.6], axis=1)))
    lab_b = assign_supervoxels(xyz, n2, l2, np.array([s_lo, s_hi]), beta_z=2.0, radius=100)
    assert np.all(lab_b[: len(lower)] == 0) and np.all(lab_b[len(lower):] == 1)
    lab_1 = assign_supervoxels(xyz, n2, l2, np.array([s_lo, s_hi]), beta_z=1.0, radius=100)
    assert np.any(lab_1[: len(lower)] == 1)  # isotropic: the lower layer's right part goes to the upper seed


def test_unreached_points_take_the_nearest_reached_label():
    a = patch(0, 2, 0, 2, 0.0, 0.2)
    b = patch(10, 12, 0, 2, 0.0, 0.2)  # far away from both seeds
    xyz = np.vstack([a, b])
    nrm, lab = np.tile(UP, (len(xyz), 1)), np.full((len(xyz), 3), 50.0)
    s0 = int(np.argmin(np.linalg.norm(xyz - [0, 1, 0], axis=1)))
    s1 = int(np.argmin(np.linalg.norm(xyz - [2, 1, 0], axis=1)))
    labels, dist = assign_supervoxels(xyz, nrm, lab, np.array([s0, s1]), radius=1.5, return_distance=True)
    far = np.arange(len(a), len(xyz))
    assert np.all(np.isinf(dist[far])) and np.all(np.isfinite(dist[: len(a)]))
    # rule: the label of the nearest reached point -- here the right edge of patch a, region 1
    assert np.all(labels[far] == 1)
    reached = np.flatnonzero(np.isfinite(dist))
    _, nn = cKDTree(xyz[reached]).query(xyz[far])
    assert np.array_equal(labels[far], labels[reached[nn]])
    assert labels[s0] == 0 and labels[s1] == 1


def test_grid_radius():
    xyz = np.array([[0, 0, 0], [10, 20, 3.0]])
    assert grid_radius(xyz, 12) == pytest.approx((600 / 12) ** (1 / 3))
    assert grid_radius(patch(0, 1, 0, 1, 0), 4) > 0  # flat: extents floored


# ------------------------------------------------------------------------------------- RAG
def brute_adjacency(xyz, labels, eps):
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    a, b = np.nonzero((d <= eps) & (labels[:, None] < labels[None, :]))
    return {(int(labels[i]), int(labels[j])) for i, j in zip(a, b)}


def test_region_adjacency_is_exact():
    rng = np.random.default_rng(3)
    for trial in range(20):
        xyz = rng.uniform(0, 5, (300, 3))
        labels = rng.integers(0, 6, 300) * 7 + 3  # arbitrary label values
        labels[xyz[:, 0] > 2.5] = 100 + (xyz[xyz[:, 0] > 2.5, 1] > 2.5)
        eps = float(rng.uniform(0.1, 1.0))
        assert region_adjacency(xyz, labels, eps) == brute_adjacency(xyz, labels, eps)


def _merge(parts, normals=None, eps=None, **kw):
    xyz = np.vstack(parts)
    labels = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    nrm = np.tile(UP, (len(xyz), 1)) if normals is None else np.vstack(normals)
    return merge_supervoxels(xyz, nrm, labels, eps=eps, **kw), labels


def test_coplanar_adjacent_patches_merge():
    merged, labels = _merge([patch(0, 1, 0, 1, 0), patch(1.05, 2, 0, 1, 0)])
    assert merged.max() == 0
    # opposite normal signs are the same plane (normals are unsigned)
    a, b = patch(0, 1, 0, 1, 0), patch(1.05, 2, 0, 1, 0)
    merged, _ = _merge([a, b], normals=[np.tile(UP, (len(a), 1)), np.tile(-UP, (len(b), 1))])
    assert merged.max() == 0


def test_roof_and_ground_parallel_planes():
    ground, roof = patch(0, 10, 0, 10, 0.0, 0.2), patch(3, 7, 3, 7, 5.0, 0.2)
    # default eps (3 x spacing 0.2): roof and ground are not adjacent -> separate
    merged, _ = _merge([ground, roof])
    assert merged.max() == 1
    # forced adjacency (eps = 6): centroids stacked exactly along the common normal: (N x d) = 0 -> no merge
    merged, _ = _merge([ground, roof], eps=6.0)
    assert merged.max() == 1
    ok, cos, cross = merge_test(UP, [5, 5, 0.0], UP, [5, 5, 5.0])
    assert not ok[0] and cos[0] == pytest.approx(1) and abs(cross[0]) < 1e-9
    # parallel planes offset vertically AND horizontally: (N x d).(N x d) = |d_xy|^2 > 0 -> the rule
    # alone merges them; only adjacency keeps a roof apart from the ground (documented in rag.py)
    roof2 = patch(6, 10, 3, 7, 5.0, 0.2)
    merged, _ = _merge([ground, roof2], eps=6.0)
    assert merged.max() == 0
    merged, _ = _merge([ground, roof2])
    assert merged.max() == 1
    # tilted normals: the product is s (s cos t - h sin t) (s horizontal, h vertical offset)
    t, s, h = math.radians(6), 0.3, 5.0
    nb = np.array([math.sin(t), 0, math.cos(t)])
    ok, _, cross = merge_test(UP, [0, 0, 0.0], nb, [-s, 0, -h])
    assert cross[0] == pytest.approx(s * (s * math.cos(t) - h * math.sin(t))) and not ok[0]


def test_perpendicular_patches_do_not_merge():
    roof = patch(0, 4, 0, 4, 5.0, 0.2)
    ys, zs = np.meshgrid(np.arange(0, 4.01, 0.2), np.arange(0, 4.81, 0.2), indexing="ij")
    facade = np.column_stack([np.full(ys.size, 4.0), ys.ravel(), zs.ravel()])
    nf = np.tile([1.0, 0, 0], (len(facade), 1))
    merged, labels = _merge([roof, facade], normals=[np.tile(UP, (len(roof), 1)), nf])
    assert merged.max() == 1
    eps = default_eps(np.vstack([roof, facade]))
    assert region_adjacency(np.vstack([roof, facade]), labels, eps) == {(0, 1)}  # adjacent, yet kept apart
    # a 5 degree tilt merges, a 15 degree one does not
    for deg, n_out in ((5, 1), (15, 2)):
        t = math.radians(deg)
        b = patch(1.05, 2, 0, 1, 0.0)
        b[:, 2] = (b[:, 0] - 1.05) * math.tan(t)
        nb = np.tile([-math.sin(t), 0, math.cos(t)], (len(b), 1))
        a = patch(0, 1, 0, 1, 0.0)
        merged, _ = _merge([a, b], normals=[np.tile(UP, (len(a), 1)), nb])
        assert merged.max() + 1 == n_out


def test_non_adjacent_coplanar_patches_do_not_merge():
    a, b = patch(0, 2, 0, 2, 0.0), patch(5, 7, 0, 2, 0.0)
    merged, labels = _merge([a, b])
    assert merged.max() == 1
    assert region_adjacency(np.vstack([a, b]), labels, default_eps(np.vstack([a, b]))) == set()
    # a bridge patch between them chains all three together (iterative merging)
    merged, _ = _merge([a, b, patch(2.1, 4.9, 0, 2, 0.0)])
    assert merged.max() == 0


def test_merge_labels_contiguous_and_deterministic():
    parts = [patch(0, 1, 0, 1, 0), patch(1.05, 2, 0, 1, 0), patch(5, 6, 0, 1, 0), patch(5, 6, 1.05, 2, 0), patch(9, 10, 0, 1, 0)]
    xyz = np.vstack(parts)
    labels = np.concatenate([np.full(len(p), v) for p, v in zip(parts, [40, 7, 13, 2, 99])])
    nrm = np.tile(UP, (len(xyz), 1))
    out1, info = merge_supervoxels(xyz, nrm, labels, return_info=True)
    out2 = merge_supervoxels(xyz, nrm, labels)
    assert np.array_equal(out1, out2)
    assert sorted(np.unique(out1)) == [0, 1, 2] and out1[0] == 0
    assert np.array_equal(out1, relabel_contiguous(out1))
    # the same partition whatever the label values
    out3 = merge_supervoxels(xyz, nrm, relabel_contiguous(labels) * 3 + 1)
    assert np.array_equal(out1, out3)
    assert info["adjacency"] == set() and len(info["merges"]) == 2
    regions = regions_from_labels(xyz, out1, nrm)
    assert [r.rid for r in regions] == [0, 1, 2]
    assert sum(len(r.point_index) for r in regions) == len(xyz)
    assert np.allclose(np.abs(regions[0].normal), UP)


def test_merge_size_cap():
    parts = [patch(i * 1.05, i * 1.05 + 1, 0, 1, 0) for i in range(4)]
    n = len(parts[0])
    merged, _ = _merge(parts)
    assert merged.max() == 0
    merged, _ = _merge(parts, max_points=2 * n)
    assert merged.max() == 1 and np.all(np.bincount(merged) == 2 * n)


# ------------------------------------------------------------------------------------- baselines
def test_grid_partition_counts_and_bounds():
    xs, ys = np.meshgrid(np.arange(0.5, 60, 1.0), np.arange(0.5, 40, 1.0), indexing="ij")
    xyz = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    cams = np.array([[0, 0, 50], [60, 40, 50], [30, 20, 55]], float)
    labels, bounds = grid_partition(xyz, cams, 3, 4)
    assert bounds.shape == (12, 2, 3)
    assert np.array_equal(np.bincount(labels, minlength=12), np.full(12, 2400 // 12))
    # label i * n + j for x-column i and y-row j
    assert labels[np.argmin(np.linalg.norm(xyz - [45, 5, 0], axis=1))] == 2 * 4 + 0
    w = bounds[:, 1, :2] - bounds[:, 0, :2]
    assert np.allclose(w, [20 * 1.4, 10 * 1.4])
    inside = points_in_bounds(xyz, bounds)
    assert inside[np.arange(len(xyz)), labels].all()  # own cell inside its expanded cell
    assert (inside.sum(1) > 1).any()  # overlap bands
    # points outside the camera box go to the border cells
    lab_out, _ = grid_partition(np.array([[-5.0, -5, 0], [70, 50, 0]]), cams, 3, 4)
    assert lab_out.tolist() == [0, 11]
    l2, b2 = grid_partition(xyz, cams, 3, 4)
    assert np.array_equal(labels, l2) and np.array_equal(bounds, b2)


def test_density_partition_counts():
    rng = np.random.default_rng(4)
    xyz = rng.normal(0, 1, (1024, 3)) * [10, 3, 1]
    lab = density_partition(xyz, 8)
    assert np.array_equal(np.bincount(lab), np.full(8, 128))
    assert np.array_equal(lab, density_partition(xyz, 8))
    lab3 = density_partition(rng.normal(0, 1, (1200, 3)), 3)  # the largest region is split first
    assert sorted(np.bincount(lab3).tolist()) == [300, 300, 600]
    # the first split is along the longer axis (x): region 0 lies left of the rest
    lab2 = density_partition(xyz, 2)
    assert xyz[lab2 == 0, 0].max() <= xyz[lab2 == 1, 0].min()
    assert density_partition(xyz, 12).max() == 11
    with pytest.raises(ValueError, match="k"):
        density_partition(xyz[:5], 6)
    with pytest.raises(ValueError, match="k"):
        density_partition(xyz, 0)


# ------------------------------------------------------------------------------------- scale
def test_assign_and_merge_scale_100k():
    rng = np.random.default_rng(5)
    p = 100_000
    xyz = np.column_stack([rng.uniform(0, 100, p), rng.uniform(0, 100, p), np.zeros(p)])
    roofs = (xyz[:, 0] % 30 < 10) & (xyz[:, 1] % 30 < 10)
    xyz[roofs, 2] = 8.0
    nrm = np.tile(UP, (p, 1)) + rng.normal(0, 0.02, (p, 3))
    lab = np.where(roofs[:, None], [60.0, 0, 0], [40.0, -20, 20]) + rng.normal(0, 2, (p, 3))
    seeds = relocate_seeds(xyz, nrm, lab, place_seeds(xyz, rng.random(p) * 0.01, 12, normals=nrm, lab=lab))
    t = time.perf_counter()
    labels = assign_supervoxels(xyz, nrm, lab, seeds)
    merged = merge_supervoxels(xyz, nrm, labels)
    elapsed = time.perf_counter() - t
    assert labels.shape == (p,) and set(np.unique(labels)) == set(range(12))
    assert merged.max() < labels.max()
    assert elapsed < 15.0, elapsed


# ------------------------------------------------------------------------------------- end to end
def _srgb_to_lab(rgb):
    rgb = np.asarray(rgb, float)
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def _sample_scene(scene, n, seed=0, vertical_weight=0.1):
    """Points on gt/mesh.ply inside the site: per-triangle normals, a constant Lab colour per material.
    Density ~ area x (vertical_weight + (1 - vertical_weight) |n_z|): SfM-like, vertical surfaces are
    seen only obliquely (the scene's own sparse model has ~6 % of its points on walls, walls are ~42 %
    of the area)."""
    import open3d as o3d

    meta = json.loads((scene / "gt" / "meta.json").read_text())
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt" / "mesh.ply"))
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    mat = np.load(scene / "gt" / "mesh_materials.npy").astype(np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    nrm = cr / np.maximum(2 * area, 1e-12)[:, None]
    half = meta["site_size"] / 2
    cen = (a + b + c) / 3
    idx = np.flatnonzero((np.abs(cen[:, :2]) < half).all(1) & (area > 0))
    w = area[idx] * (vertical_weight + (1 - vertical_weight) * np.abs(nrm[idx, 2]))
    rng = np.random.default_rng(seed)
    tri = rng.choice(idx, n, p=w / w.sum())
    u, s = rng.random(n), rng.random(n)
    flip = u + s > 1
    u[flip], s[flip] = 1 - u[flip], 1 - s[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + s[:, None] * (c[tri] - a[tri])
    keep = (np.abs(pts[:, :2]) < half).all(1)
    palette = np.array([  # rough albedo per material id (grass, soil, road, pavement, roof_flat, tiles,
        [0.30, 0.45, 0.20], [0.50, 0.40, 0.30], [0.28, 0.28, 0.30], [0.60, 0.60, 0.56],  # facade, dome,
        [0.55, 0.52, 0.50], [0.60, 0.32, 0.22], [0.80, 0.75, 0.65], [0.35, 0.60, 0.50],  # canopy, trunk,
        [0.20, 0.35, 0.12], [0.35, 0.25, 0.15], [0.50, 0.55, 0.60], [0.70, 0.68, 0.65],  # metal, concrete)
    ])
    m = mat[tri][keep]
    return pts[keep], nrm[tri][keep], _srgb_to_lab(palette[np.minimum(m, len(palette) - 1)]), m, meta


def _curvature(xyz, k=16):
    _, nb = cKDTree(xyz).query(xyz, k=k)
    q = xyz[nb] - xyz[nb].mean(1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("pki,pkj->pij", q, q))
    return ev[:, 0] / np.maximum(ev.sum(1), 1e-12)


def _poly_distance(xy, poly):
    """Distance of xy [N, 2] to a convex polygon [M, 2] (0 inside)."""
    poly = np.asarray(poly, float)
    d = np.full(len(xy), np.inf)
    sides = []
    for i in range(len(poly)):
        p0, p1 = poly[i], poly[(i + 1) % len(poly)]
        e = p1 - p0
        tt = np.clip(((xy - p0) @ e) / max(e @ e, 1e-12), 0, 1)
        d = np.minimum(d, np.linalg.norm(xy - (p0 + tt[:, None] * e), axis=1))
        sides.append(e[0] * (xy[:, 1] - p0[1]) - e[1] * (xy[:, 0] - p0[0]))
    sides = np.array(sides)
    inside = (sides >= 0).all(0) | (sides <= 0).all(0)
    return np.where(inside, 0.0, d)


def _roofs(xyz, mat, meta):
    """{name: point indices} per building roof (a wing building has two roofs: main and wing)."""
    from stars_gs_ns.synthetic.aerial import ROOF_DOME, ROOF_FLAT, ROOF_TILE

    roof = np.flatnonzero(np.isin(mat, [ROOF_FLAT, ROOF_TILE, ROOF_DOME]))
    dist = np.array([_poly_distance(xyz[roof, :2], b["footprint"]) for b in meta["buildings"]])
    owner = np.argmin(dist, 0)
    near = dist[owner, np.arange(len(roof))] < 1.5  # gable overhangs reach past the footprint
    out = {}
    for i, b in enumerate(meta["buildings"]):
        idx = roof[near & (owner == i)]
        name = f"{b['instance']}:{b['type']}"
        if b["type"] == "wing":
            low = np.abs(xyz[idx, 2] - b["wing_roof_z"]) < np.abs(xyz[idx, 2] - b["roof_z"])
            out[name + ":wing"], out[name + ":main"] = idx[low], idx[~low]
        else:
            out[name] = idx
    return {k: v for k, v in out.items() if len(v) >= 20}


def _largest_share(labels, idx):
    return np.bincount(labels[idx]).max() / len(idx)


def test_end_to_end_tiny_aerial_roofs(tmp_path):
    """place -> relocate -> assign -> merge on points sampled from the tiny scene's true mesh.

    Observed (seed 0, 30k points): every roof (flat, both planes of each gable, the dome, both roofs
    of the wing building) lies >= 95 % in one final region, while the 3 x 4 camera grid (12 cells, as
    many as K_total) cuts three. Caveat, see rag.py: the merge rule joins nearly all of the connected,
    mostly horizontal scene (the largest region holds ~97 % of the points), so the roofs are intact
    largely because there are few regions; before the merge (12 supervoxels) about half the roofs are cut.
    """
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    scene = make_aerial_scene(tmp_path / "aerial", preset="tiny", progress=False)
    xyz, nrm, lab, mat, meta = _sample_scene(scene, 30000)
    roofs = _roofs(xyz, mat, meta)
    assert len(roofs) >= 8
    seeds = place_seeds(xyz, _curvature(xyz), 12, normals=nrm, lab=lab)
    seeds = relocate_seeds(xyz, nrm, lab, seeds)
    sv = assign_supervoxels(xyz, nrm, lab, seeds)
    merged = merge_supervoxels(xyz, nrm, sv)
    assert set(np.unique(sv)) == set(range(12))
    assert 2 <= merged.max() + 1 <= 12
    share = {k: _largest_share(merged, v) for k, v in roofs.items()}
    assert all(s >= 0.95 for s in share.values()), share
    cams = np.array([c["center"] for c in meta["cameras"]], float)
    grid, _ = grid_partition(xyz, cams, 3, 4)
    grid_share = {k: _largest_share(grid, v) for k, v in roofs.items()}
    assert any(s < 0.95 for s in grid_share.values()), grid_share
    # deterministic end to end
    seeds2 = relocate_seeds(xyz, nrm, lab, place_seeds(xyz, _curvature(xyz), 12, normals=nrm, lab=lab))
    assert np.array_equal(seeds, seeds2)


@pytest.mark.parametrize("scene_seed", [0, 3])
def test_capped_merge_and_whole_roofs_beat_the_grid(tmp_path, scene_seed):
    """With the merge cap and whole surface pieces (our additions, PartitionConfig defaults), the
    structure partition keeps several regions AND cuts no roof, while the camera grid cuts some."""
    from stars_gs_ns.partition.rag import keep_segments_whole, surface_segments
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    scene = make_aerial_scene(tmp_path / "aerial", preset="tiny", seed=scene_seed, progress=False)
    xyz, nrm, lab, mat, meta = _sample_scene(scene, 30000)
    roofs = _roofs(xyz, mat, meta)
    seeds = relocate_seeds(xyz, nrm, lab, place_seeds(xyz, _curvature(xyz), 12, normals=nrm, lab=lab))
    merged = merge_supervoxels(xyz, nrm, assign_supervoxels(xyz, nrm, lab, seeds), max_points=len(xyz) // 4)
    final = keep_segments_whole(merged, surface_segments(xyz, nrm), max_fraction=0.25)
    assert final.max() + 1 >= 4 and np.bincount(final).max() <= 0.4 * len(final)
    share = {k: _largest_share(final, v) for k, v in roofs.items()}
    assert all(s >= 0.95 for s in share.values()), share
    cams = np.array([c["center"] for c in meta["cameras"]], float)
    grid, _ = grid_partition(xyz, cams, 3, 4)
    assert any(_largest_share(grid, v) < 0.95 for v in roofs.values())


def test_surface_segments_split_roof_from_ground_and_join_gables():
    ground = patch(0, 20, 0, 20, 0.0, 0.25)
    g_n = np.tile(UP, (len(ground), 1))
    # a gable: two planes tilted +-30 degrees meeting at a ridge at x = 10, 6 m up
    ys = np.arange(5, 15, 0.25)
    xs = np.arange(7, 13, 0.25)
    X, Y = np.meshgrid(xs, ys)
    Z = 6.0 - np.abs(X - 10.0) * np.tan(np.radians(30))
    gable = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    tilt = np.where((X.ravel() < 10)[:, None], [-np.sin(np.radians(30)), 0, np.cos(np.radians(30))],
                    [np.sin(np.radians(30)), 0, np.cos(np.radians(30))])
    xyz = np.vstack([ground, gable])
    seg = surface_segments(xyz, np.vstack([g_n, tilt]), eps=0.6)
    assert len(np.unique(seg[len(ground):])) == 1  # both gable planes: one piece
    assert seg[0] != seg[len(ground)]  # roof apart from the ground
    labels = np.r_[np.zeros(len(ground), int), (X.ravel() > 9).astype(int)]  # a border through the roof
    whole = keep_segments_whole(labels, seg, max_fraction=0.5)
    assert len(np.unique(whole[len(ground):])) == 1
