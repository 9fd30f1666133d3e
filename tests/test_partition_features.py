"""Partition steps 1-2: COLMAP loading, track filter, joint features, multi-view normals and their fusion."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from stars_gs_ns.partition import normals as nm
from stars_gs_ns.partition.features import covariance_features, joint_features, local_shape, neighbourhoods, rgb_to_lab
from stars_gs_ns.partition.io import filter_by_track, load_colmap, scene_diagonal, subset_points
from stars_gs_ns.partition.types import PointSet, Views


# ---------------------------------------------------------------------------- helpers
def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot_to(n):
    """A rotation whose third column is the unit vector n (maps +z to n)."""
    n = _unit(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = _unit(np.cross(a, n))
    return np.stack([u, np.cross(n, u), n], axis=1)


def _look_down_views(centers, K=None, size=(80, 60)):
    """Views at ``centers`` looking straight down (-z), OpenCV axes."""
    V = len(centers)
    K = np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]]) if K is None else K
    R = np.diag([1.0, -1.0, -1.0])  # camera x = world x, camera y = -world y, camera z = -world z
    w2c = np.tile(np.eye(4), (V, 1, 1))
    for v, c in enumerate(centers):
        w2c[v, :3, :3] = R
        w2c[v, :3, 3] = -R @ np.asarray(c, np.float64)
    return Views(
        names=[f"v{v}.png" for v in range(V)],
        image_ids=np.arange(1, V + 1),
        K=np.tile(K, (V, 1, 1)),
        w2c=w2c,
        width=np.full(V, size[0]),
        height=np.full(V, size[1]),
    )


def _points_seen_by_all(xyz, views, rgb=None):
    """PointSet whose tracks hold every view, with the projected pixels as observations."""
    P, V = len(xyz), len(views)
    tv = np.tile(np.arange(V), P)
    xy = np.zeros((P * V, 2))
    for v in range(V):
        xy[v::V] = views.project(v, xyz)[0]
    rgb = np.full((P, 3), 128, np.uint8) if rgb is None else rgb
    return PointSet(xyz, rgb, np.arange(1, P + 1), np.arange(P + 1) * V, tv, xy)


# ---------------------------------------------------------------------------- shape features
def test_plane_grid_closed_form():
    # square grid on a tilted plane: the 9 nearest (itself, 4 edge, 4 diagonal neighbours) are symmetric,
    # so l1 = l2, l3 = 0 exactly for interior points.
    n = _unit([0.3, -0.2, 1.0])
    R = _rot_to(n)
    g = np.stack(np.meshgrid(np.arange(15.0), np.arange(15.0)), -1).reshape(-1, 2)
    xyz = np.c_[g, np.zeros(len(g))] @ R.T * 0.1 + [5.0, -3.0, 100.0]
    f = local_shape(xyz, k=9)
    interior = (g.min(1) >= 1) & (g.max(1) <= 13)
    assert np.allclose(f["planarity"][interior], 1.0, atol=1e-6)
    assert f["curvature"].max() < 1e-9 and f["sphericity"].max() < 1e-9
    assert np.allclose(f["linearity"][interior], 0.0, atol=1e-6)
    assert np.allclose(np.abs(f["e3"] @ n), 1.0, atol=1e-9)  # normal perpendicular to the plane
    # random points on the plane: still no curvature, normal exact, planar on average
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)] @ R.T
    f = local_shape(xyz, k=20)
    assert f["curvature"].max() < 1e-9 and np.median(f["planarity"]) > 0.5
    assert np.allclose(np.abs(f["e3"] @ n), 1.0, atol=1e-9)


def test_line_and_isotropic_blob():
    d = _unit([1.0, 2.0, -0.5])
    line = np.linspace(0, 10, 200)[:, None] * d + [1.0, 2.0, 3.0]
    f = local_shape(line, k=20)
    assert f["linearity"].min() > 0.999 and f["planarity"].max() < 1e-3 and f["sphericity"].max() < 1e-9
    # cubic grid, itself + its 6 face neighbours: isotropic covariance for interior points
    g = np.stack(np.meshgrid(*[np.arange(7.0)] * 3), -1).reshape(-1, 3)
    f = local_shape(g, k=7)
    interior = (g.min(1) >= 1) & (g.max(1) <= 5)
    assert np.allclose(f["sphericity"][interior], 1.0) and np.allclose(f["curvature"][interior], 1 / 3)
    assert np.allclose(f["planarity"][interior], 0.0, atol=1e-9) and np.allclose(f["linearity"][interior], 0, atol=1e-9)
    blob = np.random.default_rng(1).normal(size=(3000, 3))
    fb = local_shape(blob, k=20)
    assert np.median(fb["sphericity"]) > 0.25 and fb["curvature"].max() <= 1 / 3 + 1e-9
    assert np.median(fb["sphericity"]) > 10 * np.median(local_shape(line, k=20)["sphericity"] + 1e-3)


def test_radius_limit_fallback_and_density_floor():
    rng = np.random.default_rng(2)
    # two parallel planes 0.2 apart, each sampled at ~0.1 spacing: the 20 nearest reach across (~0.25),
    # a radius of 0.15 (~7 points) does not
    a = np.c_[rng.uniform(0, 3, (900, 2)), np.zeros(900)]
    b = np.c_[rng.uniform(0, 3, (900, 2)), np.full(900, 0.2)]
    far = np.array([[50.0, 50.0, 50.0]])  # isolated point
    xyz = np.concatenate([a, b, far])
    f = local_shape(xyz, k=20, r_max=0.15, min_neighbours=3)
    assert f["radius"] == 0.15
    kept = ~f["fell_back"][:1800]
    assert kept.mean() > 0.95 and f["curvature"][:1800][kept].max() < 1e-9  # planes kept apart
    assert np.allclose(np.abs(f["e3"][:1800][kept, 2]), 1.0)
    mixed = local_shape(xyz[:1800], k=20)
    assert np.median(mixed["curvature"]) > 0.01 and np.median(np.abs(mixed["e3"][:, 2])) < 0.99
    assert f["neighbours"][-1] == 1 and f["fell_back"][-1]
    assert np.isfinite(f["planarity"][-1]) and f["fell_back"].sum() == int((f["neighbours"] < 3).sum())
    f_iso = local_shape(xyz, k=20, r_max=0.15, min_neighbours=3, fallback="isotropic")
    assert f_iso["planarity"][-1] == 0 and f_iso["curvature"][-1] == pytest.approx(1 / 3) and f_iso["sphericity"][-1] == 1
    # neighbourhoods() agrees with a brute-force radius-limited kNN
    idx, used, count, fb, r = neighbourhoods(xyz, k=20, r_max=0.2, min_neighbours=3, fallback="isotropic")
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    expect = np.minimum((d <= 0.2).sum(1), 20)
    assert np.array_equal(count, expect)
    for p in [0, 17, 1000, 1800]:
        assert set(idx[p][used[p]].tolist()) == set(np.argsort(d[p], kind="stable")[: count[p]].tolist())
    # density floor: the radius rises to the 0.75-quantile of k-th neighbour distances
    *_, r_floor = neighbourhoods(xyz, k=20, r_max=1e-3, density_quantile=0.75)
    dk = np.sort(d, axis=1)[:, 19]
    assert r_floor == pytest.approx(np.quantile(dk, 0.75))
    *_, r_keep = neighbourhoods(xyz, k=20, r_max=5.0, density_quantile=0.75)
    assert r_keep == 5.0


def test_covariance_features_compat():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]
    f = covariance_features(plane, k=20)
    assert set(f) == {"planarity", "curvature", "linearity", "sphericity", "normal"}
    assert np.allclose(np.abs(f["normal"][:, 2]), 1.0) and f["curvature"].max() < 1e-9
    assert covariance_features(plane[:2])["normal"].shape == (2, 3)


# ---------------------------------------------------------------------------- colour
def test_cielab_known_colours():
    lab = rgb_to_lab(np.array([[255, 255, 255], [255, 0, 0], [0, 0, 0], [128, 128, 128], [0, 255, 0], [0, 0, 255]], np.uint8))
    assert np.allclose(lab[0], [100.0, 0.0, 0.0], atol=1e-6)
    assert np.allclose(lab[1], [53.24, 80.09, 67.20], atol=0.02)
    assert np.allclose(lab[2], 0.0, atol=1e-9)
    assert np.allclose(lab[3, 1:], 0.0, atol=1e-6) and lab[3, 0] == pytest.approx(53.59, abs=0.02)
    assert np.allclose(lab[4], [87.73, -86.18, 83.18], atol=0.02)
    assert np.allclose(lab[5], [32.30, 79.19, -107.86], atol=0.02)
    assert np.allclose(rgb_to_lab(np.array([1.0, 0.0, 0.0])), lab[1])  # float input in [0, 1]


# ---------------------------------------------------------------------------- fusion
def test_fuse_normals_formula_and_sign_fix():
    # point 0: three views; point 1: two views, e3 pointing away from N_view (must be flipped);
    # point 2: no observation
    obs_n = _unit(np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1], [0.2, 0, 1], [-0.2, 0.1, 1]]))
    xy = np.array([[10.0, 20], [100, 80], [50, 50], [0, 0], [30, 40]])
    pp = np.array([[50.0, 50], [50, 50], [50, 50], [3, 4], [30, 40]])
    offsets = np.array([0, 3, 5, 5])
    e3 = np.array([[0.1, 0.0, 1.0], [0.0, 0.3, -1.0], [1.0, 0, 0]])
    c = np.array([0.3, 0.8, 0.5])
    delta = 2.0
    n_view, n_p = nm.fuse_normals(obs_n, xy, pp, offsets, e3, c, delta)

    w = 1.0 / (np.linalg.norm(xy - pp, axis=1) + delta)
    assert np.allclose(nm.view_weights(xy, pp, offsets, delta)[:3], w[:3] / w[:3].sum())
    assert np.allclose(nm.view_weights(xy, pp, offsets, delta)[3:], w[3:] / w[3:].sum())
    assert w[2] == pytest.approx(1 / 2.0) and w[3] == pytest.approx(1 / 7.0)  # |p - pp| = 0 and 5
    for p, rows in ((0, slice(0, 3)), (1, slice(3, 5))):
        wv = w[rows] / w[rows].sum()
        nv = _unit((wv[:, None] * obs_n[rows]).sum(0))
        e = _unit(e3[p])
        n_str = np.sign(nv @ e) * e
        assert np.allclose(n_view[p], nv)
        assert np.allclose(n_p[p], _unit((1 - c[p]) * nv + c[p] * n_str))
    assert n_view[1] @ e3[1] < 0  # the e3 of point 1 points away ...
    assert n_p[1] @ n_view[1] > 0.9 and n_p[1] @ _unit(e3[1]) < -0.9  # ... and is flipped in N_P
    assert np.allclose(n_view[2], 0) and np.allclose(n_p[2], e3[2])  # no view: N_P = e3
    # planarity 0 -> N_view; planarity 1 -> sign-fixed e3
    _, n0 = nm.fuse_normals(obs_n, xy, pp, offsets, e3, np.zeros(3), delta)
    _, n1 = nm.fuse_normals(obs_n, xy, pp, offsets, e3, np.ones(3), delta)
    assert np.allclose(n0[:2], n_view[:2]) and np.allclose(n1[1], -_unit(e3[1]))
    # invalid observations get weight 0
    valid = np.array([True, False, False, True, True])
    nv_valid, _ = nm.fuse_normals(obs_n, xy, pp, offsets, e3, c, delta, valid=valid)
    assert np.allclose(nv_valid[0], obs_n[0])


# ---------------------------------------------------------------------------- normal sources
def test_view_direction_source():
    views = _look_down_views([[0, 0, 10.0], [3, 0, 10.0], [0, 4, 10.0]])
    xyz = np.array([[0.0, 0, 0], [1.0, 1.0, 2.0]])
    pts = _points_seen_by_all(xyz, views)
    n, valid = nm.view_normals(pts, views, "view-direction")
    assert valid.all() and n.shape == (6, 3)
    for t in range(6):
        p, v = t // 3, t % 3
        assert np.allclose(n[t], _unit(views.centers[v] - xyz[p]))
    with pytest.raises(ValueError, match="unknown normal source"):
        nm.view_normals(pts, views, "lidar")
    with pytest.raises(ValueError, match="needs a path"):
        nm.view_normals(pts, views, "normal-maps:")


def test_normal_maps_source(tmp_path):
    views = _look_down_views([[0, 0, 10.0], [2, 0, 10.0]], size=(80, 60))
    xyz = np.array([[-1.0, 0.5, 0.0], [1.0, -0.5, 0.0], [0.3, 0.2, 0.5]])
    pts = _points_seen_by_all(xyz, views)
    world_left, world_right = _unit([0.3, 0.0, 1.0]), _unit([0.0, -0.4, 1.0])
    R0 = views.w2c[0, :3, :3]
    # view 0: .npy at half resolution, left half / right half different normals (one given with the
    # wrong sign: it must be flipped to face the camera)
    m = np.zeros((30, 40, 3), np.float32)
    m[:, :20] = R0 @ world_left
    m[:, 20:] = -(R0 @ world_right)
    np.save(tmp_path / "v0.npy", m)
    # view 1: 8-bit png at full resolution, constant normal (camera frame = world of view 1's rotation)
    n1_world = _unit([0.0, 0.0, 1.0])
    n1_cam = views.w2c[1, :3, :3] @ n1_world
    rgb = np.round((n1_cam + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
    img = np.tile(rgb, (60, 80, 1))
    cv2.imwrite(str(tmp_path / "v1.png"), img[:, :, ::-1])
    n, valid = nm.view_normals(pts, views, f"normal-maps:{tmp_path}")
    assert valid.all()
    px0 = pts.track_xy[0::2]
    for p in range(3):
        expect = world_left if px0[p, 0] < 40 else world_right
        assert np.allclose(n[2 * p], expect, atol=1e-6), p
        assert np.allclose(n[2 * p + 1], n1_world, atol=0.02)  # 8-bit quantization
    # a zero (no data) entry is invalid
    m[:, :20] = 0
    np.save(tmp_path / "v0.npy", m)
    n, valid = nm.view_normals(pts, views, f"normal-maps:{tmp_path}")
    assert not valid[0] and valid[1:].sum() == 5
    # missing map / folder: clear errors
    (tmp_path / "v1.png").unlink()
    with pytest.raises(nm.PriorError, match=r"no map for 1 of 2 images .*v1\.npy or \.png"):
        nm.view_normals(pts, views, f"normal-maps:{tmp_path}")
    with pytest.raises(nm.PriorError, match="does not exist"):
        nm.view_normals(pts, views, f"normal-maps:{tmp_path / 'nope'}")


def test_depth_to_normals_tilted_plane():
    K = np.array([[120.0, 0, 64.3], [0, 110.0, 47.9], [0, 0, 1]])
    H, W = 96, 128
    n = _unit([0.3, -0.5, -1.0])  # plane n . X = d in the camera frame, facing the camera (n_z < 0)
    d = -5.0
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = d / (rays @ n)
    assert (depth > 0).all()
    normals, valid = nm.depth_to_normals(depth, K)
    assert valid.all()
    assert np.allclose(normals, n, atol=1e-5)
    # holes are invalid, neighbours of holes too (non-finite differences)
    depth[10, 10] = 0
    _, valid = nm.depth_to_normals(depth, K)
    assert not valid[10, 10] and not valid[10, 11] and valid[50, 50]


def test_disparity_alignment():
    rng = np.random.default_rng(3)
    z = rng.uniform(50, 90, 300)
    pred = 7.0 / z + 0.02
    pred[:10] += 1.0  # outliers
    a, b = nm.align_disparity(pred, z)
    assert a == pytest.approx(7.0, rel=1e-6) and b == pytest.approx(0.02, abs=1e-7)
    assert nm.align_disparity(pred[:3], z[:3])[1] == 0.0  # too few points: pure scale


def test_depth_anything_missing_checkpoint(tmp_path):
    views = _look_down_views([[0, 0, 10.0]])
    pts = _points_seen_by_all(np.zeros((1, 3)), views)
    with pytest.raises(nm.PriorError, match=r"checkpoint not found: .*nothing is downloaded.*stars-gs-ns\[priors\]"):
        nm.view_normals(pts, views, f"depth-anything-v2:{tmp_path / 'missing'}", images_dir=tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(nm.PriorError, match="no config.json"):
        nm.view_normals(pts, views, f"depth-anything-v2:{tmp_path / 'empty'}", images_dir=tmp_path)
    try:
        import transformers  # noqa: F401
    except ImportError:
        ckpt = tmp_path / "hf"
        ckpt.mkdir()
        (ckpt / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
        with pytest.raises(nm.PriorError, match=r"needs transformers: pip install stars-gs-ns\[priors\]"):
            nm.DepthAnythingV2(ckpt)


def test_depth_anything_pipeline_with_stub_predictor(tmp_path):
    """The depth-anything-v2 source without the network: a stub predicts the disparity of a tilted ground
    plane up to scale and shift (4 / z + 0.05, at half resolution); the alignment to the SfM depths and
    depth -> normals recover the plane normal, and the predictions are cached per image."""
    views = _look_down_views([[0, 0, 10.0], [1.5, 0.5, 12.0]], size=(80, 60))
    rng = np.random.default_rng(4)
    xyz = np.c_[rng.uniform(-3, 3, (60, 2)), np.zeros(60)]
    images = tmp_path / "images"
    images.mkdir()
    for name in views.names:
        cv2.imwrite(str(images / name), np.zeros((60, 80, 3), np.uint8))

    n_world = _unit([0.2, 0.1, 1.0])
    xyz[:, 2] = -(n_world[0] * xyz[:, 0] + n_world[1] * xyz[:, 1]) / n_world[2]
    pts = _points_seen_by_all(xyz, views)

    class PlaneStub:
        calls = 0

        def predict(self, rgb):
            v = PlaneStub.calls
            PlaneStub.calls += 1
            h, w = 30, 40
            K = nm.scaled_intrinsics(views.K[v], 80, 60, w, h)
            R, t = views.w2c[v, :3, :3], views.w2c[v, :3, 3]
            n_cam = R @ n_world
            dist = n_cam @ t  # plane n.X = n.(R p + t) = n_cam . t for p on the plane through 0
            uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
            z = dist / (rays @ n_cam)
            return (4.0 / z + 0.05).astype(np.float32), "disparity"

    cache = tmp_path / "cache"
    n, valid = nm.depth_anything_normals(pts, views, "unused.pth", images, cache_dir=cache, predictor=PlaneStub())
    assert valid.mean() > 0.9
    assert np.abs(n[valid] - n_world).max() < 1e-4
    assert sorted(p.name for p in cache.iterdir()) == ["v0.disparity.npy", "v1.disparity.npy"]

    class Fails:
        def predict(self, rgb):
            raise AssertionError("cached predictions must be reused")

    n2, valid2 = nm.depth_anything_normals(pts, views, "unused.pth", images, cache_dir=cache, predictor=Fails())
    assert np.array_equal(valid2, valid) and np.allclose(n2, n)


# ---------------------------------------------------------------------------- io
def test_load_colmap_matches_pycolmap(tiny_scene, tiny_scene_text, tmp_path):
    import pycolmap

    points, views = load_colmap(tiny_scene)
    rec = pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0"))
    assert views.names == sorted(im.name for im in rec.images.values())
    assert len(points) == rec.num_points3D() and np.array_equal(points.ids, np.sort(list(rec.point3D_ids())))
    by_name = {im.name: im for im in rec.images.values()}
    for v, name in enumerate(views.names):
        im = by_name[name]
        assert views.image_ids[v] == im.image_id
        assert np.allclose(views.w2c[v, :3, :4], im.cam_from_world().matrix())
        assert np.allclose(views.K[v], rec.cameras[im.camera_id].calibration_matrix())
        assert views.width[v] == rec.cameras[im.camera_id].width
    vidx = {im.image_id: views.names.index(im.name) for im in rec.images.values()}
    assert np.array_equal(points.track_length, [rec.points3D[int(i)].track.length() for i in points.ids])
    for p in range(len(points)):
        pt = rec.points3D[int(points.ids[p])]
        assert np.allclose(points.xyz[p], pt.xyz) and np.array_equal(points.rgb[p], pt.color)
        s, e = points.track_offsets[p], points.track_offsets[p + 1]
        expect = sorted((vidx[el.image_id], *rec.images[el.image_id].points2D[el.point2D_idx].xy) for el in pt.track.elements)
        got = sorted(zip(points.track_views[s:e].tolist(), *points.track_xy[s:e].T.tolist()))
        assert np.allclose(np.array(got), np.array(expect))
        assert np.all(np.diff(points.track_views[s:e]) >= 0)  # ordered by view
    # the projection of a point is near its observation (pinhole, noise 0.3 px)
    uv, z = views.project(int(points.track_views[0]), points.xyz[:1])
    assert np.linalg.norm(uv[0] - points.track_xy[0]) < 2.0 and z[0] > 0
    # text model in colmap/sparse/0 is found and reads the same
    p2, v2 = load_colmap(tiny_scene_text)
    assert v2.names == views.names and np.array_equal(p2.ids, points.ids)
    assert np.array_equal(p2.track_views, points.track_views) and np.allclose(p2.track_xy, points.track_xy, atol=1e-4)
    assert load_colmap(tiny_scene, Path("sparse/0"))[0].ids.shape == points.ids.shape
    with pytest.raises(ValueError, match="no COLMAP model found under"):
        load_colmap(tmp_path)
    with pytest.raises(ValueError, match="no COLMAP model in"):
        load_colmap(tiny_scene, "nowhere")


@pytest.mark.parametrize("which", ["tiny_scene", "tiny_scene_text"])
def test_load_colmap_without_pycolmap(which, request, monkeypatch):
    """A machine without pycolmap (the GPU machine) reads the same model through nerfstudio's parser."""
    from stars_gs_ns.partition import io

    scene = request.getfixturevalue(which)
    points, views = load_colmap(scene)
    monkeypatch.setattr(io, "pycolmap", None)  # as its guarded import leaves it without pycolmap
    p2, v2 = load_colmap(scene)
    assert v2.names == views.names and np.array_equal(v2.image_ids, views.image_ids)
    assert np.allclose(v2.K, views.K) and np.allclose(v2.w2c, views.w2c, atol=1e-9)
    assert np.array_equal(v2.width, views.width) and np.array_equal(v2.height, views.height)
    assert np.array_equal(p2.ids, points.ids) and np.allclose(p2.xyz, points.xyz) and np.array_equal(p2.rgb, points.rgb)
    assert np.array_equal(p2.track_offsets, points.track_offsets)
    assert np.array_equal(p2.track_views, points.track_views) and np.allclose(p2.track_xy, points.track_xy)


def test_filter_by_track(tiny_scene):
    points, _ = load_colmap(tiny_scene)
    lengths = points.track_length
    for tau in (0, 2, 5, 8):
        f = filter_by_track(points, tau)
        assert len(f) == int((lengths >= tau).sum())
        assert (f.track_length >= tau).all()
    f = filter_by_track(points, 5)
    ref = points.subset(lengths >= 5)
    for key in ("xyz", "rgb", "ids", "track_offsets", "track_views", "track_xy"):
        assert np.array_equal(getattr(f, key), getattr(ref, key)), key
    assert np.array_equal(subset_points(points, lengths < 3).ids, points.ids[lengths < 3])
    with pytest.raises(ValueError, match=r"only 0 of \d+ SfM points have track length >= tau_track=99"):
        filter_by_track(points, 99)
    assert scene_diagonal(np.array([[0, 0, 0], [1, 2, 2.0]])) == pytest.approx(3.0)


def test_joint_features_on_tiny_scene(tiny_scene):
    points, views = load_colmap(tiny_scene)
    points = filter_by_track(points, 5)
    f = joint_features(points, views)
    P = len(points)
    for arr in (f.planarity, f.curvature, f.linearity, f.sphericity, f.neighbours):
        assert arr.shape == (P,)
    for arr in (f.e3, f.normal, f.view_normal, f.lab):
        assert arr.shape == (P, 3)
    assert np.allclose(np.linalg.norm(f.normal, axis=1), 1) and np.allclose(np.linalg.norm(f.view_normal, axis=1), 1)
    assert (np.einsum("pi,pi->p", f.normal, f.view_normal) > 0).all()  # N_P on the side of the cameras
    m = f.meta
    assert m["r_max_nominal"] == pytest.approx(0.005 * scene_diagonal(points.xyz)) and m["r_max"] >= m["r_max_nominal"]
    assert m["n_fallback"] == int((f.neighbours < 5).sum()) and m["normal_source"] == "view-direction"
    # the ground (z ~ 0, away from the box) is a plane facing up
    ground = (np.abs(points.xyz[:, 2]) < 1e-6) & (np.abs(points.xyz[:, :2]).max(1) > 2.0)
    assert ground.sum() > 50
    assert np.median(f.normal[ground, 2]) > 0.95 and np.median(f.planarity[ground]) > 0.4
    exact = joint_features(points, views, density_quantile=None, min_neighbours=3)
    assert exact.meta["r_max"] == pytest.approx(exact.meta["r_max_nominal"])


def test_features_timing_100k():
    rng = np.random.default_rng(5)
    n = 100_000
    xy = rng.uniform(0, 300, (n, 2))
    z = 3 * np.sin(xy[:, 0] / 20) * np.cos(xy[:, 1] / 30)
    roofs = (xy % 60 < 20).all(1)
    z[roofs] = 10.0
    xyz = np.c_[xy, z]
    views = _look_down_views([[x, y, 150.0] for x in (50, 150, 250) for y in (50, 150, 250)], size=(800, 600))
    tl = 6
    tv = rng.integers(0, len(views), n * tl)
    pts = PointSet(xyz, rng.integers(0, 256, (n, 3), dtype=np.uint8), np.arange(n), np.arange(n + 1) * tl, tv, rng.uniform(0, 800, (n * tl, 2)))
    t = time.perf_counter()
    f = joint_features(pts, views)
    dt = time.perf_counter() - t
    print(f"joint_features on {n} points: {dt:.2f} s (r_max {f.meta['r_max']:.3f}, fallback {f.meta['n_fallback']})")
    assert dt < 10.0
    assert np.median(f.planarity[roofs]) > 0.4 and np.median(np.abs(f.e3[roofs, 2])) > 0.99
