"""The refinement stage of `stars-gs train` (file handling around `stars_gs_ns.refine.boundary`).

Each adjacent pair's refinement is stored as `refine/pair_A_B.pt` (written atomically) holding the
refined band rows of both models; pairs run in a fixed order and a pair starts from its regions'
checkpoints plus the updates of the earlier pairs that touch them. The merge stage
(`stars_gs_ns.merge.stage`) applies all updates to the region checkpoints.

Each pair's results (the pair file and its run.json entry) record the no-holes guard's counts
(`refine.boundary.guard_coverage`): pixels of the band views covered before refinement, those
uncovered before the guard, after it (0 with the guard on), and the band Gaussians it restored.

A pair's key hashes its regions' checkpoint *contents* (the sha256 in done.json), the options, the
band and the earlier pairs' keys; each update records the fingerprint and Gaussian count of the
model it was computed for and is refused by any other. Pair files and checkpoints are read with
`torch.load(weights_only=True)` and configs with `utils.safe_config`: nothing we read runs code.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from nerfstudio.data.datasets.base_dataset import InputDataset
from tqdm import tqdm

from stars_gs_ns.data.datamanager import match_views
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.refine.boundary import RefineConfig, apply_update, mean_l_ov, median_spacing, refine_pair
from stars_gs_ns.training.region_job import RegionJob
from stars_gs_ns.utils.atomic import atomic_file
from stars_gs_ns.utils.checkpoints import load_safely, load_trained_pipeline
from stars_gs_ns.utils.fingerprint import config_key
from stars_gs_ns.utils.safe_config import load_config


class SceneData:
    """The whole scene in the regions' shared training frame: train cameras, images on demand,
    SfM points with their COLMAP ids."""

    def __init__(self, region_config: Path, device: torch.device):
        config = load_config(region_config)
        dp = config.pipeline.datamanager.dataparser
        dp.data = config.pipeline.datamanager.data
        self.outputs = dp.setup().get_dataparser_outputs(split="train")
        self.dataset = InputDataset(self.outputs)
        meta = self.outputs.metadata
        self.ids = np.asarray(meta["points3D_ids"])
        self.xyz = np.asarray(meta["points3D_xyz"], np.float64)
        self.device = device

    def points(self, point_ids) -> np.ndarray:
        return self.xyz[np.isin(self.ids, np.asarray(point_ids))]

    def views(self, names: List[str]) -> Tuple[list, list]:
        idx = match_views(self.outputs.image_filenames, names)
        cams = [self.outputs.cameras[i:i + 1].to(self.device) for i in idx]
        imgs = [self.dataset.get_data(i, image_type="float32")["image"][..., :3].to(self.device) for i in idx]
        return cams, imgs


def load_region_model(config: Path, checkpoint: Optional[Path] = None, fix: Optional[str] = None):
    """The model of a region run (:func:`load_trained_pipeline`: the config read with the safe loader,
    the checkpoint -- default the run's latest -- with weights_only=True)."""
    fix = fix or (f"delete {checkpoint} to retrain its region" if checkpoint is not None
                  else "retrain the region (rerun the same command)")
    return load_trained_pipeline(config, checkpoint=checkpoint, fix=fix, say=None).model


def _pair_fix(path: Path) -> str:
    return f"delete {path} and rerun the same command to recompute that pair"


def load_pair(path: Path) -> dict:
    """A pair file (weights_only; one-line ValueError for anything else)."""
    doc = load_safely(path, _pair_fix(path))
    if not isinstance(doc, dict) or not {"key", "regions", "a", "b"} <= set(doc):
        raise ValueError(f"{path} is not a refinement pair file; {_pair_fix(path)}")
    return doc


def region_results(jobs: List[RegionJob]) -> Dict[int, dict]:
    """Region id -> done.json (with a current checkpoint fingerprint) of every job; a job that is
    not finished is a one-line ValueError."""
    out = {}
    for job in jobs:
        res = job.verified_result()
        if res is None:
            raise ValueError(f"region {job.region_id} has no finished training ({job.done_path}); rerun the same "
                             "command to train it")
        out[job.region_id] = res
    return out


def band_pairs(partition: dict) -> List[Tuple[int, int, dict]]:
    """The partition's bands as (lower region id, higher region id, band), in the order pairs are refined."""
    return sorted((min(b["regions"]), max(b["regions"]), b) for b in partition["bands"])


def refine_all(out: Path, part_dir: Path, jobs: List[RegionJob], config: RefineConfig, manifest, quiet=False
               ) -> List[Path]:
    """Refine every adjacent pair (skipping pairs already refined from the same inputs); returns
    the update files in order."""
    partition = load_partition(part_dir)
    results = region_results(jobs)
    fps = {rid: res["checkpoint_sha256"] for rid, res in results.items()}
    regions = {r["id"]: r for r in partition["regions"]}
    folder = out / "refine"
    folder.mkdir(exist_ok=True)
    st = manifest.stage("refine")
    st["state"] = "running"
    manifest.save()
    t_stage = time.time()
    scene, files, keys = None, [], {}
    for a, b, band in band_pairs(partition):
        path = folder / f"pair_{a:03d}_{b:03d}.pt"
        earlier = [f for f in files if _touches(f, a, b)]
        key = config_key([fps[a], fps[b], vars(config), band["point_ids"][:50],
                    len(band["point_ids"]), [keys[str(f)] for f in earlier]])
        keys[str(path)] = key
        rec = manifest.doc["pairs"].setdefault(f"{a}-{b}", {})
        if path.exists() and load_pair(path).get("key") == key:
            files.append(path)
            rec["state"] = "done"
            continue
        rec.update(state="running")
        manifest.save()
        t0 = time.time()
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        scene = scene or SceneData(Path(results[a]["config"]), device)
        ma, mb = (load_region_model(Path(results[r]["config"]), Path(results[r]["checkpoint"]),
                                    f"delete {results[r]['checkpoint']} to retrain region {r}") for r in (a, b))
        for f in earlier:
            apply_pair_file(f, {a: (ma.gauss_params, fps[a]), b: (mb.gauss_params, fps[b])})
        cams, imgs = scene.views(band["views"])
        band_xyz = scene.points(band["point_ids"])
        spacing = (median_spacing(scene.points(regions[a]["point_ids"])),
                   median_spacing(scene.points(regions[b]["point_ids"])))
        before = mean_l_ov(ma, mb, band_xyz, cams, spacing, config)
        bar = tqdm(total=config.refine_iterations, desc=f"refine {a}-{b}", unit="it", disable=quiet)

        def tick(step, l_ov):
            bar.n = step
            bar.set_postfix(l_ov=f"{l_ov:.4f}")
            bar.refresh()

        res = refine_pair(ma, mb, band_xyz, cams, imgs, spacing, config, progress=tick)
        bar.close()
        apply_update(ma.gauss_params, res["a"])
        apply_update(mb.gauss_params, res["b"])
        after = mean_l_ov(ma, mb, band_xyz, cams, spacing, config)
        res["a"]["model"], res["b"]["model"] = fps[a], fps[b]
        coverage = res["coverage"]
        doc = {"key": key, "regions": (a, b), "a": res["a"], "b": res["b"], "l_ov_before": float(before),
               "l_ov_after": float(after), "band_gaussians": tuple(int(n) for n in res["band"]),
               "views": len(cams), "coverage": coverage}
        with atomic_file(path) as tmp:
            torch.save(doc, tmp)
        files.append(path)
        rec.update(state="done", l_ov_before=round(before, 5), l_ov_after=round(after, 5),
                   band_gaussians=list(res["band"]), views=len(cams), seconds=round(time.time() - t0, 2),
                   coverage={k: coverage[k] for k in ("guard", "alpha", "covered_before", "uncovered_before_guard",
                                                      "uncovered_after", "restored_gaussians", "restored_opacity",
                                                      "reverted")})
        if coverage["uncovered_before_guard"] and not quiet:
            print(f"refine {a}-{b}: {coverage['uncovered_before_guard']:,} of {coverage['covered_before']:,} covered "
                  f"band-view pixels were uncovered; " + (
                      f"restored {coverage['restored_gaussians']:,} band Gaussians "
                      f"({coverage['reverted']:,} reverted), {coverage['uncovered_after']} left uncovered"
                      if coverage["guard"] else "kept (--no-coverage-guard)"))
        manifest.save()
        del ma, mb
    st.update(state="done", seconds=round(time.time() - t_stage, 2), pairs=len(files))
    manifest.save()
    return files


def _touches(path: Path, a: int, b: int) -> bool:
    ra, rb = (int(v) for v in path.stem.split("_")[1:3])
    return bool({ra, rb} & {a, b})


def apply_pair_file(path: Path, targets: Dict[int, Tuple[Dict[str, torch.Tensor], str]]) -> None:
    """Apply a pair's update file to the regions of `targets` (region id -> (name -> [N, ...],
    fingerprint of the checkpoint they come from)); an update for another model is refused."""
    doc = load_pair(path)
    ra, rb = doc["regions"]
    for rid, upd in ((ra, doc["a"]), (rb, doc["b"])):
        if rid in targets:
            tensors, model = targets[rid]
            apply_update(tensors, upd, model=model, source=str(path))
