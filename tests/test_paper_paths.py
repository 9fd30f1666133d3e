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
