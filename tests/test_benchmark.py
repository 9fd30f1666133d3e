"""`stars-gs benchmark` cells on CPU (one single-model and one region method on the tiny
preset), split into the GPU and mesh stages, report files, resume without retraining."""

from __future__ import annotations

import json
import shutil

import pytest

from stars_gs_ns.benchmark.methods import METHODS, TABLE_ORDER, parse_methods
from stars_gs_ns.benchmark.report import markdown
from stars_gs_ns.benchmark.run import Benchmark, parse_scene


def _bench(out, stage):
    return Benchmark(scenes=("tiny:0",), methods="stars-gs,grid", out=out, iterations=30, region_iterations=20,
                     refine_iterations=5,
                     grid=(2, 1), stage=stage)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    _bench(out, "gpu").main()  # train + render view archives only, as on the GPU machine
    stamps = {m: (out / "cells" / "tiny_0" / m / "train.json").stat().st_mtime_ns for m in ("stars-gs", "grid")}
    assert not (out / "cells" / "tiny_0" / "grid" / "geometry.json").exists()
    _bench(out, "mesh").main()  # fuse + score, as on a machine with open3d
    return out, stamps


def test_cells_are_trained_meshed_and_scored(bench):
    out, _ = bench
    rows = json.loads((out / "results.json").read_text())
    assert {r["method"] for r in rows} == {"stars-gs", "grid"}
    for r in rows:
        assert 0.0 < r["f1"] <= 1.0 and r["psnr"] > 10 and r["gaussians"] > 0 and r["train_s"] > 0
        assert {"low", "high"} <= set(r["by_planarity"]) and 0.0 < r["coverage"] <= 1.0
        assert (out / "maps" / f"tiny_0__{r['method']}.png").exists()
        assert len(r["depth_size"]) == 2 and min(r["depth_size"]) > 0
    grid = next(r for r in rows if r["method"] == "grid")
    assert grid["iterations"] == 20 and next(r for r in rows if r["method"] == "stars-gs")["iterations"] == 30
    run = json.loads((out / "cells" / "tiny_0" / "grid" / "run" / "run.json").read_text())
    assert run["stages"]["refine"]["state"] == "done" and len(run["regions"]) == 2
    assert grid["gaussians"] == run["stages"]["merge"]["result"]["gaussians"]
    md = (out / "results.md").read_text()
    assert "| grid |" in md and "| stars-gs |" in md and "F1 low" in md
    w, h = rows[0]["depth_size"]
    assert f"Meshed from median depth at: tiny_0 {w}x{h}." in md
    assert (out / "f1.png").stat().st_size > 1000


def test_rerun_resumes_without_retraining(bench):
    out, stamps = bench
    _bench(out, "all").main()
    for m, stamp in stamps.items():
        assert (out / "cells" / "tiny_0" / m / "train.json").stat().st_mtime_ns == stamp


def test_method_and_scene_parsing_errors(tmp_path):
    assert [m.name for m in parse_methods(None)] == list(TABLE_ORDER)
    assert set(TABLE_ORDER) == set(METHODS)
    with pytest.raises(ValueError, match="unknown benchmark method"):
        parse_methods("full,nope")
    with pytest.raises(ValueError, match="seed"):
        parse_scene("city:x", tmp_path)
    with pytest.raises(ValueError, match="not a folder"):
        parse_scene(str(tmp_path / "missing"), tmp_path)
    assert parse_scene("city:2", tmp_path).path == tmp_path / "scenes" / "city_2"
    assert parse_scene("city-bench:1", tmp_path).name == "city-bench_1"


def test_markdown_layout_has_a_row_per_method_and_the_mean():
    rows = [{"scene": s, "method": m, "precision": 0.5, "recall": 0.5, "f1": f1, "psnr": 25.0,
             "by_planarity": {"low": {"f1": f1 - 0.1}, "high": {"f1": f1 + 0.1}}, "train_s": 10, "gaussians": 100}
            for s, m, f1 in (("a", "full", 0.6), ("b", "full", 0.4), ("a", "splatfacto", 0.3))]
    md = markdown(rows, ["a", "b"], ["splatfacto", "full"])
    full = next(line for line in md.splitlines() if line.startswith("| full |"))
    assert full.split("|")[-3].strip() == "0.500"  # mean F1 over the two scenes
    splat = next(line for line in md.splitlines() if line.startswith("| splatfacto |"))
    assert " - " in splat  # the missing cell is shown as missing, not as a number
    assert md.index("| splatfacto |") < md.index("| full |")  # the paper's order: baselines first
    assert "a ?; b ?" in md  # no depth size recorded
    rows[0]["depth_size"], rows[2]["depth_size"] = [480, 360], [240, 180]
    assert "a 240x180 (splatfacto), 480x360 (full); b ?." in markdown(rows, ["a", "b"], ["splatfacto", "full"])


def test_a_scene_without_ground_truth_gets_a_mesh_preview_instead_of_scores(bench, tmp_path):
    out, _ = bench
    site = tmp_path / "site"  # a "real" scene: the COLMAP model without the gt/ folder
    shutil.copytree(out / "scenes" / "tiny_0" / "sparse", site / "sparse")
    for m in ("stars-gs", "grid"):
        cell = tmp_path / "out" / "cells" / "site" / m
        cell.mkdir(parents=True)
        train = json.loads((out / "cells" / "tiny_0" / m / "train.json").read_text())
        (cell / "train.json").write_text(json.dumps({**train, "scene": "site"}))  # its views stay where they are
    run = Benchmark(scenes=(f"site={site}",), methods="stars-gs,grid", out=tmp_path / "out", stage="mesh")
    run.main()
    cell = tmp_path / "out" / "cells" / "site" / "stars-gs"
    geo = json.loads((cell / "geometry.json").read_text())
    assert "f1" not in geo and geo["triangles"] > 0
    # one voxel per scene (from its SfM points), not per method's depth
    assert geo["voxel"] == json.loads((cell.parent / "grid" / "geometry.json").read_text())["voxel"] > 0
    assert (cell / "mesh.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "cells" / "tiny_0" / "stars-gs" / "mesh.png").exists()  # scenes with ground truth get one too
    assert (tmp_path / "out" / "maps" / "site__stars-gs.png").exists()
    row = next(r for r in json.loads((tmp_path / "out" / "results.json").read_text()) if r["method"] == "stars-gs")
    assert row["preview"] == str(cell / "mesh.png") and row["psnr"] == train_psnr(out, "stars-gs")
    mesh_stamp = (cell / "mesh.ply").stat().st_mtime_ns
    (cell / "mesh.png").unlink()  # e.g. meshed before meshes came with a picture: redrawn, not re-fused
    run.main()
    assert (cell / "mesh.png").exists() and (cell / "mesh.ply").stat().st_mtime_ns == mesh_stamp


def train_psnr(out, method):
    return json.loads((out / "cells" / "tiny_0" / method / "train.json").read_text())["psnr"]


def test_markdown_shows_image_metrics_for_scenes_without_ground_truth():
    gt = {"scene": "a", "method": "full", "precision": 0.5, "recall": 0.5, "f1": 0.5, "psnr": 25.0,
          "by_planarity": {"low": {"f1": 0.4}, "high": {"f1": 0.6}}}
    site = {"scene": "site", "method": "full", "psnr": 29.5, "ssim": 0.9}
    mixed = markdown([gt, site], ["a", "site"], ["full"])
    head = next(line for line in mixed.splitlines() if line.startswith("| method | a P"))
    assert "site PSNR | site SSIM" in head and "site F1" not in head and "mean F1" in head
    row = next(line for line in mixed.splitlines() if line.startswith("| full |"))
    assert len(row.split("|")) == len(head.split("|")) and "| 29.50 | 0.900 |" in row
    only = markdown([site], ["site"], ["full"])
    assert "## Image metrics per scene" in only and "Planarity" not in only and "mean F1" not in only
    assert "| full | 29.50 | 0.900 | 29.50 |" in only


def test_help_names_every_method_and_preset(capsys):
    import tyro

    from stars_gs_ns.synthetic.aerial import PRESETS

    with pytest.raises(SystemExit):
        tyro.cli(Benchmark, args=["--help"])
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    listed = text.split("Comma-separated (default all):", 1)[1].split(". A study variant", 1)[0]
    assert set(listed.replace(",", " ").split()) == set(METHODS)
    for preset in PRESETS:
        assert preset in text.split("PRESET:SEED", 1)[1].split("[NAME=]PATH", 1)[0], preset
