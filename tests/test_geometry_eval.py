"""Geometric evaluation (CityGaussianV2 protocol): analytic cases, outputs, CLI errors, speed. CPU only."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from stars_gs_ns.evaluation.geometry import (
    Footprint,
    crop_points,
    estimate_tau,
    evaluate_geometry,
    reference_footprint,
    sample_mesh,
    save_result_json,
    voxel_downsample,
    write_report_png,
)
from stars_gs_ns.evaluation.geometry_cli import EvalGeometry


# ------------------------------------------------------------------------------------------------
# analytic meshes
# ------------------------------------------------------------------------------------------------


def grid_mesh(n: int = 101, size: float = 10.0, height=None):
    """Heightfield over [0, size]^2 with n x n vertices (spacing size/(n-1)): (vertices [n*n, 3], faces)."""
    x, y = np.meshgrid(np.linspace(0.0, size, n), np.linspace(0.0, size, n), indexing="ij")
    z = np.zeros_like(x) if height is None else height(x, y)
    verts = np.c_[x.ravel(), y.ravel(), z.ravel()]
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.r_[np.c_[i, i + n, i + 1], np.c_[i + 1, i + n, i + n + 1]]
    return verts, faces


def box_mesh(size: float = 4.0, n: int = 41):
    """Closed axis-aligned cube [0, size]^3, each face an n x n vertex grid: (vertices, faces)."""
    verts, faces = [], []
    u, v = np.meshgrid(np.linspace(0.0, size, n), np.linspace(0.0, size, n), indexing="ij")
    u, v = u.ravel(), v.ravel()
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tri = np.r_[np.c_[i, i + n, i + 1], np.c_[i + 1, i + n, i + n + 1]]
    zero, full = np.zeros_like(u), np.full_like(u, size)
    for face in (
        np.c_[u, v, zero], np.c_[u, v, full], np.c_[u, zero, v], np.c_[u, full, v], np.c_[zero, u, v], np.c_[full, u, v]
    ):
        faces.append(tri + sum(len(f) for f in verts))
        verts.append(face)
    return np.vstack(verts), np.vstack(faces)


# ------------------------------------------------------------------------------------------------
# protocol scores
# ------------------------------------------------------------------------------------------------


def test_plane_against_itself_scores_f1_one():
    verts, faces = grid_mesh(101, 10.0)  # spacing 0.1
    reference = verts  # the grid vertices: a regular (LiDAR-like) sample of the same surface
    res = evaluate_geometry((verts, faces), reference)
    assert res.tau == pytest.approx(1.5 * 0.1, rel=1e-6) and res.tau_estimated
    # default sample count: 64 per tau^2 of area (100 m^2 here), not V + F
    assert res.n_mesh_input == int(np.ceil(64.0 * 100.0 / res.tau**2)) and res.sampling["mode"] == "density"
    assert res.precision > 0.98 and res.recall > 0.98 and res.f1 > 0.98, res.to_dict()


def test_box_surface_against_itself_scores_f1_one():
    verts, faces = box_mesh(4.0, 41)
    res = evaluate_geometry((verts, faces), verts)
    assert res.f1 > 0.98, res.to_dict()


def test_shift_by_three_tau_along_normal_scores_f1_zero():
    verts, faces = grid_mesh(101, 10.0)
    tau = estimate_tau(verts)
    shifted = verts + np.array([0.0, 0.0, 3.0 * tau])
    res = evaluate_geometry((shifted, faces), verts)
    assert res.f1 < 0.02 and res.precision < 0.02 and res.recall < 0.02, res.to_dict()
    assert res.n_mesh > 1000  # not vacuous: the shifted mesh is inside the (XY) footprint crop
    # the same mesh unshifted is perfect, so the drop is due to the shift alone
    assert evaluate_geometry((verts, faces), verts).f1 > 0.98


def test_half_surface_removed_halves_recall_keeps_precision():
    verts, faces = grid_mesh(101, 10.0)
    centroid_x = verts[faces].mean(axis=1)[:, 0]
    half = faces[centroid_x < 5.0]
    res = evaluate_geometry((verts, half), verts)
    assert res.recall == pytest.approx(0.5, abs=0.05), res.to_dict()
    assert res.precision > 0.98, res.to_dict()
    assert 0.6 < res.f1 < 0.7  # 2 * 1 * 0.5 / 1.5


def test_given_tau_is_respected_at_09_and_11_tau():
    # regular grid, spacing 0.1; tau 0.15 (the tau/2 voxels are smaller than the spacing, so every
    # grid point survives downsampling and each mesh point's nearest reference point is right below)
    x, y = np.meshgrid(np.arange(50) * 0.1, np.arange(50) * 0.1, indexing="ij")
    reference = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    tau = 0.15
    near = reference + [0.0, 0.0, 0.9 * tau]
    far = reference + [0.0, 0.0, 1.1 * tau]

    res = evaluate_geometry(near, reference, tau=tau)
    assert res.tau == tau and not res.tau_estimated
    assert res.precision == 1.0 and res.recall == 1.0 and res.f1 == 1.0

    res = evaluate_geometry(far, reference, tau=tau)
    assert res.tau == tau
    assert res.precision == 0.0 and res.recall == 0.0 and res.f1 == 0.0

    # half the points at 0.9 tau, half at 1.1 tau: exactly half are precise
    left = reference[:, 0] < 2.45
    mixed = np.where(left[:, None], near, far)
    res = evaluate_geometry(mixed, reference, tau=tau)
    assert res.precision == pytest.approx(left.mean(), abs=1e-12)
    assert res.n_mesh == len(reference)


def test_icp_recovers_a_small_offset_and_is_off_by_default():
    verts, faces = grid_mesh(121, 12.0, height=lambda x, y: 0.8 * np.sin(x / 1.5) * np.cos(y / 2.0))
    tau = estimate_tau(verts)
    offset = np.array([0.3 * tau, -0.2 * tau, 2.0 * tau])
    moved = (verts + offset, faces)
    plain = evaluate_geometry(moved, verts)
    assert plain.transform is None and plain.f1 < 0.2
    aligned = evaluate_geometry(moved, verts, icp=True)
    assert aligned.f1 > 0.95, aligned.to_dict()
    assert aligned.transform[2, 3] == pytest.approx(-offset[2], abs=0.2 * tau)  # the normal offset is undone
    assert np.median(aligned.mesh_dist) < 0.3 * tau


# ------------------------------------------------------------------------------------------------
# cropping
# ------------------------------------------------------------------------------------------------


def test_crop_polygon_excludes_geometry_outside():
    verts, faces = grid_mesh(101, 10.0)
    inside = sample_mesh(verts, faces, seed=0)
    extra_v, extra_f = grid_mesh(51, 10.0)
    outside = sample_mesh(extra_v + [20.0, 0.0, 3.0], extra_f, n_points=len(inside), seed=1)  # far right
    polygon = [[-0.5, -0.5], [10.5, -0.5], [10.5, 10.5], [-0.5, 10.5]]

    clean = evaluate_geometry(inside, verts, crop_polygon=polygon)
    cropped = evaluate_geometry(np.vstack([inside, outside]), verts, crop_polygon=polygon)
    assert cropped.crop == "polygon"
    assert cropped.n_mesh_input == 2 * len(inside)
    assert cropped.n_mesh_cropped == len(inside)  # exactly the outside points are gone
    assert cropped.n_mesh == clean.n_mesh
    assert cropped.precision == clean.precision and clean.precision > 0.98

    # the default crop (reference footprint) drops the outside geometry as well
    footprint = evaluate_geometry(np.vstack([inside, outside]), verts)
    assert footprint.crop == "footprint" and footprint.n_mesh_cropped == len(inside)
    assert footprint.precision > 0.98
    # ... and without any crop the outside half would count as imprecise (the check can fail)
    uncropped = evaluate_geometry(np.vstack([inside, outside]), verts, use_footprint=False)
    assert uncropped.crop == "none" and uncropped.precision == pytest.approx(0.5, abs=0.05)


def test_z_range_excludes_geometry_above():
    verts, faces = grid_mesh(101, 10.0)
    surface = sample_mesh(verts, faces, seed=0)
    roof = surface[::4] + [0.0, 0.0, 5.0]  # inside the XY polygon, above the z range
    polygon = [[0, 0], [10, 0], [10, 10], [0, 10]]
    res = evaluate_geometry(np.vstack([surface, roof]), verts, crop_polygon=polygon, z_range=(-1.0, 1.0))
    assert res.n_mesh_cropped == len(surface)
    assert res.precision > 0.98 and res.z_range == (-1.0, 1.0)
    loose = evaluate_geometry(np.vstack([surface, roof]), verts, crop_polygon=polygon)
    assert loose.n_mesh_cropped == len(surface) + len(roof) and loose.precision < 0.9


def test_crop_points_concave_polygon_and_boundary():
    # L shape: [0,2]x[0,1] plus [0,1]x[1,2]; the notch (1,2]x(1,2] is outside
    polygon = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    pts = np.array([
        [0.5, 0.5, 0.0],   # inside
        [1.5, 0.5, 9.0],   # inside (z ignored without z_range)
        [0.5, 1.5, 0.0],   # inside
        [1.5, 1.5, 0.0],   # the notch: outside
        [3.0, 0.5, 0.0],   # outside
        [2.0, 0.5, 0.0],   # on the boundary: inside
    ])
    mask = crop_points(pts, polygon)
    assert mask.tolist() == [True, True, True, False, False, True]
    mask = crop_points(pts, polygon, z_range=(-1.0, 1.0))
    assert mask.tolist() == [True, False, True, False, False, True]
    assert crop_points(pts, None, None).all()
    with pytest.raises(ValueError):
        crop_points(pts, [[0, 0], [1, 1]])


def test_reference_footprint_is_concave_and_contains_the_reference():
    x, y = np.meshgrid(np.arange(0, 20, 0.1), np.arange(0, 20, 0.1), indexing="ij")
    xy = np.c_[x.ravel(), y.ravel()]
    xy = xy[~((xy[:, 0] > 10) & (xy[:, 1] > 10))]  # L-shaped block
    reference = np.c_[xy, np.zeros(len(xy))]
    fp = reference_footprint(reference)  # cell = 2 tau = 0.3
    assert isinstance(fp, Footprint) and fp.cell == pytest.approx(0.3)
    assert fp.contains(reference).all()
    assert not fp.contains(np.array([[15.0, 15.0], [25.0, 5.0], [-3.0, 5.0]])).any()  # notch + outside
    assert fp.contains(np.array([[5.0, 15.0], [15.0, 5.0], [5.0, 5.0]])).all()
    assert fp.area == pytest.approx(300.0, rel=0.05)  # 400 - 100, not the convex hull's 400
    assert crop_points(reference, fp).all()


# ------------------------------------------------------------------------------------------------
# tau, sampling, downsampling
# ------------------------------------------------------------------------------------------------


def test_tau_is_one_and_a_half_mean_nn_spacing_on_a_grid():
    x, y = np.meshgrid(np.arange(60) * 0.2, np.arange(40) * 0.3, indexing="ij")  # NN spacing 0.2
    grid = np.c_[x.ravel(), y.ravel(), np.full(x.size, 7.0)]
    assert estimate_tau(grid) == pytest.approx(1.5 * 0.2, rel=1e-9)
    # duplicated returns do not shrink tau
    assert estimate_tau(np.vstack([grid, grid[:500]])) == pytest.approx(0.3, rel=1e-9)
    # integer grid, voxel 2 keeps every other row/column: spacing 2 -> tau 3
    xi, yi = np.meshgrid(np.arange(40.0), np.arange(30.0), indexing="ij")
    ints = np.c_[xi.ravel(), yi.ravel(), np.zeros(xi.size)]
    assert estimate_tau(ints) == pytest.approx(1.5)
    assert estimate_tau(ints, downsample_voxel=2.0) == pytest.approx(3.0)
    # a 3-D grid (spacing 0.5)
    g = np.stack(np.meshgrid(*[np.arange(15) * 0.5] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert estimate_tau(g) == pytest.approx(0.75)


def test_sample_mesh_is_deterministic_and_area_weighted():
    # two disjoint triangles, areas 1.5 and 0.5 (3:1)
    verts = np.array([[0, 0, 0], [3, 0, 0], [0, 1, 0], [10, 0, 0], [11, 0, 0], [10, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    a = sample_mesh(verts, faces, n_points=40_000, seed=3)
    b = sample_mesh(verts, faces, n_points=40_000, seed=3)
    c = sample_mesh(verts, faces, n_points=40_000, seed=4)
    assert a.shape == (40_000, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    n_big = int(np.sum(a[:, 0] < 5.0))
    assert n_big / (len(a) - n_big) == pytest.approx(3.0, rel=0.01)
    assert sample_mesh(verts, faces).shape == (len(verts) + len(faces), 3)  # default n = V + F
    assert np.all(a[:, 2] == 0.0)

    # uniform inside a triangle: the medial sub-triangle (a quarter of the area) gets a quarter
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    p = sample_mesh(tri, np.array([[0, 1, 2]]), n_points=100_000, seed=0)
    x, y = p[:, 0], p[:, 1]
    assert (x >= -1e-12).all() and (y >= -1e-12).all() and (x + y <= 1 + 1e-12).all()
    medial = (x <= 0.5) & (y <= 0.5) & (x + y >= 0.5)
    assert medial.mean() == pytest.approx(0.25, abs=0.01)
    corner = (x + y) <= 0.5  # a quarter of the area at the right-angle corner
    assert corner.mean() == pytest.approx(0.25, abs=0.01)
    with pytest.raises(ValueError):
        sample_mesh(tri, np.zeros((0, 3), dtype=int))


def test_voxel_downsample_keeps_one_point_per_voxel():
    rng = np.random.default_rng(0)
    pts = rng.random((20_000, 3)) * 10.0
    out = voxel_downsample(pts, 1.0)
    assert len(out) == 1000  # 10 x 10 x 10 voxels, all occupied
    keys = np.floor((out - pts.min(0)) / 1.0).astype(int)
    assert len(np.unique(keys, axis=0)) == len(out)
    # actual input points, deterministic
    assert np.isin(out.view([("", float)] * 3), pts.view([("", float)] * 3)).all()
    assert np.array_equal(out, voxel_downsample(pts, 1.0))


# ------------------------------------------------------------------------------------------------
# outputs and CLI
# ------------------------------------------------------------------------------------------------


def test_report_png_and_json_are_written_and_valid(tmp_path):
    from PIL import Image

    verts, faces = grid_mesh(61, 6.0)
    keep = faces[verts[faces].mean(axis=1)[:, 1] > 2.0]  # a recall hole
    res = evaluate_geometry((verts + [0.0, 0.0, 0.05], keep), verts)
    png = write_report_png(res, tmp_path / "out" / "geometry.png", title="plane with a hole")
    js = save_result_json(res, tmp_path / "out" / "geometry.json", extra={"mesh": "plane"})
    with Image.open(png) as img:
        img.verify()
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size[0] > 800 and img.size[1] > 400
    data = json.loads(js.read_text())
    for key in ("precision", "recall", "f1", "tau", "n_mesh", "n_reference"):
        assert data[key] == pytest.approx(getattr(res, key))
    assert data["mesh"] == "plane" and data["crop"] == "footprint"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["geometry.json", "geometry.png"]  # no temp files
    # overwriting replaces the files in place
    write_report_png(res, png)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["geometry.json", "geometry.png"]


def _write_plane(tmp_path: Path):
    import open3d as o3d

    verts, faces = grid_mesh(81, 8.0)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    mesh_path = tmp_path / "mesh" / "mesh.ply"
    mesh_path.parent.mkdir(parents=True)
    o3d.io.write_triangle_mesh(str(mesh_path), mesh)
    ref_path = tmp_path / "gt" / "reference.npy"
    ref_path.parent.mkdir(parents=True)
    np.save(ref_path, verts)
    return mesh_path, ref_path, verts


def test_cli_runs_end_to_end_and_writes_next_to_the_mesh(tmp_path, capsys):
    import tyro

    mesh_path, ref_path, verts = _write_plane(tmp_path)
    meta = tmp_path / "gt" / "meta.json"
    meta.write_text(json.dumps({"crop_polygon": [[0, 0], [4, 0], [4, 8], [0, 8]], "z_range": [-1, 1]}))
    cmd = tyro.cli(EvalGeometry, args=["--mesh", str(mesh_path), "--reference", str(ref_path), "--crop", str(meta)])
    assert isinstance(cmd, EvalGeometry) and cmd.crop == meta and cmd.tau is None and cmd.icp is False
    res = cmd.main()
    assert res.f1 > 0.98 and res.crop == "polygon"
    assert res.n_reference_cropped == int(np.sum(verts[:, 0] <= 4.0))
    data = json.loads((mesh_path.parent / "geometry.json").read_text())
    assert data["f1"] == pytest.approx(res.f1) and data["mesh_input"] == "mesh"
    assert (mesh_path.parent / "geometry.png").stat().st_size > 10_000
    assert "F1" in capsys.readouterr().out

    # a point cloud as --mesh is used as points directly; output_dir is honoured
    pts_path = tmp_path / "points.npy"
    np.save(pts_path, sample_mesh(*grid_mesh(81, 8.0), seed=2))
    res = EvalGeometry(mesh=pts_path, reference=ref_path, output_dir=tmp_path / "o", tau=0.15).main()
    assert res.tau == 0.15 and (tmp_path / "o" / "geometry.json").exists()
    assert json.loads((tmp_path / "o" / "geometry.json").read_text())["mesh_input"] == "points"


def _one_line_error(cmd: EvalGeometry, *needles: str) -> str:
    with pytest.raises(ValueError) as info:
        cmd.main()
    msg = str(info.value)
    assert "\n" not in msg and msg.strip() == msg and len(msg) < 400, msg
    for needle in needles:
        assert needle in msg, msg
    return msg


def test_cli_errors_are_clear_one_liners(tmp_path):
    mesh_path, ref_path, _ = _write_plane(tmp_path)
    missing = tmp_path / "nope.ply"
    _one_line_error(EvalGeometry(mesh=missing, reference=ref_path), str(missing), "--mesh", "not found")
    _one_line_error(EvalGeometry(mesh=mesh_path, reference=tmp_path / "no.npy"), "no.npy", "--reference")
    _one_line_error(EvalGeometry(mesh=mesh_path, reference=ref_path, crop=tmp_path / "meta.json"), "--crop")

    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    _one_line_error(EvalGeometry(mesh=empty, reference=ref_path), "empty.ply")

    far = tmp_path / "far.json"
    far.write_text(json.dumps({"crop_polygon": [[100, 100], [101, 100], [101, 101]]}))
    _one_line_error(EvalGeometry(mesh=mesh_path, reference=ref_path, crop=far), "no mesh points left")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"crop_polygon": [[0, 0], [1, 1]]}))
    _one_line_error(EvalGeometry(mesh=mesh_path, reference=ref_path, crop=bad), "crop_polygon")
    _one_line_error(EvalGeometry(mesh=mesh_path, reference=ref_path, tau=-1.0), "--tau")
    # nothing was written by the failed runs
    assert not (mesh_path.parent / "geometry.json").exists()


# ------------------------------------------------------------------------------------------------
# performance
# ------------------------------------------------------------------------------------------------


def test_two_million_reference_one_million_mesh_points_under_20s():
    rng = np.random.default_rng(0)

    def surface(n):
        xy = rng.random((n, 2)) * 100.0
        return np.c_[xy, 3.0 * np.sin(xy[:, 0] / 7.0) * np.cos(xy[:, 1] / 5.0)]

    reference = surface(2_000_000)
    mesh = surface(1_000_000)
    mesh[:, 2] += rng.normal(0.0, 0.01, len(mesh))
    t0 = time.perf_counter()
    res = evaluate_geometry(mesh, reference)
    seconds = time.perf_counter() - t0
    print(f"\ngeometry eval of {len(reference):,} reference + {len(mesh):,} mesh points: {seconds:.1f} s "
          f"(steps: {', '.join(f'{k} {v:.1f}' for k, v in res.seconds.items())})")
    assert res.n_reference > 1_500_000 and res.n_mesh > 900_000
    assert 0.5 < res.precision <= 1.0 and 0.3 < res.recall <= 1.0
    assert seconds < 20.0


def test_split_by_planarity_separates_flat_and_rough_surfaces():
    """Reference = a flat roof + a rough tree crown; the mesh has only the roof: the high-planarity
    half is mostly found, the low-planarity half mostly missed (the median split puts a few crown
    points with planar-looking neighbourhoods in the high half and vice versa)."""
    import numpy as np

    from stars_gs_ns.evaluation.geometry import evaluate_geometry, split_by_planarity

    rng = np.random.default_rng(0)
    roof = np.c_[rng.uniform(0, 10, (4000, 2)), np.full(4000, 5.0)]
    crown = rng.normal([20.0, 5.0, 5.0], 1.5, (4000, 3))
    mesh_pts = np.c_[rng.uniform(0, 10, (8000, 2)), np.full(8000, 5.0)]
    res = evaluate_geometry(mesh_pts, np.r_[roof, crown], tau=0.3, use_footprint=False)
    halves = split_by_planarity(res)
    assert halves["high"]["recall"] > 0.7 and halves["low"]["recall"] < 0.3, halves
    assert halves["high"]["f1"] > halves["low"]["f1"] + 0.5
    assert halves["high"]["precision"] > 0.9
    assert abs(halves["high"]["n_reference"] - halves["low"]["n_reference"]) <= 1 + 0.01 * res.n_reference
    assert halves["high"]["n_mesh"] + halves["low"]["n_mesh"] == res.n_mesh
    assert 0 <= halves["low"]["planarity_median"] <= 1
