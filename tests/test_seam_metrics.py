"""Seam metrics (`stars_gs_ns.evaluation.seams`): analytic band / away scores and DSM errors.

Scene: ground plane z = 0 over [-2, 32] x [-2, 12] m with a box (top at z = 2) in region 0; three
regions side by side along x (x < 10, 10 <= x < 20, x >= 20), SfM points on a 0.5 m grid, bands
(0, 1) and (1, 2) = the points within 1 m of x = 10 and x = 20. The partition is written by the real
writer (`partition.pipeline.write_partition`), so the files are those `stars-gs train` reads.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stars_gs_ns.evaluation.geometry import sample_mesh
from stars_gs_ns.evaluation.seams import (
    AWAY,
    OFF_SITE,
    band_masks,
    band_membership,
    find_run_layout,
    load_bands,
    seam_metrics,
    seam_report,
    seam_report_for_run,
)
from stars_gs_ns.evaluation.seams_cli import EvalSeams
from stars_gs_ns.partition.frame import SiteFrame

TAU = 0.3
BOX = (np.array([3.0, 3.0, 0.0]), np.array([5.0, 6.0, 2.0]))


def _ground_box_mesh():
    """(vertices [V, 3], faces [F, 3]): a 1 m grid ground plane and an open-bottomed box."""
    xs, ys = np.arange(-2.0, 32.01, 1.0), np.arange(-2.0, 12.01, 1.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    verts = [np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]]
    ny = len(ys)
    faces = []
    for i in range(len(xs) - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            faces += [[a, b, c], [a, c, d]]
    (x0, y0, z0), (x1, y1, z1) = BOX
    corners = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)])
    o = len(verts[0])
    quads = [(4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # top and four sides
    for q in quads:
        faces += [[o + q[0], o + q[1], o + q[2]], [o + q[0], o + q[2], o + q[3]]]
    return np.concatenate([verts[0], corners]), np.asarray(faces, np.int64)


def _write_ply(path: Path, verts, faces) -> Path:
    from stars_gs_ns.synthetic.common import write_mesh_ply

    path.parent.mkdir(parents=True, exist_ok=True)
    write_mesh_ply(path, verts, faces)
    return path


def _write_partition(scene: Path, out: Path) -> Path:
    """A 3-region, 2-band partition of SfM points on a 0.5 m grid, through the real writer."""
    from stars_gs_ns.partition.compute import PartitionConfig, PartitionResult, write_partition
    from stars_gs_ns.partition.types import Features, PointSet, Views
    from stars_gs_ns.partition.view_assignment import Band

    model = scene / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    for name in ("cameras", "images", "points3D"):  # only hashed by the partition's fingerprint
        (model / f"{name}.txt").write_text(f"# {name}\n")
    gx, gy = np.meshgrid(np.arange(0.25, 30.0, 0.5), np.arange(0.25, 10.0, 0.5), indexing="ij")
    xyz = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    p = len(xyz)
    points = PointSet(xyz=xyz, rgb=np.zeros((p, 3), np.uint8), ids=np.arange(1, p + 1, dtype=np.int64),
                      track_offsets=np.arange(0, 2 * p + 1, 2, dtype=np.int64),
                      track_views=np.tile([0, 1], p).astype(np.int64), track_xy=np.zeros((2 * p, 2)))
    K = np.array([[20.0, 0, 32], [0, 20.0, 24], [0, 0, 1]])
    w2c = np.tile(np.eye(4), (2, 1, 1))
    for v, c in enumerate(([8.0, 5.0, 30.0], [22.0, 5.0, 30.0])):  # nadir: camera z = -world z
        R = np.diag([1.0, -1.0, -1.0])
        w2c[v, :3, :3], w2c[v, :3, 3] = R, -R @ np.asarray(c)
    views = Views(names=["a.png", "b.png"], image_ids=np.array([1, 2]), K=np.stack([K, K]), w2c=w2c,
                  width=np.array([64, 64]), height=np.array([48, 48]))
    zeros = np.zeros(p)
    up = np.tile([0.0, 0.0, 1.0], (p, 1))
    feats = Features(planarity=zeros + 1, curvature=zeros, linearity=zeros, sphericity=zeros, e3=up, normal=up,
                     view_normal=up, lab=np.zeros((p, 3)), neighbours=zeros + 8)
    labels = np.digitize(xyz[:, 0], [10.0, 20.0])
    bands = [Band(0, 1, np.flatnonzero(np.abs(xyz[:, 0] - 10.0) < 1.0), [0, 1]),
             Band(1, 2, np.flatnonzero(np.abs(xyz[:, 0] - 20.0) < 1.0), [0, 1])]
    result = PartitionResult(points, views, feats, labels, {0: [0, 1], 1: [0, 1], 2: [0, 1]}, bands,
                             np.zeros(0, np.int64), frame=SiteFrame.identity())
    return write_partition(result, scene, PartitionConfig(method="grid", grid=(3, 1)), out, progress=False)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """(scene folder with gt/mesh.ply, partition folder, GT mesh (verts, faces))."""
    root = tmp_path_factory.mktemp("seams")
    scene = root / "scene"
    verts, faces = _ground_box_mesh()
    _write_ply(scene / "gt" / "mesh.ply", verts, faces)
    part = _write_partition(scene, root / "run" / "partitions")
    return scene, part, (verts, faces)


@pytest.fixture(scope="module")
def masks(site):
    _, part, _ = site
    _, pairs, band_xyz, site_xyz = load_bands(part)
    return band_masks(band_xyz, pairs, site_xyz=site_xyz)


def test_partition_fixture_and_default_radius(site, masks):
    _, part, _ = site
    doc = json.loads((part / "partitions.json").read_text())
    assert [b["regions"] for b in doc["bands"]] == [[0, 1], [1, 2]]
    assert masks.pairs == [(0, 1), (1, 2)]
    assert [len(p) for p in masks.points] == [80, 80]  # 4 columns x 20 rows of the 0.5 m grid
    np.testing.assert_allclose(masks.radii, [1.5, 1.5])  # 3 x the 0.5 m XY spacing
    np.testing.assert_allclose(masks.site_radius, 1.5)
    q = np.array([[10.0, 5.0, 0.0], [12.2, 5, 9.0], [12.4, 5, 0], [20.0, 1.0, 0], [2.0, 5.0, 0], [40.0, 5.0, 0]])
    assert masks.label(q).tolist() == [0, 0, AWAY, 1, AWAY, OFF_SITE]  # height does not matter


def test_perfect_mesh_scores_one_everywhere(site, tmp_path):
    scene, part, (verts, faces) = site
    mesh = _write_ply(tmp_path / "pred" / "mesh.ply", verts, faces)  # prediction == GT mesh
    report = EvalSeams(mesh=mesh, scene=scene, partition=part, output_dir=tmp_path / "out", tau=TAU).main()
    assert report["reference"] == "mesh" and report["tau"] == TAU and len(report["pairs"]) == 2
    for p in report["pairs"]:
        assert p["band_f1"] > 0.995 and p["band_precision"] > 0.99 and p["band_recall"] > 0.99
        assert abs(p["band_dsm_abs"]) < 1e-9 and abs(p["band_dsm_signed"]) < 1e-9  # flat ground in the bands
        assert p["n_pred"] > 500 and p["n_gt"] > 500 and p["dsm_cells"] > 100
    assert report["away_f1"] > 0.995 and report["band_f1"] > 0.995
    assert report["away"]["dsm_abs"] < 0.02 and abs(report["away"]["dsm_signed"]) < 0.02  # box edges: few cells
    assert report["off_site"]["n_gt"] > 0  # the GT ground past the SfM points is left out
    on_disk = json.loads((tmp_path / "out" / "seams.json").read_text())
    assert on_disk["pairs"] == report["pairs"]
    png = tmp_path / "out" / "seams.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["seams.json", "seams.png"]  # no temp files


@pytest.mark.parametrize("h", [1.0, -1.0])
def test_raised_or_sunk_band(site, masks, h):
    """The prediction moved by h (|h| > tau) inside band (0, 1) only: that band fails, the rest does not."""
    _, _, (verts, faces) = site
    gt = sample_mesh(verts, faces, n_points=400_000, seed=1)
    pred = gt.copy()
    in_band = masks.label(pred) == 0
    pred[in_band, 2] += h
    res = seam_metrics(pred, gt, masks, TAU)
    r = res.report
    b01, b12 = r["pairs"]
    assert b01["pair"] == [0, 1] and b01["band_precision"] == 0.0 and b01["band_f1"] < 0.05
    assert b01["band_recall"] < 0.2  # only GT points within tau of the band's edge are reached
    assert b01["band_dsm_signed"] == pytest.approx(h, abs=1e-9) and b01["band_dsm_abs"] == pytest.approx(abs(h))
    assert b12["band_f1"] == 1.0 and b12["band_dsm_abs"] == 0.0
    assert r["away"]["f1"] == 1.0 and r["away_f1"] == 1.0 and r["away"]["dsm_abs"] == 0.0
    assert 0.3 < r["band_f1"] < 0.8  # all bands together: one of two fails
    assert r["overall"]["f1"] < 1.0


def test_band_membership_matches_brute_force():
    rng = np.random.default_rng(0)
    bands = [rng.uniform([0, 0, 0], [10, 3, 5], (60, 3)), rng.uniform([4, 1, 0], [8, 9, 5], (40, 3)),
             rng.uniform([9, 5, -2], [12, 10, 2], (30, 3))]
    radii = np.array([0.8, 1.1, 0.6])
    q = rng.uniform([-1, -1, -5], [13, 11, 5], (3000, 3))
    d = np.stack([np.linalg.norm(q[:, None, :2] - b[None, :, :2], axis=-1).min(1) for b in bands], 1)  # [Q, B]
    d[d > radii] = np.inf
    want = np.where(np.isfinite(d).any(1), np.argmin(d, 1), AWAY)
    got = band_membership(q, bands, radii)
    np.testing.assert_array_equal(got, want)
    assert (want == AWAY).any() and all((want == i).any() for i in range(3))

    # in a rotated ground frame (up = partition site frame) membership follows the site coordinates
    a = 0.4
    rot = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1.0]]) @ \
        np.array([[1, 0, 0], [0, 0, -1], [0, 1.0, 0]])  # the COLMAP model's "up" is its -y
    frame = SiteFrame(rot, np.array([1.0, 2.0, 3.0]))
    colmap = [frame.to_colmap(b) for b in bands]
    m = band_masks(colmap, [(0, 1), (1, 2), (0, 2)], radius=radii, frame=frame)
    np.testing.assert_array_equal(m.label(frame.to_colmap(q)), want)


def test_bad_inputs(site, tmp_path):
    scene, part, (verts, faces) = site
    mesh = _write_ply(tmp_path / "mesh.ply", verts, faces)

    def one_line(excinfo, *words):
        msg = str(excinfo.value)
        assert "\n" not in msg and all(w in msg for w in words), msg

    with pytest.raises(FileNotFoundError) as e:
        seam_report(mesh, scene, tmp_path / "nowhere", tau=TAU)
    one_line(e, "partitions.json", "run/partitions")
    with pytest.raises(FileNotFoundError) as e:
        seam_report(tmp_path / "missing.ply", scene, part, tau=TAU)
    one_line(e, "mesh file not found", "missing.ply")
    with pytest.raises(FileNotFoundError) as e:
        seam_report(mesh, tmp_path, part, tau=TAU)
    one_line(e, "no ground truth", "--scene")
    with pytest.raises(ValueError) as e:
        seam_report(mesh, scene, part)  # GT mesh without meta.json gsd_m: tau needed
    one_line(e, "--tau")
    with pytest.raises(ValueError) as e:
        EvalSeams(mesh=mesh, scene=scene, partition=part, tau=-1.0).main()
    one_line(e, "--tau", "positive")

    no_bands = tmp_path / "no_bands"
    shutil.copytree(part, no_bands)
    doc = json.loads((no_bands / "partitions.json").read_text())
    doc["bands"] = []
    (no_bands / "partitions.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError) as e:
        seam_report(mesh, scene, no_bands, tau=TAU)
    one_line(e, "no overlap bands", "neighbouring regions")

    doc["schema"] = "something-else"
    (no_bands / "partitions.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError) as e:
        seam_report(mesh, scene, no_bands, tau=TAU)
    one_line(e, "stars-gs partition")

    with pytest.raises(FileNotFoundError) as e:
        seam_report_for_run(tmp_path / "empty_run", scene)
    one_line(e, "partitions/partitions.json", "benchmark region cell")


def test_run_layouts(site, tmp_path):
    """`seam_report_for_run` on a benchmark region cell: run/partitions, mesh.ply, eval/geometry.json's tau."""
    scene, part, (verts, faces) = site
    cell = tmp_path / "cells" / "scene" / "no-refine"
    shutil.copytree(part, cell / "run" / "partitions")
    _write_ply(cell / "mesh.ply", verts, faces)
    (cell / "eval").mkdir()
    (cell / "eval" / "geometry.json").write_text(json.dumps({"tau": 0.4}))
    for run_dir in (cell, cell / "run"):
        layout = find_run_layout(run_dir)
        assert layout["partition"] == cell / "run" / "partitions" and layout["mesh"] == cell / "mesh.ply"
        assert layout["geometry"] == cell / "eval" / "geometry.json"
    report = seam_report_for_run(cell, scene)
    assert report["tau"] == 0.4 and report["band_f1"] > 0.99 and report["away_f1"] > 0.99

    # a single-model cell (no partition of its own) scored at the region cell's seams
    single = tmp_path / "cells" / "scene" / "stars-gs"
    _write_ply(single / "mesh.ply", verts, faces)
    report = seam_report_for_run(single, scene, partition_dir=cell / "run" / "partitions", tau=TAU)
    assert [p["pair"] for p in report["pairs"]] == [[0, 1], [1, 2]] and report["band_f1"] > 0.99
