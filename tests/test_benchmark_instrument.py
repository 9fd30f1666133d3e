"""The benchmark's instrument on CPU: the `gt-depth` ceiling cell of the tiny scene, the fine
protocol, distance percentiles, per-view depth errors and their picture, the report's tables, and
the GPU script's split packs that the unpack helper joins again."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from stars_gs_ns.benchmark.depth_error import error_stats, view_comparison
from stars_gs_ns.benchmark.protocol import crop_box, fine_protocol
from stars_gs_ns.benchmark.report import markdown
from stars_gs_ns.benchmark.run import Benchmark
from stars_gs_ns.benchmark.transport import unpack_cells
from stars_gs_ns.evaluation.geometry import GeometryResult, crop_points
from stars_gs_ns.evaluation.geometry_cli import load_points, score_mesh

REPO = Path(__file__).resolve().parents[1]

F1_TOLERANCE = 0.02
"""How far below the true mesh's own F1 the gt-depth cell may score: the TSDF's discretisation
(measured on tiny:0: gt-depth 0.763, the true mesh 0.762)."""


@pytest.fixture(scope="module")
def gt_bench(tmp_path_factory):
    """`stars-gs benchmark --scenes tiny:0 --methods gt-depth --stage mesh`: the scene is generated,
    ray cast, fused (both protocols) and scored without any training."""
    out = tmp_path_factory.mktemp("gt_bench")
    Benchmark(scenes=("tiny:0",), methods="gt-depth", out=out, stage="mesh").main()
    rows = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in rows] == ["gt-depth"]
    return out, rows[0]


def test_gt_depth_cell_scores_at_least_the_true_mesh(gt_bench, tmp_path):
    out, row = gt_bench
    scene = out / "scenes" / "tiny_0"
    truth = score_mesh(scene, scene / "gt" / "mesh.ply", tmp_path)
    assert row["f1"] >= truth.f1 - F1_TOLERANCE
    assert row["tau"] == pytest.approx(truth.tau)
    train = json.loads((out / "cells" / "tiny_0" / "gt-depth" / "train.json").read_text())
    assert train["train_s"] == 0 and train["psnr"] is None and train["gaussians"] is None
    # the exact depth against itself: only the archive's 5 mm quantisation is left
    assert row["depth_abs_median"] < 0.003 and row["depth_within_tau"] == 1.0 and row["depth_within_tau_fine"] == 1.0
    assert row["depth_front_1m"] == 0.0 and row["depth_behind_1m"] == 0.0 and row["depth_normal_deg"] < 1.0
    assert row["depth_found"] == 1.0 and row["depth_pixels"] > 10_000


def test_every_row_has_both_protocols_quantiles_and_pictures(gt_bench):
    out, row = gt_bench
    fine = fine_protocol(out / "scenes" / "tiny_0")
    assert row["fine_protocol"] == fine and row["voxel_fine"] == fine["voxel"] and row["tau_fine"] == fine["tau"]
    for sfx in ("", "_fine"):
        assert 0 < row[f"f1{sfx}"] <= 1 and 0 < row[f"f1_ground{sfx}"] <= 1
        for d in ("mesh_to_ref", "ref_to_mesh"):
            assert 0 <= row[f"{d}_p50{sfx}"] <= row[f"{d}_p90{sfx}"] <= row[f"{d}_p95{sfx}"]
    assert (out / "cells" / "tiny_0" / "gt-depth" / "mesh_fine.ply").exists()
    assert (out / "maps" / "tiny_0__gt-depth__depth.png").stat().st_size > 10_000
    md = (out / "results.md").read_text()
    assert f"## Fine protocol (voxel {fine['voxel']:g} m, tau {fine['tau']:g} m)" in md
    assert "paper protocol (voxel 0.25 m" in md and "## Per-view depth against the ray-cast truth" in md
    assert "| gt-depth | 0.0" in md.split("## Per-view depth")[1]


def test_truth_archive_holds_z_depth_at_the_training_cameras(gt_bench):
    from stars_gs_ns.benchmark.truth import truth_scene
    from stars_gs_ns.export.view_archive import read_view_archive

    out, _ = gt_bench
    scene = out / "scenes" / "tiny_0"
    index = json.loads((out / "cells" / "tiny_0" / "gt-depth" / "views" / "views.json").read_text())
    n = len(list((scene / "images").iterdir()))
    assert len(index["views"]) == n - len(range(0, n, 8))  # nerfstudio's train split: all but every 8th
    rays = truth_scene(scene)
    for depth, _, K, w2c in list(read_view_archive(out / "cells" / "tiny_0" / "gt-depth" / "views"))[:3]:
        v, u = np.nonzero(depth > 0)
        cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(u))], -1) * depth[v, u, None]
        c2w = np.linalg.inv(w2c)
        world = cam @ c2w[:3, :3].T + c2w[:3, 3]  # camera z-depth, not ray distance: on the surface
        assert np.percentile(rays.distance(world), 99) < 0.005


def test_depth_errors_split_front_behind_and_normals():
    H, W = 40, 60
    K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    true = np.full((H, W), 30.0, np.float32)
    pred = true.copy()
    pred[:, :12] += 2.0  # behind the truth
    pred[:, 12:18] -= 1.5  # in front
    pred[:5] = 0.0  # no depth
    cmp = view_comparison(pred, true, K, np.eye(4), None, None)
    stats = error_stats(cmp["error"], cmp["angle"], int(cmp["inside"].sum()), {"tau": 0.5})
    assert stats["depth_found"] == pytest.approx(35 / 40, abs=1e-4) and stats["depth_pixels"] == 35 * 60
    assert stats["depth_behind_1m"] == pytest.approx(12 / 60, abs=1e-4)
    assert stats["depth_front_1m"] == pytest.approx(6 / 60, abs=1e-4)
    assert stats["depth_within_tau"] == pytest.approx(42 / 60, abs=1e-4) and stats["depth_abs_median"] == 0.0
    assert stats["depth_abs_p95"] == pytest.approx(2.0)
    # a plane tilted by 20 degrees about the camera's y axis: z = z0 + tan(20) x z
    x = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
    tilted = np.broadcast_to(30.0 / (1.0 - np.tan(np.radians(20.0)) * x), (H, W)).astype(np.float32)
    cmp = view_comparison(tilted, true, K, np.eye(4), None, None)
    assert np.median(cmp["angle"]) == pytest.approx(20.0, abs=0.2)
    # the crop: pixels whose true point is outside it do not count
    half = view_comparison(pred, true, K, np.eye(4), np.array([[-100.0, -100], [0, -100], [0, 100], [-100, 100]]), None)
    assert half["inside"][:, : W // 2].all() and not half["inside"][:, W // 2 + 1:].any()


def test_distance_quantiles_of_a_result():
    d = np.linspace(0.0, 1.0, 101)
    res = GeometryResult(precision=1, recall=1, f1=1, tau=1, n_mesh=101, n_reference=3, mesh_points=np.zeros((101, 3)),
                         mesh_dist=d, reference_points=np.zeros((3, 3)), reference_dist=np.array([0.0, 2.0, np.inf]))
    q = res.distance_quantiles()
    assert (q["mesh_to_ref_p50"], q["mesh_to_ref_p90"], q["mesh_to_ref_p95"]) == pytest.approx((0.5, 0.9, 0.95))
    assert q["ref_to_mesh_p50"] == pytest.approx(1.0)  # the infinite distance (no mesh point) is left out
    assert res.to_dict()["accuracy"]["p95"] == pytest.approx(0.95)


def test_fine_protocol_ties_voxel_to_gsd_and_tau_to_lidar_spacing(gt_bench):
    out, _ = gt_bench
    scene = out / "scenes" / "tiny_0"
    meta = json.loads((scene / "gt" / "meta.json").read_text())
    lidar = load_points(scene / "gt" / "lidar.ply")
    lidar = lidar[crop_points(lidar, np.array(meta["crop_polygon"]), tuple(meta["z_range"]))]
    spacing = np.median(cKDTree(lidar).query(lidar, k=2)[0][:, 1])
    fine = fine_protocol(scene)
    assert fine["voxel"] == pytest.approx(0.5 * meta["gsd_m"], abs=1e-4)
    assert fine["lidar_spacing"] == pytest.approx(spacing, abs=1e-4)
    assert fine["tau"] == pytest.approx(max(2 * spacing, fine["voxel"]), abs=1e-4)
    lo_hi = [float(v) for v in crop_box(scene).split(",")]
    assert lo_hi[:2] == [-32.0, -32.0] and lo_hi[3:5] == [32.0, 32.0] and lo_hi[2] == meta["z_range"][0] - 2


def test_report_has_one_table_per_protocol():
    row = {"scene": "a", "method": "stars-gs", "precision": 0.5, "recall": 0.5, "f1": 0.5, "tau": 0.44, "voxel": 0.6,
           "f1_roof": 0.4, "precision_fine": 0.3, "recall_fine": 0.3, "f1_fine": 0.3, "f1_roof_fine": 0.2,
           "tau_fine": 0.2, "voxel_fine": 0.16, "mesh_to_ref_p95": 1.5, "mesh_to_ref_p95_fine": 1.8,
           "depth_abs_median": 0.29, "depth_behind_1m": 0.066}
    md = markdown([row], ["a"], ["stars-gs"])
    assert "paper protocol (voxel 0.6 m, tau 0.44 m)" in md
    assert "## Fine protocol (voxel 0.16 m, tau 0.2 m)" in md and "| stars-gs | 0.300 | 0.300 | 0.300 | 0.300 |" in md
    paper_classes = md.split("## F1 per LiDAR class (mean over scenes)")[1].split("\n\n")[1]
    assert paper_classes.splitlines()[0] == "| method | F1 roof |"  # the fine fields are no class
    assert "## F1 per LiDAR class, fine protocol" in md and "| stars-gs | 0.200 |" in md
    assert "1.500" in md and "1.800" in md and "0.290" in md and "0.066" in md


def test_gt_depth_refuses_a_real_scene(tiny_scene, tmp_path):
    with pytest.raises(ValueError, match="gt-depth needs a generated scene"):
        Benchmark(scenes=(str(tiny_scene),), methods="gt-depth,stars-gs", out=tmp_path, stage="mesh").main()
    assert not (tmp_path / "cells").exists()


def _fake_cell(root: Path, name: str, method: str, seed: int) -> None:
    views = root / "cells" / name / method / "views"
    views.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(3):  # random depth: incompressible, so the pack needs several parts
        np.savez_compressed(views / f"{i:05d}.npz", depth_q=rng.integers(1, 65535, (60, 80), dtype=np.uint16),
                            depth_offset=np.float64(1.0), depth_step=np.float64(0.005))
    (views / "views.json").write_text(json.dumps({"format": 1, "views": []}))
    (root / "cells" / name / method / "train.json").write_text(json.dumps({"method": method}))


def _files(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_device_script_splits_big_packs_and_unpack_joins_them(tmp_path):
    root, out, home = tmp_path / "hbench", tmp_path / "out", tmp_path / "home"
    for i, m in enumerate(("stars-gs", "2dgs")):
        _fake_cell(root, "tiny_0", m, i)
    (root / "logs").mkdir()
    (root / "logs" / "tiny_0__stars-gs.txt").write_text("log\n")
    out.mkdir()
    env = dict(os.environ, OUT=str(out), SPLIT_BYTES="12000", PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    subprocess.run(["bash", str(REPO / "benchmarks" / "device_benchmark.sh"), "--pack", str(root), "tiny_0",
                    "stars-gs,2dgs"], env=env, check=True, capture_output=True, text=True)
    names = sorted(p.name for p in out.iterdir())
    assert "tiny_0__stars-gs.tar.xz.part00" in names and "tiny_0__stars-gs.tar.xz.part02" in names
    assert "tiny_0__stars-gs.tar.xz" not in names and "tiny_0__logs.tar.xz" in names and len(names) <= 8
    assert all((out / n).stat().st_size <= 12000 for n in names)
    assert unpack_cells(out, home) == ["tiny_0__2dgs.tar.xz", "tiny_0__logs.tar.xz", "tiny_0__stars-gs.tar.xz"]
    assert _files(home) == _files(root)  # byte-identical to what was packed
    # a missing part is refused before anything is unpacked
    (out / "tiny_0__2dgs.tar.xz.part01").unlink()
    with pytest.raises(ValueError, match=r"tiny_0__2dgs.tar.xz.part01 is missing"):
        unpack_cells(out, tmp_path / "other")
    assert not (tmp_path / "other").exists()


def test_device_script_runs_export_variants_after_every_training(tmp_path):
    """METHOD+export.* cells render a trained model again: they start only once all trainings ended."""
    scene, fake = tmp_path / "scene", tmp_path / "bin"
    (scene / "sparse").mkdir(parents=True)
    fake.mkdir()
    calls = tmp_path / "calls.txt"
    (fake / "python3").write_text(
        "#!/usr/bin/env bash\n"
        f'if [ "$2" = stars_gs_ns.cli ]; then m=$(echo "$@" | sed "s/.*--methods \\([^ ]*\\).*/\\1/"); '
        f'echo "start $m" >> {calls}; sleep 0.3; echo "end $m" >> {calls}; exit 0; fi\n'
        f'exec {sys.executable} "$@"\n')
    (fake / "nvidia-smi").write_text("#!/usr/bin/env bash\nexec sleep 30\n")
    for f in fake.iterdir():
        f.chmod(0o755)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, OUT=str(out), ROOT=str(tmp_path / "root"), JOBS="4", PATH=f"{fake}:{os.environ['PATH']}")
    methods = "stars-gs,stars-gs+export.median_threshold=0.7,2dgs,splatfacto+export.median_threshold=0.6"
    subprocess.run(["bash", str(REPO / "benchmarks" / "device_benchmark.sh"), "ignored", f"s={scene}", "10", "10", "1",
                    methods], env=env, check=True, capture_output=True, text=True, timeout=60)
    lines = calls.read_text().split("\n")
    starts = [ln.split()[1] for ln in lines if ln.startswith("start")]
    assert sorted(starts[:2]) == ["2dgs", "stars-gs"]  # the trainings, side by side
    assert sorted(starts[2:]) == ["splatfacto+export.median_threshold=0.6", "stars-gs+export.median_threshold=0.7"]
    last_training_end = max(i for i, ln in enumerate(lines) if ln in ("end stars-gs", "end 2dgs"))
    first_export = min(i for i, ln in enumerate(lines) if "start" in ln and "+export." in ln)
    assert last_training_end < first_export
