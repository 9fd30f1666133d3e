"""StarsGSDataManager: nerfstudio's full-image datamanager restricted to one partition region.

With `partition_file` and `region_id` set (per-region training, docs/method.md), training uses only the region's
assigned views, each batch carries the region's convex-hull mask (`batch["mask"]`, bool [H, W, 1]
at the cached image size) and the seed points are the region's SfM points, with the partition's
features of those points and its whole site's diagonal in the metadata
(:func:`~stars_gs_ns.data.seed_features.add_partition_features`). Without them it is exactly
FullImageDatamanager. The camera frame is the dataparser's frame over *all* images, so
every region of one scene trains in the same coordinates and their Gaussians can be merged.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path, PurePosixPath
from typing import Dict, Iterable, List, Literal, Optional, Sequence, Type

import cv2
import numpy as np
import torch
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.utils.rich_utils import CONSOLE
from PIL import Image, UnidentifiedImageError

from stars_gs_ns.data.seed_features import add_partition_features
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.utils.errors import StarsDataError


@dataclass
class StarsGSDataManagerConfig(FullImageDatamanagerConfig):
    """Full-image datamanager that can train one region of a `stars-gs partition`."""

    _target: Type = field(default_factory=lambda: StarsGSDataManager)
    partition_file: Optional[Path] = None
    """partitions.json (or its folder) written by `stars-gs partition`; None: the whole scene."""
    region_id: Optional[int] = None
    """Region of partition_file to train (its views, hull masks and seed points)."""


def image_key(image_filename: Path, names: Iterable[str]) -> Optional[str]:
    """The COLMAP image name among ``names`` that is the longest path tail of ``image_filename``, or None.

    COLMAP names are relative to the image folder (e.g. `a/img.jpg`); the dataparser's paths point
    into `images/` or a downscaled copy such as `images_2/`, so names are compared as path tails,
    and the longest wins: `images/cam1/x.png` is `cam1/x.png`, not `x.png`, when both are registered.
    """
    parts = PurePosixPath(Path(image_filename).as_posix()).parts
    best = None
    for n in names:
        tail = PurePosixPath(n).parts
        if tail and len(tail) <= len(parts) and parts[-len(tail):] == tail and (best is None or len(tail) > best[0]):
            best = (len(tail), n)
    return None if best is None else best[1]


def match_views(image_filenames: Sequence[Path], view_names: Sequence[str],
                known_names: Sequence[str] = ()) -> List[int]:
    """Indices of `image_filenames` that are one of the COLMAP images `view_names` (:func:`image_key`).

    `known_names`: every registered image name; an image whose longest matching name is one of them
    but not in `view_names` (e.g. `cam1/x.png` while the view is `x.png`) is not matched.
    """
    wanted = set(view_names)
    names = wanted | set(known_names)
    return [i for i, f in enumerate(image_filenames) if image_key(f, names) in wanted]


def subset_outputs(outputs: DataparserOutputs, index: Sequence[int]) -> DataparserOutputs:
    """DataparserOutputs restricted to the images `index` (per-image metadata lists too)."""
    index = list(index)
    n = len(outputs.image_filenames)
    pick = lambda seq: None if seq is None else [seq[i] for i in index]  # noqa: E731
    metadata = dict(outputs.metadata)
    for key, value in outputs.metadata.items():
        if isinstance(value, list) and len(value) == n and key.endswith("filenames"):
            metadata[key] = pick(value)
    return dataclasses.replace(
        outputs,
        image_filenames=pick(outputs.image_filenames),
        cameras=outputs.cameras[torch.tensor(index, dtype=torch.long)],
        mask_filenames=pick(outputs.mask_filenames),
        metadata=metadata,
    )


def subset_points(metadata: Dict, point_ids: np.ndarray) -> Dict:
    """Metadata whose `points3D_*` arrays keep only the SfM points in `point_ids` (needs the
    stars-colmap dataparser's `points3D_ids`)."""
    if "points3D_ids" not in metadata:
        raise ValueError("region training needs the stars-colmap dataparser (it records COLMAP point ids)")
    ids = np.asarray(metadata["points3D_ids"])
    keep = np.isin(ids, np.asarray(point_ids))
    if not keep.any():
        raise ValueError("none of the region's points survived the dataparser's track filter; "
                         "re-run `stars-gs partition` with the same --tau-track as training")
    out = dict(metadata)
    n = len(ids)
    for key, value in metadata.items():
        if key.startswith("points3D_") and hasattr(value, "__len__") and len(value) == n:
            out[key] = value[torch.from_numpy(keep)] if torch.is_tensor(value) else np.asarray(value)[keep]
    return out


class StarsGSDataManager(FullImageDatamanager):
    """See the module docstring. Config: :class:`StarsGSDataManagerConfig`."""

    config: StarsGSDataManagerConfig

    def __init__(self, config: StarsGSDataManagerConfig, device="cpu", test_mode: Literal["test", "val", "inference"] = "val",
                 world_size: int = 1, local_rank: int = 0, **kwargs):
        self.region = None
        self.known_names: List[str] = []
        if (config.partition_file is None) != (config.region_id is None):
            raise ValueError("give both --pipeline.datamanager.partition-file and --pipeline.datamanager.region-id "
                             "(or neither, to train the whole scene)")
        if config.partition_file is not None:
            self.partition_dir = Path(config.partition_file)
            self.partition_dir = self.partition_dir if self.partition_dir.is_dir() else self.partition_dir.parent
            doc = load_partition(self.partition_dir)
            regions = {r["id"]: r for r in doc["regions"]}
            if config.region_id not in regions:
                raise ValueError(f"region {config.region_id} is not in {self.partition_dir}; "
                                 f"it has regions {sorted(regions)}")
            self.region = regions[config.region_id]
            # every registered image (a partition without that list: those of its regions), so a name never
            # matches an image that is registered under a longer name
            self.known_names = doc.get("images") or sorted({n for r in doc["regions"] for n in r["views"]})
            if getattr(config.dataparser, "partition", False) is None:
                # the site's features from the partition (read, not computed); the caller's config is left alone
                config = dataclasses.replace(config, dataparser=dataclasses.replace(config.dataparser,
                                                                                    partition=self.partition_dir))
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                         **kwargs)

    def next_train(self, step: int):
        camera, data = super().next_train(step)
        # the image size as host ints: the model reads it without waiting on the GPU copy of the cameras
        idx = camera.metadata["cam_idx"]
        camera.metadata["image_size"] = self.train_image_sizes[idx]
        return camera, data

    @cached_property
    def train_image_sizes(self) -> List[tuple]:
        """(width, height) of every training camera, read once from the dataset's host-side cameras."""
        cams = self.train_dataset.cameras
        return list(zip(cams.width.reshape(-1).tolist(), cams.height.reshape(-1).tolist()))

    def _region_outputs(self, outputs: DataparserOutputs, split: str) -> DataparserOutputs:
        index = match_views(outputs.image_filenames, self.region["views"], self.known_names)
        if not index and split == "train":
            raise ValueError(f"no training image matches region {self.region['id']}'s views; was the partition "
                             f"made from this scene ({self.config.data})?")
        if not index:  # a region without an eval image: evaluate on one of its training images
            train = self.train_dataparser_outputs
            index = match_views(train.image_filenames, self.region["views"], self.known_names)[:1]
            outputs = train
        return subset_outputs(outputs, index)

    def create_train_dataset(self):
        if self.region is not None:
            full = self.train_dataparser_outputs
            self.train_dataparser_outputs = self._region_outputs(full, "train")
            meta = self.train_dataparser_outputs.metadata
            meta.update(subset_points(full.metadata, np.asarray(self.region["point_ids"])))
            # the region's points' features and the whole site's diagonal, fitted on the region's points
            add_partition_features(meta, getattr(self.config.dataparser, "partition", None) or self.partition_dir)
            CONSOLE.log(f"Region {self.region['id']}: {len(self.train_dataparser_outputs.image_filenames)} of "
                        f"{len(full.image_filenames)} training images, "
                        f"{len(self.train_dataparser_outputs.metadata['points3D_xyz'])} seed points")
        return super().create_train_dataset()

    def create_eval_dataset(self):
        outputs = self.dataparser.get_dataparser_outputs(split=self.test_split)
        if self.region is not None:
            outputs = self._region_outputs(outputs, self.test_split)
        return self.dataset_type(dataparser_outputs=outputs, scale_factor=self.config.camera_res_scale_factor)

    @cached_property
    def cached_train(self) -> List[Dict[str, torch.Tensor]]:
        with _name_unreadable_image(self.train_dataset.image_filenames):
            cache = super().cached_train
        return self._with_masks(cache, self.train_dataset)

    @cached_property
    def cached_eval(self) -> List[Dict[str, torch.Tensor]]:
        with _name_unreadable_image(self.eval_dataset.image_filenames):
            cache = super().cached_eval
        return self._with_masks(cache, self.eval_dataset)

    def _with_masks(self, cache: List[Dict[str, torch.Tensor]], dataset) -> List[Dict[str, torch.Tensor]]:
        """Attach the region's hull mask (resized to the cached image) to each cached image; a mask
        already there (undistortion's valid area, dataset masks) is intersected with it."""
        if self.region is None:
            return cache
        masks = self.region["masks"]
        for data, path in zip(cache, dataset.image_filenames):
            name = image_key(path, set(masks) | set(self.known_names))
            if name not in masks:
                continue
            H, W = data["image"].shape[:2]
            mask = region_mask(self.partition_dir / masks[name], W, H).to(data["image"].device)
            data["mask"] = mask if "mask" not in data else data["mask"].to(mask.device).bool() & mask
        return cache


def first_unreadable_image(files: Sequence[Path]) -> Optional[tuple]:
    """(path, reason) of the first image in ``files`` that does not decode fully, or None."""
    for f in files:
        try:
            with Image.open(f) as im:
                im.load()
        except Exception as exc:  # noqa: BLE001 - PIL raises OSError, SyntaxError, ValueError, ...
            return Path(f), " ".join(str(exc).split())[:120]
    return None


@contextlib.contextmanager
def _name_unreadable_image(files: Sequence[Path]):
    """Turn an image decoding error of nerfstudio's cache (which does not say which file) into a
    one-line StarsDataError naming the file; the files are only re-read when loading failed."""
    try:
        yield
    except (OSError, UnidentifiedImageError, SyntaxError) as exc:
        bad = first_unreadable_image(files)
        if bad is None:
            raise
        raise StarsDataError(f"cannot decode image {bad[0]} ({bad[1]}); replace it with the original image "
                             "or remove it from the COLMAP model") from exc


def region_mask(path: Path, width: int, height: int) -> torch.Tensor:
    """A hull mask PNG as bool [H, W, 1] at (width, height) (nearest-neighbour resize)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"cannot read region mask {path}; re-run `stars-gs partition`")
    if img.shape != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)
    return torch.from_numpy(img > 127)[..., None]
