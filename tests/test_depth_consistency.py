"""Multi-view depth consistency (export.consistency): speckles that no other view sees are dropped."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stars_gs_ns.export.consistency import (FOOTPRINTS, agrees, check_consistency, consistent_depth, filter_archive,
                                            filter_views, nearest_views)
from stars_gs_ns.export.view_archive import read_view_archive, write_view_archive

W, H = 40, 30
K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])


def _look_down(x: float, y: float, height: float = 10.0) -> np.ndarray:
    """w2c of a camera at (x, y, height) looking straight down (-z world) at the ground z = 0."""
    R = np.diag([1.0, -1.0, -1.0])  # camera z = -world z
    c = np.array([x, y, height])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, -R @ c
    return w2c


def _ground_depth(w2c: np.ndarray) -> np.ndarray:
    """Exact depth of the plane z = 0 seen by a downward camera: its height everywhere."""
    return np.full((H, W), np.linalg.inv(w2c)[2, 3], np.float32)


def _views(n=5, spacing=0.5):
    return [(_ground_depth(w), np.zeros((H, W, 3), np.float32), K, w)
            for w in (_look_down(i * spacing, 0.3 * i) for i in range(n))]


def _brute_counts(depth, K_, w2c, others, rel_tol):
    """Per pixel, one at a time: how many other views see its point at the same depth."""
    c2w = np.linalg.inv(w2c)
    out = np.zeros(depth.shape, int)
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            z = float(depth[v, u])
            if z <= 0:
                continue
            p = c2w[:3, :3] @ np.array([(u - K_[0, 2]) / K_[0, 0] * z, (v - K_[1, 2]) / K_[1, 1] * z, z]) + c2w[:3, 3]
            for d2, _, K2, w2 in others:
                q = w2[:3, :3] @ p + w2[:3, 3]
                if q[2] <= 0:
                    continue
                uu, vv = int(np.round(K2[0, 0] * q[0] / q[2] + K2[0, 2])), int(np.round(K2[1, 1] * q[1] / q[2] + K2[1, 2]))
                if 0 <= uu < d2.shape[1] and 0 <= vv < d2.shape[0] and d2[vv, uu] > 0 \
                        and abs(d2[vv, uu] - q[2]) <= max(rel_tol, FOOTPRINTS / K2[0, 0]) * q[2]:
                    out[v, u] += 1
    return out


def test_counts_match_a_pixel_by_pixel_reference():
    rng = np.random.default_rng(0)
    views = _views(4)
    depth = views[0][0] + rng.choice([0.0, 0.0, 0.0, 1.5, -2.0], size=(H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0  # holes
    others = [(v[0] + rng.normal(0, 0.03, (H, W)).astype(np.float32), *v[1:]) for v in views[1:]]
    ref = _brute_counts(depth, K, views[0][3], others, 0.01)
    for min_views in (1, 2, 3):
        got = consistent_depth(depth, K, views[0][3], others, min_views, 0.01)
        np.testing.assert_array_equal(got > 0, ref >= min_views)
        np.testing.assert_array_equal(got[got > 0], depth[got > 0])  # kept depths are untouched
    assert 0 < (ref >= 2).mean() < (depth > 0).mean()


def test_speckles_behind_and_in_front_are_dropped_the_surface_kept():
    rng = np.random.default_rng(1)
    views = _views(5)
    speck = rng.random((H, W)) < 0.15
    bad = views[2][0].copy()
    bad[speck] += rng.choice([-3.0, 2.0], size=int(speck.sum()))
    views[2] = (bad, *views[2][1:])
    out = list(filter_views(lambda i: views[i], [v[3] for v in views], min_views=2, rel_tol=0.01, neighbours=4))
    kept = out[2][0] > 0
    assert not kept[speck].any()  # every speckle is gone
    # the true ground is kept wherever at least two other views cover it (the camera overlap)
    covered = _brute_counts(views[2][0], K, views[2][3], [views[j] for j in (0, 1, 3, 4)], 0.01) >= 2
    assert kept[~speck & covered].all() and covered.mean() > 0.5
    # views without speckles keep all the ground the others cover
    assert (out[0][0] > 0).mean() > 0.4


def test_agrees_separates_unseen_from_disagreeing():
    views = _views(2)
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -2.0], [100.0, 0.0, 0.0], [0.0, 0.0, 20.0]])
    seen, ok = agrees(p, views[1][0], K, views[1][3], 0.01)
    assert seen.tolist() == [True, True, False, False]  # off the image; behind the camera
    assert ok.tolist() == [True, False, False, False]


def test_cache_bounds_reads_and_changes_nothing():
    views = _views(12, spacing=0.2)
    reads = []

    def get(i):
        reads.append(i)
        return views[i]

    small = list(filter_views(get, [v[3] for v in views], 2, 0.01, neighbours=3, cache=4))
    n_small = len(reads)
    big = list(filter_views(lambda i: views[i], [v[3] for v in views], 2, 0.01, neighbours=3, cache=100))
    for a, b in zip(small, big):
        np.testing.assert_array_equal(a[0], b[0])
    assert n_small > 12  # views fell out of the 4-view cache and were read again
    assert nearest_views(np.array([[0.0, 0, 0], [5, 0, 0], [1, 0, 0], [2, 0, 0]]), 0, 2).tolist() == [2, 3]


def test_archive_round_trip(tmp_path):
    views = _views(4)
    write_view_archive(views, tmp_path / "a", with_rgb=False)
    out = list(filter_archive(tmp_path / "a", 1, 0.01, 3))
    again = list(filter_views(lambda i: list(read_view_archive(tmp_path / "a"))[i], [v[3] for v in views], 1, 0.01, 3))
    assert len(out) == 4 and all(np.array_equal(a[0], b[0]) for a, b in zip(out, again))


@pytest.mark.parametrize("args, flag", [((-1, 0.01, 8), "--consistent-views"), ((2, 0.0, 8), "--consistency-tol"),
                                        ((2, 1.5, 8), "--consistency-tol"), ((4, 0.01, 3), "--consistency-neighbours"),
                                        ((2.5, 0.01, 8), "--consistent-views")])
def test_bad_options_name_their_flag(args, flag):
    with pytest.raises(ValueError, match=flag):
        check_consistency(*args)


def test_mesh_stage_makes_the_filtered_cell_without_a_model(tmp_path, monkeypatch):
    from stars_gs_ns.benchmark import run as bench_run
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.benchmark.run import Benchmark, Scene

    def no_training(*a, **kw):
        raise AssertionError("the mesh stage trained or rendered a model")

    monkeypatch.setattr(bench_run, "train_for_demo", no_training)
    monkeypatch.setattr(bench_run, "export_views", no_training)
    out = tmp_path / "bench"
    base = out / "cells" / "s" / "stars-gs"
    write_view_archive(_views(4), base / "views", with_rgb=False)
    (base / "train.json").write_text(json.dumps({"key": "k0", "method": "stars-gs", "views": str(base / "views"),
                                                 "psnr": 30.0}))
    method = get_method("stars-gs+export.consistent_views=2+export.consistency_tol=0.02")
    bench = Benchmark(scenes=(), out=out, iterations=10, stage="mesh")
    cell = out / "cells" / "s" / method.name
    row = bench.train_cell(Scene("s", tmp_path / "scene", None), method, cell)
    assert row["trained_in"] == "stars-gs" and row["export"] == {"consistent_views": 2, "consistency_tol": 0.02}
    assert len(list(read_view_archive(cell / "views"))) == 4 and row["psnr"] == 30.0
    with pytest.raises(ValueError, match="has no view archive"):
        bench.train_cell(Scene("s", tmp_path / "scene", None), get_method("2dgs+export.consistent_views=2"),
                         out / "cells" / "s" / "2dgs+export.consistent_views=2")
    with pytest.raises(ValueError, match="not an integer"):
        get_method("stars-gs+export.consistent_views=two")


def _speckled_ring_views(n=16, share=0.15, seed=0):
    """Exact depth of test_tsdf_accuracy's box scene, a share of each view's pixels moved 0.4-0.8 m
    behind or in front (a 3DGS layer's speckles)."""
    from test_tsdf_accuracy import intrinsics, ring_cameras, views

    rng = np.random.default_rng(seed)
    W_, H_ = 160, 120
    out = []
    for depth, rgb, K_, w2c in views(ring_cameras(n), intrinsics(W_, H_), W_, H_):
        speck = (rng.random(depth.shape) < share) & (depth > 0)
        depth = depth.copy()
        depth[speck] += rng.choice([-1.0, 1.0], int(speck.sum())) * rng.uniform(0.4, 0.8, int(speck.sum()))
        out.append((depth.astype(np.float32), rgb, K_, w2c))
    return out


def _score(mesh_path):
    import open3d as o3d
    from test_tsdf_accuracy import VOXEL, known_mesh

    from stars_gs_ns.evaluation.geometry import evaluate_geometry, sample_mesh

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    gv, gf = known_mesh()
    return evaluate_geometry((np.asarray(mesh.vertices), np.asarray(mesh.triangles)),
                             sample_mesh(gv, gf, 100_000, seed=1), tau=VOXEL)


def test_export_mesh_check_removes_speckled_surface(tmp_path, monkeypatch):
    """Through extract_mesh (archives, and a rendered run via its scratch archive): the check lifts
    the precision the speckles cost and keeps the recall."""
    from test_tsdf_accuracy import VOXEL

    from stars_gs_ns.export import mesh as mesh_mod
    from stars_gs_ns.export.tsdf import TSDFParams

    speckled = _speckled_ring_views()
    write_view_archive(speckled, tmp_path / "views")
    plain = _score(mesh_mod.extract_mesh(None, tmp_path / "a" / "mesh.ply", TSDFParams(voxel_size=VOXEL, consistent_views=0),
                                         views=[tmp_path / "views"], preview=False)["mesh"])
    info = mesh_mod.extract_mesh(None, tmp_path / "b" / "mesh.ply",
                                 TSDFParams(voxel_size=VOXEL, consistent_views=2, consistency_tol=0.02),
                                 views=[tmp_path / "views"], preview=False)
    checked = _score(info["mesh"])
    assert info["params"]["consistent_views"] == 2
    assert plain.precision < 0.97 and checked.precision > 0.99, (plain, checked)
    assert checked.recall >= plain.recall - 0.02 and checked.f1 > plain.f1
    # a rendered run: its views go through a scratch archive beside the mesh, removed afterwards
    monkeypatch.setattr(mesh_mod, "load_run", lambda c, trust=False: ("pipeline", np.eye(4)[:3], 1.0))
    monkeypatch.setattr(mesh_mod, "sfm_points_colmap", lambda *a: np.concatenate(
        [mesh_mod.backproject(d, K_, w, 8) for d, _, K_, w in speckled]))
    monkeypatch.setattr(mesh_mod, "model_views", lambda *a, **kw: iter(speckled))
    config = tmp_path / "config.yml"
    config.write_text("x")
    rendered = mesh_mod.extract_mesh(config, tmp_path / "c" / "mesh.ply",
                                     TSDFParams(voxel_size=VOXEL, consistent_views=2, consistency_tol=0.02), preview=False)
    assert abs(_score(rendered["mesh"]).f1 - checked.f1) < 0.01  # the same views, 5 mm quantization apart
    assert [p.name for p in (tmp_path / "c").iterdir() if p.name.startswith(".views_")] == []


def test_tsdf_params_refuse_bad_check_options():
    from stars_gs_ns.export.tsdf import TSDFParams

    with pytest.raises(ValueError, match="--consistency-tol"):
        TSDFParams(consistent_views=2, consistency_tol=2.0)
    with pytest.raises(ValueError, match="--consistency-neighbours"):
        TSDFParams(consistent_views=5, consistency_neighbours=3)


def test_unchecked_export_variant_fuses_the_base_archive_as_it_is(tmp_path):
    """`+export.consistent_views=0` (the paper's form under a checked default): no archive of its own, no check."""
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.benchmark.run import Benchmark, Scene
    from stars_gs_ns.export.tsdf import TSDFParams

    assert TSDFParams().consistent_views == 3 and Benchmark(scenes=()).consistent_views == 3
    out = tmp_path / "bench"
    base = out / "cells" / "s" / "stars-gs"
    write_view_archive(_views(3), base / "views", with_rgb=False)
    (base / "train.json").write_text(json.dumps({"key": "k0", "method": "stars-gs", "views": str(base / "views")}))
    method = get_method("stars-gs+export.consistent_views=0")
    row = Benchmark(scenes=(), out=out, stage="mesh").train_cell(Scene("s", tmp_path, None), method,
                                                                 out / "cells" / "s" / method.name)
    assert row["views"] == str(base / "views") and not (out / "cells" / "s" / method.name / "views").exists()


def test_coarse_views_agree_within_a_few_pixel_footprints():
    """On a 40-pixel view (focal 30 px) a pixel spans 1/30 of the depth: depths 2.5 % apart still agree
    (the floor of FOOTPRINTS pixel footprints, beyond the 1 % tolerance); 3 m apart at 10 m do not."""
    views = _views(4)
    d0 = views[0][0]
    near = [(v[0] + 0.25, *v[1:]) for v in views[1:]]
    assert (consistent_depth(d0, K, views[0][3], near, 2, 0.01) > 0).mean() > 0.5
    far = [(v[0] + 3.0, *v[1:]) for v in views[1:]]
    assert not (consistent_depth(d0, K, views[0][3], far, 1, 0.01) > 0).any()
