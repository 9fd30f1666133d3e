"""Per-class P/R/F1 against the generated scenes' LiDAR, area-density mesh sampling
(scores independent of the tessellation), and the benchmark's per-class columns and re-scoring. CPU only."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
import warnings

import numpy as np
import pytest

from stars_gs_ns.evaluation.geometry import (
    CLASSES,
    SAMPLES_PER_TAU2,
    evaluate_geometry,
    material_class,
    split_by_class,
    voxel_downsample,
    write_report_png,
)
from stars_gs_ns.evaluation.geometry_cli import EvalGeometry, class_table, load_reference, material_names


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny generated scene: (scene path, GT vertices, GT faces, per-face material, LiDAR, LiDAR material, meta)."""
    import open3d as o3d

    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    scene = make_aerial_scene(tmp_path_factory.mktemp("aerial") / "tiny", preset="tiny", seed=0, progress=False)
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt" / "mesh.ply"))
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    face_mat = np.load(scene / "gt" / "mesh_materials.npy")
    lidar, lidar_mat = load_reference(scene / "gt" / "lidar.ply")
    meta = json.loads((scene / "gt" / "meta.json").read_text())
    return scene, verts, faces, face_mat, lidar, lidar_mat, meta


def _score(tiny, mesh=None, **kw):
    """The benchmark's scoring of a mesh (default: the GT mesh) against the tiny scene's LiDAR."""
    _, verts, faces, _, lidar, lidar_mat, meta = tiny
    names = {int(k): v for k, v in meta["materials"].items()}
    return evaluate_geometry(mesh if mesh is not None else (verts, faces), lidar, crop_polygon=meta["crop_polygon"],
                             z_range=meta["z_range"], reference_voxel=meta["gsd_m"], reference_labels=lidar_mat,
                             material_names=names, **kw)


# ------------------------------------------------------------------------------------------------
# per-class scores
# ------------------------------------------------------------------------------------------------


def test_material_grouping_of_the_generator():
    from stars_gs_ns.synthetic.aerial import MATERIALS

    got = {name: material_class(name) for name in MATERIALS.values()}
    assert got == {
        "grass": "ground", "bare_soil": "ground", "road": "ground", "pavement": "ground",
        "roof_flat": "roof", "roof_tiles": "roof", "roof_dome": "roof", "facade": "facade",
        "tree_canopy": "tree", "tree_trunk": "tree", "metal": "other", "concrete": "other",
    }
    assert material_class("Sidewalk") == "ground" and material_class("low_vegetation") == "tree"
    assert material_class("power_line") == "other" and set(got.values()) == set(CLASSES)


def test_per_class_scores_on_two_labelled_planes():
    """Ground plane (material 0) and a roof plane 5 m up (material 4); the mesh is the ground only:
    ground recall 1, roof recall 0, the roof gets no mesh points (precision None, F1 0)."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 10, (6000, 2)), np.zeros(6000)]
    roof = np.c_[rng.uniform(20, 30, (6000, 2)), np.full(6000, 5.0)]
    reference = np.r_[ground, roof]
    labels = np.r_[np.zeros(6000, int), np.full(6000, 4)]
    mesh = np.c_[rng.uniform(0, 10, (20000, 2)), np.zeros(20000)]
    res = evaluate_geometry(mesh, reference, tau=0.3, use_footprint=False, reference_labels=labels,
                            material_names={0: "grass", 4: "roof_flat"})
    split = split_by_class(res)
    assert list(split["classes"]) == ["roof", "ground"]
    g, r = split["classes"]["ground"], split["classes"]["roof"]
    assert g["recall"] > 0.99 and g["precision"] > 0.99 and g["f1"] > 0.99
    assert r["recall"] == 0.0 and r["precision"] is None and r["f1"] == 0.0 and r["n_mesh"] == 0
    assert split["materials"]["roof_flat"]["class"] == "roof" and split["grouping"] == {"roof": ["roof_flat"],
                                                                                       "ground": ["grass"]}
    # the labels followed the crop and the downsampling: one label per scored reference point
    assert len(res.reference_labels) == res.n_reference
    assert r["n_reference"] + g["n_reference"] == res.n_reference
    # without labels there is no split
    assert split_by_class(evaluate_geometry(mesh, reference, tau=0.3, use_footprint=False)) is None


def test_tiny_scene_per_class_counts_add_up_and_follow_the_damage(tiny):
    _, verts, faces, face_mat, *_ = tiny
    res = _score(tiny)
    split = split_by_class(res)
    assert set(split["classes"]) == set(CLASSES)
    for level in ("classes", "materials"):
        parts = split[level].values()
        assert sum(c["n_reference"] for c in parts) == res.n_reference
        assert sum(c["n_mesh"] for c in parts) == res.n_mesh
        assert sum(c["n_reference_hit"] for c in parts) == int(np.sum(res.reference_dist <= res.tau))
        assert sum(c["n_mesh_hit"] for c in parts) == int(np.sum(res.mesh_dist <= res.tau))
        total_p = sum(c["n_mesh_hit"] for c in parts) / res.n_mesh
        assert total_p == pytest.approx(res.precision, abs=1e-12)
    classes = split["classes"]
    assert all(c["recall"] > 0.99 for c in classes.values())  # the GT mesh covers every class
    assert classes["ground"]["precision"] > classes["facade"]["precision"]  # facades are hidden from the scan

    # the GT mesh without its roofs: roof recall collapses, the ground's does not move
    from stars_gs_ns.synthetic.aerial import ROOF_DOME, ROOF_FLAT, ROOF_TILE

    keep = ~np.isin(face_mat, [ROOF_FLAT, ROOF_TILE, ROOF_DOME])
    holed = split_by_class(_score(tiny, (verts, faces[keep])))["classes"]
    print({c: (round(v["f1"], 3), round(holed[c]["f1"], 3)) for c, v in classes.items()})
    # (roof points near walls and rooftop units stay within tau of the mesh)
    assert holed["roof"]["recall"] < 0.45 and holed["ground"]["recall"] > 0.99
    assert holed["roof"]["f1"] < classes["roof"]["f1"] - 0.3
    assert abs(holed["ground"]["f1"] - classes["ground"]["f1"]) < 0.02


def test_cli_reports_classes_and_draws_the_worst_class(tiny, tmp_path, capsys):
    scene, *_, meta = tiny
    gt = scene / "gt"
    res = EvalGeometry(mesh=gt / "mesh.ply", reference=gt / "lidar.ply", crop=gt / "meta.json", output_dir=tmp_path,
                       reference_voxel=meta["gsd_m"], class_report="worst").main()
    data = json.loads((tmp_path / "geometry.json").read_text())
    assert set(data["by_class"]["classes"]) == set(CLASSES) and data["scoring_version"] >= 2
    assert data["by_class"]["grouping"]["ground"] == ["grass", "bare_soil", "road", "pavement"]
    worst = data["class_report"]["class"]
    assert worst == min(data["by_class"]["classes"].items(), key=lambda kv: kv[1]["f1"])[0]
    assert (tmp_path / f"geometry_{worst}.png").stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "by class" in out and all(f"\n  {c} " in out for c in CLASSES)
    assert class_table(res.by_class).splitlines()[0].strip().startswith("by class")
    # names come from the crop file, else a meta.json beside the reference, else the generator's table
    assert material_names(None, gt / "lidar.ply")[6] == "facade"
    assert material_names(None, tmp_path / "elsewhere.ply")[8] == "tree_canopy"


def test_reference_without_materials_has_no_class_part(tiny, tmp_path, capsys):
    scene, _, _, _, lidar, *_ = tiny
    np.save(tmp_path / "lidar.npy", lidar)
    assert load_reference(tmp_path / "lidar.npy")[1] is None
    res = EvalGeometry(mesh=scene / "gt" / "mesh.ply", reference=tmp_path / "lidar.npy", crop=scene / "gt" / "meta.json",
                       output_dir=tmp_path, tau=1.0, class_report="worst").main()
    assert res.by_class is None and res.reference_labels is None
    data = json.loads((tmp_path / "geometry.json").read_text())
    assert data["by_class"] is None and "class_report" not in data
    assert "by class" not in capsys.readouterr().out
    with pytest.raises(ValueError, match="per-point materials"):
        write_report_png(res, tmp_path / "x.png", only_class="roof")


# ------------------------------------------------------------------------------------------------
# area-density sampling
# ------------------------------------------------------------------------------------------------


def test_default_sampling_scores_the_gt_mesh_high_and_converged(tiny):
    _, verts, faces, *_ = tiny
    default = _score(tiny)
    assert default.sampling["mode"] == "density" and not default.sampling["capped"]
    assert default.n_mesh_input == pytest.approx(SAMPLES_PER_TAU2 * default.sampling["area"] / default.tau**2, abs=1)
    assert default.f1 > 0.72 and default.recall > 0.99, default.to_dict()
    dense = _score(tiny, n_samples=4 * default.n_mesh_input)  # over the whole mesh: > 2x the density
    assert dense.sampling["mode"] == "count"
    for k in ("precision", "recall", "f1"):
        assert getattr(default, k) == pytest.approx(getattr(dense, k), abs=0.005), k
    # the old default (V + F samples) is far from converged: this is what the density fixes
    old = _score(tiny, n_samples=len(verts) + len(faces))
    assert old.f1 < default.f1 - 0.1


def test_retessellated_mesh_scores_the_same(tiny):
    import open3d as o3d

    _, verts, faces, *_ = tiny
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    fine = mesh.subdivide_midpoint(number_of_iterations=2)  # 16x the triangles, same surface
    fv, ff = np.asarray(fine.vertices), np.asarray(fine.triangles)
    assert len(ff) == 16 * len(faces)
    a, b = _score(tiny), _score(tiny, (fv, ff), seed=1)
    # same density per area (the faces near the crop differ a little: finer ones straddle its border less)
    assert b.n_mesh_input / b.sampling["area"] == pytest.approx(a.n_mesh_input / a.sampling["area"], rel=1e-3)
    for k in ("precision", "recall", "f1"):
        assert getattr(a, k) == pytest.approx(getattr(b, k), abs=0.005), k
    sa, sb = split_by_class(a)["classes"], split_by_class(b)["classes"]
    for c in CLASSES:
        assert sa[c]["f1"] == pytest.approx(sb[c]["f1"], abs=0.02), c


def test_sample_cap_warns_and_chunked_downsampling_is_exact():
    x, y = np.meshgrid(np.linspace(0, 10, 11), np.linspace(0, 10, 11), indexing="ij")
    verts = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = (np.arange(10)[:, None] * 11 + np.arange(10)[None, :]).ravel()
    faces = np.r_[np.c_[i, i + 11, i + 1], np.c_[i + 1, i + 11, i + 12]]
    reference = np.c_[np.random.default_rng(0).uniform(0, 10, (5000, 2)), np.zeros(5000)]
    with pytest.warns(RuntimeWarning, match="capped"):
        res = evaluate_geometry((verts, faces), reference, tau=0.2, max_samples=10_000)
    assert res.sampling["capped"] and res.n_mesh_input == 10_000
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = evaluate_geometry((verts, faces), reference, tau=0.2)
    assert res.n_mesh_input == int(np.ceil(SAMPLES_PER_TAU2 * 100.0 / 0.04))

    # downsampling chunks on one anchored grid, then their concatenation == downsampling everything
    pts = np.random.default_rng(1).uniform(-3, 7, (50_000, 3))
    anchor = np.array([0.05, -0.4, 1.0])
    whole = voxel_downsample(pts, 0.5, anchor=anchor)
    parts = [voxel_downsample(c, 0.5, anchor=anchor) for c in np.array_split(pts, 7)]
    assert np.array_equal(voxel_downsample(np.concatenate(parts), 0.5, anchor=anchor), whole)
    kept, idx = voxel_downsample(pts, 0.5, return_index=True)
    assert np.array_equal(pts[idx], kept) and np.array_equal(kept, voxel_downsample(pts, 0.5))


# ------------------------------------------------------------------------------------------------
# benchmark: per-class columns, re-scoring of cells meshed before
# ------------------------------------------------------------------------------------------------


def test_markdown_has_a_column_per_class():
    from stars_gs_ns.benchmark.report import markdown

    rows = [{"scene": s, "method": m, "precision": 0.5, "recall": 0.5, "f1": 0.5, "psnr": 25.0, "f1_roof": fr,
             "f1_facade": 0.1, "f1_ground": 0.7, "f1_tree": None,
             "by_class": {"grouping": {"roof": ["roof_flat"], "facade": ["facade"]}}}
            for s, m, fr in (("a", "full", 0.6), ("b", "full", 0.4), ("a", "splatfacto", 0.3))]
    md = markdown(rows, ["a", "b"], ["splatfacto", "full"])
    assert "| method | F1 roof | F1 facade | F1 ground |" in md  # no tree column: no row has a tree F1
    full = [line for line in md.splitlines() if line.startswith("| full |")][-2]
    assert full == "| full | 0.500 | 0.100 | 0.700 |"
    assert "roof: roof_flat; facade: facade" in md
    assert "F1 roof" not in markdown([{k: v for k, v in r.items() if not k.startswith("f1_")} for r in rows],
                                     ["a", "b"], ["splatfacto", "full"])


def test_mesh_cell_rescores_a_cell_meshed_before_without_refusing(tiny, tmp_path, monkeypatch):
    import stars_gs_ns.benchmark.run as bench_run
    from stars_gs_ns.benchmark.run import Benchmark, Scene
    from stars_gs_ns.utils.fingerprint import config_key

    scene_path = tiny[0]
    scene = Scene("tiny_0", scene_path, "tiny")
    # a cell fused unchecked, meshed again unchecked (with the depth check on it would be re-fused, rightly)
    bench = Benchmark(scenes=("tiny:0",), out=tmp_path, stage="mesh", consistent_views=0)
    cell = tmp_path / "cells" / "tiny_0" / "stars-gs"
    cell.mkdir(parents=True)
    shutil.copy(scene_path / "gt" / "mesh.ply", cell / "mesh.ply")
    (cell / "mesh.png").write_bytes(b"\x89PNG")
    # the cell's views: the exact depth at two training cameras (the per-view errors read them)
    from stars_gs_ns.benchmark.truth import training_cameras, truth_scene, truth_views
    from stars_gs_ns.export.view_archive import write_view_archive

    write_view_archive(truth_views(truth_scene(scene_path), training_cameras(scene_path)[:2]), tmp_path / "views")
    (cell / "train.json").write_text(json.dumps({"key": "t0", "views": str(tmp_path / "views")}))
    voxel = bench._voxel(scene)
    old = {"key": config_key(["t0", voxel]), "voxel": voxel, "triangles": 1, "fuse_s": 1.0, "precision": 0.1,
           "recall": 0.1, "f1": 0.1, "tau": 1.0, "preview": str(cell / "mesh.png")}
    (cell / "geometry.json").write_text(json.dumps(old))  # scored before per-class scores existed
    stamp = (cell / "mesh.ply").stat().st_mtime_ns

    def no_fusing(*a, **k):
        raise AssertionError("the mesh was re-fused")

    def fine_only(config, output_path, *a, **k):  # the fine mesh is new since the cell was scored
        if Path(output_path).name != "mesh_fine.ply":
            no_fusing()
        shutil.copy(scene_path / "gt" / "mesh.ply", output_path)
        return {"triangles": 2, "seconds": 0.0}

    monkeypatch.setattr(bench_run, "extract_mesh", fine_only)
    monkeypatch.setattr(bench_run, "write_mesh_preview", lambda mesh, png, **k: png)
    monkeypatch.setattr(Benchmark, "_preview_frame", lambda self, scene, views: None)
    from stars_gs_ns.benchmark.methods import get_method

    method = get_method("stars-gs")
    row = bench.mesh_cell(scene, method, cell)
    assert (cell / "mesh.ply").stat().st_mtime_ns == stamp and row["triangles"] == 1  # not re-fused
    assert row["f1"] > 0.7 and row["score_key"] and row["scoring_version"] >= 2
    for c in CLASSES:
        assert 0.0 <= row[f"f1_{c}"] <= 1.0 and row[f"recall_{c}"] > 0.99 and f"precision_{c}" in row
    assert row["worst_class"] == min(CLASSES, key=lambda c: row[f"f1_{c}"])
    assert (cell / "eval" / f"geometry_{row['worst_class']}.png").exists()
    assert json.loads((cell / "geometry.json").read_text()) == row

    # scored with the current protocol: nothing is redone
    monkeypatch.setattr(bench_run, "extract_mesh", no_fusing)
    monkeypatch.setattr(bench_run, "score_mesh", no_fusing)
    assert bench.mesh_cell(scene, method, cell) == row
