"""`stars-gs export regions`: the trained Gaussians coloured by partition region (COLMAP frame).

Each Gaussian takes the region of its nearest partitioned SfM point, so one can see in any point
cloud viewer (or the top-down PNG) which region will own which part of the model, and whether
borders follow roofs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from stars_gs_ns.data.transforms import to_colmap_frame
from stars_gs_ns.export.mesh import load_run
from stars_gs_ns.partition import io
from stars_gs_ns.partition.io import load_partition, load_region_points
from stars_gs_ns.partition.preview import write_preview, write_regions_ply
from stars_gs_ns.partition.compute import partition_frame
from stars_gs_ns.utils.checkpoints import user_config_fix
from stars_gs_ns.utils.safe_config import load_config


def label_by_nearest(points: np.ndarray, ref_xyz: np.ndarray, ref_labels: np.ndarray) -> np.ndarray:
    """Region id [M] of each of `points` [M, 3]: that of its nearest reference point."""
    _, idx = cKDTree(ref_xyz).query(points, k=1, workers=-1)
    return ref_labels[idx]


def run_scene(config_path: Path, trust: bool = False) -> Tuple[Optional[Path], Optional[Path]]:
    """(scene folder, COLMAP model folder) a run was trained on, from its config.yml (the model as the
    stars-colmap dataparser finds it: its colmap_path when that holds a model, else auto-detected);
    None where the config does not say or the folder holds no model."""
    cfg = load_config(config_path, trust, fix=user_config_fix())
    dm = cfg.pipeline.datamanager
    data = getattr(dm, "data", None) or getattr(dm.dataparser, "data", None)
    if data is None:
        return None, None
    data = Path(data)
    colmap_path = getattr(dm.dataparser, "colmap_path", None)
    if colmap_path is not None and io.has_model(data / colmap_path):
        return data, data / colmap_path
    return data, io.scene_model_dir(data)


def export_regions(config_path: Path, partition: Path, output_dir: Path, trust: bool = False) -> dict:
    """Write regions.ply (Gaussian centres coloured by region) and regions.png into `output_dir`.
    A partition made from another scene than the run's is refused before the model is loaded. `trust`: as
    :func:`stars_gs_ns.export.mesh.load_run`."""
    partition_dir = Path(partition) if Path(partition).is_dir() else Path(partition).parent
    doc = load_partition(partition_dir)
    if Path(config_path).exists():
        scene, model_dir = run_scene(config_path, trust)
        io.check_partition_scene(doc, partition_dir, model_dir, scene)
    ref_xyz, ref_labels = load_region_points(partition)
    pipeline, transform, scale = load_run(config_path, trust)
    means = to_colmap_frame(pipeline.model.means.detach().cpu().numpy(), transform, scale)
    labels = label_by_nearest(means, ref_xyz, ref_labels)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    write_regions_ply(output_dir / "regions.ply", means.astype(np.float32), labels)
    frame = partition_frame(doc)
    # top-down in the partition's site frame (COLMAP's z need not be up); the PLY stays in COLMAP's frame
    write_preview(output_dir / "regions.png", frame.to_site(means), labels, None, [], title="Gaussians by region",
                  axis_labels=("x", "y") if frame.method == "colmap" else ("site axis 1", "site axis 2"))
    counts = {int(r): int((labels == r).sum()) for r in np.unique(labels)}
    return {"ply": str(output_dir / "regions.ply"), "png": str(output_dir / "regions.png"), "gaussians": counts}


@dataclass
class ExportRegions:
    """The trained Gaussians coloured by partition region: regions.ply + a top-down regions.png."""

    load_config: Path
    partition: Path
    """The partition folder (DATA/partitions) written by `stars-gs partition`."""
    output_dir: Path = Path("exports")
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names (see
    `stars-gs export mesh --help`)."""

    def main(self) -> None:
        info = export_regions(self.load_config, self.partition, self.output_dir, self.trust_config)
        per = ", ".join(f"{r}: {n}" for r, n in info["gaussians"].items())
        print(f"regions: {info['ply']}, look at {info['png']}  (Gaussians per region: {per})")
