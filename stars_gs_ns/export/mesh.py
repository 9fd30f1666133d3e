"""`stars-gs export mesh`: median-depth TSDF mesh of a trained run, written in the COLMAP frame."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from stars_gs_ns.export.tsdf import TSDFParams, fuse_views, model_views
from stars_gs_ns.utils.atomic import atomic_write_text


def write_mesh_atomic(mesh, path: Path) -> None:
    """Write an open3d legacy mesh to `path` via a temporary file, so a crash never leaves half a PLY."""
    import open3d as o3d

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not o3d.io.write_triangle_mesh(str(tmp), mesh):
        raise OSError(f"open3d could not write {tmp}")
    os.replace(tmp, path)


def extract_mesh(config_path: Path, output_path: Path, params: TSDFParams, split: str = "train") -> dict:
    """Load a run, fuse its views' median depths, write `output_path` (+ `.json` sidecar); returns the sidecar."""
    from nerfstudio.utils.eval_utils import eval_setup

    t0 = time.time()
    _, pipeline, _, _ = eval_setup(Path(config_path), test_mode="inference")
    outputs = pipeline.datamanager.train_dataparser_outputs
    transform = outputs.dataparser_transform.cpu().numpy()
    scale = float(outputs.dataparser_scale)
    mesh = fuse_views(model_views(pipeline, params, transform, scale, split=split), params)
    if len(mesh.triangles) == 0:
        raise ValueError(
            "the TSDF produced an empty mesh; lower --weight-threshold or --alpha-min, or use a larger --voxel-size"
        )
    write_mesh_atomic(mesh, Path(output_path))
    info = {
        "mesh": str(output_path),
        "frame": "colmap",
        "config": str(config_path),
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "seconds": round(time.time() - t0, 1),
        "params": asdict(params),
    }
    atomic_write_text(Path(output_path).with_suffix(".json"), json.dumps(info, indent=2))
    return info


@dataclass
class ExportMesh:
    """Median-depth TSDF mesh of a trained stars-gs (or any splatfacto-based) run, COLMAP frame."""

    load_config: Path
    output_dir: Path = Path("exports")
    params: TSDFParams = field(default_factory=TSDFParams)

    def main(self) -> None:
        info = extract_mesh(self.load_config, self.output_dir / "mesh.ply", self.params)
        print(f"mesh: {info['mesh']}  ({info['vertices']} vertices, {info['triangles']} triangles, "
              f"{info['seconds']} s)")
