"""View archives: depth quantization bounds, round trip, atomic writes, and meshes fused from them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stars_gs_ns.export.view_archive import (decode_depth, encode_depth, read_view_archive, repack_for_transport,
                                             view_coverage, write_view_archive)


def test_depth_quantization_error_is_within_half_a_step():
    rng = np.random.default_rng(0)
    depth = rng.uniform(80.0, 420.0, size=(60, 80)).astype(np.float32)
    depth[::7, ::5] = 0.0  # invalid pixels
    depth[3, 3] = np.nan
    q, offset, step = encode_depth(depth, min_step=0.005)
    back = decode_depth(q, offset, step)
    valid = np.isfinite(depth) & (depth > 0)
    assert q.dtype == np.uint16
    assert (q[~valid] == 0).all() and (back[~valid] == 0).all()
    assert (q[valid] > 0).all()
    # a 340 m range does not fit 5 mm x 65534 levels: the step grows to fit, and the error stays <= step / 2
    assert step == pytest.approx(float(depth[valid].max() - depth[valid].min()) / 65533, rel=1e-6)
    assert np.abs(back[valid] - depth[valid]).max() <= step / 2 + 1e-4


def test_small_range_keeps_the_minimum_step():
    depth = np.linspace(10.0, 11.0, 100, dtype=np.float32).reshape(10, 10)
    q, offset, step = encode_depth(depth, min_step=0.005)
    assert step == 0.005
    assert np.abs(decode_depth(q, offset, step) - depth).max() <= 0.0025 + 1e-5


def test_all_invalid_view_encodes_to_zeros():
    q, offset, step = encode_depth(np.zeros((4, 5), np.float32))
    assert (q == 0).all() and (decode_depth(q, offset, step) == 0).all()


def _views(n, rng):
    for i in range(n):
        depth = rng.uniform(5.0, 9.0, size=(12, 16)).astype(np.float32)
        depth[0] = 0.0
        rgb = rng.uniform(0, 1, size=(12, 16, 3)).astype(np.float32)
        K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
        w2c = np.eye(4)
        w2c[:3, 3] = [i, 0.5 * i, 2.0]
        yield depth, rgb, K, w2c


def test_archive_round_trip_and_two_archives_in_order(tmp_path):
    rng = np.random.default_rng(1)
    originals = list(_views(3, rng))
    write_view_archive(iter(originals), tmp_path / "a")
    write_view_archive(iter(originals[:1]), tmp_path / "b", with_rgb=False)
    index = json.loads((tmp_path / "a" / "views.json").read_text())
    assert index["frame"] == "colmap" and len(index["views"]) == 3

    got = list(read_view_archive([tmp_path / "a", tmp_path / "b"]))
    assert len(got) == 4
    for (d0, c0, K0, T0), (d1, c1, K1, T1) in zip(originals + originals[:1], got):
        assert np.allclose(d1, d0, atol=0.0026) and (d1[0] == 0).all()
        assert np.allclose(K1, K0) and np.allclose(T1, T0)
    assert np.abs(got[0][1] - originals[0][1]).max() <= 1 / 255
    assert np.allclose(got[3][1], 0.5)  # no colour stored: neutral grey


def test_failed_write_keeps_the_earlier_archive(tmp_path):
    rng = np.random.default_rng(2)
    write_view_archive(_views(2, rng), tmp_path / "a")
    before = (tmp_path / "a" / "views.json").read_text()

    def broken():
        yield next(_views(1, rng))
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError):
        write_view_archive(broken(), tmp_path / "a")
    assert (tmp_path / "a" / "views.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]  # no temporary folder left


def test_refuses_to_overwrite_a_folder_that_is_not_an_archive(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        write_view_archive(_views(1, np.random.default_rng(0)), tmp_path / "notes")
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"


def test_reading_a_non_archive_says_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="stars-gs export views"):
        list(read_view_archive(tmp_path))


def test_mesh_from_archive_matches_direct_fusion(tmp_path):
    """Exact depth of a known mesh, fused directly and through an archive, gives the same surface."""
    from test_tsdf_accuracy import VOXEL, intrinsics, known_mesh, ring_cameras, views

    from stars_gs_ns.evaluation.geometry import evaluate_geometry, sample_mesh
    from stars_gs_ns.export.tsdf import TSDFParams, fuse_views

    W, H = 160, 120
    K = intrinsics(W, H)
    cams = ring_cameras(12)
    params = TSDFParams(voxel_size=VOXEL, weight_threshold=2.0)
    write_view_archive(views(cams, K, W, H), tmp_path / "arch")
    mesh = fuse_views(read_view_archive(tmp_path / "arch"), params)
    gv, gf = known_mesh()
    res = evaluate_geometry((np.asarray(mesh.vertices), np.asarray(mesh.triangles)),
                            sample_mesh(gv, gf, 100_000, seed=1), tau=VOXEL)
    assert res.f1 >= 0.95, (res.precision, res.recall)
    direct = fuse_views(views(cams, K, W, H), params)
    assert abs(len(direct.triangles) - len(mesh.triangles)) <= 0.01 * len(direct.triangles)


def test_view_coverage_is_the_mean_surface_fraction(tmp_path):
    K, w2c = np.eye(3), np.eye(4)
    full = np.full((4, 5), 3.0, np.float32)
    quarter = np.zeros((4, 5), np.float32)
    quarter[:2, :] = 2.0  # 10 of 20 pixels
    quarter[0, :] = 0.0  # leaves 5 of 20
    write_view_archive([(full, None, K, w2c), (quarter, None, K, w2c)], tmp_path / "a", with_rgb=False)
    assert view_coverage(tmp_path / "a") == pytest.approx((1.0 + 0.25) / 2)


def test_repack_for_transport_requantizes_within_half_the_new_step(tmp_path):
    rng = np.random.default_rng(3)
    depths = [rng.uniform(90.0, 140.0, size=(30, 40)).astype(np.float32) for _ in range(2)]
    depths[1][:5] = 0.0  # no depth there
    K, w2c = np.eye(3), np.eye(4)
    write_view_archive([(d, np.zeros(d.shape + (3,)), K, w2c) for d in depths], tmp_path / "a", with_rgb=False)
    before = [v[0] for v in read_view_archive(tmp_path / "a")]
    assert repack_for_transport(tmp_path / "a", step=0.01) == 2
    after = [v[0] for v in read_view_archive(tmp_path / "a")]
    for d, b, a in zip(depths, before, after):
        assert ((a == 0) == (d == 0)).all()
        assert np.abs(a - d)[d > 0].max() <= 0.005 + 0.0025 + 1e-4  # the new half step plus the old one
        assert np.abs(a - b)[d > 0].max() > 0.001  # it did change: coarser than the 5 mm it had
    with np.load(tmp_path / "a" / "00000.npz") as z:
        assert float(z["depth_step"]) == pytest.approx(0.01)
    assert not list((tmp_path / "a").glob("*.tmp.npz"))
    # no step: only stored uncompressed, the depths bit for bit
    repack_for_transport(tmp_path / "a")
    assert all((x == y).all() for x, y in zip(after, (v[0] for v in read_view_archive(tmp_path / "a"))))
