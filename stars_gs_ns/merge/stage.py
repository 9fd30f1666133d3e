"""The merge stage of `stars-gs train` (file handling around `stars_gs_ns.merge.ownership`).

The merge applies the refinement's pair updates (`stars_gs_ns.refine.stage`) to the region
checkpoints and keeps each region's owned Gaussians (see `merge.ownership`); inside the bands the
merge rule (`--merge`: nearest-point, band-render, renormalise; `merge.ownership` says what each
does) decides, and the merge result (in run.json, and each pair's entry there under "merge")
records per pair how many band Gaussians each region had and kept.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch

from stars_gs_ns.merge.ownership import (MERGE_RULES, PREFIX, band_rule_masks, merge_region_gaussians, partition_labels,
                                       score_band, write_merged_run)
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.refine.boundary import GEOMETRIC, median_spacing
from stars_gs_ns.refine.stage import SceneData, apply_pair_file, band_pairs, load_region_model, region_results
from stars_gs_ns.training.region_job import RegionJob
from stars_gs_ns.utils.checkpoints import load_checkpoint
from stars_gs_ns.utils.fingerprint import file_sha256, file_stamp


def merge_all(out: Path, part_dir: Path, jobs: List[RegionJob], updates: List[Path], rule: str = "nearest-point",
              band_radius_factor: float = 3.0) -> dict:
    """Apply the refinement updates to the region checkpoints, keep each region's Gaussians under
    the merge `rule` (`merge.ownership`; band radius = `band_radius_factor` x the region's median SfM
    spacing, as the refinement), write the merged run; returns {"config", "gaussians", "owned"
    (kept per region), "rule", "pairs" ("A-B" -> band Gaussians and kept band Gaussians per
    region), "checkpoint", ...}."""
    if rule not in MERGE_RULES:
        raise ValueError(f"--merge {rule!r}: choose one of {', '.join(MERGE_RULES)}")
    t0 = time.time()
    results = region_results(jobs)
    states, steps = {}, []
    for rid, res in results.items():
        ckpt = load_checkpoint(res["checkpoint"], f"delete {res['checkpoint']} to retrain region {rid}")
        states[rid] = dict(ckpt["pipeline"])
        steps.append(int(ckpt["step"]))
    # the checkpoints were just loaded for this merge: their tensors can be updated in place
    gaussians = {rid: ({k: st[PREFIX + k] for k in GEOMETRIC}, results[rid]["checkpoint_sha256"])
                 for rid, st in states.items()}
    for path in updates:
        apply_pair_file(path, gaussians)
    device = torch.device("cuda" if rule == "band-render" and torch.cuda.is_available() else "cpu")
    scene = SceneData(Path(results[min(results)]["config"]), device)
    partition = load_partition(part_dir)
    rows, labels = partition_labels(partition, scene.ids)
    keeps, opacities, pairs = band_rule_keeps(rule, states, results, partition, scene, scene.xyz[rows], labels,
                                              band_radius_factor)
    merged, owned = merge_region_gaussians(states, scene.xyz[rows], labels, keeps=keeps, opacities=opacities)
    config = write_merged_run(Path(results[min(results)]["config"]), merged, max(steps), out)
    ckpt = merged_checkpoint(config)
    return {"config": str(config), "gaussians": int(merged[PREFIX + "means"].shape[0]),
            "owned": {str(k): v for k, v in owned.items()}, "rule": rule, "pairs": pairs,
            "seconds": round(time.time() - t0, 2), "checkpoint": str(ckpt),
            "checkpoint_sha256": file_sha256(ckpt), "checkpoint_stamp": file_stamp(ckpt)}


def band_rule_keeps(rule: str, states: Dict[int, Dict[str, torch.Tensor]], results: Dict[int, dict], partition: dict,
                    scene: SceneData, point_xyz: np.ndarray, point_labels: np.ndarray, band_radius_factor: float
                    ) -> Tuple[Dict[int, torch.Tensor], Dict[int, torch.Tensor], Dict[str, dict]]:
    """`merge.ownership.band_rule_masks` on the (updated) region `states` of a partition: bands and
    radii as the refinement has them; for band-render each pair's two models are loaded (with the
    updates) and rendered on the band's co-visible views."""
    regions = {int(r["id"]): r for r in partition["regions"]}
    radius = {rid: band_radius_factor * median_spacing(scene.points(regions[rid]["point_ids"])) for rid in states}
    pairs = {(a, b): band for a, b, band in band_pairs(partition) if a in states and b in states}
    bands = {p: scene.points(band["point_ids"]) for p, band in pairs.items()}

    def scorer(a: int, b: int, ia: torch.Tensor, ib: torch.Tensor) -> dict:
        ma, mb = (_merge_model(results[r], states[r]) for r in (a, b))
        cams, imgs = scene.views(pairs[(a, b)]["views"])
        scores = score_band(ma, mb, ia, ib, bands[(a, b)], cams, imgs, depth_tol=max(radius[a], radius[b]))
        return {**scores, "views": len(cams)}

    means = {rid: st[PREFIX + "means"] for rid, st in states.items()}
    opacities = {rid: st[PREFIX + "opacities"] for rid, st in states.items()}
    return band_rule_masks(rule, means, opacities, bands, radius, point_xyz, point_labels,
                           scorer if rule == "band-render" else None)


def _merge_model(result: dict, state: Dict[str, torch.Tensor]):
    """A region's model holding the Gaussians of `state` (its checkpoint with the updates applied)."""
    model = load_region_model(Path(result["config"]), Path(result["checkpoint"]),
                              f"delete {result['checkpoint']} to retrain its region")
    with torch.no_grad():
        for k in GEOMETRIC:
            model.gauss_params[k].data.copy_(state[PREFIX + k].to(model.gauss_params[k].device))
    return model


def merged_checkpoint(config: Path) -> Path:
    """The checkpoint of the merged run whose config is `config` (there is exactly one)."""
    found = sorted((Path(config).parent / "nerfstudio_models").glob("step-*.ckpt"))
    if not found:
        raise ValueError(f"the merged run {Path(config).parent} has no checkpoint; delete it and rerun to merge again")
    return found[-1]
