"""The partition works in the site frame ("up" from the cameras), so any COLMAP frame gives the same
partition: a rotated (and shifted) copy of the tiny aerial scene's model is partitioned identically."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from stars_gs_ns.partition.frame import SiteFrame, site_frame
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, partition_frame, write_partition

SHIFT = np.array([3.0, -7.0, 11.0])


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture(scope="module")
def aerial(tmp_path_factory):
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0, progress=False)


def rotated_copy(scene: Path, dst: Path, Q: np.ndarray, shift: np.ndarray = SHIFT) -> Path:
    """The scene with its COLMAP model moved by p -> Q p + shift (points and camera poses), images kept."""
    shutil.copytree(scene, dst, ignore=shutil.ignore_patterns("partitions"))
    rec = pycolmap.Reconstruction(str(dst / "sparse" / "0"))
    rec.transform(pycolmap.Sim3d(np.c_[Q, shift]))
    rec.write(str(dst / "sparse" / "0"))
    return dst


def test_site_frame_is_rotation_equivariant():
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-50, 50, 3000), rng.uniform(-20, 30, 3000), rng.gamma(1.0, 2.0, 3000)]
    cams = np.c_[rng.uniform(-40, 40, 12), rng.uniform(-20, 20, 12), np.full(12, 60.0)]
    axes, origin = site_frame(pts, cams)
    for seed in range(4):
        Q = _rotation(seed)
        axes_q, origin_q = site_frame(pts @ Q.T + SHIFT, cams @ Q.T + SHIFT)
        np.testing.assert_allclose(axes_q, axes @ Q.T, atol=1e-9)
        np.testing.assert_allclose(origin_q, Q @ origin + SHIFT, atol=1e-9)


@pytest.mark.parametrize("method", ["structure", "grid", "density"])
def test_rotated_model_gives_the_same_partition(aerial, tmp_path, method):
    cfg = PartitionConfig(method=method, k_total=8 if method == "density" else 12)
    base = compute_partition(aerial, cfg, progress=False)
    assert base.frame.up @ [0, 0, 1] > 0.99  # the generated scene is z-up: found from the cameras
    for seed in (0, 1):
        Q = _rotation(seed)
        rot = compute_partition(rotated_copy(aerial, tmp_path / f"rot{seed}", Q), cfg, progress=False)
        assert np.array_equal(rot.points.ids, base.points.ids)
        np.testing.assert_allclose(rot.points.xyz, base.points.xyz @ Q.T + SHIFT, atol=1e-9)  # outputs: COLMAP frame
        assert np.array_equal(rot.labels, base.labels)  # same region per point id (labels in first-point order)
        assert rot.region_views == base.region_views
        assert [(b.a, b.b, b.point_index.tolist(), b.views) for b in rot.bands] == \
            [(b.a, b.b, b.point_index.tolist(), b.views) for b in base.bands]
        np.testing.assert_allclose(rot.frame.rotation, base.frame.rotation @ Q.T, atol=1e-9)
        np.testing.assert_allclose(rot.features.normal, base.features.normal @ Q.T, atol=1e-9)


def test_partition_files_record_the_frame_and_stay_in_colmap_coordinates(aerial, tmp_path):
    cfg = PartitionConfig()
    Q = _rotation(5)
    out_a = write_partition(compute_partition(aerial, cfg, progress=False), aerial, cfg, tmp_path / "a", progress=False)
    rot = rotated_copy(aerial, tmp_path / "rot", Q)
    out_b = write_partition(compute_partition(rot, cfg, progress=False), rot, cfg, tmp_path / "b", progress=False)
    a, b = load_partition(out_a), load_partition(out_b)
    fa, fb = partition_frame(a), partition_frame(b)
    assert fa.method == fb.method == "cameras"
    np.testing.assert_allclose(fb.rotation, fa.rotation @ Q.T, atol=1e-9)
    np.testing.assert_allclose(np.asarray(b["site_frame"]["up"]), Q @ np.asarray(a["site_frame"]["up"]), atol=1e-9)
    assert len(a["regions"]) == len(b["regions"])
    for ra, rb in zip(a["regions"], b["regions"]):
        assert ra["point_ids"] == rb["point_ids"] and ra["views"] == rb["views"] and ra["neighbours"] == rb["neighbours"]
        np.testing.assert_allclose(rb["site_bounds"], ra["site_bounds"], atol=1e-7)
        xyz_a = np.load(out_a / ra["attributes"])["xyz"]
        xyz_b = np.load(out_b / rb["attributes"])["xyz"]
        np.testing.assert_allclose(xyz_b, xyz_a @ Q.T + SHIFT, atol=1e-7)  # regions/*.npz: COLMAP frame
        moved = xyz_a @ Q.T + SHIFT  # bounds: the axis-aligned box of the region in the (rotated) COLMAP frame
        np.testing.assert_allclose(rb["bounds"], [moved.min(0), moved.max(0)], atol=1e-7)
        np.testing.assert_allclose(rb["normal"], Q @ np.asarray(ra["normal"]), atol=1e-7)
        for name, mask in ra["masks"].items():  # image space: the same pixels
            assert (out_a / mask).read_bytes() == (out_b / rb["masks"][name]).read_bytes()
    # a file without the field reads as COLMAP's axes
    old = dict(a)
    old.pop("site_frame")
    for r in old["regions"]:
        r.pop("site_bounds")
    (out_a / "partitions.json").write_text(json.dumps(old))
    assert partition_frame(load_partition(out_a)).method == "colmap"
    from stars_gs_ns.partition.io import load_region_points

    xyz, region = load_region_points(out_a)
    assert len(xyz) == len(region) == a["n_points"]


def test_colmap_frame_option_keeps_z_up(aerial):
    res = compute_partition(aerial, PartitionConfig(frame="colmap"), progress=False)
    assert res.frame.method == "colmap" and np.array_equal(res.frame.rotation, np.eye(3))
    assert SiteFrame.from_dict(None).method == "colmap"
