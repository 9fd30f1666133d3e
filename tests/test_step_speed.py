"""The sync-free training step (accel auto) computes what nerfstudio's stock step computes.

Each speed change against its stock counterpart: gsplat's per-step densification statistics,
nerfstudio's camera matrices, splatfacto's loss, torch's plain Adam, metrics on logging steps;
and a whole training run on both paths (the fixture test runs accel auto against the Gaussians
recorded before any of this; here eager against auto directly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gsplat.strategy import DefaultStrategy
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.engine.optimizers import AdamOptimizerConfig, Optimizers
from nerfstudio.models.splatfacto import get_viewmat

from stars_gs_ns.model import camera_tensors
from stars_gs_ns.model.densify import SteadyStrategy
from stars_gs_ns.training.trainer import FusedAdamOptimizerConfig, fused_optimizers


def _info(n: int, seed: int, width=64, height=48):
    g = torch.Generator().manual_seed(seed)
    means2d = torch.randn(1, n, 2, generator=g).requires_grad_()
    (means2d * torch.randn(1, n, 2, generator=g)).sum().backward()
    radii = torch.randint(0, 4, (1, n), generator=g).to(torch.int32)  # ~a quarter unseen
    means2d.grad[radii == 0] = 0.0  # as the rasterizer leaves them
    means2d.absgrad = means2d.grad.abs() * 1.5
    return {"width": width, "height": height, "n_cameras": 1, "radii": radii, "gaussian_ids": None,
            "means2d": means2d}


@pytest.mark.parametrize("absgrad", [False, True])
def test_steady_statistics_are_gsplats_bit_for_bit(absgrad):
    n = 500
    params = {"means": torch.zeros(n, 3)}
    stock, steady = (cls(absgrad=absgrad, refine_scale2d_stop_iter=100) for cls in (DefaultStrategy, SteadyStrategy))
    s1, s2 = stock.initialize_state(), steady.initialize_state()
    for seed in range(6):  # accumulates over steps, from the None state on
        info = _info(n, seed)
        stock._update_state(params, s1, info)
        steady._update_state(params, s2, info)
    for key in ("grad2d", "count", "radii"):
        assert torch.equal(s1[key], s2[key]), key
    assert (s1["count"] > 0).any() and (s1["count"] < 6).any()  # seen and unseen rows both exercised


def _cameras(device="cpu"):
    g = torch.Generator().manual_seed(3)
    q = torch.randn(2, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(2, 3, 3)
    c2w = torch.cat((R, torch.randn(2, 3, 1, generator=g) * 5), -1)
    return Cameras(camera_to_worlds=c2w, fx=torch.tensor([[301.7], [512.3]]), fy=torch.tensor([[299.1], [510.9]]),
                   cx=torch.tensor([[160.3], [255.5]]), cy=torch.tensor([[120.9], [191.1]]),
                   width=torch.tensor([[321], [511]]), height=torch.tensor([[241], [383]]),
                   camera_type=CameraType.PERSPECTIVE).to(device)


@pytest.mark.parametrize("factor", [1, 2, 4, 3])
def test_camera_tensors_are_nerfstudios_values(factor):
    for i in range(2):
        cam = _cameras()[i:i + 1]
        want_view = get_viewmat(cam.camera_to_worlds)
        ref = _cameras()[i:i + 1]
        ref.rescale_output_resolution(1 / factor)
        want_K = ref.get_intrinsics_matrices()
        want_size = (int(ref.width.item()), int(ref.height.item()))
        assert torch.equal(camera_tensors.world_to_camera(cam.camera_to_worlds), want_view)
        assert torch.equal(camera_tensors.intrinsics(cam, 1 / factor), want_K)
        assert camera_tensors.image_size(cam, 1 / factor) == want_size
        cam.metadata = {"image_size": (int(cam.width.item()), int(cam.height.item()))}  # the datamanager's
        assert camera_tensors.image_size(cam, 1 / factor) == want_size


def test_fused_adam_is_plain_adam_to_rounding():
    table = {"means": {"optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15), "scheduler": None},
             "other": {"optimizer": FusedAdamOptimizerConfig(lr=1e-2), "scheduler": None}}
    fused = fused_optimizers(table)
    assert type(table["means"]["optimizer"]) is AdamOptimizerConfig  # the table itself is left alone
    torch.manual_seed(0)
    start = torch.randn(2000, 3)
    runs = []
    for t in (table, fused):
        p = torch.nn.Parameter(start.clone())
        opt = Optimizers({"means": t["means"]}, {"means": [p]})
        assert opt.optimizers["means"].defaults.get("fused") is (t is fused or None)
        runs.append((p, opt))
    g = torch.Generator().manual_seed(1)
    for _ in range(300):
        grad = torch.randn(2000, 3, generator=g) * torch.rand(2000, 1, generator=g)
        for p, opt in runs:
            p.grad = grad.clone()
            opt.optimizer_step_all()
    (a, _), (b, _) = runs
    moved = (a - start).abs().max().item()
    assert moved > 0.05
    assert (a - b).abs().max().item() <= 1e-6 * max(1.0, start.abs().max().item())


def _trained_model(tiny_scene, tmp_path, accel, steps=40, trainer="stars-gs"):
    from stars_gs_ns.training.launch import train_stars_gs
    from stars_gs_ns.utils.safe_config import load_config

    torch.manual_seed(0)
    cfg_path = train_stars_gs(data=tiny_scene, output_dir=tmp_path / accel, iterations=steps, rasterizer="torch",
                              experiment_name="speed", trainer=trainer,
                              extra={"machine.device_type": "cpu", "machine.seed": 3, "fused_adam": False,
                                     "pipeline.model.accel": accel, "pipeline.model.num_downscales": 1,
                                     "pipeline.model.resolution_schedule": 20, "pipeline.model.warmup_length": 5,
                                     "pipeline.model.refine_every": 10, "pipeline.model.sh_degree_interval": 10,
                                     "pipeline.model.neighbourhood.start": 10, "pipeline.model.surf_start_step": 15,
                                     "pipeline.model.schedule": "fixed"})
    ckpt = sorted((cfg_path.parent / "nerfstudio_models").glob("*.ckpt"))[-1]
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["pipeline"]
    return load_config(cfg_path), {k.rsplit(".", 1)[-1]: v for k, v in state.items() if ".gauss_params." in k}


@pytest.mark.parametrize("trainer", ["stars-gs", "stars-2dgs"])
def test_a_training_run_is_the_same_on_the_sync_free_step(tiny_scene, tmp_path, trainer):
    """40 steps with densification, a downscaled start, SH growth, the graph and the surface term
    (stars-2dgs: its distortion and normal terms instead): accel eager (nerfstudio's stock step) and
    auto (fused Adam off, which the test above covers) end with the same Gaussians to float
    rounding, and the same number of them."""
    cfg_e, eager = _trained_model(tiny_scene, tmp_path, "eager", trainer=trainer)
    cfg_a, auto = _trained_model(tiny_scene, tmp_path, "auto", trainer=trainer)
    assert type(cfg_a).__name__ == "StarsTrainerConfig" and cfg_a.pipeline.model.accel == "auto"
    assert sorted(eager) == sorted(auto)
    for name in eager:
        assert eager[name].shape == auto[name].shape, name
        np.testing.assert_allclose(auto[name].numpy(), eager[name].numpy(), rtol=1e-4, atol=1e-5, err_msg=name)


def test_metrics_only_on_logged_steps(tiny_scene, tmp_path):
    """With accel auto the trainer asks for metrics on the writer's steps only; eager and
    evaluation always get them."""
    from nerfstudio.utils.misc import step_check

    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 12, rasterizer="torch",
                          extra={"machine.device_type": "cpu", "pipeline.model.accel": "auto"})
    config.logging.steps_per_log = 5
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    model = trainer.pipeline.model
    seen = []
    get = model.get_metrics_dict
    model.get_metrics_dict = lambda o, b: seen.append((model.metrics_due, bool(get(o, b)))) or {}
    config.max_num_iterations = 7
    trainer.train()
    want = [step_check(s, 5, run_at_zero=True) for s in range(7)]
    assert [due for due, _ in seen] == want and [got for _, got in seen] == want
    assert model.metrics_due  # restored for evaluation
    model.config.accel = "eager"
    seen.clear()
    trainer._start_step, config.max_num_iterations = 7, 2  # steps 7 and 8: not logged
    trainer.train()
    assert seen == [(True, True), (True, True)]


def test_photometric_loss_is_splatfactos(tiny_scene, tmp_path):
    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 5, rasterizer="torch", extra={"machine.device_type": "cpu"})
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    model = trainer.pipeline.model
    model.train()
    model.optimizers = trainer.optimizers.optimizers  # as the trainer's step callback sets it
    camera, batch = trainer.pipeline.datamanager.next_train(0)
    assert camera.metadata["image_size"] == (int(camera.width.item()), int(camera.height.item()))
    outputs = model(camera)
    ours = model._photometric_loss_dict(outputs, batch)
    theirs = super(type(model), model).get_loss_dict(outputs, batch)
    assert sorted(ours) == sorted(theirs)
    for k in ours:
        assert torch.equal(ours[k], theirs[k]), k
    assert math.isfinite(float(ours["main_loss"])) and float(ours["main_loss"]) > 0


@pytest.mark.parametrize("shape", [(1, 3, 90, 120), (2, 3, 11, 37)])
def test_fused_ssim_is_pytorch_msssims_to_rounding(shape):
    from pytorch_msssim import SSIM as Reference

    from stars_gs_ns.regularization.ssim import SSIM

    g = torch.Generator().manual_seed(1)
    x = torch.rand(shape, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
        a, b = x.to(dtype).requires_grad_(), x.to(dtype).requires_grad_()
        ref = Reference(data_range=1.0, size_average=True, channel=shape[1])(y.to(dtype), a)
        ours = SSIM(data_range=1.0)(y.to(dtype), b)
        (ga,), (gb,) = torch.autograd.grad(ref, a), torch.autograd.grad(ours, b)
        assert abs(float(ref) - float(ours)) <= tol
        assert float((ga - gb).abs().max()) <= tol * float(ga.abs().max())
        assert 0.0 < float(ours) < 1.0  # not identical images: a real SSIM, not 1
    with pytest.raises(ValueError, match="at least 11x11"):
        SSIM()(x[..., :10, :], y[..., :10, :])


def test_bench_steps_stage_clock_is_exclusive_and_accounts_for_the_rest(monkeypatch):
    """bench_step's StageClock: a stage's time excludes the stages nested in it, repeated stages add
    up, and what no stage holds is the timed wall minus the sum ("loop (unlabelled)")."""
    import importlib.util
    from pathlib import Path

    bench_dir = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench_dir))  # bench_step imports trace_summary beside it
    spec = importlib.util.spec_from_file_location("bench_step", bench_dir / "bench_step.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    ticks = iter([0.000, 0.001, 0.003, 0.010, 0.020, 0.0205])  # seconds
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(ticks))
    clock = bench.StageClock()
    with clock("outer"):
        with clock("inner"):
            pass
    with clock("inner"):
        pass
    out = clock.per_step(steps=2, wall_s=0.030)
    assert out["outer"] == pytest.approx(4.0)  # (10 - 2) ms over 2 steps
    assert out["inner"] == pytest.approx(1.25)  # (2 + 0.5) ms over 2 steps
    assert out["loop (unlabelled)"] == pytest.approx((30 - 8 - 2.5) / 2)
    assert list(out)[:2] == ["outer", "inner"]  # largest first


def test_region_models_train_on_the_same_sync_free_step(tmp_path):
    """The region pipeline's per-region trainer is the single model's: StarsTrainer, fused Adam, accel auto."""
    from stars_gs_ns.training.region_job import RegionJob, region_config
    from stars_gs_ns.training.trainer import StarsTrainer

    job = RegionJob(data=str(tmp_path), partition_dir=str(tmp_path / "partition"), region_id=2,
                    out_dir=str(tmp_path / "r"), iterations=50, rasterizer="torch")
    config = region_config(job)
    assert config._target is StarsTrainer and config.fused_adam
    assert config.pipeline.model.accel == "auto" and config.pipeline.datamanager.region_id == 2
