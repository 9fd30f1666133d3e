"""The plan `stars-gs train` prints and writes (plan.json) before any region trains,
and its refusal of regions that cannot fit the GPU (CPU: the GPU memory is given with
--gpu-memory-gib; region training is replaced by a stop, so nothing trains)."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from stars_gs_ns.site import plan as planning
from stars_gs_ns.site.command import Train
from stars_gs_ns.partition import io
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.partition.compute import PartitionConfig
from stars_gs_ns.refine.boundary import RefineConfig

ITERS, REFINE_ITERS = 600, 40


class _Stop(Exception):
    """Raised instead of training the regions."""


def _train(scene: Path, out: Path, **kw) -> Train:
    options = dict(partition=PartitionConfig(method="grid", grid=(2, 1)), iterations=ITERS,
                   refine_config=RefineConfig(refine_iterations=REFINE_ITERS), mesh=False, quiet=True,
                   force_regions=True)
    return Train(data=scene, output_dir=out, **{**options, **kw})


def _run(scene: Path, out: Path, monkeypatch, **kw) -> list:
    """Train.main up to region training (which is stopped); returns the jobs it would have trained."""
    seen = []

    def stop(self, jobs, manifest):
        seen.extend(jobs)
        raise _Stop()

    monkeypatch.setattr(Train, "_train_regions", stop)
    with pytest.raises(_Stop):
        _train(scene, out, **kw).main()
    return seen


@pytest.fixture(scope="module")
def planned(tiny_scene, tmp_path_factory) -> Path:
    """An output folder with the tiny scene's 2-region partition and a plan (CPU, no GPU check)."""
    out = tmp_path_factory.mktemp("plan") / "out"
    with pytest.MonkeyPatch.context() as mp:
        _run(tiny_scene, out, mp)
    return out


def _copy(planned: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(planned, out)
    for name in ("plan.json", "plan-refused.json"):
        (out / name).unlink(missing_ok=True)
    return out


def _plan(out: Path, name: str = "plan.json") -> dict:
    return json.loads((out / name).read_text())


def _rounds_brute_force(iterations: int) -> int:
    """Densification steps of the region schedule (cli.short_schedule + neighbourhood_schedule),
    counted step by step as gsplat's DefaultStrategy refines."""
    warmup = int(max(10, min(500, iterations // 15)))
    every = int(max(10, min(250, iterations // 20)))
    stop = iterations // 2
    return sum(1 for s in range(stop) if s > warmup and s % every == 0)


# ---------------------------------------------------------------- the numbers
def test_plan_counts_match_a_brute_force_count(planned, tiny_scene):
    plan = _plan(planned)
    doc = load_partition(planned / "partitions")
    cfg = PartitionConfig(method="grid", grid=(2, 1))
    points, views = io.load_colmap(tiny_scene)
    pts = io.filter_by_track(points, cfg.tau_track)
    rounds = _rounds_brute_force(ITERS)
    assert plan["densify_rounds"] == rounds > 0
    assert len(plan["regions"]) == len(doc["regions"]) == 2
    for row in plan["regions"]:
        region = next(r for r in doc["regions"] if r["id"] == row["id"])
        ids = np.load(planned / "partitions" / region["attributes"])["point_ids"]
        mine = np.isin(pts.ids, ids)
        xyz = pts.xyz[mine]
        assert row["points"] == int(mine.sum()) > 0
        seen = 0  # views: >= view_threshold of the region's points (and >= 10) project into the frame
        for v in range(len(views)):
            cam = xyz @ views.w2c[v, :3, :3].T + views.w2c[v, :3, 3]
            uv = cam[:, :2] / cam[:, 2:3] @ views.K[v, :2, :2].T + views.K[v, :2, 2]
            inside = ((cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < views.width[v]) & (uv[:, 1] >= 0)
                      & (uv[:, 1] < views.height[v]))
            seen += int(inside.sum() >= 10 and inside.sum() >= cfg.view_threshold * len(xyz))
        assert row["views"] == seen > 0
        assert row["gaussians"] == math.ceil(row["points"] * planning.growth_factor(rounds))
        assert row["source"] == "growth" and row["state"] == "todo"
        # training resolution: the tiny scene's 64x48 images (no downscale), all cached on the GPU
        assert row["max_image_pixels"] == 64 * 48 and row["pixels"] == row["views"] * 64 * 48
        assert row["gpu_bytes"] == planning.region_gpu_bytes(row["gaussians"], 64 * 48, row["pixels"], True)
    assert plan["pairs"] == [[0, 1]] and len(doc["bands"]) == 1
    assert plan["steps_total"] == plan["steps_remaining"] == 2 * ITERS + 1 * REFINE_ITERS
    assert plan["eta_s"] == pytest.approx(2 * ITERS * 1.0 + REFINE_ITERS * 2.0)  # CPU: one region at once
    assert plan["check"].startswith("skipped: no CUDA GPU here")


def test_memory_formula_and_growth_factor():
    mib = 2**20
    # 1M Gaussians, one 1600x1200 image per step, 100 cached views: the documented constants
    px = 1600 * 1200
    expected = 1.15 * (3072 * 10**6 + 320 * px + 100 * px * 4 + 320 * mib) + 512 * mib
    assert planning.region_gpu_bytes(10**6, px, 100 * px, True) == int(expected)
    assert planning.region_gpu_bytes(10**6, px, 100 * px, False) == int(expected - 1.15 * 100 * px * 4)
    assert planning.growth_factor(0) == 1.0 and planning.growth_factor(1) == 2.0  # a round at most doubles
    assert planning.growth_factor(8) == pytest.approx(6.0)
    assert planning.densify_rounds(500, 250, 15000) == 57  # the 30k schedule
    assert planning.growth_factor(57) == pytest.approx(6.0 * math.sqrt(57 / 8))
    assert planning.downscale_factor(4000) == 4 and planning.downscale_factor(1600) == 1
    assert planning.downscale_factor(4000, configured=2) == 2
    assert planning.images_on_gpu(571) and not planning.images_on_gpu(572)  # > 500 train images: CPU cache


def test_estimate_respects_max_gaussians(planned, tiny_scene, tmp_path, monkeypatch):
    assert planning.estimate_gaussians(1000, 8, None) == (6000, "growth")
    assert planning.estimate_gaussians(1000, 8, 2500) == (2500, "budget")
    assert planning.estimate_gaussians(1000, 8, 9000) == (6000, "growth")  # a budget above the growth
    out = _copy(planned, tmp_path)
    jobs = _run(tiny_scene, out, monkeypatch, max_gaussians=1000)
    plan = _plan(out)
    assert plan["max_gaussians"] == 1000
    for row in plan["regions"]:
        assert row["gaussians"] == min(1000, math.ceil(row["points"] * plan["growth_factor"]))
        assert row["source"] == ("budget" if row["gaussians"] == 1000 else "growth")
    assert any(r["source"] == "budget" for r in plan["regions"])
    # the budget reaches every region's model config through the jobs
    from stars_gs_ns.training.region_job import region_config

    assert [j.max_gaussians for j in jobs] == [1000, 1000]
    assert region_config(jobs[0]).pipeline.model.max_gaussians == 1000
    unset = _train(tiny_scene, out)._region_job(out, out / "partitions", 0)
    assert unset.max_gaussians is None and region_config(unset).pipeline.model.max_gaussians is None


# ---------------------------------------------------------------- the refusal
def _tight_gib(rows) -> float:
    """GPU memory [GiB] with room for some of the worst region's Gaussians, not all."""
    worst = max(rows, key=lambda r: r["gpu_bytes"])
    floor = planning.region_gpu_bytes(0, worst["max_image_pixels"], worst["pixels"], True)
    return (floor + (worst["gpu_bytes"] - floor) * 0.4) / 2**30


def test_refusal_names_the_flag_and_its_value_fits(planned, tiny_scene, tmp_path, monkeypatch):
    out, scene = _copy(planned, tmp_path), tiny_scene
    rows = _plan(planned)["regions"]
    worst = max(rows, key=lambda r: r["gpu_bytes"])
    gib = _tight_gib(rows)
    seen = []
    monkeypatch.setattr(Train, "_train_regions", lambda self, jobs, m: seen.append(1))
    with pytest.raises(SystemExit) as err:
        _train(scene, out, gpu_memory_gib=gib).main()
    msg = str(err.value)
    assert not seen, "a refused plan trained"
    assert "\n" not in msg and msg.startswith("stars-gs train: region ")
    assert f"region {worst['id']} needs about {worst['gpu_bytes'] / 2**30:.2f} GiB" in msg
    assert f"{gib:.2f} GiB free on the GPU" in msg
    n = int(re.search(r"--max-gaussians (\d+)", msg).group(1))
    grid = re.search(r"more regions \(--grid (\d+) (\d+)\)", msg)
    assert grid and int(grid.group(1)) * int(grid.group(2)) > 2
    PartitionConfig(method="grid", grid=(int(grid.group(1)), int(grid.group(2))))  # a valid partition flag
    budget = gib * 2**30
    for r in rows:  # the suggested budget fits by the same formula
        g = min(n, r["gaussians"])
        assert planning.region_gpu_bytes(g, r["max_image_pixels"], r["pixels"], r["images_on_gpu"]) <= budget
    assert planning.region_gpu_bytes(worst["gaussians"], worst["max_image_pixels"], worst["pixels"], True) > budget
    refused = _plan(out, "plan-refused.json")
    assert refused["check"].startswith("refused: region") and not (out / "plan.json").exists()
    # and it does: the same run with that budget passes the check and goes on to train
    assert [j.region_id for j in _run(scene, out, monkeypatch, gpu_memory_gib=gib, max_gaussians=n)] == [0, 1]
    assert _plan(out)["check"].startswith("fits:") and not (out / "plan-refused.json").exists()


def test_refusal_flags_for_other_partitions():
    row = {"id": 3, "views": 40, "points": 10**5, "gaussians": 6 * 10**6, "source": "growth",
           "max_image_pixels": 10**6, "pixels": 40 * 10**6, "images_on_gpu": True, "state": "todo"}
    row["gpu_bytes"] = planning.region_gpu_bytes(row["gaussians"], 10**6, 40 * 10**6, True)
    plan = {"regions": [row], "regions_per_gpu": 1,
            "partition": {"method": "structure", "k_total": 4, "cap": 6, "force_regions": False}}
    gpu = row["gpu_bytes"] / 3
    with pytest.raises(planning.PlanDoesNotFit, match=r"--k-total 12 --force-regions \(the small-site rule allows 6\)"):
        planning.check_fits(plan, gpu)
    plan["regions_per_gpu"] = 2  # two regions on one GPU: half of it each, and --max-parallel helps
    with pytest.raises(planning.PlanDoesNotFit, match=r"2 regions share one GPU.*fewer regions at once"):
        planning.check_fits(plan, 2 * gpu)
    done = dict(row, state="done")  # a trained region is not checked again
    planning.check_fits({**plan, "regions": [done]}, gpu)
    tiny = planning.region_gpu_bytes(0, 10**6, 0, False) * 0.9  # not even an empty region fits
    with pytest.raises(planning.PlanDoesNotFit, match="use a GPU with more free memory") as err:
        planning.check_fits({**plan, "regions_per_gpu": 1}, tiny)
    assert "--max-gaussians" not in str(err.value)


def test_resumed_regions_are_not_refused(planned, tiny_scene, tmp_path, monkeypatch):
    """Finished regions (done.json of the same job) show as trained with their real Gaussians and
    are not checked: a resume is never refused for the regions it will not train."""
    out, scene = _copy(planned, tmp_path), tiny_scene
    for job in _run(scene, out, monkeypatch):
        job.folder.mkdir(parents=True, exist_ok=True)
        job.write()
        (job.folder / "fake.ckpt").write_bytes(b"x")
        (job.folder / "config.yml").write_text("x")
        (job.folder / "done.json").write_text(json.dumps({"checkpoint": str(job.folder / "fake.ckpt"),
                                                           "config": str(job.folder / "config.yml"),
                                                           "gaussians": 1234 + job.region_id}))
    monkeypatch.setattr(Train, "_train_regions", lambda self, jobs, m: (_ for _ in ()).throw(_Stop()))
    with pytest.raises(_Stop):
        _train(scene, out, gpu_memory_gib=0.01).main()  # nothing to train: nothing to refuse
    plan = _plan(out)
    assert [(r["state"], r["gaussians"], r["source"]) for r in plan["regions"]] == [
        ("done", 1234, "trained"), ("done", 1235, "trained")]
    assert plan["steps_remaining"] == REFINE_ITERS and plan["steps_total"] == 2 * ITERS + REFINE_ITERS
    assert plan["check"].startswith("every region is trained")


# ---------------------------------------------------------------- plan.json
def test_plan_json_is_kept_when_a_plan_is_refused_or_cannot_be_written(planned, tiny_scene, tmp_path, monkeypatch,
                                                                        capsys):
    out, scene = _copy(planned, tmp_path), tiny_scene
    _run(scene, out, monkeypatch, quiet=False)
    table = capsys.readouterr().out
    assert "region  views   SfM pts   Gaussians  GPU GiB" in table and "ETA ~" in table
    good = (out / "plan.json").read_bytes()
    with pytest.raises(SystemExit, match="--max-gaussians"):
        _train(scene, out, gpu_memory_gib=_tight_gib(_plan(out)["regions"])).main()
    assert (out / "plan.json").read_bytes() == good  # the refused plan went to plan-refused.json
    assert _plan(out, "plan-refused.json")["check"].startswith("refused:")
    with pytest.raises(TypeError):  # a plan that cannot be serialized leaves the file as it was
        planning.write_plan(out / "plan.json", {"bad": object()})
    assert (out / "plan.json").read_bytes() == good
    assert not [p for p in out.iterdir() if p.name.startswith(".plan")]  # no temporary left behind
    doc = json.loads((out / "run.json").read_text())
    assert doc["plan"]["check"].startswith("refused:") and doc["stages"]["partition"]["state"] == "done"
    assert "regions" not in doc["stages"]  # nothing started training


def test_gpu_memory_is_read_in_a_child_process(monkeypatch):
    """The free memory of the visible GPU with the least (the orchestrator itself opens no CUDA
    context); without CUDA there is nothing to read."""
    import subprocess

    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert planning.query_gpu_memory() is None
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        return subprocess.CompletedProcess(cmd, 0, stdout="noise\n[[70000000000, 80000000000], [9000, 80000000000]]\n")

    monkeypatch.setattr(subprocess, "run", fake_run)
    assert planning.query_gpu_memory() == (9000, 80000000000)
    assert "mem_get_info" in calls[0][-1]
    monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: (_ for _ in ()).throw(subprocess.TimeoutExpired(cmd, 1)))
    assert planning.query_gpu_memory() is None
