"""`stars-surfels`: 2DGS surfels with the neighbourhood graph and L_bin (beyond the paper).

The surfels start with their normals on the SfM features' normals, the graph is built on the surfels'
own normals and both its loss and L_bin train, the schedule follows the run length with 2DGS's
densification rhythm kept, and the 2DGS baseline is unchanged."""

from __future__ import annotations

from importlib.metadata import entry_points

import pytest
import torch

ITERS = 60


def test_method_is_registered_with_the_graph_and_l_bin_on():
    (ep,) = [e for e in entry_points(group="nerfstudio.method_configs") if e.name == "stars-surfels"]
    config = ep.load().config
    model = config.pipeline.model
    assert config.method_name == "stars-surfels" and type(model).__name__ == "Stars2DGSModelConfig"
    assert model.neighbourhood.mode == "graph" and model.surface_reg == "adaptive" and model.align_init_to_normals
    assert (model.refine_every, model.dist_lambda, model.normal_lambda) == (100, 0.01, 0.05)  # 2DGS's own


def test_surfel_schedule_scales_the_graph_and_surface_starts_but_keeps_2dgs_rhythm():
    from method_configs.stars_2dgs import surfels_config
    from stars_gs_ns.model.schedule import neighbourhood_schedule, surfel_schedule, two_dgs_schedule

    default = surfels_config()
    s = surfel_schedule(default, 10000)
    assert s.neighbourhood.start == 2333 and s.surf_start_step == 5000
    assert s.dist_start_step == two_dgs_schedule(default, 10000).dist_start_step == 1000
    assert s.refine_every == 100  # splatfacto's / 2DGS's, not stars-gs's 250
    assert s.reset_alpha_every == default.reset_alpha_every  # the rhythm's reset period is kept
    assert neighbourhood_schedule(default, 10000).refine_every == 250
    assert surfel_schedule(default, 30000) is default
    assert default.neighbourhood.start == 7000  # a new config: the input is left as it was


def test_ns_train_length_turns_the_graph_and_l_bin_on(tiny_scene, tmp_path):
    """`ns-train stars-surfels --max-num-iterations 10000`: both terms start inside the run."""
    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 10000, rasterizer="torch", trainer="stars-surfels",
                          extra={"machine.device_type": "cpu"})
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    pipeline.model.follow_run_length(10000)
    cfg = pipeline.model.config
    assert cfg.neighbourhood.start == 2333 and cfg.surf_start_step == 5000 and cfg.refine_every == 100
    assert cfg.dist_start_step == 1000 and cfg.normal_start_step == 2333


def test_baseline_refuses_only_the_depth_normal_mode(tiny_scene, tmp_path):
    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 10, rasterizer="torch", trainer="stars-2dgs",
                          extra={"machine.device_type": "cpu", "pipeline.model.neighbourhood.mode": "depth-normal"})
    with pytest.raises(ValueError, match="own depth-normal consistency"):
        config.pipeline.setup(device="cpu", test_mode="val")


@pytest.fixture(scope="module")
def trained(tiny_scene, tmp_path_factory):
    from test_2dgs_model import TINY_RUN, record_losses

    from stars_gs_ns.training.launch import build_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        extra = {
            **TINY_RUN,
            "pipeline.model.stop_split_at": 45,
            "pipeline.model.neighbourhood.start": 5,
            "pipeline.model.neighbourhood.ramp": 10,
            "pipeline.model.neighbourhood.rebuild_every": 25,
            "pipeline.model.surf_start_step": 5,
            "pipeline.model.surf_ramp_steps": 10,
            "pipeline.model.schedule": "fixed",
        }
        config = build_config(tiny_scene, tmp_path_factory.mktemp("surfels"), ITERS, rasterizer="torch",
                              experiment_name="tiny", extra=extra, trainer="stars-surfels")
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        model = trainer.pipeline.model
        init = {"normals": model.gaussian_normals().detach().clone(), "n": model.num_points}
        losses = record_losses(model)
        trainer.train()
        yield {"model": model, "losses": losses, "init": init, "data": tiny_scene}
    finally:
        torch.set_num_threads(threads)


def test_surfels_start_on_the_seed_normals(tiny_scene, tmp_path):
    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 10, rasterizer="torch", trainer="stars-surfels",
                          extra={"machine.device_type": "cpu"})
    model = config.pipeline.setup(device="cpu", test_mode="val").model
    seed_normals = model._seed_features(model.seed_points[0].float(), model.kwargs.get("metadata") or {}, None,
                                        True)["normal"]
    cos = (model.gaussian_normals().detach().double() * torch.from_numpy(seed_normals)).sum(-1).abs()
    scales = model.gauss_params["scales"].detach()
    assert (scales[:, 2] < scales[:, :2].amin(-1) - 6).all()  # flat: the third axis is the normal
    assert cos.min() > 0.999  # the surfel's normal (its flat axis) is the seed's normal


def test_training_runs_the_graph_l_bin_and_2dgs_losses(trained):
    losses, model = trained["losses"], trained["model"]
    assert len(losses) == ITERS
    late = losses[-1]
    for key in ("nbr_graph", "surf_bin", "distortion", "normal_consistency"):
        assert key in late and late[key] > 0, (key, late)
    assert "surf_var" not in late  # no depth-squared channel in the 2DGS pass
    assert model.num_points > trained["init"]["n"]  # densified, and the graph kept up with it
    edges = model.neighbourhood.graph.edges
    assert edges is not None and int(edges.max()) < model.num_points
    assert torch.isfinite(model.means).all() and torch.isfinite(model.quats).all()
