"""A top-down picture of a site mesh: height colours with hill shading, for scenes without ground truth.

With LiDAR, the evaluation's `geometry.png` shows where the mesh is wrong. A real scene has no
reference, and a user still wants to see what came out without opening a 3D viewer. COLMAP's frame
has no "up", so the site frame comes from the mesh itself: an aerial site is much wider than it is
tall, so its smallest principal axis is the vertical. The cameras, which fly above it, pick the sign
(:func:`stars_gs_ns.partition.frame.site_frame`, the same estimate the partition works in).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np
import trimesh

from stars_gs_ns.partition.frame import site_frame  # noqa: F401  (one estimate of "up", shared with the partition)
from stars_gs_ns.utils.atomic import atomic_file

# A preview wider than this adds file size, not information.
_MAX_PIXELS = 1000


def height_grid(points: np.ndarray, axes: np.ndarray, origin: np.ndarray, cell: float
                ) -> Tuple[np.ndarray, Tuple[float, float, float, float]]:
    """Highest point per square cell seen from above (a digital surface model).

    Args:
        points: [M, 3]; axes, origin: from `site_frame`; cell: cell size in the points' units.
    Returns:
        heights [H, W] (NaN where no point falls; row 0 is the smallest second coordinate),
        extent (u0, u1, v0, v1) of the grid in the horizontal site coordinates.
    """
    local = (points - origin) @ axes.T
    u0, v0 = local[:, 0].min(), local[:, 1].min()
    iu = np.floor((local[:, 0] - u0) / cell).astype(np.int64)
    iv = np.floor((local[:, 1] - v0) / cell).astype(np.int64)
    w, h = int(iu.max()) + 1, int(iv.max()) + 1
    grid = np.full(h * w, -np.inf)
    np.maximum.at(grid, iv * w + iu, local[:, 2])
    grid[np.isinf(grid)] = np.nan
    return grid.reshape(h, w), (float(u0), float(u0 + w * cell), float(v0), float(v0 + h * cell))


def hillshade(heights: np.ndarray, cell: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """Lambertian shading of a height grid lit from `azimuth_deg` (clockwise from +v), `altitude_deg` up.

    Args:
        heights: [H, W] (NaN allowed: treated as the lowest height for the gradients).
    Returns:
        [H, W] in [0, 1]; 1 faces the light.
    """
    filled = np.where(np.isfinite(heights), heights, np.nanmin(heights) if np.isfinite(heights).any() else 0.0)
    dv, du = np.gradient(filled, cell)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    light = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    normal = np.stack([-du, -dv, np.ones_like(du)], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return np.clip(normal @ light, 0.0, 1.0)


def _surface_samples(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertices and triangle centroids: a TSDF mesh is dense enough that this leaves no holes at
    the preview's resolution."""
    if len(faces) == 0:
        return vertices
    return np.concatenate([vertices, vertices[faces].mean(1)])


def _median_edge(vertices: np.ndarray, faces: np.ndarray, max_faces: int = 200_000) -> float:
    f = faces[:: max(1, len(faces) // max_faces)]
    return float(np.median(np.linalg.norm(vertices[f] - vertices[np.roll(f, 1, axis=1)], axis=-1)))


@dataclass(frozen=True)
class PreviewFrame:
    """Where "above" is and which heights get the colour scale's ends. Pass one frame to the
    previews of several meshes of one site (e.g. from its SfM points) to make them comparable."""

    axes: np.ndarray
    """[3, 3] rows: two horizontal axes, up (from `site_frame`)."""
    origin: np.ndarray
    """[3]"""
    heights: Tuple[float, float]
    """(low, high) heights above `origin` at the colour scale's ends."""

    @classmethod
    def of_points(cls, points: np.ndarray, cameras: Optional[np.ndarray] = None) -> "PreviewFrame":
        """Frame from `points` [M, 3]; heights between their 2nd and 98th percentiles, so a few
        floaters do not flatten the site's colours."""
        axes, origin = site_frame(points, cameras)
        lo, hi = np.percentile((points - origin) @ axes[2], [2, 98])
        return cls(axes, origin, (float(lo), float(max(hi, lo + 1e-9))))


def write_mesh_preview(mesh_path: Union[str, Path], png: Union[str, Path], cameras: Optional[np.ndarray] = None,
                       title: Optional[str] = None, frame: Optional[PreviewFrame] = None) -> Path:
    """`draw_mesh_preview` of a mesh file (any format trimesh reads)."""
    mesh = trimesh.load(str(mesh_path), process=False, force="mesh")
    return draw_mesh_preview(np.asarray(mesh.vertices), np.asarray(mesh.faces), png, cameras,
                             title, frame=frame, source=str(mesh_path))


def draw_mesh_preview(vertices: np.ndarray, faces: np.ndarray, png: Union[str, Path],
                      cameras: Optional[np.ndarray] = None, title: Optional[str] = None,
                      frame: Optional[PreviewFrame] = None, source: str = "the mesh") -> Path:
    """Draw a mesh from above into `png`, written atomically.

    Args:
        vertices: [V, 3]; faces: [F, 3] int; cameras: [C, 3] centres (they pick "up"), or None.
        frame: site axes and colour range; None: `PreviewFrame.of_points` of this mesh.
    The cell size is the mesh's median edge length (about the TSDF voxel), coarsened so that the
    picture stays under 1000 pixels a side.
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64).reshape(-1, 3)
    if len(vertices) < 3:
        raise ValueError(f"{source} has {len(vertices)} vertices: nothing to draw (was it fused from empty depth?)")
    pts = _surface_samples(vertices, faces)
    frame = frame or PreviewFrame.of_points(pts, cameras)
    local = (pts - frame.origin) @ frame.axes.T
    # a far floater would otherwise shrink the site to a corner of the picture
    lo_uv, hi_uv = np.percentile(local[:, :2], [0.5, 99.5], axis=0)
    margin = 0.05 * (hi_uv - lo_uv)
    inside = np.all((local[:, :2] >= lo_uv - margin) & (local[:, :2] <= hi_uv + margin), axis=1)
    pts, local = pts[inside], local[inside]
    span = float(max(np.ptp(local[:, 0]), np.ptp(local[:, 1]), 1e-9))
    cell = max(_median_edge(vertices, faces) if len(faces) else 0.0, span / _MAX_PIXELS)
    heights, extent = height_grid(pts, frame.axes, frame.origin, cell)
    lo, hi = frame.heights
    rgb = matplotlib.colormaps["terrain"](Normalize(lo, hi)(heights))[..., :3]
    rgb *= (0.35 + 0.65 * hillshade(heights, cell))[..., None]
    rgba = np.concatenate([rgb, np.isfinite(heights)[..., None].astype(float)], -1)

    aspect = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-9)
    fig = Figure(figsize=(9, 1.2 + 8.2 * min(max(aspect, 0.3), 2.0)), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest")
    fig.colorbar(matplotlib.cm.ScalarMappable(Normalize(lo, hi), "terrain"), ax=ax, shrink=0.8,
                 label="height (mesh units)")
    ax.set_aspect("equal")
    ax.set_xlabel("site axis 1")
    ax.set_ylabel("site axis 2")
    ax.set_title((f"{title}\n" if title else "") + f"{len(faces):,} triangles, top-down, cell {cell:.3g}")
    with atomic_file(png) as tmp:
        fig.savefig(tmp, format="png")
    return Path(png)
