"""The paper's features, schedules, meshing resolution and loss forms on every entry point: a model
without a partition starts like one with it, `ns-train` scales its schedule like the benchmark,
`stars-gs train` meshes at a voxel from the images' ground sample distance, and the options that
name the paper's form compute it."""

from __future__ import annotations

import numpy as np
import pytest
import torch


def _seeded_model(scene, partition=None, **options):
    """A stars-gs model set up (not trained) on a scene's dataparser outputs."""
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    meta = StarsColmapDataParserConfig(data=scene).setup().get_dataparser_outputs("train").metadata
    model = StarsGSModelConfig(rasterizer="torch", partition=partition, **options).setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
        seed_points=(meta["points3D_xyz"], meta["points3D_rgb"]), metadata=meta)
    return model, meta


def test_single_model_starts_from_the_partition_features(tiny_scene, tmp_path):
    """Without a partition the seed Gaussians get the same planarity, curvature and normals as with one."""
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition

    parts = tmp_path / "partitions"
    cfg = PartitionConfig(k_total=2)
    write_partition(compute_partition(tiny_scene, cfg, progress=False), tiny_scene, cfg, parts, progress=False)
    alone, _ = _seeded_model(tiny_scene)
    with_partition, _ = _seeded_model(tiny_scene, partition=parts)
    assert alone.num_points == with_partition.num_points > 20
    np.testing.assert_allclose(alone.planarity.detach().numpy(), with_partition.planarity.detach().numpy(), atol=1e-6)
    np.testing.assert_allclose(alone.curvature.detach().numpy(), with_partition.curvature.detach().numpy(), atol=1e-6)
    cos = (alone.gaussian_normals() * with_partition.gaussian_normals()).sum(-1).abs().detach()
    assert torch.allclose(cos, torch.ones_like(cos), atol=1e-5)


def _ns_train_config(*args):
    """The TrainerConfig `ns-train stars-gs ARGS` builds (tyro over the registered method's defaults)."""
    import tyro
    from nerfstudio.engine.trainer import TrainerConfig

    from method_configs.stars_gs import stars_gs_trainer_config

    return tyro.cli(TrainerConfig, default=stars_gs_trainer_config(), args=list(args))


def _schedule(model_config) -> dict:
    from stars_gs_ns.training.schedule import run_schedule

    out = {}
    for key in run_schedule(1000):
        obj = model_config
        *parents, leaf = key[len("pipeline.model."):].split(".")
        for name in parents:
            obj = getattr(obj, name)
        out[key] = getattr(obj, leaf)
    return out


def test_ns_train_at_10k_steps_turns_both_terms_on():
    from stars_gs_ns.training.schedule import follow_run_length, ramp_weight

    config = _ns_train_config("--max-num-iterations", "10000")
    model = config.pipeline.model
    follow_run_length(model, config.max_num_iterations)
    end = config.max_num_iterations - 1
    n = model.neighbourhood
    assert ramp_weight(end, n.start, n.ramp, n.lambda_max) > 0
    assert ramp_weight(end, model.surf_start_step, model.surf_ramp_steps, model.surf_lambda_max) > 0
    assert model.stop_split_at == 5000


@pytest.mark.parametrize("iterations", [600, 3000, 10000, 30000, 60000])
def test_ns_train_schedule_equals_the_benchmark_schedule(iterations):
    """The benchmark sets short_schedule + neighbourhood_schedule as overrides (launch.train_for_demo);
    ns-train's run-length scaling gives the same steps, and they survive the model's own scaling."""
    from stars_gs_ns.training.launch import build_config
    from stars_gs_ns.training.schedule import follow_run_length, neighbourhood_schedule, short_schedule

    bench = build_config("scene", "out", iterations,
                         extra={**short_schedule(iterations), **neighbourhood_schedule(iterations)})
    want = _schedule(bench.pipeline.model)
    follow_run_length(bench.pipeline.model, iterations)
    assert _schedule(bench.pipeline.model) == want
    config = _ns_train_config("--max-num-iterations", str(iterations))
    follow_run_length(config.pipeline.model, config.max_num_iterations)
    assert _schedule(config.pipeline.model) == want


def test_explicit_steps_are_kept():
    from stars_gs_ns.training.schedule import follow_run_length

    config = _ns_train_config("--max-num-iterations", "10000", "--pipeline.model.surf-start-step", "9000")
    follow_run_length(config.pipeline.model, 10000)
    assert config.pipeline.model.surf_start_step == 9000 and config.pipeline.model.neighbourhood.start == 2333


def test_model_scales_its_schedule_when_training_starts(tiny_scene, capsys):
    """The model reads the trainer's iteration count through its training callbacks, rebuilds the
    densification strategy from the scaled schedule and prints it."""
    from types import SimpleNamespace

    model, _ = _seeded_model(tiny_scene)
    saved = []
    trainer = SimpleNamespace(config=SimpleNamespace(max_num_iterations=10000, save_config=lambda: saved.append(1)))
    model.get_training_callbacks(SimpleNamespace(trainer=trainer, optimizers=None, grad_scaler=None, pipeline=None))
    assert model.config.surf_start_step == 5000 and model.config.neighbourhood.start == 2333
    assert model.strategy.refine_stop_iter == 5000 and saved == [1]
    assert "schedule for 10,000 steps" in capsys.readouterr().out.replace("\n", " ")
    fixed, _ = _seeded_model(tiny_scene, schedule="fixed")
    fixed.get_training_callbacks(SimpleNamespace(trainer=trainer, optimizers=None, grad_scaler=None, pipeline=None))
    assert fixed.config.surf_start_step == 15000 and saved == [1]


def test_stars_gs_train_refines_for_a_tenth_of_the_iterations(tmp_path):
    """As the benchmark (iterations / 10): 3,000 steps per pair at 30k, 100 at 1,000, an explicit value kept."""
    from stars_gs_ns.refine.boundary import RefineConfig
    from stars_gs_ns.site.command import Train

    assert Train(data=tmp_path, iterations=30000).refine_config.refine_iterations == 3000
    assert Train(data=tmp_path, iterations=1000).refine_config.refine_iterations == 100
    kept = Train(data=tmp_path, iterations=1000, refine_config=RefineConfig(refine_iterations=50))
    assert kept.refine_config.refine_iterations == 50
