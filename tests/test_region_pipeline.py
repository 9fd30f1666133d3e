"""Boundary refinement, merge and the `stars-gs train` orchestrator (local + Ray,
failure reporting, kill-and-resume) on a tiny two-region aerial scene, on CPU."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from stars_gs_ns.site.command import Train
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.partition.compute import PartitionConfig
from stars_gs_ns.refine.boundary import GEOMETRIC, RefineConfig

ITERS, REFINE_ITERS = 30, 10


def _train(scene: Path, out: Path, **kw) -> Train:
    options = dict(partition=PartitionConfig(method="grid", grid=(2, 1)), iterations=ITERS,
                   refine_config=RefineConfig(refine_iterations=REFINE_ITERS), mesh=False, quiet=True,
                   force_regions=True)  # two regions of the tiny scene (below the small-site rule)
    return Train(data=scene, output_dir=out, **{**options, **kw})


def _cli_args(scene: Path, out: Path):
    return [sys.executable, "-m", "stars_gs_ns.cli", "train", "--data", str(scene), "--output-dir", str(out),
            "--method", "grid", "--grid", "2", "1", "--iterations", str(ITERS), "--refine-iterations",
            str(REFINE_ITERS), "--no-mesh", "--quiet", "--force-regions"]


@pytest.fixture(scope="module")
def aerial(tmp_path_factory) -> Path:
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0)


@pytest.fixture(scope="module")
def run(aerial, tmp_path_factory) -> Path:
    """The whole chain with the local executor."""
    out = tmp_path_factory.mktemp("run") / "out"
    _train(aerial, out).main()
    return out


def _manifest(out: Path) -> dict:
    return json.loads((out / "run.json").read_text())


def _region_configs(out: Path):
    doc = _manifest(out)
    return {int(k): Path(v["config"]) for k, v in doc["regions"].items()}


def test_local_run_finishes_every_stage_and_opens_like_a_trained_model(run, tmp_path):
    from nerfstudio.scripts.exporter import ExportGaussianSplat
    from nerfstudio.utils.eval_utils import eval_setup

    doc = _manifest(run)
    assert [doc["stages"][s]["state"] for s in ("partition", "regions", "refine", "merge")] == ["done"] * 4
    assert set(doc["regions"]) == {"0", "1"} and all(r["state"] == "done" for r in doc["regions"].values())
    assert doc["pairs"]["0-1"]["state"] == "done"
    merged = Path(doc["stages"]["merge"]["result"]["config"])
    _, pipeline, _, _ = eval_setup(merged, test_mode="inference")
    assert pipeline.model.num_points == doc["stages"]["merge"]["result"]["gaussians"]
    ExportGaussianSplat(load_config=merged, output_dir=tmp_path).main()
    header = (tmp_path / "splat.ply").read_bytes()[:2000].decode("latin-1")
    assert f"element vertex {pipeline.model.num_points}" in header


def test_rerun_with_mesh_keeps_every_stage_and_adds_the_mesh(run, aerial):
    before = _manifest(run)
    done = {p: p.stat().st_mtime_ns for p in (run / "regions").glob("*/done.json")}
    pair = run / "refine" / "pair_000_001.pt"
    pair_stamp = pair.stat().st_mtime_ns
    _train(aerial, run, mesh=True).main()
    after = _manifest(run)
    assert {p: p.stat().st_mtime_ns for p in done} == done and pair.stat().st_mtime_ns == pair_stamp
    assert after["stages"]["merge"]["started"] == before["stages"]["merge"]["started"]  # not redone
    mesh = after["stages"]["mesh"]
    assert mesh["state"] == "done" and mesh["result"]["triangles"] > 0 and (run / "mesh.ply").exists()
    assert mesh["result"]["picture"] == str(run / "mesh.png") and (run / "mesh.png").stat().st_size > 10_000


def _load(config: Path):
    from stars_gs_ns.refine.stage import load_region_model

    return load_region_model(config)


def test_refinement_freezes_everything_outside_the_band_and_lowers_l_ov(run):
    from stars_gs_ns.refine.stage import SceneData
    from stars_gs_ns.refine.boundary import apply_update, band_gaussians, mean_l_ov, median_spacing, refine_pair

    configs = _region_configs(run)
    part = load_partition(run / "partitions")
    band = part["bands"][0]
    scene = SceneData(configs[0], torch.device("cpu"))
    ma, mb = _load(configs[0]), _load(configs[1])
    before = {k: ma.gauss_params[k].detach().clone() for k in GEOMETRIC}
    cams, imgs = scene.views(band["views"])
    band_xyz = scene.points(band["point_ids"])
    spacing = tuple(median_spacing(scene.points(r["point_ids"])) for r in part["regions"])
    # the overlap term alone: does optimizing L_ov make the two renders agree?
    cfg = RefineConfig(refine_iterations=40, lambda_bd=1.0)
    l0 = mean_l_ov(ma, mb, band_xyz, cams, spacing, cfg)
    res = refine_pair(ma, mb, band_xyz, cams, imgs, spacing, cfg)
    for k in GEOMETRIC:  # refine_pair leaves the models as they were
        assert torch.equal(ma.gauss_params[k].detach(), before[k])
    apply_update(ma.gauss_params, res["a"])
    apply_update(mb.gauss_params, res["b"])
    l1 = mean_l_ov(ma, mb, band_xyz, cams, spacing, cfg)
    assert l1 < 0.9 * l0, (l0, l1)
    inside = band_gaussians(before["means"], band_xyz, cfg.band_radius_factor * spacing[0])
    assert torch.equal(inside, res["a"]["index"]) and 0 < len(inside) < len(before["means"])
    outside = torch.ones(len(before["means"]), dtype=torch.bool)
    outside[inside] = False
    for k in GEOMETRIC:
        assert torch.equal(ma.gauss_params[k].detach()[outside], before[k][outside]), k  # bit-identical
    assert not torch.equal(ma.gauss_params["features_dc"].detach()[inside], before["features_dc"][inside])


def test_merge_keeps_owned_gaussians_and_renders_regions_as_well(run):
    from stars_gs_ns.regularization.photometric import masked_psnr
    from stars_gs_ns.merge.stage import merge_all
    from stars_gs_ns.refine.stage import SceneData
    from stars_gs_ns.merge.ownership import PREFIX, partition_labels
    from stars_gs_ns.training.region_job import RegionJob

    doc = _manifest(run)
    jobs = [RegionJob.read(p) for p in sorted((run / "regions").glob("region_*/job.json"))]
    part = load_partition(run / "partitions")
    scene = SceneData(_region_configs(run)[0], torch.device("cpu"))
    rows, labels = partition_labels(part, scene.ids)
    pts = scene.xyz[rows]
    owned = 0
    for job in jobs:  # brute-force nearest labelled point
        means = torch.load(job.result()["checkpoint"], map_location="cpu", weights_only=False)["pipeline"][
            PREFIX + "means"].numpy()
        d = ((means[:, None, :] - pts[None]) ** 2).sum(-1)
        owned += int((labels[d.argmin(1)] == job.region_id).sum())
    res = merge_all(run / "merge_check", run / "partitions", jobs, [])
    assert res["gaussians"] == owned == sum(res["owned"].values())

    # refined merge from the run itself: each region's views rendered by the merged model inside
    # the region's masks are as good as by the region's own model
    from stars_gs_ns.data.datamanager import match_views, region_mask

    merged = _load(Path(doc["stages"]["merge"]["result"]["config"]))
    for region in part["regions"]:
        model = _load(_region_configs(run)[region["id"]])
        names = list(region["masks"])[:6]
        cams, imgs = scene.views(names)
        idx = match_views(scene.outputs.image_filenames, names)
        p_region, p_merged = [], []
        for cam, img, i in zip(cams, imgs, idx):
            name = next(n for n in names if match_views([scene.outputs.image_filenames[i]], [n]))
            H, W = img.shape[:2]
            mask = region_mask(run / "partitions" / region["masks"][name], W, H)
            with torch.no_grad():
                p_region.append(float(masked_psnr(model.get_outputs(cam)["rgb"], img, mask)))
                p_merged.append(float(masked_psnr(merged.get_outputs(cam)["rgb"], img, mask)))
        assert np.mean(p_merged) > np.mean(p_region) - 1.0, (region["id"], p_region, p_merged)


def test_ray_executor_trains_regions_on_a_local_ray_instance(aerial, tmp_path):
    out = tmp_path / "ray"
    merged = _train(aerial, out, executor="ray", max_parallel=2).main()
    doc = _manifest(out)
    assert all(r["state"] == "done" for r in doc["regions"].values())
    assert merged.exists() and doc["stages"]["merge"]["state"] == "done"


def test_failed_region_is_reported_others_finish_and_rerun_resumes(aerial, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(aerial, scene)
    out = tmp_path / "out"
    t = _train(scene, out)
    from stars_gs_ns.partition.compute import compute_partition, write_partition

    write_partition(compute_partition(scene, t.partition, progress=False), scene, t.partition, out / "partitions",
                    progress=False)
    part = load_partition(out / "partitions")
    bad = out / "partitions" / next(iter(part["regions"][1]["masks"].values()))
    good_bytes = bad.read_bytes()
    bad.write_bytes(b"not a png")
    with pytest.raises(SystemExit) as err:
        t.main()
    log = out / "regions" / "region_001" / "train.log"
    assert str(log) in str(err.value) and log.exists()
    doc = _manifest(out)
    assert doc["regions"]["0"]["state"] == "done" and doc["regions"]["1"]["state"] == "failed"
    done0 = out / "regions" / "region_000" / "done.json"
    stamp = done0.stat().st_mtime_ns
    bad.write_bytes(good_bytes)
    _train(scene, out).main()
    assert done0.stat().st_mtime_ns == stamp  # region 0 was not retrained
    assert _manifest(out)["regions"]["1"]["state"] == "done"


def test_kill_after_first_region_then_resume(aerial, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli_args(aerial, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    done0 = out / "regions" / "region_000" / "done.json"
    try:
        deadline = time.time() + 300
        while not done0.exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert done0.exists(), "the first region never finished"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the orchestrator and its region process
        proc.wait()
    json.loads((out / "run.json").read_text())  # the manifest is never half-written
    assert not (out / "regions" / "region_001" / "done.json").exists()
    stamp = done0.stat().st_mtime_ns
    ckpt = Path(json.loads(done0.read_text())["checkpoint"])
    ckpt_stamp = ckpt.stat().st_mtime_ns
    merged = _train(aerial, out).main()
    assert done0.stat().st_mtime_ns == stamp and ckpt.stat().st_mtime_ns == ckpt_stamp
    assert merged.exists()
    doc = _manifest(out)
    assert all(r["state"] == "done" for r in doc["regions"].values())


def test_local_executor_shares_gpus_round_robin_when_asked_for_more_slots(tmp_path, monkeypatch):
    """max_parallel above the GPU count runs that many regions at once, pinned to the GPUs in
    turn (the GPU's memory is ample for small regions; their steps are launch-bound)."""
    from stars_gs_ns.site import executors
    from stars_gs_ns.training.region_job import RegionJob

    launched, live = [], set()

    class FakeProc:
        def __init__(self, rid):
            self.rid, self.polls = rid, 0

        def poll(self):
            self.polls += 1
            if self.polls < 3:
                return None
            live.discard(self.rid)
            return 0

        def kill(self):
            pass

    def fake_launch(job, env):
        live.add(job.region_id)
        launched.append((job.region_id, env.get("CUDA_VISIBLE_DEVICES"), len(live)))
        return FakeProc(job.region_id)

    monkeypatch.setattr(executors, "visible_gpus", lambda: ["0", "1"])
    monkeypatch.setattr(executors, "_launch", fake_launch)
    monkeypatch.setattr(executors, "job_error", lambda job, rc: None if rc == 0 else "failed")
    jobs = [RegionJob(data="d", partition_dir="p", region_id=i, out_dir=str(tmp_path / str(i)), iterations=1)
            for i in range(5)]
    errors = executors.LocalExecutor(max_parallel=4, poll_s=0.0).run(jobs)
    assert errors == {i: None for i in range(5)}
    first = launched[:4]
    assert [g for _, g, _ in first] == ["0", "1", "0", "1"] and max(n for *_, n in first) == 4
    assert launched[4][1] in ("0", "1")  # the fifth waits for a free slot and takes its GPU
    # default: one job per GPU
    launched.clear()
    executors.LocalExecutor(poll_s=0.0).run(jobs[:3])
    assert max(n for *_, n in launched) == 2


def test_boundary_loss_is_the_papers_composition():
    """L_render + lambda_bd (L_ov + lambda_sp L_sparse), L_sparse the mean of the two band opacity
    means; the legacy form put lambda_sp on their sum outside lambda_bd."""
    from stars_gs_ns.refine.boundary import boundary_loss

    r, ov, ops = torch.tensor(0.7), torch.tensor(0.3), [torch.tensor(0.4), torch.tensor(0.2)]
    got = boundary_loss(r, ov, ops, lambda_bd=0.01, lambda_sp=0.01)
    assert torch.isclose(got, torch.tensor(0.7 + 0.01 * (0.3 + 0.01 * 0.3)))
    legacy = boundary_loss(r, ov, ops, 0.01, 0.01, "legacy")
    assert torch.isclose(legacy, torch.tensor(0.7 + 0.01 * 0.3 + 0.01 * 0.6))
    # the sparsity's share of the gradient on the opacities: 200x smaller in the paper's form
    assert RefineConfig().boundary_loss == "paper"
    one = [torch.tensor(0.4)]
    assert torch.isclose(boundary_loss(r, ov, one, 0.5, 0.1), torch.tensor(0.7 + 0.5 * (0.3 + 0.1 * 0.4)))


def test_refine_pair_uses_the_configured_boundary_loss(run, monkeypatch):
    """refine_pair feeds the paper's composition with the render loss of both models (L1 + SSIM)."""
    from stars_gs_ns.refine.stage import SceneData
    from stars_gs_ns.refine import boundary as refine_mod

    configs = _region_configs(run)
    part = load_partition(run / "partitions")
    band = part["bands"][0]
    scene = SceneData(configs[0], torch.device("cpu"))
    ma, mb = _load(configs[0]), _load(configs[1])
    cams, imgs = scene.views(band["views"])
    spacing = tuple(refine_mod.median_spacing(scene.points(r["point_ids"])) for r in part["regions"])
    seen, renders = [], []
    real_loss, real_render = refine_mod.boundary_loss, refine_mod.band_render_loss
    monkeypatch.setattr(refine_mod, "boundary_loss", lambda *a: seen.append(a) or real_loss(*a))
    monkeypatch.setattr(refine_mod, "band_render_loss", lambda *a: renders.append(a[-1]) or real_render(*a))
    refine_mod.refine_pair(ma, mb, scene.points(band["point_ids"]), cams, imgs, spacing, RefineConfig(refine_iterations=3))
    assert len(seen) == 3 and all(a[-1] == "paper" and len(a[2]) == 2 for a in seen)
    assert len(renders) == 6 and all(c.boundary_loss == "paper" for c in renders)
