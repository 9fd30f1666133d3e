"""TSDF grid planning, memory refusal, --crop and stitching several view sets into one TSDF."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_tsdf_accuracy import VOXEL, intrinsics, known_mesh, ring_cameras, views

from stars_gs_ns.evaluation.geometry import evaluate_geometry, sample_mesh
from stars_gs_ns.export.tsdf import (
    BLOCK_BYTES,
    TSDFParams,
    backproject,
    estimate_surface_blocks,
    fuse_views,
    parse_crop,
    plan_grid,
)
from stars_gs_ns.partition.compute import SCHEMA, SCHEMA_VERSION

W, H = 160, 120


def _samples(cams, K):
    return np.concatenate([backproject(d, K, w2c, stride=4) for d, _, K, w2c in views(cams, K, W, H)])


def test_parse_crop_numbers_and_partition_bounds(tmp_path):
    lo, hi = parse_crop("-1,-2,-3,4,5,6")
    assert lo.tolist() == [-1, -2, -3] and hi.tolist() == [4, 5, 6]
    doc = {"schema": SCHEMA, "version": SCHEMA_VERSION, "regions": [
        {"id": 0, "bounds": [[0, 0, 0], [1, 1, 1]]}, {"id": 3, "bounds": [[-2, 0.5, -1], [0.5, 4, 2]]}]}
    (tmp_path / "partitions.json").write_text(json.dumps(doc))
    lo, hi = parse_crop(str(tmp_path))
    assert lo.tolist() == [-2, 0, -1] and hi.tolist() == [1, 4, 2]
    lo, hi = parse_crop(f"{tmp_path / 'partitions.json'}:3")
    assert lo.tolist() == [-2, 0.5, -1] and hi.tolist() == [0.5, 4, 2]
    with pytest.raises(ValueError, match="no region 7"):
        parse_crop(f"{tmp_path}:7")
    with pytest.raises(ValueError, match="xmin,ymin,zmin"):
        parse_crop("1,2,3")
    with pytest.raises(ValueError, match="xmin<xmax"):
        parse_crop("0,0,0,1,-1,1")


def test_surface_block_estimate_is_conservative_and_close():
    K = intrinsics(W, H)
    cams = ring_cameras(12)
    params = TSDFParams(voxel_size=VOXEL)
    plan = plan_grid(_samples(cams, K), params)
    fuse_views(views(cams, K, W, H), params, plan=plan)
    assert plan.allocated_blocks > 0
    assert plan.allocated_blocks <= plan.blocks <= 4 * plan.allocated_blocks, (plan.blocks, plan.allocated_blocks)


def test_block_estimate_follows_area_not_sample_count():
    """A plane sampled sparsely or densely needs the same blocks; a 2x finer voxel needs ~4x."""
    rng = np.random.default_rng(0)
    def plane(n):
        return np.c_[rng.uniform(0, 40, (n, 2)), np.zeros(n)]
    sparse, dense = estimate_surface_blocks(plane(2_000), 0.1, 0.4), estimate_surface_blocks(plane(200_000), 0.1, 0.4)
    analytic = (40 / 0.8) ** 2 * (1 + 2 * 0.4 / 0.8)  # columns x band thickness
    assert 0.7 * analytic <= dense <= 1.5 * analytic and 0.7 * analytic <= sparse <= 1.5 * analytic
    fine = estimate_surface_blocks(plane(200_000), 0.05, 0.2)
    assert 3.0 <= fine / dense <= 5.0


def test_refuses_grids_that_do_not_fit_and_says_what_to_change():
    K = intrinsics(W, H)
    samples = _samples(ring_cameras(4), K)
    need = plan_grid(samples, TSDFParams(voxel_size=VOXEL)).bytes
    with pytest.raises(ValueError, match="raise --voxel-size.*--crop"):
        plan_grid(samples, TSDFParams(voxel_size=VOXEL, max_memory_fraction=1.0), available_bytes=need // 2)


def test_growth_past_the_limit_stops_fusion():
    K = intrinsics(W, H)
    cams = ring_cameras(6)
    plan = plan_grid(_samples(cams, K), TSDFParams(voxel_size=VOXEL))
    plan.limit_bytes = 500 * BLOCK_BYTES  # below the 1000-block minimum capacity: stops at the first view
    with pytest.raises(ValueError, match="grew past"):
        fuse_views(views(cams, K, W, H), TSDFParams(voxel_size=VOXEL, block_count=1000), plan=plan)


def test_crop_keeps_only_the_box_and_its_surface_is_right():
    K = intrinsics(W, H)
    cams = ring_cameras(16)
    lo, hi = np.array([-1.5, -1.5, -0.1]), np.array([0.0, 1.5, 1.0])  # the -x half, box included
    params = TSDFParams(voxel_size=VOXEL, crop="-1.5,-1.5,-0.1,0,1.5,1.0")
    mesh = fuse_views(views(cams, K, W, H), params)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert len(F) > 500
    assert (V >= lo - 1e-6).all() and (V <= hi + 1e-6).all()
    gv, gf = known_mesh()
    ref = sample_mesh(gv, gf, 200_000, seed=1)
    ref = ref[((ref >= lo) & (ref <= hi)).all(1)]
    res = evaluate_geometry((V, F), ref, tau=VOXEL)
    assert res.precision >= 0.95 and res.recall >= 0.9, (res.precision, res.recall)


def test_two_view_sets_stitch_into_one_surface():
    """Half the cameras each (as two region models would render) fused into one TSDF recover the
    whole surface; either half alone misses part of it."""
    K = intrinsics(W, H)
    cams = ring_cameras(16)
    params = TSDFParams(voxel_size=VOXEL, weight_threshold=2.0)
    gv, gf = known_mesh()
    ref = sample_mesh(gv, gf, 200_000, seed=1)

    def score(mesh):
        return evaluate_geometry((np.asarray(mesh.vertices), np.asarray(mesh.triangles)), ref, tau=VOXEL)

    east, west = cams[:8], cams[8:]

    def both():
        yield from views(east, K, W, H)
        yield from views(west, K, W, H)

    stitched, half = score(fuse_views(both(), params)), score(fuse_views(views(east, K, W, H), params))
    assert stitched.f1 >= 0.95, (stitched.precision, stitched.recall)
    assert half.recall < stitched.recall - 0.05, (half.recall, stitched.recall)


def _grid_mesh(n: int, offset: float):
    """An n x n quad grid (2 (n-1)^2 triangles) at x offset `offset`, as one connected component."""
    import open3d as o3d

    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    verts = np.c_[u.ravel() + offset, v.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tris = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))


def test_cluster_filter_keeps_the_largest_and_drops_the_small():
    from stars_gs_ns.export.tsdf import remove_small_clusters

    def three():
        return _grid_mesh(11, 0.0) + _grid_mesh(8, 100.0) + _grid_mesh(3, 200.0)  # 200, 98, 8 triangles

    assert len(remove_small_clusters(three(), 1).triangles) == 306
    assert len(remove_small_clusters(three(), 50).triangles) == 298
    one = remove_small_clusters(three(), 1, keep_largest=1)
    assert len(one.triangles) == 200 and np.asarray(one.vertices)[:, 0].max() <= 10.0
    assert len(remove_small_clusters(three(), 50, keep_largest=5).triangles) == 298
