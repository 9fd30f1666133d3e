"""The paper's features, schedules, meshing resolution and loss forms on every entry point: a model
without a partition starts like one with it, `ns-train` scales its schedule like the benchmark,
`stars-gs train` meshes at a voxel from the images' ground sample distance, and the options that
name the paper's form compute it."""

from __future__ import annotations

import numpy as np
import pytest
import torch


def _seeded_model(scene, partition=None, **options):
    """A stars-gs model set up (not trained) on a scene's dataparser outputs (the partition's
    features with `partition`: the dataparser reads it)."""
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    meta = StarsColmapDataParserConfig(data=scene, partition=partition).setup().get_dataparser_outputs("train").metadata
    model = StarsGSModelConfig(rasterizer="torch", **options).setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
        seed_points=(meta["points3D_xyz"], meta["points3D_rgb"]), metadata=meta)
    return model, meta


def test_single_model_starts_from_the_partition_features(tiny_scene, tmp_path):
    """Without a partition the seed Gaussians get the same planarity, curvature and normals as with one."""
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition

    parts = tmp_path / "partitions"
    cfg = PartitionConfig(k_total=2)
    write_partition(compute_partition(tiny_scene, cfg, progress=False), tiny_scene, cfg, parts, progress=False)
    alone, meta = _seeded_model(tiny_scene)
    with_partition, part_meta = _seeded_model(tiny_scene, partition=parts)
    assert (meta["point_features_from"], part_meta["point_features_from"]) == ("colmap", "partition")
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
    """The values of every option the run-length schedule sets (those a 1,000-step run changes)."""
    import copy

    from stars_gs_ns.model.schedule import follow_run_length
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    out = {}
    for key in follow_run_length(copy.deepcopy(StarsGSModelConfig()), 1000):
        obj = model_config
        *parents, leaf = key.split(".")
        for name in parents:
            obj = getattr(obj, name)
        out[key] = getattr(obj, leaf)
    assert len(out) == 12  # splatfacto's six, the graph's three, the surface's two, the reset period
    return out


def test_ns_train_at_10k_steps_turns_both_terms_on():
    from stars_gs_ns.model.schedule import follow_run_length
    from stars_gs_ns.regularization.weights import ramp_weight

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
    """The benchmark sets the method's schedule on its config (launch.demo_config); ns-train's
    run-length scaling gives the same steps, and they survive the model's own scaling."""
    from stars_gs_ns.model.schedule import follow_run_length
    from stars_gs_ns.training.launch import demo_config

    bench = demo_config("scene", "out", iterations, "stars-gs")
    want = _schedule(bench.pipeline.model)
    follow_run_length(bench.pipeline.model, iterations)
    assert _schedule(bench.pipeline.model) == want
    config = _ns_train_config("--max-num-iterations", str(iterations))
    follow_run_length(config.pipeline.model, config.max_num_iterations)
    assert _schedule(config.pipeline.model) == want


def test_explicit_steps_are_kept():
    from stars_gs_ns.model.schedule import follow_run_length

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


def _nadir_site(altitude: float, focal: float, heights=(0.0,)):
    """Nadir cameras at `altitude` over a ground plane (and roofs at `heights`), focal length `focal`
    pixels, each observing every point below it."""
    from stars_gs_ns.partition.types import PointSet, Views

    rng = np.random.default_rng(0)
    xyz = np.concatenate([np.c_[rng.uniform(-40, 40, (200, 2)), np.full(200, h)] for h in heights])
    centres = np.array([[x, y, altitude] for x in (-20.0, 0.0, 20.0) for y in (-10.0, 10.0)])
    V = len(centres)
    w2c = np.tile(np.eye(4), (V, 1, 1))
    R = np.diag([1.0, -1.0, -1.0])  # looking straight down
    w2c[:, :3, :3] = R
    w2c[:, :3, 3] = -centres @ R.T
    K = np.tile(np.array([[focal, 0, 400.0], [0, focal, 300.0], [0, 0, 1]]), (V, 1, 1))
    views = Views(names=[f"v{i}.png" for i in range(V)], image_ids=np.arange(1, V + 1), K=K, w2c=w2c,
                  width=np.full(V, 800), height=np.full(V, 600))
    track_views = np.tile(np.arange(V), len(xyz))
    points = PointSet(xyz=xyz, rgb=np.zeros((len(xyz), 3), np.uint8), ids=np.arange(1, len(xyz) + 1),
                      track_offsets=np.arange(len(xyz) + 1) * V, track_views=track_views,
                      track_xy=np.zeros((len(track_views), 2)))
    return points, views


def test_default_voxel_follows_the_ground_sample_distance():
    """Cameras 120 m above the ground at f = 600 px: GSD 0.2 m, default voxel 4 x 0.2 = 0.8 m, whatever the site's extent."""
    from stars_gs_ns.data.gsd import ground_sample_distance
    from stars_gs_ns.export.mesh import gsd_voxel

    points, views = _nadir_site(120.0, 600.0)
    assert ground_sample_distance(points, views) == pytest.approx(0.2)
    assert gsd_voxel(ground_sample_distance(points, views)) == pytest.approx(0.8)
    wide, wide_views = _nadir_site(120.0, 600.0)
    wide.xyz[:, :2] *= 25  # a 2 km site seen at the same GSD
    assert gsd_voxel(ground_sample_distance(wide, wide_views)) == pytest.approx(0.8)
    # median depth: mostly ground at 120 m, some roofs at 20 m
    mixed = ground_sample_distance(*_nadir_site(120.0, 600.0, heights=(0.0, 0.0, 20.0)))
    assert mixed == pytest.approx(0.2)
    with pytest.raises(ValueError, match="voxel-size"):
        gsd_voxel(float("nan"))


def test_stars_gs_train_meshes_at_the_gsd_voxel(tiny_scene, tmp_path, monkeypatch, capsys):
    """The mesh stage of `stars-gs train` picks 4 x GSD (from the scene's COLMAP model) and prints it."""
    from stars_gs_ns.data.gsd import ground_sample_distance
    from stars_gs_ns.partition import io
    from stars_gs_ns.site import command

    seen = {}

    def fake_extract(merged, path, params):
        seen["voxel"] = params.voxel_size
        path.write_text("mesh")
        return {"triangles": 1, "preview": None}

    monkeypatch.setattr(command, "extract_mesh", fake_extract)
    train = command.Train(data=tiny_scene, output_dir=tmp_path / "run")
    manifest = command.Manifest(tmp_path / "run.json", tiny_scene)
    train._mesh(tmp_path, tmp_path / "merged.yml", manifest)
    points, views = io.load_colmap(tiny_scene)
    gsd = ground_sample_distance(io.filter_by_track(points, 5), views)
    assert seen["voxel"] == pytest.approx(4 * gsd)
    assert "ground sample distance" in capsys.readouterr().out


def _gaussians(n=40, seed=0, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * spread
    means[:, 2] *= 0.1
    return {"means": means, "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
            "scales": torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01),
            "curvature": torch.rand(n, 1, generator=g) * 0.1}


def test_sum_reduction_is_the_papers_double_sum_over_i_and_j_in_n_i():
    from stars_gs_ns.geometry.gaussians import gaussian_normals
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    params = _gaussians()
    strategy = NeighbourhoodConfig(loss_reduction="sum", start=0, ramp=0, lambda_max=1.0, rebuild_every=0,
                                   r_max=0.5).setup(accel="eager")
    got = float(strategy.loss(params, 1, {})["nbr_graph"])
    edges = strategy.graph.edges
    assert edges.shape[0] > 10
    neighbours = {i: set() for i in range(params["means"].shape[0])}
    for i, j in edges.tolist():
        neighbours[i].add(j)
        neighbours[j].add(i)
    n = torch.nn.functional.normalize(gaussian_normals(params["quats"], torch.exp(params["scales"])), dim=-1).double()
    mu = params["means"].double()
    want = 0.0
    for i, nbrs in neighbours.items():
        for j in nbrs:
            dot = float(n[i] @ n[j])
            avg = 0.5 * (n[i] + (1.0 if dot >= 0 else -1.0) * n[j])
            want += (1.0 - abs(dot)) + float((mu[j] - mu[i]) @ avg) ** 2
    assert got == pytest.approx(want, rel=1e-5)


def test_diagonal_radius_is_the_scenes_not_the_regions():
    """radius_from diagonal: 0.005 x the scene diagonal the model gives, not the Gaussians' own box."""
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    params = _gaussians(spread=1.0)  # a region about 1 unit wide of a scene 100 units across
    strategy = NeighbourhoodConfig(radius_from="diagonal").setup(accel="eager")
    strategy.scene_diagonal = 100.0
    assert strategy.radius(params) == pytest.approx(0.5)


def test_region_model_reads_the_whole_sites_diagonal(tiny_scene, tmp_path):
    """A region's seeds are part of the site; the model's scene diagonal is the whole site's, in the
    training frame (the same as a model of the whole scene)."""
    from stars_gs_ns.data.datamanager import subset_points
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition
    from stars_gs_ns.partition.io import load_partition, partition_diagonal, scene_diagonal

    parts = tmp_path / "partitions"
    cfg = PartitionConfig(k_total=2)
    write_partition(compute_partition(tiny_scene, cfg, progress=False), tiny_scene, cfg, parts, progress=False)
    whole, meta = _seeded_model(tiny_scene)
    site = scene_diagonal(meta["points3D_xyz"].double().numpy())
    assert whole.neighbourhood.scene_diagonal == pytest.approx(site)
    region = load_partition(parts)["regions"][0]
    region_meta = subset_points(meta, np.asarray(region["point_ids"]))
    assert scene_diagonal(region_meta["points3D_xyz"].double().numpy()) < 0.95 * site
    assert partition_diagonal(parts, region_meta) == pytest.approx(site, rel=1e-4)


def test_vanilla_variant_has_the_3dgs_densification():
    """`stars-gs-vanilla` (a region model or benchmark variant): 3DGS's cull alpha, gradient
    threshold on the plain gradient and no resolution warm-up, in place of splatfacto's."""
    from stars_gs_ns.training.ablations import ablation
    from stars_gs_ns.training.launch import build_config, demo_config

    model = ablation("stars-gs-vanilla")(build_config("scene", "out", 1000).pipeline.model)
    assert (model.cull_alpha_thresh, model.densify_grad_thresh, model.use_absgrad, model.num_downscales) == \
        (0.005, 0.0002, False, 0)
    model = demo_config("scene", "out", 1000, "stars-gs-vanilla").pipeline.model
    assert (model.cull_alpha_thresh, model.densify_grad_thresh, model.use_absgrad, model.num_downscales) == \
        (0.005, 0.0002, False, 0)
