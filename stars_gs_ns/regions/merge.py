"""Merge region models into one stars-gs run (DESIGN.md step 8).

Ownership rule: a Gaussian of region K is kept when the SfM point nearest to its centre (over all
points of the partition, in the shared training frame) is labelled K. Inside an overlap band both
regions have Gaussians; each keeps the ones on its own side of the points' labels, so the band is
covered once and nothing outside a region's own area survives from it (a region's model is poorly
constrained outside its mask). The merged run is an ordinary nerfstudio output folder —
`config.yml` + `nerfstudio_models/step-*.ckpt` — so `ns-viewer`, `ns-export gaussian-splat` and
`stars-gs export mesh` open it like any trained model.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

PREFIX = "_model.gauss_params."


def owned_mask(means: torch.Tensor, region_id: int, point_xyz: np.ndarray, point_labels: np.ndarray) -> torch.Tensor:
    """[N] bool: Gaussians whose nearest labelled SfM point belongs to `region_id`.

    Args:
        means: [N, 3] Gaussian centres; point_xyz: [P, 3]; point_labels: [P] region ids.
    """
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(np.asarray(point_xyz, np.float64)).query(means.detach().cpu().numpy().astype(np.float64))
    return torch.from_numpy(np.asarray(point_labels)[nearest] == region_id)


def merge_state_dicts(states: Sequence[Dict[str, torch.Tensor]], keeps: Sequence[torch.Tensor]
                      ) -> Dict[str, torch.Tensor]:
    """Pipeline state dict whose Gaussian tensors concatenate `states[i]`'s rows `keeps[i]`.

    Everything that is not a Gaussian tensor (camera optimizer, buffers) comes from the first state.
    """
    merged = dict(states[0])
    keys = [k for k in states[0] if k.startswith(PREFIX)]
    for k in keys:
        merged[k] = torch.cat([s[k].cpu()[m.cpu()] for s, m in zip(states, keeps)], dim=0)
    return merged


def write_merged_run(template_config: Path, state: Dict[str, torch.Tensor], step: int, run_dir: Path) -> Path:
    """Write `run_dir/merged/stars-gs/final/{config.yml, nerfstudio_models/step-N.ckpt}` atomically
    from a region run's config (its partition/region cleared) and the merged state; returns the
    config path."""
    import yaml

    from stars_gs_ns.utils.atomic import atomic_output_dir
    from stars_gs_ns.utils.safe_config import load_config

    config = load_config(template_config)  # a config we wrote: read without running code
    config = copy.deepcopy(config)
    config.pipeline.datamanager.partition_file = None
    config.pipeline.datamanager.region_id = None
    config.output_dir = Path(run_dir)
    config.experiment_name = "merged"
    config.timestamp = "final"
    config.load_dir = None
    final = config.get_base_dir()
    with atomic_output_dir(final, lambda d: True) as tmp:
        (tmp / "nerfstudio_models").mkdir()
        torch.save({"step": step, "pipeline": state}, tmp / "nerfstudio_models" / f"step-{step:09d}.ckpt")
        (tmp / "config.yml").write_text(yaml.dump(config), "utf8")
    return final / "config.yml"


def partition_labels(partition: dict, ids: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(rows of `ids` that a region of `partition` owns [P'], their region labels [P'])."""
    owner = {}
    for r in partition["regions"]:
        for pid in r["point_ids"]:
            owner[int(pid)] = int(r["id"])
    rows = np.array([i for i, pid in enumerate(np.asarray(ids).tolist()) if pid in owner], dtype=np.int64)
    labels = np.array([owner[int(ids[i])] for i in rows], dtype=np.int64)
    return rows, labels


def merge_regions(region_states: Dict[int, Dict[str, torch.Tensor]], point_xyz: np.ndarray,
                  point_labels: np.ndarray) -> Tuple[Dict[str, torch.Tensor], Dict[int, int]]:
    """(merged pipeline state, owned Gaussian count per region) under the ownership rule."""
    rids = sorted(region_states)
    keeps: List[torch.Tensor] = []
    for rid in rids:
        keeps.append(owned_mask(region_states[rid][PREFIX + "means"], rid, point_xyz, point_labels))
    merged = merge_state_dicts([region_states[r] for r in rids], keeps)
    return merged, {r: int(k.sum()) for r, k in zip(rids, keeps)}
