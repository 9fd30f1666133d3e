"""Region training: StarsGSDataManager restricted to one partition region,
its hull masks in the batch, the masked photometric loss and a short RegionJob run, all on CPU.

The partition is a 2 x 1 camera grid of the tiny aerial scene with view_threshold=0.7: at the
default 0.3 every one of the 16 views is assigned to both regions of this small scene, which would
make "only the region's views" vacuous; at 0.7 each region gets 11 of them.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pytorch_msssim import SSIM

from stars_gs_ns.regularization.photometric import masked_photometric_loss
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition
from stars_gs_ns.training.launch import build_config

PARTITION_TAU = 5  # PartitionConfig's and the dataparser's default track filter
STRICT_TAU = 8  # a stricter dataparser filter: some of a region's points must then be dropped


# ---------------------------------------------------------------- fixtures / helpers
@pytest.fixture(scope="module")
def aerial(tmp_path_factory) -> Path:
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("region_aerial") / "scene", preset="tiny", seed=0,
                             progress=False)


@pytest.fixture(scope="module")
def partition(aerial):
    """(partitions folder, its partitions.json document)."""
    cfg = PartitionConfig(method="grid", grid=(2, 1), view_threshold=0.7)
    out = write_partition(compute_partition(aerial, cfg, progress=False), aerial, cfg, progress=False)
    return out, load_partition(out)


def _region(doc: dict, rid: int) -> dict:
    return next(r for r in doc["regions"] if r["id"] == rid)


def _config(data: Path, out: Path, partition_file=None, region_id=None, tau=None, downscale=None, iters=2,
            extra=None):
    extra = dict(extra or {})
    extra["machine.device_type"] = "cpu"
    if tau is not None:
        extra["pipeline.datamanager.dataparser.tau_track"] = tau
    if downscale is not None:
        extra["pipeline.datamanager.dataparser.downscale_factor"] = downscale
    config = build_config(data, out, iters, rasterizer="torch", extra=extra)
    dm = config.pipeline.datamanager
    dm.data = Path(data)
    dm.partition_file = None if partition_file is None else Path(partition_file)
    dm.region_id = region_id
    return config


def _datamanager(data: Path, tmp: Path, **kw):
    return _config(data, tmp, **kw).pipeline.datamanager.setup(device="cpu", test_mode="val")


def _names(filenames):
    return [str(f) for f in filenames]


def _png_mask(partition_dir: Path, region: dict, image_path: Path, width: int, height: int) -> torch.Tensor:
    """The region's hull mask for `image_path`, read independently of the datamanager."""
    png = cv2.imread(str(partition_dir / region["masks"][Path(image_path).name]), cv2.IMREAD_GRAYSCALE)
    assert png is not None
    if png.shape != (height, width):
        png = cv2.resize(png, (width, height), interpolation=cv2.INTER_NEAREST)
    return torch.from_numpy(png > 127)[..., None]


# ---------------------------------------------------------------- 1. views and seed points
@pytest.mark.parametrize("tau", [PARTITION_TAU, STRICT_TAU])
@pytest.mark.parametrize("rid", [0, 1])
def test_datamanager_uses_only_the_regions_views_and_points(aerial, partition, tmp_path, rid, tau):
    part_dir, doc = partition
    region = _region(doc, rid)
    full = _datamanager(aerial, tmp_path, tau=tau)
    reg = _datamanager(aerial, tmp_path, partition_file=part_dir / "partitions.json", region_id=rid, tau=tau)
    views = set(region["views"])

    # training images: the full train split filtered by name, in the same order
    full_train = _names(full.train_dataset.image_filenames)
    expected = [f for f in full_train if Path(f).name in views]
    assert 0 < len(expected) < len(full_train), "partition does not restrict the views; the test would be vacuous"
    assert _names(reg.train_dataset.image_filenames) == expected
    assert _names(reg.train_dataparser_outputs.image_filenames) == expected
    assert len(reg.train_dataset) == len(reg.train_dataset.cameras) == len(expected)
    # ... and each keeps its own camera
    rows = [full_train.index(f) for f in expected]
    assert torch.equal(reg.train_dataset.cameras.camera_to_worlds, full.train_dataset.cameras.camera_to_worlds[rows])
    assert torch.equal(reg.train_dataset.cameras.fx, full.train_dataset.cameras.fx[rows])

    # eval images: the region's share of the eval split, else (documented fallback) its first training image
    expected_eval = [f for f in _names(full.eval_dataset.image_filenames) if Path(f).name in views]
    assert _names(reg.eval_dataset.image_filenames) == (expected_eval or expected[:1])

    # seed points: the region's points that survive the dataparser's track filter
    full_meta, reg_meta = full.train_dataparser_outputs.metadata, reg.train_dataparser_outputs.metadata
    full_ids = np.asarray(full_meta["points3D_ids"]).tolist()
    reg_ids = np.asarray(reg_meta["points3D_ids"]).tolist()
    want = set(full_ids) & set(region["point_ids"])
    if tau == PARTITION_TAU:
        assert want == set(region["point_ids"])  # the partition used the same filter
    else:
        assert 0 < len(want) < len(region["point_ids"]), "the stricter filter should drop some region points"
    assert set(reg_ids) == want and len(reg_ids) == len(want)
    # every per-point array stays aligned with the ids
    row_of = {pid: i for i, pid in enumerate(full_ids)}
    rows = torch.tensor([row_of[pid] for pid in reg_ids], dtype=torch.long)
    for key in ("points3D_xyz", "points3D_rgb", "points3D_track_length", "points3D_error"):
        assert len(reg_meta[key]) == len(reg_ids), key
        assert torch.equal(torch.as_tensor(reg_meta[key]), torch.as_tensor(full_meta[key])[rows]), key
    # the partition's features of the region's points, and the whole site's diagonal, as tensors
    from stars_gs_ns.partition.io import load_partition_points, partition_diagonal

    part = load_partition_points(part_dir)
    prow = {int(pid): i for i, pid in enumerate(part["point_ids"])}
    prows = [prow[pid] for pid in reg_ids]
    R = np.asarray(reg_meta["colmap_to_ns_rotation"], np.float64)
    assert reg_meta["point_features_from"] == "partition" and bool(reg_meta["points3D_features_known"].all())
    assert np.allclose(reg_meta["points3D_normals"].numpy(), part["normal"][prows] @ R.T, atol=1e-12)
    assert np.array_equal(reg_meta["points3D_planarity"].numpy(), part["planarity"][prows].astype(np.float64))
    assert np.array_equal(reg_meta["points3D_curvature"].numpy(), part["curvature"][prows].astype(np.float64))
    assert reg_meta["scene_diagonal"] == partition_diagonal(part_dir, reg_meta)


# ---------------------------------------------------------------- 2. masks in the batch
@pytest.mark.parametrize("downscale", [None, 2])
def test_hull_masks_reach_the_batch(aerial, partition, tmp_path, downscale):
    part_dir, doc = partition
    rid = 1
    region = _region(doc, rid)
    data = aerial
    if downscale:  # the dataparser writes images_2/ into the scene: work on a copy
        data = tmp_path / "scene"
        shutil.copytree(aerial, data)
    reg = _datamanager(data, tmp_path, partition_file=part_dir, region_id=rid, downscale=downscale)
    pngs = {n: cv2.imread(str(part_dir / m), cv2.IMREAD_GRAYSCALE) > 127 for n, m in region["masks"].items()}
    partial = {n for n, m in pngs.items() if m.any() and not m.all()}

    camera, batch = reg.next_train(0)  # what the trainer calls first
    seen, mixed = set(), []
    for step in range(1, len(reg.train_dataset) + 1):
        idx = int(camera.metadata["cam_idx"])
        assert int(batch["image_idx"]) == idx
        path = reg.train_dataset.image_filenames[idx]
        H, W = batch["image"].shape[:2]
        assert (H, W) == (int(camera.height), int(camera.width))
        mask = batch["mask"]
        assert mask.dtype == torch.bool and tuple(mask.shape) == (H, W, 1)
        png_h, png_w = pngs[Path(path).name].shape
        if downscale:
            assert (H, W) == (png_h // downscale, png_w // downscale)  # the mask was resized
        else:
            assert (H, W) == (png_h, png_w)
        assert torch.equal(mask.cpu(), _png_mask(part_dir, region, path, W, H))
        if Path(path).name in partial:
            mixed.append(bool(mask.any() and not mask.all()))
        seen.add(idx)
        camera, batch = reg.next_train(step)
    assert seen == set(range(len(reg.train_dataset)))
    if not partial:
        pytest.skip("every hull mask of this region covers its whole view; nothing to tell inside from outside")
    assert mixed and any(mixed), "a partial hull mask lost its True or its False pixels"

    # eval images carry the mask too
    for data_i, path in zip(reg.cached_eval, reg.eval_dataset.image_filenames):
        H, W = data_i["image"].shape[:2]
        assert torch.equal(data_i["mask"].cpu(), _png_mask(part_dir, region, path, W, H))


# ---------------------------------------------------------------- 3. errors
def test_region_config_errors(aerial, partition, tmp_path):
    part_dir, doc = partition
    with pytest.raises(ValueError, match=r"partition-file.*region-id"):
        _datamanager(aerial, tmp_path, partition_file=part_dir / "partitions.json")
    with pytest.raises(ValueError, match=r"partition-file.*region-id"):
        _datamanager(aerial, tmp_path, region_id=0)
    ids = sorted(r["id"] for r in doc["regions"])
    with pytest.raises(ValueError, match=re.escape(str(ids))) as err:
        _datamanager(aerial, tmp_path, partition_file=part_dir, region_id=max(ids) + 7)
    assert str(max(ids) + 7) in str(err.value)
    # positive control: the folder form of partition_file and a known id are accepted
    assert len(_datamanager(aerial, tmp_path, partition_file=part_dir, region_id=ids[-1]).train_dataset) > 0


# ---------------------------------------------------------------- 4. masked_photometric_loss
def _images(seed=0, H=40, W=56):
    g = torch.Generator().manual_seed(seed)
    pred, gt = torch.rand(H, W, 3, generator=g), torch.rand(H, W, 3, generator=g)
    mask = torch.zeros(H, W, 1, dtype=torch.bool)
    mask[8:30, 10:41] = True
    mask[30:36, 20:25] = True  # not a plain rectangle
    return pred, gt, mask, g


def _ssim():
    return SSIM(data_range=1.0, size_average=True, channel=3)


@pytest.mark.parametrize("lam", [0.0, 0.2, 1.0])
def test_masked_loss_ignores_outside_pixels(lam):
    pred, gt, mask, g = _images()
    loss = masked_photometric_loss(pred, gt, mask, _ssim(), lam)
    out = ~mask.expand_as(pred)
    pred2, gt2 = pred.clone(), gt.clone()
    pred2[out] = torch.rand(int(out.sum()), generator=g)
    gt2[out] = torch.rand(int(out.sum()), generator=g)
    assert not torch.equal(pred2, pred) and not torch.equal(gt2, gt)
    assert torch.equal(masked_photometric_loss(pred2, gt2, mask, _ssim(), lam), loss)
    # control: a change inside does count
    inside = pred.clone()
    inside[mask.expand_as(pred)] = 1.0 - inside[mask.expand_as(pred)]
    assert abs(float(masked_photometric_loss(inside, gt, mask, _ssim(), lam)) - float(loss)) > 1e-4


@pytest.mark.parametrize("lam", [0.0, 0.2, 1.0])
def test_masked_loss_with_full_mask_is_splatfactos(lam):
    pred, gt, _, _ = _images(seed=1)
    full = torch.ones(*pred.shape[:2], 1, dtype=torch.bool)
    l1 = (gt - pred).abs().mean()
    sim = 1.0 - _ssim()(gt.permute(2, 0, 1)[None], pred.permute(2, 0, 1)[None])
    want = (1.0 - lam) * l1 + lam * sim
    got = masked_photometric_loss(pred, gt, full, _ssim(), lam)
    assert torch.allclose(got, want, rtol=1e-6, atol=1e-7), (float(got), float(want))


@pytest.mark.parametrize("c", [0.05, 0.3])
def test_masked_loss_is_normalized_by_area(c):
    H, W = 40, 56
    gt = torch.rand(H, W, 3, generator=torch.Generator().manual_seed(2)) * 0.6
    areas = []
    for rows, cols in [((0, 4), (0, 5)), ((5, 25), (3, 40)), ((0, H), (0, W))]:
        mask = torch.zeros(H, W, 1, dtype=torch.bool)
        mask[rows[0]:rows[1], cols[0]:cols[1]] = True
        pred = gt + c * mask.float()  # differs by c inside, equal outside
        got = masked_photometric_loss(pred, gt, mask, _ssim(), 0.0)
        assert torch.allclose(got, torch.tensor(c), rtol=1e-5, atol=1e-7), (int(mask.sum()), float(got))
        areas.append(int(mask.sum()))
    assert len(set(areas)) == 3


def test_masked_ssim_term_is_not_down_weighted_for_small_regions():
    """The same masked content in a 4x larger frame (mask share / 4): the SSIM term, divided by the
    share, stays about the same; undivided it would drop about 4x. (SSIM averages over valid 11x11
    windows, not pixels, hence only approximately equal.)"""
    g = torch.Generator().manual_seed(3)
    patch_p, patch_g = torch.rand(24, 30, 3, generator=g), torch.rand(24, 30, 3, generator=g)
    losses, shares = [], []
    for H, W in [(96, 128), (192, 256)]:
        pred, gt = torch.zeros(H, W, 3), torch.zeros(H, W, 3)
        mask = torch.zeros(H, W, 1, dtype=torch.bool)
        pred[12:36, 16:46], gt[12:36, 16:46], mask[12:36, 16:46] = patch_p, patch_g, True
        losses.append(float(masked_photometric_loss(pred, gt, mask, _ssim(), 1.0)))
        shares.append(float(mask.float().mean()))
    assert shares[0] == pytest.approx(4 * shares[1])
    assert 0.75 < losses[1] / losses[0] < 1.33, losses


# ---------------------------------------------------------------- 5. the model's loss on a region batch
@pytest.fixture(scope="module")
def region_trainer(aerial, partition, tmp_path_factory):
    """A set-up Trainer for region 1 (full resolution from step 0), with step 0's callbacks run."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    part_dir, _ = partition
    config = _config(aerial, tmp_path_factory.mktemp("region_trainer"), partition_file=part_dir / "partitions.json",
                     region_id=1, extra={"pipeline.model.num_downscales": 0})
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    for cb in trainer.callbacks:  # what Trainer.train does before each iteration (hands the model its optimizers)
        cb.run_callback_at_location(step=0, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    return trainer


def _partial_batch(dm):
    """The next training camera and batch whose hull mask has inside and outside pixels."""
    for step in range(len(dm.train_dataset)):
        camera, batch = dm.next_train(step)
        if batch["mask"].any() and not batch["mask"].all():
            return camera, batch
    pytest.skip("every hull mask of the region covers its whole view; nothing to tell inside from outside")


def _main_loss(model, outputs, batch) -> float:
    return float(model.get_loss_dict(outputs, batch)["main_loss"].detach())


def _flip(image: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    out = image.clone()
    w = where[..., 0]
    out[w] = 255 - out[w]
    return out


def test_model_loss_on_region_batch_is_masked(region_trainer):
    model, dm = region_trainer.pipeline.model, region_trainer.pipeline.datamanager
    assert type(model).__name__ == "StarsGSModel" and model.training
    assert model.num_points == len(dm.train_dataparser_outputs.metadata["points3D_ids"])  # region seeds only
    camera, batch = _partial_batch(dm)
    mask = batch["mask"]
    outputs = model(camera)
    assert outputs["rgb"].shape[:2] == batch["image"].shape[:2]
    loss = model.get_loss_dict(outputs, batch)["main_loss"]
    gt = batch["image"].float() / 255.0
    want = masked_photometric_loss(outputs["rgb"], gt, mask, _ssim(), model.config.ssim_lambda)
    assert torch.allclose(loss, want, rtol=1e-6, atol=1e-7), (float(loss.detach()), float(want.detach()))

    outside = dict(batch, image=_flip(batch["image"], ~mask))
    assert not torch.equal(outside["image"], batch["image"])
    assert torch.equal(model.get_loss_dict(outputs, outside)["main_loss"], loss)
    inside = dict(batch, image=_flip(batch["image"], mask))
    assert abs(_main_loss(model, outputs, inside) - float(loss.detach())) > 1e-4
    # control: without the mask the model falls back to splatfacto's whole-image loss
    unmasked = {k: v for k, v in batch.items() if k != "mask"}
    assert abs(_main_loss(model, outputs, unmasked) - float(loss.detach())) > 1e-4


def test_model_loss_ignores_outside_pixels_at_downscaled_resolution(region_trainer):
    model, dm = region_trainer.pipeline.model, region_trainer.pipeline.datamanager
    camera, batch = _partial_batch(dm)
    model.config.num_downscales = 1  # step 0 renders at 1/2 resolution, as default training does early on
    try:
        outputs = model(camera)
        assert outputs["rgb"].shape[0] * 2 == batch["image"].shape[0]
        loss = model.get_loss_dict(outputs, batch)["main_loss"]
        outside = dict(batch, image=_flip(batch["image"], ~batch["mask"]))
        assert torch.equal(model.get_loss_dict(outputs, outside)["main_loss"], loss)
    finally:
        model.config.num_downscales = 0


# ---------------------------------------------------------------- 6. a short region job
def test_region_job_writes_done_with_checkpoint(aerial, partition, tmp_path):
    from stars_gs_ns.training.region_job import RegionJob, train_region

    part_dir, doc = partition
    rid, iters = 1, 20
    full_ids = _datamanager(aerial, tmp_path).train_dataparser_outputs.metadata["points3D_ids"]
    n_seeds = len(set(np.asarray(full_ids).tolist()) & set(_region(doc, rid)["point_ids"]))
    job = RegionJob(data=str(aerial), partition_dir=str(part_dir), region_id=rid, out_dir=str(tmp_path / "job"),
                    iterations=iters, rasterizer="torch", extra={"machine.device_type": "cpu"})
    done = train_region(job)
    assert json.loads(job.done_path.read_text()) == done
    assert job.result() == done and done["region_id"] == rid
    ckpt = Path(done["checkpoint"])
    assert ckpt.exists() and Path(done["config"]).exists()
    # no densification before warmup_length (500): the Gaussians are the region's seed points
    assert done["gaussians"] == n_seeds
    state = torch.load(ckpt, map_location="cpu")
    assert state["pipeline"]["_model.gauss_params.means"].shape[0] == n_seeds
    assert json.loads(job.progress_path.read_text())["step"] == iters
