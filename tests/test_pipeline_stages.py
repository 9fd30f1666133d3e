"""The stage runner (`pipeline.stages`) and the chains on it: a stage is reused when its record
holds its key and its output is there, else rerun; outputs saved by the chains before they shared
the runner (benchmark cells, run.json stages) resume without rerunning a stage."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import pytest

from stars_gs_ns.pipeline.stages import ALWAYS, FileExists, RowFile, Stage, StageTable, run_stages
from stars_gs_ns.utils.fingerprint import config_key


def _counting(result):
    calls = []

    def run(results):
        calls.append(dict(results))
        return result

    return run, calls


def test_a_stage_is_reused_under_its_key_and_rerun_when_it_changes(tmp_path):
    table = StageTable(tmp_path / "run.json")
    run, calls = _counting({"n": 1})
    assert run_stages([Stage("a", run, key="k1")], table)["a"] == {"n": 1}
    again = run_stages([Stage("a", run, key="k1")], StageTable(tmp_path / "run.json",
                                                              json.loads((tmp_path / "run.json").read_text())))
    assert len(calls) == 1 and again.reused == {"a"} and again["a"] == {"n": 1}
    run_stages([Stage("a", run, key="k2")], table)
    assert len(calls) == 2
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["stages"]["a"]["state"] == "done" and doc["stages"]["a"]["key"] == "k2"


def test_missing_output_reruns_and_later_stages_see_earlier_results(tmp_path, capsys):
    out = tmp_path / "out.txt"

    def write(results):
        out.write_text("x")
        return str(out)

    def after(results):
        return results["make"] + "!"

    stages = [Stage("make", write, key="k", ok=lambda res: Path(res).exists()),
              Stage("after", after, key=lambda results: results["make"], record=ALWAYS)]
    table = StageTable(tmp_path / "run.json")
    assert run_stages(stages, table)["after"] == str(out) + "!"
    out.unlink()
    run_stages(stages, table)
    assert out.exists() and "make: its output is missing or changed; rebuilding it" in capsys.readouterr().out


def test_a_failing_stage_keeps_the_earlier_row_and_is_marked(tmp_path):
    path = tmp_path / "train.json"
    path.write_text(json.dumps({"key": "old", "value": 1}))

    def boom(results):
        raise RuntimeError("bad input")

    with pytest.raises(RuntimeError):
        run_stages([Stage("train", boom, key="new", record=RowFile(path))])
    assert json.loads(path.read_text()) == {"key": "old", "value": 1}
    table = StageTable(tmp_path / "run.json")
    with pytest.raises(RuntimeError):
        run_stages([Stage("train", boom, key="new")], table)
    assert json.loads((tmp_path / "run.json").read_text())["stages"]["train"]["state"] == "running"


def test_skip_and_file_exists(tmp_path):
    table = StageTable(tmp_path / "run.json")
    run, calls = _counting(1)
    done = run_stages([Stage("mesh", run, key="k", skip=lambda results: "no open3d"),
                       Stage("scene", run, record=FileExists(tmp_path / "run.json"))], table)
    assert calls == [] and done["mesh"] is None
    assert table.doc["stages"]["mesh"] == {"state": "skipped", "reason": "no open3d"}


# ---------------------------------------------------------------- saved runs resume


def test_a_benchmark_cell_saved_before_the_runner_is_resumed(tiny_scene, tmp_path, monkeypatch):
    """train.json / geometry.json / mesh.ply written with the keys of the chain before the runner (their
    formulas spelled out here): a rerun trains, renders, fuses and draws nothing."""
    from stars_gs_ns.benchmark import run as bench_run
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.export.mesh import default_voxel
    from stars_gs_ns.export.tsdf import TSDFParams
    from stars_gs_ns.partition.io import load_colmap

    method = get_method("stars-gs")
    cell = tmp_path / "bench" / "cells" / "s" / "stars-gs"
    cell.mkdir(parents=True)
    fields = {k: v for k, v in vars(method).items() if k not in ("steps", "export")}
    train_key = config_key([fields, str(tiny_scene), 40, None, (2, 2), 1, 0])
    (cell / "train.json").write_text(json.dumps({"key": train_key, "scene": "s", "method": "stars-gs",
                                                 "views": str(cell / "views"), "config": "c.yml"}))
    voxel = default_voxel(load_colmap(tiny_scene)[0].xyz)
    mesh_key = config_key([train_key, voxel, {"consistent_views": TSDFParams.consistent_views}])
    (cell / "mesh.ply").write_text("mesh")
    (cell / "mesh.png").write_text("png")
    (cell / "geometry.json").write_text(json.dumps({"key": mesh_key, "voxel": voxel, "preview": str(cell / "mesh.png")}))
    before = {p.name: p.stat().st_mtime_ns for p in cell.iterdir()}

    calls = []

    def work(name):
        return lambda *a, **kw: calls.append(name)

    for name in ("train_for_demo", "export_views", "extract_mesh", "write_mesh_preview", "score_mesh"):
        monkeypatch.setattr(bench_run, name, work(name))
    monkeypatch.setattr(bench_run, "write_report", lambda *a: None)
    bench_run.Benchmark(scenes=(f"s={tiny_scene}",), methods="stars-gs", out=tmp_path / "bench", iterations=40).main()
    assert calls == []
    assert {p.name: p.stat().st_mtime_ns for p in cell.iterdir()} == before

    # another seed is another cell key: trained again (the fake training stops the chain)
    monkeypatch.setattr(bench_run, "train_for_demo", lambda *a, **kw: calls.append("train") or 1 / 0)
    with pytest.raises(ZeroDivisionError):
        bench_run.Benchmark(scenes=(f"s={tiny_scene}",), methods="stars-gs", out=tmp_path / "bench",
                            iterations=40, seed=1).main()
    assert calls == ["train"] and json.loads((cell / "train.json").read_text())["key"] == train_key


def test_benchmark_keys_are_the_saved_cells_keys():
    """Keys of cells saved before the runner (fixed inputs): a change here retrains every saved cell."""
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.benchmark.run import Benchmark, Scene, _score_key

    bench = Benchmark(scenes=("tiny:0",), out=Path("/tmp/bench"), iterations=5, seed=0)
    scene = Scene("tiny_0", Path("/tmp/bench/scenes/tiny_0"), "tiny")
    assert bench._train_key(scene, get_method("stars-gs")) == "0093825cccbafcce"
    assert bench._train_key(scene, get_method("grid")) == "220310a3a2444aee"
    assert _score_key("k", 0, None) == "5d8997f143e2f02a"


def test_a_site_mesh_saved_before_the_runner_is_kept(tiny_scene, tmp_path, monkeypatch):
    """run.json's mesh stage as `stars-gs train` wrote it before the runner: not meshed again; a
    changed TSDF option is."""
    from stars_gs_ns.site import command

    calls = []

    def fake_extract(merged, path, params):
        calls.append(params.voxel_size)
        path.write_text("mesh")
        return {"triangles": 1, "preview": None}

    monkeypatch.setattr(command, "extract_mesh", fake_extract)
    train = command.Train(data=tiny_scene, output_dir=tmp_path / "run")
    (tmp_path / "mesh.ply").write_text("mesh")
    old = {"schema": "stars-gs-run", "version": 1, "data": str(tiny_scene), "regions": {}, "pairs": {}, "stages": {
        "merge": {"state": "done", "key": "m", "result": {"checkpoint_sha256": "abc", "config": "x"}},
        "mesh": {"state": "done", "key": config_key(["mesh-v3", "abc", asdict(train.tsdf)]), "started": "then",
                 "result": {"path": str(tmp_path / "mesh.ply"), "triangles": 5}}}}
    (tmp_path / "run.json").write_text(json.dumps(old))
    train._mesh(tmp_path, tmp_path / "merged.yml", command.Manifest(tmp_path / "run.json", tiny_scene))
    assert calls == [] and json.loads((tmp_path / "run.json").read_text())["stages"]["mesh"]["started"] == "then"
    train.tsdf.voxel_size = 0.5
    train._mesh(tmp_path, tmp_path / "merged.yml", command.Manifest(tmp_path / "run.json", tiny_scene))
    assert calls == [0.5]


def test_demo_chain_makes_the_scene_once_and_writes_the_summary(tmp_path, monkeypatch):
    from stars_gs_ns import cli
    from stars_gs_ns.pipeline import demo

    calls = []

    def scene(path, preset, seed):
        calls.append("scene")
        (Path(path) / "gt").mkdir(parents=True)
        (Path(path) / "gt" / "meta.json").write_text("{}")

    monkeypatch.setattr(demo, "make_aerial_scene", lambda path, preset, seed: scene(path, preset, seed))
    monkeypatch.setattr(demo, "train_for_demo", lambda *a, **kw: calls.append("train") or tmp_path / "config.yml")
    monkeypatch.setattr(demo, "extract_mesh", lambda *a: calls.append("mesh") or {"triangles": 3, "preview": "m.png"})
    geo = SimpleNamespace(precision=0.5, recall=0.25, f1=1 / 3, tau=0.1)
    monkeypatch.setattr(demo, "score_mesh", lambda *a: calls.append("score") or geo)
    monkeypatch.setattr(demo, "evaluate_images", lambda config: {"psnr": 20.0, "ssim": 0.5})
    for _ in range(2):
        summary = cli.Demo(preset="tiny", iterations=3, output_dir=tmp_path / "d").main()
    assert calls == ["scene", "train", "mesh", "score", "train", "mesh", "score"]
    assert list(summary["seconds"]) == ["scene", "train", "mesh", "eval"]
    assert summary["f1"] == 0.3333 and summary["iterations"] == 3 and summary["mesh_triangles"] == 3
    assert json.loads((tmp_path / "d" / "summary.json").read_text()) == summary


def test_output_found_on_disk_is_entered_as_done(tmp_path):
    from stars_gs_ns.pipeline.stages import OnDisk

    table = StageTable(tmp_path / "run.json")
    run, calls = _counting("computed")
    found = {"yes": False}
    stage = Stage("partition", run, key="fp", record=OnDisk(table, lambda: found["yes"], "on disk"))
    assert run_stages([stage])["partition"] == "computed" and len(calls) == 1
    table.doc["stages"].clear()
    found["yes"] = True
    assert run_stages([stage])["partition"] == "on disk" and len(calls) == 1
    assert table.doc["stages"]["partition"] == {"state": "done", "key": "fp", "result": "on disk"}
