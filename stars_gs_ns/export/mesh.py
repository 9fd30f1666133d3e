"""`stars-gs export mesh`: median-depth TSDF mesh of a trained run, written in the COLMAP frame."""

from __future__ import annotations

import contextlib
import json
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import List, Literal, Sequence, Tuple, Union

import numpy as np

from stars_gs_ns.data.transforms import to_colmap_frame
from stars_gs_ns.export.consistency import filter_archive
from stars_gs_ns.export.tsdf import TSDFParams, backproject, crop_error, fuse_views, model_views, plan_grid
from stars_gs_ns.export.mesh_preview import draw_mesh_preview
from stars_gs_ns.export.view_archive import camera_centre, read_view_archive, write_view_archive
from stars_gs_ns.render import check_median_threshold
from stars_gs_ns.utils.atomic import atomic_file, atomic_write_text
from stars_gs_ns.utils.checkpoints import load_trained_pipeline
from stars_gs_ns.utils.paths import check_output_dir


def write_mesh_atomic(mesh, path: Path) -> None:
    """Write an open3d legacy mesh to `path` via a temporary file, so a crash never leaves half a PLY."""
    import open3d as o3d

    with atomic_file(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise OSError(f"open3d could not write {tmp}")


def load_run(config_path: Path, trust: bool = False):
    """(pipeline, dataparser transform [3, 4], dataparser scale) of a trained run, for rendering; the
    config is read without running code unless `trust` (see :func:`load_trained_pipeline`)."""
    if not Path(config_path).is_file():
        raise FileNotFoundError(f"{config_path} does not exist; pass the config.yml that ns-train wrote")
    pipeline = load_trained_pipeline(config_path, test_mode="inference", trust=trust)
    outputs = pipeline.datamanager.train_dataparser_outputs
    return pipeline, outputs.dataparser_transform.cpu().numpy(), float(outputs.dataparser_scale)


def sfm_points_colmap(pipeline, transform: np.ndarray, scale: float) -> np.ndarray:
    """The run's seed SfM points [N, 3] mapped back to the COLMAP frame (empty if it has none)."""
    xyz = pipeline.datamanager.train_dataparser_outputs.metadata.get("points3D_xyz")
    if xyz is None:
        return np.zeros((0, 3))
    return to_colmap_frame(xyz.cpu().numpy() if hasattr(xyz, "cpu") else xyz, transform, scale)


def _archive_samples(views: Sequence[Path], stride: int = 4) -> np.ndarray:
    return np.concatenate([backproject(d, K, w2c, stride) for d, _, K, w2c in read_view_archive(list(views))] or
                          [np.zeros((0, 3))])


VOXEL_GSD = 4.0
"""The default TSDF voxel in ground sample distances: a voxel fuses about 4 x 4 depth pixels of
each nadir view, fine enough for what the images resolve and smooth against per-pixel depth noise
(on the synthetic city preset, GSD 0.19 m, it gives 0.78 m, near the paper's 1 m)."""


def default_voxel(points: np.ndarray) -> float:
    """The benchmark's voxel for a scene without a preset one: 1/400 of the 5th-95th percentile
    diagonal of its SfM points [M, 3] (robust to outliers; about 0.3 m on a 100 m square site)."""
    return float(np.linalg.norm(np.percentile(points, 95, 0) - np.percentile(points, 5, 0))) / 400


def gsd_voxel(gsd: float) -> float:
    """TSDF voxel for a site without a given one: `VOXEL_GSD` x its images' ground sample distance
    (`stars_gs_ns.data.gsd.ground_sample_distance`, COLMAP units)."""
    if not (np.isfinite(gsd) and gsd > 0):
        raise ValueError(f"ground sample distance {gsd}: must be a positive length; pass --voxel-size")
    return VOXEL_GSD * float(gsd)


def extract_mesh(config_path: Union[None, Path, Sequence[Path]], output_path: Path, params: TSDFParams,
                 split: str = "train", downscale: int = 1, views: Sequence[Path] = (), stride: int = 1,
                 preview: bool = True, depth: str = "median", trust: bool = False) -> dict:
    """Fuse the median depths of one or more runs' views (or of view archives) into one TSDF and write
    `output_path` (+ `.json` sidecar, + with `preview` a top-down `.png` picture of the mesh). Several
    runs (e.g. one model per region) are stitched by the shared TSDF. With `views`, the archives
    written by :func:`export_views` are fused, no model loaded; `depth` (rendered runs only) as
    :func:`model_views`'s depth_kind. `trust` lets the configs run code (nerfstudio's own YAML
    loader), for foreign configs one trusts.
    """
    _check_positive_int(downscale, "--downscale", "1 renders at full resolution")
    _check_positive_int(stride, "--view-stride", "1 uses every view")
    t0 = time.time()
    configs = [] if config_path is None else [Path(config_path)] if isinstance(config_path, (str, Path)) \
        else [Path(c) for c in config_path]
    if views:
        plan = plan_grid(_archive_samples(views), params)
        source = read_view_archive(list(views))
    elif configs:
        runs = [load_run(c, trust) for c in configs]
        plan = plan_grid(np.concatenate([sfm_points_colmap(*r) for r in runs]), params)

        def source_fn():
            for pipeline, transform, scale in runs:
                yield from model_views(pipeline, params, transform, scale, split=split, downscale=downscale,
                                       stride=stride, depth_kind=depth)

        source = source_fn()
    else:
        raise ValueError("nothing to mesh: pass --load-config (a trained run) or --views (view archives)")
    print(plan.describe())
    centres: List[np.ndarray] = []  # the cameras pick the preview's "up"

    def tapped(views_in):
        for view in views_in:
            centres.append(camera_centre(view[3]))
            yield view

    rendered_check = bool(params.consistent_views) and not views
    if rendered_check:
        Path(output_path).parent.mkdir(parents=True, exist_ok=True)
    with (tempfile.TemporaryDirectory(dir=Path(output_path).parent, prefix=".views_") if rendered_check
          else contextlib.nullcontext()) as scratch:
        if params.consistent_views:
            if rendered_check:  # the check needs every view at hand: render them into a scratch archive first
                write_view_archive(source, Path(scratch) / "views", with_rgb=True)
            # a voxel is the floor of the tolerance: the fusion cannot tell nearer depths apart anyway, and
            # on a small scene (depth ~ a few voxels / 1 %) a relative 1 % alone rejects its surface
            source = filter_archive(list(views) or [Path(scratch) / "views"], params.consistent_views,
                                    params.consistency_tol, params.consistency_neighbours, abs_tol=params.voxel_size)
        mesh = fuse_views(tapped(source), params, plan=plan)
    if len(mesh.triangles) == 0:
        raise ValueError(
            "the TSDF produced an empty mesh; lower --weight-threshold or --alpha-min, use a larger --voxel-size, "
            "or check --crop"
        )
    write_mesh_atomic(mesh, Path(output_path))
    png = None
    if preview:
        png = str(draw_mesh_preview(np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                                    Path(output_path).with_suffix(".png"), np.array(centres).reshape(-1, 3),
                                    title=Path(output_path).name))
    info = {
        "mesh": str(output_path),
        "preview": png,
        "frame": "colmap",
        "configs": [str(c) for c in configs],
        "views": [str(v) for v in views],
        "downscale": downscale,
        "grid": {"blocks_estimated": plan.blocks, "blocks_allocated": plan.allocated_blocks,
                 "bytes_estimated": plan.bytes,
                 "bounds": [plan.lo.tolist(), plan.hi.tolist()]},
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "seconds": round(time.time() - t0, 1),
        "params": asdict(params),
    }
    atomic_write_text(Path(output_path).with_suffix(".json"), json.dumps(info, indent=2))
    return info


def export_views(config_path: Path, out_dir: Path, split: str = "train", downscale: int = 1, alpha_min: float = 0.5,
                 with_rgb: bool = True, depth: str = "median", trust: bool = False, median_threshold: float = 0.5) -> dict:
    """Render every view's median (centre or ray) or expected depth and colour of a run into a view archive;
    returns timing info. `trust`: as :func:`load_run`; `median_threshold`: the transmittance at which
    the median depth is read (`render.median_depth`)."""
    pipeline, transform, scale = load_run(config_path, trust)
    t0 = time.time()
    index = write_view_archive(
        model_views(pipeline, TSDFParams(alpha_min=alpha_min), transform, scale, split=split, downscale=downscale,
                    depth_kind=depth, median_threshold=median_threshold),
        out_dir, with_rgb=with_rgb,
    )
    seconds = time.time() - t0
    return {"archive": str(out_dir), "views": len(index["views"]), "seconds": round(seconds, 2),
            "ms_per_view": round(1000 * seconds / len(index["views"]), 2), "size": index["views"][0]["size"]}


def _check_positive_int(value, flag: str, hint: str) -> None:
    """``ValueError`` naming ``flag`` unless ``value`` is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{flag} must be an integer >= 1 ({hint}), got {value}")


@dataclass
class ExportMesh:
    """Median-depth TSDF mesh of a trained stars-gs (or any splatfacto-based) run, COLMAP frame."""

    load_config: Tuple[Path, ...] = ()
    """config.yml of the run to render; several (e.g. region models) are stitched in one TSDF. Or give --views."""
    views: Tuple[Path, ...] = ()
    """View archives (`stars-gs export views`) to fuse instead of rendering; several are fused into one TSDF."""
    output_dir: Path = Path("exports")
    downscale: int = 1
    """Render each view at 1/downscale resolution (ignored with --views)."""
    view_stride: int = 1
    """Use every N-th training view (ignored with --views)."""
    depth: Literal["median", "ray", "expected"] = "median"
    """The depth fused (ignored with --views, whose archives chose theirs): as `stars-gs export views --depth`."""
    params: TSDFParams = field(default_factory=TSDFParams)
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names: only
    for a config you trust that the safe loader refuses (by default a config may hold only config
    dataclasses, enums, class references and paths)."""

    def __post_init__(self) -> None:
        # before the model load (~10 s): every number, and the inputs' existence
        if not self.params.voxel_size > 0:
            raise ValueError(f"--voxel-size must be a positive length (COLMAP units), got {self.params.voxel_size}")
        _check_positive_int(self.downscale, "--downscale", "1 renders at full resolution")
        _check_positive_int(self.view_stride, "--view-stride", "1 uses every view")
        for c in self.load_config:
            if not Path(c).is_file():
                raise ValueError(f"--load-config {c} does not exist; pass the config.yml that ns-train wrote")
        for v in self.views:
            if not Path(v).exists():
                raise ValueError(f"--views {v} does not exist; pass a folder written by `stars-gs export views`")
        check_output_dir(self.output_dir, "--output-dir")
        for target in (self.output_dir / "mesh.ply", self.output_dir / "mesh.json", self.output_dir / "mesh.png"):
            if target.is_dir():
                raise ValueError(f"--output-dir {self.output_dir}: {target} is a folder; remove it or choose another "
                                 "--output-dir")
        for msg in filter(None, [crop_error(self.params.crop)]):
            raise ValueError(msg)

    def main(self) -> None:
        info = extract_mesh(self.load_config or None, self.output_dir / "mesh.ply", self.params,
                            downscale=self.downscale, views=self.views, stride=self.view_stride, depth=self.depth,
                            trust=self.trust_config)
        print(f"mesh: {info['mesh']}  ({info['vertices']} vertices, {info['triangles']} triangles, "
              f"{info['seconds']} s)  picture: {info['preview']}")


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
    depth: Literal["median", "ray", "expected"] = "median"
    """The depth fused: median (centre depth of the Gaussian at the T = 0.5 crossing), ray (where the
    pixel's ray meets that Gaussian: its plane when it is flat) or expected (alpha-normalized mean)."""
    median_threshold: float = 0.5
    """The transmittance at which median and ray depth are read: 0.5 is the median; 0.7 reads where 30 %
    of a pixel's opacity has accumulated, nearer the front of a thick layer of 3D Gaussians (3DGS models only)."""
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names (see
    `stars-gs export mesh --help`)."""

    def __post_init__(self) -> None:
        _check_positive_int(self.downscale, "--downscale", "1 renders at full resolution")
        if not 0 <= self.alpha_min <= 1:
            raise ValueError(f"--alpha-min must be in [0, 1], got {self.alpha_min}")
        check_median_threshold(self.median_threshold, "--median-threshold")

    def main(self) -> None:
        info = export_views(self.load_config, self.output_dir, downscale=self.downscale, alpha_min=self.alpha_min,
                            with_rgb=self.rgb, depth=self.depth, trust=self.trust_config,
                            median_threshold=self.median_threshold)
        print(f"views: {info['archive']}  ({info['views']} views at {info['size'][0]}x{info['size'][1]}, "
              f"{info['ms_per_view']} ms/view)  mesh it with: stars-gs export mesh --views {info['archive']}")
