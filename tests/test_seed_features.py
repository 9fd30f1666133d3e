"""The seed Gaussians' structure features arrive as tensors in the stars-colmap metadata
(`data/seed_features.py`): they equal what `partition/io.py` reads for those points, the model given
them sets the seed features the model computed itself when it read the files (the reference below
is that computation: the partition read by id over kNN features of the kept seeds, else the COLMAP
model's features), and the model's partition and feature options reach the dataparser."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
from stars_gs_ns.data.seed_features import forward_model_options
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, seed_point_features, write_partition
from stars_gs_ns.partition.features import DENSITY_QUANTILE, covariance_features
from stars_gs_ns.partition.io import load_partition_points, partition_diagonal, scene_diagonal
from stars_gs_ns.utils.errors import StarsDataError


@pytest.fixture(scope="module")
def parts(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("seed_features") / "partitions"
    cfg = PartitionConfig(k_total=2)
    write_partition(compute_partition(tiny_scene, cfg, progress=False), tiny_scene, cfg, out, progress=False)
    return out


def _meta(scene, **kw):
    return StarsColmapDataParserConfig(data=scene, tau_track=2, **kw).setup().get_dataparser_outputs("train").metadata


def _model(meta, **options):
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    return StarsGSModelConfig(rasterizer="torch", **options).setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
        seed_points=(meta["points3D_xyz"], meta["points3D_rgb"]), metadata=meta)


def _file_reading_reference(meta, partition, seed_rows):
    """(normal, planarity, curvature) of the kept seeds and the scene diagonal, computed from the files
    as the model did at set-up: a partition over the seeds' covariance features, else the COLMAP
    model's features of the seed points; the diagonal the partition's site's, else the seeds' box."""
    R = np.asarray(meta["colmap_to_ns_rotation"], np.float64)
    ids = np.asarray(meta["points3D_ids"])
    rows = slice(None) if seed_rows is None else seed_rows
    xyz = meta["points3D_xyz"].float()[rows].double().numpy()
    if partition is None:
        shape = seed_point_features(Path(meta["colmap_model_dir"]), ids)
        return ({"normal": shape["normal"][rows] @ R.T, "planarity": shape["planarity"][rows],
                 "curvature": shape["curvature"][rows]}, scene_diagonal(meta["points3D_xyz"].double().numpy()))
    shape = covariance_features(xyz, k=20, r_max=0.005 * scene_diagonal(xyz), density_quantile=DENSITY_QUANTILE)
    part = load_partition_points(partition)
    by_id = {int(i): k for k, i in enumerate(part["point_ids"])}
    for m, pid in enumerate(ids[rows]):
        if int(pid) in by_id:
            k = by_id[int(pid)]
            shape["normal"][m] = part["normal"][k] @ R.T
            shape["planarity"][m], shape["curvature"][m] = part["planarity"][k], part["curvature"][k]
    return shape, partition_diagonal(partition, meta)


def test_metadata_holds_the_partitions_features_of_its_points(tiny_scene, parts):
    meta = _meta(tiny_scene, partition=parts)
    part = load_partition_points(parts)
    by_id = {int(i): k for k, i in enumerate(part["point_ids"])}
    ids = meta["points3D_ids"].tolist()
    known = np.array([i in by_id for i in ids])
    assert known.sum() > 0.5 * len(ids)
    assert np.array_equal(meta["points3D_features_known"].numpy(), known)
    k = [by_id[i] for i in np.asarray(ids)[known]]
    R = meta["colmap_to_ns_rotation"].double().numpy()
    n = len(ids)
    assert all(meta[key].shape[0] == n for key in ("points3D_normals", "points3D_planarity", "points3D_curvature"))
    np.testing.assert_allclose(meta["points3D_normals"].numpy()[known], part["normal"][k] @ R.T, atol=1e-12)
    assert np.array_equal(meta["points3D_planarity"].numpy()[known], part["planarity"][k].astype(np.float64))
    assert np.array_equal(meta["points3D_curvature"].numpy()[known], part["curvature"][k].astype(np.float64))
    assert isinstance(meta["scene_diagonal"], float)
    assert meta["scene_diagonal"] == partition_diagonal(parts, meta)


@pytest.mark.parametrize("with_partition", [False, True])
@pytest.mark.parametrize("max_gaussians", [None, 30])
def test_the_model_sets_the_seed_features_it_read_from_the_files(tiny_scene, parts, with_partition, max_gaussians):
    """Bit for bit, with and without a partition and with a Gaussian budget (a subset of the seeds)."""
    from stars_gs_ns.geometry.gaussians import quats_from_normals
    from stars_gs_ns.model import budget

    partition = parts if with_partition else None
    meta = _meta(tiny_scene, partition=partition)
    assert meta["point_features_from"] == ("partition" if with_partition else "colmap")
    model = _model(meta, max_gaussians=max_gaussians)
    seed_rows = budget.seed_keep_rows(len(meta["points3D_ids"]), max_gaussians)
    want, diagonal = _file_reading_reference(meta, partition, None if seed_rows is None else seed_rows.numpy())
    assert torch.equal(model.planarity, torch.from_numpy(want["planarity"]).float()[:, None])
    assert torch.equal(model.curvature, torch.from_numpy(want["curvature"]).float()[:, None])
    assert torch.equal(model.gauss_params["quats"], quats_from_normals(torch.from_numpy(want["normal"]).float()))
    assert model.neighbourhood.scene_diagonal == diagonal


def test_the_model_reads_no_file(tiny_scene, parts, monkeypatch):
    """Set up from the metadata alone: neither the partition nor the COLMAP model is opened."""
    meta = _meta(tiny_scene, partition=parts)
    import stars_gs_ns.data.seed_features as seed_features
    import stars_gs_ns.partition.compute as compute
    import stars_gs_ns.partition.io as io

    def refuse(*args, **kwargs):
        raise AssertionError("the model read a file")

    for mod, name in ((io, "load_partition_points"), (io, "load_partition"), (io, "load_colmap"),
                      (compute, "seed_point_features"), (seed_features, "add_point_features"),
                      (seed_features, "add_partition_features"), (seed_features, "seed_point_features"),
                      (seed_features, "partition_point_features")):
        monkeypatch.setattr(mod, name, refuse)
    model = _model(meta)
    assert model.num_points == len(meta["points3D_ids"])


def test_the_models_partition_option_reaches_the_dataparser(tiny_scene, parts, tmp_path):
    from stars_gs_ns.training.launch import build_config

    pipeline = build_config(tiny_scene, tmp_path, 10, rasterizer="torch",
                            extra={"pipeline.model.partition": parts, "pipeline.model.feature_knn": 16}).pipeline
    forward_model_options(pipeline)
    parser = pipeline.datamanager.dataparser
    assert (parser.partition, parser.feature_knn, parser.feature_r_max_fraction) == (parts, 16, 0.005)
    forward_model_options(pipeline)  # again (a reloaded config.yml holds both): accepted
    parser.partition = tmp_path / "another"
    with pytest.raises(StarsDataError, match="differ; give one of them"):
        forward_model_options(pipeline)


def test_a_missing_partition_is_one_line(tiny_scene, tmp_path):
    with pytest.raises(StarsDataError, match=r"no partition in .*nope.*run `stars-gs partition") as err:
        _meta(tiny_scene, partition=tmp_path / "nope")
    assert "\n" not in str(err.value)


def test_another_scenes_partition_is_one_line(tiny_scene, parts, tmp_path):
    from stars_gs_ns.synthetic.tiny import make_tiny_scene

    other = make_tiny_scene(tmp_path / "other", seed=1)
    with pytest.raises(StarsDataError, match="was made from another scene") as err:
        _meta(other, partition=parts)
    assert "\n" not in str(err.value) and str(parts) in str(err.value)


def test_the_trainer_seeds_from_the_models_partition_option(tiny_scene, parts, tmp_path):
    """`--pipeline.model.partition` as ns-train and `stars-gs train` pass it: the trainer's set-up
    hands it to the dataparser, and the model's seeds take the partition's features."""
    from stars_gs_ns.training.launch import build_config

    config = build_config(tiny_scene, tmp_path, 2, rasterizer="torch",
                          extra={"pipeline.model.partition": parts, "machine.device_type": "cpu",
                                 "pipeline.datamanager.dataparser.tau_track": 2})
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    meta = trainer.pipeline.datamanager.train_dataparser_outputs.metadata
    assert meta["point_features_from"] == "partition"
    known = meta["points3D_features_known"].numpy()
    planarity = trainer.pipeline.model.planarity.detach()[:, 0].numpy()
    assert np.array_equal(planarity[known], meta["points3D_planarity"].float().numpy()[known])


def test_a_parser_without_point_features_computes_none(tiny_scene, monkeypatch):
    """The splatfacto baseline reads no features: its parser (point_features off) never computes them,
    and a stars model given such metadata seeds from covariance features of its seeds, as it does for
    another dataparser's points."""
    from stars_gs_ns.data import seed_features

    monkeypatch.setattr(seed_features, "seed_point_features", lambda *a, **k: pytest.fail("features computed"))
    meta = _meta(tiny_scene, point_features=False)
    assert not {seed_features.KNOWN, seed_features.DIAGONAL, *seed_features.FEATURE_KEYS.values()} & set(meta)
    model = _model(meta)
    xyz = meta["points3D_xyz"].float().double().numpy()
    want = covariance_features(xyz, k=20, r_max=0.005 * scene_diagonal(xyz), density_quantile=DENSITY_QUANTILE)
    np.testing.assert_array_equal(model.planarity[:, 0].numpy(), np.float32(want["planarity"]))


def test_the_splatfacto_baseline_parser_computes_no_features(monkeypatch):
    from stars_gs_ns.training import launch

    monkeypatch.setattr(launch.torch.cuda, "is_available", lambda: True)  # the baseline is built, not trained
    parser = launch.build_config("scene", "out", 10, baseline=True).pipeline.datamanager.dataparser
    assert parser.point_features is False and parser.load_3D_points
