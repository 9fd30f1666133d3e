"""Median-depth TSDF mesh of a trained model, in the COLMAP (metric) frame.

Each view's median depth (the T = 0.5 crossing) and colour are fused with open3d's tensor
`VoxelBlockGrid` one view at a time, so memory does not grow with the number of views. open3d
0.20's legacy `ScalableTSDFVolume` returns empty meshes, hence the tensor API.
Integration happens directly in the COLMAP frame: nerfstudio's dataparser maps COLMAP points as
p_ns = s (R p + t), so we map the cameras back and divide depths by s; voxel sizes are metres.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Tuple

import numpy as np
import psutil
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from stars_gs_ns.render import splat_median_depth
from stars_gs_ns.partition.io import load_partition

# OpenGL (nerfstudio) camera axes -> OpenCV (open3d / COLMAP) camera axes
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class TSDFParams:
    voxel_size: float = 1.0
    """Voxel edge in COLMAP-frame units (metres for a metric model)."""
    sdf_trunc: Optional[float] = None
    """Truncation distance; default 4 x voxel_size."""
    depth_trunc: Optional[float] = None
    """Ignore depths beyond this (COLMAP units); default: no limit."""
    alpha_min: float = 0.5
    """Drop pixels whose accumulated opacity is below this."""
    weight_threshold: float = 2.0
    """Keep voxels observed by at least this much integration weight (about this many views);
    1 would mesh every voxel seen once, including one-view floaters."""
    min_cluster_triangles: int = 50
    """Remove connected components with fewer triangles."""
    keep_largest: int = 0
    """Keep only this many largest connected components (0: all above --min-cluster-triangles)."""
    device: str = "auto"
    """open3d device for fusion: auto (CUDA:0 when open3d has CUDA and a GPU, else CPU:0), CPU:0, CUDA:0."""
    crop: Optional[str] = None
    """Fuse and keep only this COLMAP-frame box: 'xmin,ymin,zmin,xmax,ymax,zmax', or a partition
    (DATA/partitions or its partitions.json: all regions' bounds; append ':ID' for one region)."""
    block_count: int = 0
    """Initial hash-map capacity in 8^3-voxel blocks; 0 sizes it from the scene (SfM points or
    the depths themselves). The map grows when needed, up to the memory limit."""
    max_memory_fraction: float = 0.8
    """Refuse (before fusing) or stop (while fusing) when the grid would need more than this share
    of the available RAM."""
    consistent_views: int = 3
    """Fuse a pixel's depth only where at least this many of the nearest views see its point at the
    same depth (`export.consistency`: drops the speckles of a 3DGS layer's median depth); 0: no check
    (the paper's form). On city-bench it lifts every method's F1 (stars-gs +0.09 under the paper
    protocol: benchmarks/results/results_city-bench_0_consistency_h100_bd30863.json); points fewer than this many neighbours see are
    dropped too, so thinly seen borders shrink. A rendered run is checked through a scratch archive
    beside the mesh (disk about the size of `stars-gs export views`' output)."""
    consistency_tol: float = 0.01
    """Two depths of a point agree within this share of the depth (0.01: 1 m at 100 m), or within one
    voxel where that is more."""
    consistency_neighbours: int = 8
    """How many nearest views (camera centres) each view's pixels are checked against."""

    def __post_init__(self) -> None:
        for msg in tsdf_param_errors(self):
            raise ValueError(msg)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def tsdf_param_errors(p: TSDFParams) -> list:
    """One-line messages for the out-of-range TSDF options (flag names as on the command line).
    ``voxel_size`` 0 is let through: callers use it for "their default" (`export mesh` refuses it)."""
    checks = [
        (_finite(p.voxel_size) and p.voxel_size >= 0, f"--voxel-size must be a positive length, got {p.voxel_size}"),
        (p.sdf_trunc is None or (_finite(p.sdf_trunc) and p.sdf_trunc > 0),
         f"--sdf-trunc must be a positive distance (or left unset for 4 x --voxel-size), got {p.sdf_trunc}"),
        (p.depth_trunc is None or (_finite(p.depth_trunc) and p.depth_trunc > 0),
         f"--depth-trunc must be a positive distance (or left unset for no limit), got {p.depth_trunc}"),
        (_finite(p.alpha_min) and 0 <= p.alpha_min <= 1, f"--alpha-min must be in [0, 1], got {p.alpha_min}"),
        (_finite(p.weight_threshold) and p.weight_threshold >= 0, f"--weight-threshold must be >= 0, got {p.weight_threshold}"),
        (_finite(p.min_cluster_triangles) and p.min_cluster_triangles >= 0,
         f"--min-cluster-triangles must be >= 0, got {p.min_cluster_triangles}"),
        (_finite(p.keep_largest) and p.keep_largest >= 0, f"--keep-largest must be >= 0 (0 keeps all), got {p.keep_largest}"),
        (_finite(p.block_count) and p.block_count >= 0, f"--block-count must be >= 0 (0 sizes it from the scene), got {p.block_count}"),
        (_finite(p.max_memory_fraction) and 0 < p.max_memory_fraction <= 1,
         f"--max-memory-fraction must be in (0, 1], got {p.max_memory_fraction}"),
    ]
    try:
        from stars_gs_ns.export.consistency import check_consistency

        check_consistency(p.consistent_views, p.consistency_tol, p.consistency_neighbours)
    except ValueError as err:
        checks.append((False, str(err)))
    return [msg for ok, msg in checks if not ok] + [m for m in [o3d_device_error(p.device)] if m]


def o3d_device_error(choice: str) -> Optional[str]:
    """Why --device `choice` cannot fuse here (None when it can): auto, CPU:0, or CUDA:N of an open3d
    build with CUDA that sees GPU N. open3d is imported only for a CUDA device."""
    m = re.fullmatch(r"(cpu|cuda|sycl)(?::(\d+))?", str(choice).strip(), re.IGNORECASE)
    if str(choice) == "auto" or (m and m.group(1).lower() == "cpu" and int(m.group(2) or 0) == 0):
        return None
    if m is None or m.group(1).lower() == "cpu":
        return f"--device {choice!r}: must be auto, CPU:0 or CUDA:N (open3d device for the TSDF fusion)"
    if m.group(1).lower() == "sycl":
        return f"--device {choice}: SYCL is not supported here; use auto, CPU:0 or CUDA:N"
    import open3d as o3d

    n = o3d.core.cuda.device_count() if o3d.core.cuda.is_available() else 0
    if int(m.group(2) or 0) >= n:
        return (f"--device {choice}: this open3d build sees {n} CUDA device(s); use --device auto or CPU:0"
                + ("" if n else " (no CUDA here)"))
    return None


def crop_error(spec: Optional[str], written_later: Iterable[Path] = ()) -> Optional[str]:
    """Why --crop `spec` is unusable (None when it is fine or unset), checked before any work: as
    `parse_crop`, except that a partition in `written_later` (one the command writes itself before it
    fuses) need not exist yet."""
    if not spec:
        return None
    later = {Path(p).resolve() for p in written_later}
    later |= {p / "partitions.json" for p in later}
    path = spec if Path(spec).exists() else spec.partition(":")[0]
    if len(spec.split(",")) != 6 and Path(path).resolve() in later:
        return None
    try:
        parse_crop(spec)
    except (ValueError, OSError) as err:
        return str(err)
    return None


BLOCK_RESOLUTION = 8
BYTES_PER_VOXEL = 4 + 4 + 12  # tsdf, weight, colour (float32)
BLOCK_BYTES = BLOCK_RESOLUTION**3 * BYTES_PER_VOXEL


def truncation(params: TSDFParams) -> float:
    return params.sdf_trunc if params.sdf_trunc is not None else 4.0 * params.voxel_size


def parse_crop(spec: str) -> Tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) of a --crop value: six numbers, or a partition folder/file with optional ':ID'."""
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) == 6:
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            v = None
        if v is not None:
            lo, hi = v[:3], v[3:]
            if not (hi > lo).all():
                raise ValueError(f"--crop {spec}: need xmin<xmax, ymin<ymax, zmin<zmax")
            return lo, hi
    path, _, rid = spec.partition(":") if not Path(spec).exists() else (spec, "", "")
    if not Path(path).exists():
        raise ValueError(f"--crop {spec!r} is neither 'xmin,ymin,zmin,xmax,ymax,zmax' nor an existing partition "
                         "(DATA/partitions[:ID])")
    regions = load_partition(Path(path))["regions"]
    if rid:
        regions = [r for r in regions if str(r["id"]) == rid]
        if not regions:
            raise ValueError(f"--crop {spec}: no region {rid} in {path}")
    lo = np.min([r["bounds"][0] for r in regions], axis=0)
    hi = np.max([r["bounds"][1] for r in regions], axis=0)
    return np.asarray(lo, float), np.asarray(hi, float)


@dataclass
class GridPlan:
    voxel: float
    trunc: float
    lo: np.ndarray
    hi: np.ndarray
    blocks: int
    limit_bytes: int
    allocated_blocks: int = 0
    """Filled in by fuse_views: what the grid really allocated."""

    @property
    def bytes(self) -> int:
        return self.blocks * BLOCK_BYTES

    def describe(self) -> str:
        ext = self.hi - self.lo
        dims = np.ceil(ext / self.voxel).astype(int)
        return (f"TSDF grid: voxel {self.voxel:g}, truncation {self.trunc:g}, bounds "
                f"{ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} ({dims[0]} x {dims[1]} x {dims[2]} voxels if dense), "
                f"~{self.blocks:,} surface blocks of {BLOCK_RESOLUTION}^3, ~{self.bytes / 2**30:.2f} GiB "
                f"(limit {self.limit_bytes / 2**30:.1f} GiB)")


def estimate_surface_blocks(points: np.ndarray, voxel: float, trunc: float) -> int:
    """Blocks a TSDF allocates around the surfaces sampled by `points` [N, 3].

    The surface area is measured by counting occupied cells at a cell size the samples resolve
    (at least 4x their median spacing, so sparse samples do not undercount), then converted
    to blocks: area / edge^2 columns, each (1 + 2 trunc / edge) blocks thick (the truncation band).
    """
    pts = np.asarray(points, np.float64)
    if len(pts) == 0:
        return 0
    if len(pts) > 200_000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
    edge = BLOCK_RESOLUTION * voxel
    spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])) if len(pts) > 1 else edge
    cell = max(edge, 4.0 * spacing)
    cells = len(np.unique(np.floor(pts / cell).astype(np.int64), axis=0))
    return int(np.ceil(cells * (cell / edge) ** 2 * (1.0 + 2.0 * trunc / edge)))


def plan_grid(points: np.ndarray, params: TSDFParams, available_bytes: Optional[int] = None) -> GridPlan:
    """Size the grid from surface samples [N, 3] (COLMAP frame) and refuse what would not fit in RAM."""
    if params.voxel_size <= 0:
        raise ValueError(f"--voxel-size must be > 0, got {params.voxel_size}")
    trunc = truncation(params)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if params.crop:
        lo, hi = parse_crop(params.crop)
        pts = pts[((pts >= lo - trunc) & (pts <= hi + trunc)).all(1)]
    if len(pts) == 0:
        raise ValueError("no surface samples inside the crop box; check --crop against the scene's COLMAP bounds")
    lo, hi = pts.min(0), pts.max(0)
    # x2: SfM points and subsampled depths miss part of what full depth maps reach
    blocks = 2 * estimate_surface_blocks(pts, params.voxel_size, trunc)
    available = psutil.virtual_memory().available if available_bytes is None else available_bytes
    plan = GridPlan(params.voxel_size, trunc, lo, hi, blocks, int(params.max_memory_fraction * available))
    if plan.bytes > plan.limit_bytes:
        raise ValueError(
            f"the TSDF would need ~{plan.bytes / 2**30:.1f} GiB ({blocks:,} blocks at voxel {params.voxel_size:g}) "
            f"but {plan.limit_bytes / 2**30:.1f} GiB may be used; raise --voxel-size (memory falls with its square) "
            "or fuse a part with --crop"
        )
    return plan


def pixels_to_world(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    """World points [..., 3] of pixels (u, v) [...] at camera depth z [...]."""
    z = z.astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    c2w = np.linalg.inv(w2c)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def backproject(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, stride: int = 1) -> np.ndarray:
    """World points [M, 3] of the valid pixels (depth > 0) of a view, every `stride`-th pixel."""
    d = depth[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    return pixels_to_world(u * stride, v * stride, d[v, u], K, w2c)


def crop_depth(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Depth [H, W] with pixels whose surface point falls outside the box [lo, hi] set to 0."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    world = pixels_to_world(u, v, depth, K, w2c)
    inside = ((world >= lo) & (world <= hi)).all(-1)
    return np.where(inside & (depth > 0), depth, 0.0).astype(np.float32)


def colmap_camera_from_ns(c2w_ns: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """World-to-camera [4, 4] (OpenCV axes, COLMAP frame) from a nerfstudio camera-to-world [3, 4].

    Args:
        c2w_ns: [3, 4] nerfstudio (OpenGL axes) pose in the dataparser frame.
        transform: [3, 4] dataparser transform (p_ns = scale * (R p + t)).
        scale: dataparser scale factor.
    """
    c2w = np.eye(4)
    c2w[:3, :] = c2w_ns
    c2w = c2w @ _GL_TO_CV
    c2w[:3, 3] /= scale
    T = np.eye(4)
    T[:3, :] = transform
    c2w_colmap = np.linalg.inv(T) @ c2w
    return np.linalg.inv(c2w_colmap)


def fuse_views(
    views: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    params: TSDFParams,
    device: Optional[str] = None,
    plan: Optional[GridPlan] = None,
):
    """Fuse (depth [H, W] float32, rgb [H, W, 3] float32 in [0, 1], K [3, 3], w2c [4, 4]) views.

    Depths are camera z in the frame of `w2c`; 0 marks an invalid pixel. Views are consumed one at
    a time. `plan` (from :func:`plan_grid`) sizes the hash map and bounds its growth. Returns an
    open3d legacy TriangleMesh (vertex colours), cropped and small clusters removed.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device(resolve_o3d_device(device or params.device))
    trunc = truncation(params)
    blocks = params.block_count or (plan.blocks if plan is not None else 50_000)
    limit = plan.limit_bytes if plan is not None else None
    box = parse_crop(params.crop) if params.crop else None
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=params.voxel_size,
        block_resolution=BLOCK_RESOLUTION,
        block_count=max(int(blocks), 1000),
        device=dev,
    )
    depth_max = float(params.depth_trunc) if params.depth_trunc is not None else 1e9
    n = 0
    for depth, rgb, K, w2c in views:
        if box is not None:
            # samples just outside still shape the surface inside: keep the truncation band
            depth = crop_depth(depth, K, w2c, box[0] - trunc, box[1] + trunc)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32))).to(dev)
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, np.float32))).to(dev)
        intr = o3c.Tensor(np.asarray(K, np.float64))
        extr = o3c.Tensor(np.asarray(w2c, np.float64))
        coords = vbg.compute_unique_block_coordinates(
            depth_img, intr, extr, depth_scale=1.0, depth_max=depth_max, trunc_voxel_multiplier=trunc / params.voxel_size
        )
        vbg.integrate(coords, depth_img, color_img, intr, intr, extr, depth_scale=1.0, depth_max=depth_max,
                      trunc_voxel_multiplier=trunc / params.voxel_size)
        n += 1
        if limit is not None and vbg.hashmap().capacity() * BLOCK_BYTES > limit:
            raise ValueError(
                f"the TSDF grew past {limit / 2**30:.1f} GiB after {n} views ({vbg.hashmap().size():,} blocks); "
                "raise --voxel-size or fuse a part with --crop"
            )
    if n == 0:
        raise ValueError("no views to fuse; check the camera selection")
    if plan is not None:
        plan.allocated_blocks = int(vbg.hashmap().size())
    mesh = vbg.extract_triangle_mesh(weight_threshold=params.weight_threshold).to_legacy()
    if box is not None and len(mesh.vertices):
        mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(box[0], box[1]))
    return remove_small_clusters(mesh, params.min_cluster_triangles, params.keep_largest)


def resolve_o3d_device(choice: str) -> str:
    """'auto' -> 'CUDA:0' if this open3d build has CUDA and sees a GPU, else 'CPU:0'."""
    if choice != "auto":
        return choice
    import open3d as o3d

    return "CUDA:0" if o3d.core.cuda.is_available() else "CPU:0"


def remove_small_clusters(mesh, min_triangles: int, keep_largest: int = 0):
    """Drop connected components with fewer than `min_triangles` triangles and, with `keep_largest` > 0,
    all but that many largest ones (open3d legacy mesh; the 2DGS / CityGaussianV2 post-processing)."""
    if len(mesh.triangles) == 0 or (min_triangles <= 1 and keep_largest <= 0):
        return mesh
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    drop = counts < min_triangles
    if keep_largest > 0 and len(counts) > keep_largest:
        drop[np.argsort(-counts, kind="stable")[keep_largest:]] = True
    mesh.remove_triangles_by_mask(drop[clusters])
    mesh.remove_unreferenced_vertices()
    return mesh


DEPTH_KINDS = ("median", "ray", "expected")


@torch.no_grad()
def model_views(pipeline, params: TSDFParams, transform: np.ndarray, scale: float, split: str = "train",
                downscale: int = 1, stride: int = 1, depth_kind: str = "median", median_threshold: float = 0.5):
    """Yield fusable views of a trained nerfstudio pipeline: depth, colour, K, w2c (COLMAP frame).

    `downscale` renders every view at 1/downscale of its resolution (a TSDF voxel usually spans
    several pixels on the ground, so full resolution mostly costs time); `stride` uses every
    stride-th view only. `depth_kind`: "median" (the centre depth of the Gaussian at the T = 0.5
    crossing, the default), "ray" (where the pixel's ray meets that Gaussian: its plane when it is
    flat; models with their own median, stars-2dgs's surfels, already intersect rays and use it for
    both) or "expected" (the alpha-normalized mean depth of the model's own render).
    """
    if depth_kind not in DEPTH_KINDS:
        raise ValueError(f"depth {depth_kind!r}: choose one of {', '.join(DEPTH_KINDS)}")
    model = pipeline.model
    dataset = pipeline.datamanager.train_dataset if split == "train" else pipeline.datamanager.eval_dataset
    cameras = dataset.cameras
    model.eval()
    for i in tqdm(range(0, len(cameras), max(1, stride)), desc="median depth", unit="view"):
        cam = cameras[i : i + 1].to(model.device)
        if downscale != 1:
            cam.rescale_output_resolution(1.0 / downscale)
        outputs = model.get_outputs_for_camera(cam)
        if depth_kind == "expected":
            median = torch.where(outputs["accumulation"] > 0, outputs["depth"], torch.zeros_like(outputs["depth"]))[..., 0]
        else:
            # a model with its own median (stars-2dgs: the surfels' render_median) uses it
            surface = "ray" if depth_kind == "ray" else "centre"
            get_median = getattr(model, "get_median_depth", None)
            median = (get_median(cam, surface, median_threshold) if get_median is not None
                      else splat_median_depth(model, cam, surface=surface, threshold=median_threshold))[..., 0]
        ok = (outputs["accumulation"][..., 0] >= params.alpha_min) & (median > 0)
        depth = torch.where(ok, median / scale, torch.zeros_like(median)).cpu().numpy()
        rgb = outputs["rgb"].clamp(0, 1).cpu().numpy()
        K = cam.get_intrinsics_matrices()[0].cpu().numpy()
        w2c = colmap_camera_from_ns(cam.camera_to_worlds[0].cpu().numpy(), transform, scale)
        yield depth, rgb, K, w2c
