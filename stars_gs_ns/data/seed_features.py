"""The SfM points' structure features, as tensors in the stars-colmap metadata, for the seed Gaussians.

The model seeds its Gaussians' planarity, curvature and shortest axes from these and reads no file
itself. :func:`add_point_features` fills, aligned with ``points3D_xyz`` [P]:

* ``points3D_normals`` float64 [P, 3] (robust normals, training frame), ``points3D_planarity`` and
  ``points3D_curvature`` float64 [P];
* ``points3D_features_known`` bool [P]: the rows that carry features (a partition covers only its own
  points; the model gives the others covariance features of its seeds);
* ``scene_diagonal`` (float): the bounding-box diagonal of the site in the training frame, a
  partition's whole site also when one region of it trains;
* ``point_features_from`` (str): "partition" or "colmap", where they came from.

With a partition folder the features are the partition's (matched by COLMAP point id); without one
they are computed from the COLMAP model over exactly the metadata's points, as `stars-gs partition`
computes them (the two agree: `tests/test_paper_paths.py`). Region training (the datamanager) calls
:func:`add_partition_features` on its region's points.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np
import torch
from nerfstudio.utils.rich_utils import CONSOLE

from stars_gs_ns.partition.compute import seed_point_features
from stars_gs_ns.partition.io import (
    check_partition_scene,
    load_partition,
    partition_diagonal,
    partition_point_features,
    scene_diagonal,
)
from stars_gs_ns.utils.errors import StarsDataError

NORMALS, PLANARITY, CURVATURE = "points3D_normals", "points3D_planarity", "points3D_curvature"
KNOWN = "points3D_features_known"
DIAGONAL = "scene_diagonal"
SOURCE = "point_features_from"
FEATURE_KEYS = {"normal": NORMALS, "planarity": PLANARITY, "curvature": CURVATURE}
"""Feature name (as `partition.features` names them) -> metadata key."""


FEATURE_KNN = 20
"""Neighbours of a seed point's features (the model's and the dataparser's feature_knn default)."""
FEATURE_R_MAX_FRACTION = 0.005
"""Their radius as a share of the scene diagonal (the paper's 0.005; both configs' default)."""

FORWARDED = {"partition": None, "feature_knn": FEATURE_KNN, "feature_r_max_fraction": FEATURE_R_MAX_FRACTION}
"""Model options (`pipeline.model.X`) the stars-colmap dataparser reads, with their defaults."""


def forward_model_options(pipeline) -> None:
    """Copy the model's partition and feature options that differ from their defaults onto the
    stars-colmap dataparser of ``pipeline`` (a pipeline config), in place, before the data are read:
    the dataparser reads the partition and computes the features, the model takes them as tensors.
    A one-line :class:`StarsDataError` when both name different values, or a partition is given to
    another dataparser."""
    model, parser = pipeline.model, pipeline.datamanager.dataparser
    for name, default in FORWARDED.items():
        value = getattr(model, name, default)
        if value == default:
            continue
        if not hasattr(parser, name):
            if name == "partition":
                raise StarsDataError(f"--pipeline.model.partition {value} seeds the Gaussians through the "
                                     "stars-colmap dataparser (it records COLMAP point ids); train with `stars-colmap`")
            continue
        given = getattr(parser, name)
        if given != default and given != value:
            flag = name.replace("_", "-")
            raise StarsDataError(f"--pipeline.model.{name} {value} and the dataparser's --{flag} {given} differ; "
                                 "give one of them")
        setattr(parser, name, value)


def add_point_features(metadata: Dict, partition: Optional[Path] = None, knn: int = FEATURE_KNN,
                       r_max_fraction: float = FEATURE_R_MAX_FRACTION) -> Dict:
    """Put the features of the metadata's SfM points (module docstring) into ``metadata``, in place:
    a partition's with ``partition``, else the COLMAP model's (``colmap_model_dir``) with the
    neighbourhood of ``knn`` points within ``r_max_fraction`` x the scene diagonal."""
    if partition is not None:
        return add_partition_features(metadata, partition)
    ids = np.asarray(metadata["points3D_ids"])
    shape = seed_point_features(Path(metadata["colmap_model_dir"]), ids, knn=knn, r_max_fraction=r_max_fraction)
    shape["normal"] = shape["normal"] @ _rotation(metadata).T
    metadata.update(_tensors(shape, np.ones(len(ids), bool)))
    metadata[DIAGONAL] = scene_diagonal(np.asarray(metadata["points3D_xyz"], np.float64))
    metadata[SOURCE] = "colmap"
    return metadata


def add_partition_features(metadata: Dict, partition: Path) -> Dict:
    """Put a partition folder's features of the metadata's SfM points and its site's diagonal into
    ``metadata``, in place; a one-line :class:`StarsDataError` when the folder is no partition of
    this scene."""
    folder = partition_folder(partition)
    if "points3D_ids" not in metadata or "colmap_to_ns_rotation" not in metadata:
        raise StarsDataError(f"the partition {folder} seeds the Gaussians through the stars-colmap dataparser "
                             "(it records COLMAP point ids); train with `stars-colmap`")
    model_dir = metadata.get("colmap_model_dir")
    ids = np.asarray(metadata["points3D_ids"])
    try:  # a partition of another scene, or one sharing too few points with these seeds
        check_partition_scene(load_partition(folder), folder, None if model_dir is None else Path(model_dir))
        shape, hit = partition_point_features(folder, ids)
        diagonal = partition_diagonal(folder, metadata)
    except ValueError as exc:
        raise StarsDataError(str(exc)) from exc
    shape["normal"][hit] = shape["normal"][hit] @ _rotation(metadata).T
    metadata.update(_tensors(shape, hit))
    metadata[DIAGONAL] = diagonal
    metadata[SOURCE] = "partition"
    CONSOLE.log(f"Partition features for {int(hit.sum())} of {len(ids)} SfM points from {folder}")
    return metadata


def partition_folder(partition: Path) -> Path:
    """The folder of a partition given as its folder or its partitions.json; a one-line
    :class:`StarsDataError` when it holds none."""
    folder = Path(partition)
    folder = folder.parent if folder.name == "partitions.json" else folder
    if not (folder / "partitions.json").is_file():
        raise StarsDataError(f"no partition in {folder} (no partitions.json there); run `stars-gs partition "
                             "--data SCENE` or pass the folder it wrote (SCENE/partitions by default)")
    return folder


def _rotation(metadata: Dict) -> np.ndarray:
    return np.asarray(metadata["colmap_to_ns_rotation"], np.float64)


def _tensors(shape: Dict[str, np.ndarray], known: np.ndarray) -> Dict[str, torch.Tensor]:
    out = {key: torch.from_numpy(np.asarray(shape[name], np.float64)) for name, key in FEATURE_KEYS.items()}
    out[KNOWN] = torch.from_numpy(np.asarray(known, bool))
    return out
