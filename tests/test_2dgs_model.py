"""stars-2dgs on CPU: trains through the torch 2DGS rasterizer with both 2DGS losses, densifies from
gradient_2dgs, reloads from its checkpoint and gives a median depth on the scene's surfaces."""

from __future__ import annotations

import dataclasses
import math
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
import torch

ITERS = 100
TINY_RUN = {
    "machine.device_type": "cpu",
    "pipeline.model.num_downscales": 0,
    "pipeline.model.warmup_length": 10,
    "pipeline.model.refine_every": 20,
    "pipeline.model.stop_split_at": 60,  # one refinement round (step 40; 20 is in the reset pause)
    "pipeline.model.densify_grad_thresh": 1e-9,  # every visible surfel grows
    "pipeline.model.sh_degree_interval": 20,
    "pipeline.model.dist_start_step": 5,
    "pipeline.model.normal_start_step": 5,
}
"""A 100-step CPU run of the tiny scene with both 2DGS losses on and one densification round."""


@pytest.fixture(scope="module")
def trained(tiny_scene, tmp_path_factory):
    from stars_gs_ns.training.launch import build_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is faster, and much faster on a busy machine
    try:
        extra = dict(TINY_RUN)
        config = build_config(tiny_scene, tmp_path_factory.mktemp("run"), ITERS, rasterizer="torch",
                              experiment_name="tiny", extra=extra, trainer="stars-2dgs")
        config.save_config()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        model = trainer.pipeline.model
        n_seed = model.num_points
        scales0 = model.gauss_params["scales"].detach().clone()
        losses = record_losses(model)
        trainer.train()
        yield {"config": config.get_base_dir() / "config.yml", "model": model, "losses": losses, "n_seed": n_seed,
               "scales0": scales0}
    finally:
        torch.set_num_threads(threads)


def record_losses(model) -> list:
    """The list the model's get_loss_dict appends each call's losses (floats) to, from now on."""
    losses, loss_dict = [], model.get_loss_dict

    def recording(outputs, batch, metrics_dict=None):
        out = loss_dict(outputs, batch, metrics_dict)
        losses.append({k: float(v.detach()) for k, v in out.items()})
        return out

    model.get_loss_dict = recording
    return losses


def test_method_is_registered_with_its_own_name():
    (ep,) = [e for e in entry_points(group="nerfstudio.method_configs") if e.name == "stars-2dgs"]
    spec = ep.load()
    assert spec.config.method_name == "stars-2dgs"
    model = spec.config.pipeline.model
    assert type(model).__name__ == "Stars2DGSModelConfig"
    # 2DGS / gsplat 2DGS trainer defaults; STARS-GS additions off
    assert (model.dist_lambda, model.dist_start_step, model.normal_lambda, model.normal_start_step) == (
        0.01, 3000, 0.05, 7000)
    assert model.neighbourhood.mode == "off" and model.surface_reg == "none" and not model.use_absgrad


def test_two_dgs_schedule_scales_the_start_steps():
    from stars_gs_ns.model.schedule import two_dgs_schedule

    from stars_gs_ns.model.two_dgs import Stars2DGSModelConfig

    default = Stars2DGSModelConfig()
    assert two_dgs_schedule(default, 30000) is default
    scaled = two_dgs_schedule(default, 3000)
    assert (scaled.dist_start_step, scaled.normal_start_step) == (300, 700)
    assert dataclasses.replace(scaled, dist_start_step=default.dist_start_step,
                               normal_start_step=default.normal_start_step) == default  # nothing else


def test_training_runs_both_losses_and_densifies(trained):
    losses, model = trained["losses"], trained["model"]
    assert len(losses) == ITERS
    early = [d for d in losses if "distortion" in d]
    assert len(early) >= ITERS - 10 and all("normal_consistency" in d for d in early)
    for d in early:
        assert math.isfinite(d["distortion"]) and d["distortion"] >= 0
        assert math.isfinite(d["normal_consistency"]) and 0 <= d["normal_consistency"] <= 2 * 0.05
    assert "distortion" not in losses[0] and "normal_consistency" not in losses[0]  # before the start steps
    main = [d["main_loss"] for d in losses]
    assert np.mean(main[-20:]) < 0.9 * np.mean(main[:20]), (np.mean(main[:20]), np.mean(main[-20:]))
    # the normal term falls as the surfels turn onto the surface they form
    nc = [d["normal_consistency"] for d in early]
    assert np.mean(nc[-20:]) < np.mean(nc[:20])
    # densification read gsplat's 2DGS key and doubled the surfels at step 40
    assert model.strategy.key_for_gradient == "gradient_2dgs"
    assert model.num_points > 1.5 * trained["n_seed"]
    assert float(model.strategy_state["grad2d"].sum()) > 0
    # surfels: the third scale stays negligible (it never gets a gradient; splits only shrink it)
    s = torch.exp(model.gauss_params["scales"].detach())
    assert float(s[:, 2].max()) <= float(torch.exp(trained["scales0"][:, 2]).max()) * (1 + 1e-6)
    assert float((s[:, 2] / s[:, :2].min(dim=-1).values).max()) < 1e-2


def test_checkpoint_reloads_and_renders_every_output(trained):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, step = eval_setup(trained["config"], test_mode="test")
    model = pipeline.model
    assert type(model).__name__ == "Stars2DGSModel" and model.backend == "torch"
    assert model.num_points == trained["model"].num_points
    assert torch.equal(model.means.cpu(), trained["model"].means.detach().cpu())
    cam = pipeline.datamanager.eval_dataset.cameras[0:1].to(model.device)
    outs = model.get_outputs_for_camera(cam)
    H, W = int(cam.height), int(cam.width)
    for key, ch in (("rgb", 3), ("depth", 1), ("accumulation", 1), ("normal", 3), ("surf_normal", 3),
                    ("distortion", 1)):
        assert outs[key].shape == (H, W, ch), key
        assert torch.isfinite(outs[key]).all(), key
    hit = outs["accumulation"][..., 0] > 0.5
    assert hit.float().mean() > 0.5
    # training improved on the seed-point initialization of the same model
    meta = pipeline.datamanager.train_dataparser_outputs.metadata
    init = type(model)(config=model.config, scene_box=model.scene_box, num_train_data=model.num_train_data,
                       seed_points=(meta["points3D_xyz"], meta["points3D_rgb"])).eval()
    batch = pipeline.datamanager.eval_dataset[0]
    metrics, _ = model.get_image_metrics_and_images(outs, batch)
    init_metrics, _ = init.get_image_metrics_and_images(init.get_outputs_for_camera(cam), batch)
    assert metrics["psnr"] > init_metrics["psnr"] + 1.0, (metrics, init_metrics)

    median = model.get_median_depth(cam)
    assert median.shape == (H, W, 1)
    with pytest.raises(ValueError, match="gsplat's own median"):  # no other threshold for surfels
        model.get_median_depth(cam, "ray", 0.7)
    m, e = median[hit][:, 0], outs["depth"][hit][:, 0]
    assert torch.all(m > 0)
    assert float(((m - e).abs() / e).median()) < 0.1


def test_median_depth_views_lie_on_the_scene_surfaces(trained, tiny_scene):
    """The mesh stage's views (tsdf.model_views -> the model's own 2DGS median) back-project onto the
    tiny scene's ground (z = 0) and box (top at z = 1.2) in the COLMAP frame."""
    from nerfstudio.utils.eval_utils import eval_setup

    from stars_gs_ns.data.transforms import load_dataparser_transform
    from stars_gs_ns.export.tsdf import TSDFParams, backproject, model_views

    config = trained["config"]
    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    called = []
    own = pipeline.model.get_median_depth
    pipeline.model.get_median_depth = lambda cam, surface="centre", threshold=0.5: called.append(1) or own(cam, surface, threshold)
    transform, scale = load_dataparser_transform(Path(config).parent / "dataparser_transforms.json")
    points = []
    for depth, _, K, w2c in model_views(pipeline, TSDFParams(), transform, scale, stride=3):
        assert (depth > 0).mean() > 0.5
        points.append(backproject(depth, K, w2c))
    assert called, "model_views did not use the model's get_median_depth"
    z = np.concatenate(points)[:, 2]
    # cameras fly at 5.5-7 m; the surfaces are between 0 and 1.2 m
    inside = (z > -0.4) & (z < 1.6)
    assert inside.mean() > 0.85, (inside.mean(), np.percentile(z, [5, 50, 95]))


def test_expected_depth_views_are_the_models_own_depth_render(trained, tiny_scene):
    """depth_kind="expected" fuses the render's alpha-normalized depth (not the median), in the
    COLMAP frame, on the same pixels' surfaces; an unknown kind is refused."""
    from nerfstudio.utils.eval_utils import eval_setup

    from stars_gs_ns.data.transforms import load_dataparser_transform
    from stars_gs_ns.export.tsdf import TSDFParams, backproject, model_views

    config = trained["config"]
    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    pipeline.model.get_median_depth = lambda cam, surface="centre", threshold=0.5: pytest.fail("expected depth must not read the median")
    transform, scale = load_dataparser_transform(Path(config).parent / "dataparser_transforms.json")
    cam = pipeline.datamanager.train_dataset.cameras[0:1].to(pipeline.model.device)
    with torch.no_grad():
        out = pipeline.model.get_outputs_for_camera(cam)
    want = torch.where(out["accumulation"][..., 0] >= 0.5, out["depth"][..., 0] / scale, 0.0).cpu().numpy()
    views = list(model_views(pipeline, TSDFParams(), transform, scale, stride=100, depth_kind="expected"))
    assert len(views) == 1 and np.allclose(views[0][0], want, rtol=1e-5, atol=1e-6)
    z = backproject(views[0][0], views[0][2], views[0][3])[:, 2]
    assert ((z > -0.4) & (z < 1.6)).mean() > 0.85
    with pytest.raises(ValueError, match="choose one of median, ray, expected"):
        next(model_views(pipeline, TSDFParams(), transform, scale, depth_kind="mean"))
