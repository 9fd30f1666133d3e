"""The 3DGS model and the surfel model are siblings on one base that holds D and E for both, and they
train as they did before the split: a fixed-seed CPU run of the tiny scene (stars-gs, stars-surfels)
gives, step by step, the loss values recorded in a fixture.

Both runs switch on what the base now holds for either representation (the neighbourhood graph and
its losses, L_bin, L_flat, densification with the graph kept in step, the sync-free step) and what
each keeps for itself (L_var on the 3DGS geometry pass; the surfels' distortion and normal terms).
The fixture was recorded with commit e0e12b5's classes (Stars2DGSModel then subclassed StarsGSModel):
`python tests/test_sibling_models.py SCENE OUT` records it again.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

FIXTURE = Path(__file__).parent / "fixtures" / "sibling_losses.json"
ITERATIONS = 30
COMMON = {
    "machine.device_type": "cpu",
    "machine.seed": 11,
    "pipeline.model.schedule": "fixed",
    "pipeline.model.num_downscales": 0,
    "pipeline.model.warmup_length": 5,
    "pipeline.model.refine_every": 10,
    "pipeline.model.stop_split_at": 25,
    "pipeline.model.densify_grad_thresh": 1e-6,
    "pipeline.model.sh_degree_interval": 10,
    "pipeline.model.neighbourhood.start": 4,
    "pipeline.model.neighbourhood.ramp": 10,
    "pipeline.model.neighbourhood.rebuild_every": 15,
    "pipeline.model.surf_start_step": 4,
    "pipeline.model.surf_ramp_steps": 10,
    "pipeline.model.surf_lambda_max": 0.1,
    "pipeline.model.flat_lambda": 0.01,
}
RUNS = {
    "stars-gs": {**COMMON, "pipeline.model.surf_var_weight": 0.01},  # L_var is off by default
    "stars-surfels": {**COMMON, "pipeline.model.dist_start_step": 4, "pipeline.model.normal_start_step": 4},
}
"""Every stage within 30 steps: two densifications (steps 10 and 20), the graph built at step 4 and
rebuilt at 15, L_bin and L_flat from step 4, and each representation's own terms from step 4."""


def train_and_record(scene: Path, out: Path, method: str) -> dict:
    """Train `method` for ITERATIONS steps; its per-step losses and its final Gaussian count."""
    from test_2dgs_model import record_losses

    from stars_gs_ns.training.launch import build_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: tiny tensors, and the same reduction order on every machine
    try:
        torch.manual_seed(0)
        config = build_config(scene, out, ITERATIONS, rasterizer="torch", experiment_name=method,
                              extra=RUNS[method], trainer=method)
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        losses = record_losses(trainer.pipeline.model)
        trainer.train()
        return {"losses": losses, "gaussians": trainer.pipeline.model.num_points}
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("method", sorted(RUNS))
def test_training_gives_the_losses_recorded_before_the_split(tiny_scene, tmp_path, method):
    want = json.loads(FIXTURE.read_text())[method]
    got = train_and_record(tiny_scene, tmp_path, method)
    assert got["gaussians"] == want["gaussians"]  # the same densification decisions
    assert len(got["losses"]) == len(want["losses"]) == ITERATIONS
    for step, (g, w) in enumerate(zip(got["losses"], want["losses"])):
        assert list(g) == list(w), step  # the same terms, summed in the same order
        np.testing.assert_allclose([g[k] for k in w], [w[k] for k in w], rtol=1e-4, atol=1e-7,
                                   err_msg=f"{method} step {step}")
    late = want["losses"][-1]  # the fixture does exercise what it is meant to
    assert {"nbr_graph", "surf_bin", "flat"} <= set(late)
    assert ("surf_var" in late) == (method == "stars-gs")
    assert ("distortion" in late and "normal_consistency" in late) == (method == "stars-surfels")


def _plane_model(config_cls, **options):
    """A `config_cls` model on seed points of a gently tilted plane, the graph and L_bin on from step 0."""
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    g = torch.Generator().manual_seed(0)
    xy = torch.rand(80, 2, generator=g) * 2 - 1
    xyz = torch.cat([xy, 0.3 * xy[:, :1] + 0.005 * torch.randn(80, 1, generator=g)], 1)
    rgb = (torch.rand(80, 3, generator=g) * 255).to(torch.uint8)
    cfg = config_cls(rasterizer="torch", sh_degree=1, num_downscales=0, align_init_to_normals=True,
                     neighbourhood=NeighbourhoodConfig(mode="graph", start=0, ramp=4, k=8, lambda_max=1.0,
                                                       rebuild_every=0),
                     surface_reg="adaptive", surf_start_step=0, surf_ramp_steps=4, **options)
    model = cfg.setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                      seed_points=(xyz, rgb))
    return model, Optimizers(stars_gs_optimizers(100), model.get_param_groups())


def test_the_models_are_siblings_on_one_base():
    from stars_gs_ns.model.base import StarsBaseModel, StarsBaseModelConfig
    from stars_gs_ns.model.stars_gs import StarsGSModel, StarsGSModelConfig
    from stars_gs_ns.model.two_dgs import Stars2DGSModel, Stars2DGSModelConfig

    for a, b, base in ((StarsGSModel, Stars2DGSModel, StarsBaseModel),
                       (StarsGSModelConfig, Stars2DGSModelConfig, StarsBaseModelConfig)):
        assert a.__bases__ == (base,) and b.__bases__ == (base,)
        assert not issubclass(a, b) and not issubclass(b, a)
    # D and E, densification and the losses' skeleton are the base's; each model only renders
    for name in ("populate_modules", "step_cb", "step_post_backward", "get_loss_dict", "get_metrics_dict",
                 "follow_run_length", "load_state_dict", "get_outputs", "surface_weight", "_surface_losses"):
        assert name in vars(StarsBaseModel), name
    assert "get_loss_dict" not in vars(StarsGSModel) and "get_outputs" not in vars(StarsGSModel)
    with pytest.raises(TypeError, match="abstract"):  # the base renders nothing
        _plane_model(StarsBaseModelConfig)


@pytest.mark.parametrize("config", ["StarsGSModelConfig", "Stars2DGSModelConfig"])
def test_either_representation_takes_the_graph_loss_and_l_bin(config):
    from stars_gs_ns.model import stars_gs, two_dgs
    from stars_gs_ns.model.base import StarsBaseModel

    from test_model_parts import _nadir_camera

    model, opts = _plane_model(getattr(stars_gs if config.startswith("StarsGS") else two_dgs, config))
    assert isinstance(model, StarsBaseModel)
    model.train()
    model.step_cb(opts, 2)
    out = model.get_outputs(_nadir_camera())
    loss = model.get_loss_dict(out, {"image": torch.full((32, 48, 3), 0.5)})
    assert loss["nbr_graph"] > 0 and loss["surf_bin"] > 0
    assert "surf_var" not in loss  # L_var (3DGS only) is off by default
    grads = torch.autograd.grad(loss["nbr_graph"] + loss["surf_bin"], (model.quats, model.opacities))
    assert all(g.abs().sum() > 0 for g in grads)  # the graph turns the Gaussians, L_bin moves opacities


def test_the_3dgs_options_are_the_3dgs_configs_and_old_surfel_configs_still_load():
    import dataclasses

    import yaml

    from method_configs.stars_2dgs import stars_surfels_trainer_config
    from stars_gs_ns.model.base import StarsBaseModelConfig
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.model.two_dgs import THREE_DGS_OPTIONS, Stars2DGSModelConfig
    from stars_gs_ns.training.launch import with_option
    from stars_gs_ns.utils import safe_config

    names = lambda cls: {f.name for f in dataclasses.fields(cls)}  # noqa: E731
    assert names(StarsGSModelConfig) - names(StarsBaseModelConfig) == set(THREE_DGS_OPTIONS)
    assert not names(Stars2DGSModelConfig) & set(THREE_DGS_OPTIONS)
    # a stars-surfels config.yml written when the surfel config subclassed the 3DGS one
    new = Stars2DGSModelConfig()
    old = object.__new__(Stars2DGSModelConfig)
    object.__setattr__(old, "__dict__", {**vars(new), "geometry_channels_in_training": False,
                                         "surf_alpha_threshold": 0.5, "surf_var_weight": 0.0})
    for loader in (yaml.Loader, safe_config.TrustedConfigLoader):
        cfg = yaml.load(yaml.dump(old), Loader=loader)
        assert type(cfg) is Stars2DGSModelConfig and vars(cfg) == vars(new)
    # dotted overrides: the old flat names reach either model's neighbourhood; L_var only the 3DGS one
    config = with_option(stars_surfels_trainer_config(), "pipeline.model.nbr_k", 5)
    assert config.pipeline.model.neighbourhood.k == 5
    with pytest.raises(AttributeError, match="Stars2DGSModelConfig has no option 'surf_var_weight'"):
        with_option(config, "pipeline.model.surf_var_weight", 0.01)


if __name__ == "__main__":  # record the fixture: python tests/test_sibling_models.py SCENE OUT
    sys.path.insert(0, str(Path(__file__).parent))
    scene, out = Path(sys.argv[1]), Path(sys.argv[2])
    FIXTURE.write_text(json.dumps({m: train_and_record(scene, out / m, m) for m in sorted(RUNS)}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
