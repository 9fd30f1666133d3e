"""`stars-gs export mesh`: median-depth TSDF mesh of a trained run, written in the COLMAP frame."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Tuple

from stars_gs_ns.export.tsdf import TSDFParams, fuse_views, model_views
from stars_gs_ns.export.views import read_view_archive, write_view_archive
from stars_gs_ns.utils.atomic import atomic_write_text


def write_mesh_atomic(mesh, path: Path) -> None:
    """Write an open3d legacy mesh to `path` via a temporary file, so a crash never leaves half a PLY."""
    import open3d as o3d

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not o3d.io.write_triangle_mesh(str(tmp), mesh):
        raise OSError(f"open3d could not write {tmp}")
    os.replace(tmp, path)


def load_run(config_path: Path):
    """(pipeline, dataparser transform [3, 4], dataparser scale) of a trained run, for rendering."""
    from nerfstudio.utils.eval_utils import eval_setup

    if not Path(config_path).exists():
        raise FileNotFoundError(f"{config_path} does not exist; pass the config.yml that ns-train wrote")
    _, pipeline, _, _ = eval_setup(Path(config_path), test_mode="inference")
    outputs = pipeline.datamanager.train_dataparser_outputs
    return pipeline, outputs.dataparser_transform.cpu().numpy(), float(outputs.dataparser_scale)


def extract_mesh(config_path: Optional[Path], output_path: Path, params: TSDFParams, split: str = "train",
                 downscale: int = 1, views: Sequence[Path] = ()) -> dict:
    """Fuse the median depths of a run's views (or of view archives) into `output_path` (+ `.json` sidecar).

    With `views`, the archives written by :func:`export_views` are fused and no model is loaded.
    """
    t0 = time.time()
    if views:
        source = read_view_archive(list(views))
    elif config_path is not None:
        pipeline, transform, scale = load_run(config_path)
        source = model_views(pipeline, params, transform, scale, split=split, downscale=downscale)
    else:
        raise ValueError("nothing to mesh: pass --load-config (a trained run) or --views (view archives)")
    mesh = fuse_views(source, params)
    if len(mesh.triangles) == 0:
        raise ValueError(
            "the TSDF produced an empty mesh; lower --weight-threshold or --alpha-min, or use a larger --voxel-size"
        )
    write_mesh_atomic(mesh, Path(output_path))
    info = {
        "mesh": str(output_path),
        "frame": "colmap",
        "config": str(config_path) if config_path is not None else None,
        "views": [str(v) for v in views],
        "downscale": downscale,
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "seconds": round(time.time() - t0, 1),
        "params": asdict(params),
    }
    atomic_write_text(Path(output_path).with_suffix(".json"), json.dumps(info, indent=2))
    return info


def export_views(config_path: Path, out_dir: Path, split: str = "train", downscale: int = 1, alpha_min: float = 0.5,
                 with_rgb: bool = True) -> dict:
    """Render every view's median depth (and colour) of a run into a view archive; returns timing info."""
    pipeline, transform, scale = load_run(config_path)
    t0 = time.time()
    index = write_view_archive(
        model_views(pipeline, TSDFParams(alpha_min=alpha_min), transform, scale, split=split, downscale=downscale),
        out_dir, with_rgb=with_rgb,
    )
    seconds = time.time() - t0
    return {"archive": str(out_dir), "views": len(index["views"]), "seconds": round(seconds, 2),
            "ms_per_view": round(1000 * seconds / len(index["views"]), 2), "size": index["views"][0]["size"]}


@dataclass
class ExportMesh:
    """Median-depth TSDF mesh of a trained stars-gs (or any splatfacto-based) run, COLMAP frame."""

    load_config: Optional[Path] = None
    """config.yml of the run to render (or give --views)."""
    views: Tuple[Path, ...] = ()
    """View archives (`stars-gs export views`) to fuse instead of rendering; several are fused into one TSDF."""
    output_dir: Path = Path("exports")
    downscale: int = 1
    """Render each view at 1/downscale resolution (ignored with --views)."""
    params: TSDFParams = field(default_factory=TSDFParams)

    def main(self) -> None:
        info = extract_mesh(self.load_config, self.output_dir / "mesh.ply", self.params, downscale=self.downscale,
                            views=self.views)
        print(f"mesh: {info['mesh']}  ({info['vertices']} vertices, {info['triangles']} triangles, "
              f"{info['seconds']} s)")


@dataclass
class ExportViews:
    """Render median depth + colour of every training view into a view archive (fuse it later, elsewhere)."""

    load_config: Path
    output_dir: Path = Path("exports/views")
    downscale: int = 1
    alpha_min: float = 0.5
    """Pixels with less accumulated opacity get no depth."""
    rgb: bool = True
    """Store colour too (for vertex colours)."""

    def main(self) -> None:
        info = export_views(self.load_config, self.output_dir, downscale=self.downscale, alpha_min=self.alpha_min,
                            with_rgb=self.rgb)
        print(f"views: {info['archive']}  ({info['views']} views at {info['size'][0]}x{info['size'][1]}, "
              f"{info['ms_per_view']} ms/view)  mesh it with: stars-gs export mesh --views {info['archive']}")
