"""Building blocks shared by the synthetic scenes (:mod:`.tiny`, :mod:`.aerial`).

* :func:`look_at`, :func:`intrinsics`, :func:`camera_center`: OpenCV / COLMAP pinhole cameras
  (x right, y down, z forward; world-to-camera ``[R | t]`` as a ``[3, 4]`` array).
* :class:`RayScene`: an open3d ``RaycastingScene`` over one or more triangle-mesh parts, each
  triangle carrying an integer label (surface / material id); casts return depth, label and normal.
* :func:`render_view`: ray-cast rendering of one view with supersampling; colour comes from a
  caller-supplied ``shade(HitBatch) -> [N, 3]`` function (textures, lighting), misses get a
  background colour. COLMAP pixel convention: pixel centres at ``+0.5``.
* :func:`observe_points`: visibility of 3D points in one view (inside the image, facing the camera,
  not occluded according to a ray-cast depth test) with random matching failures and pixel noise:
  the visibility-based "feature tracks" of the synthetic SfM models.
* :func:`build_reconstruction` / :func:`write_reconstruction`: a ``pycolmap.Reconstruction`` with one
  shared PINHOLE camera, images with their 2D observations and 3D points with tracks.
* :func:`write_mesh_ply`, :func:`save_image`: file output helpers (the scene folder itself:
  :mod:`stars_gs_ns.synthetic.scene_dir`).

Everything is deterministic for given inputs (random numbers only come from the ``rng`` passed in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from PIL import Image

try:
    import pycolmap
except ImportError:  # e.g. a GPU machine without it: only writing a scene's COLMAP model needs it
    pycolmap = None

SKY_RGB = np.array([0.62, 0.76, 0.92])


# ---------------------------------------------------------------------------- cameras
def look_at(center: np.ndarray, target: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """World-to-camera ``[R|t]`` (OpenCV / COLMAP: x right, y down, z forward) looking from ``center``
    at ``target``; the image "up" direction is as close to ``up_hint`` as possible."""
    center = np.asarray(center, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - center
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, up_hint)
    right = right / np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
    t = -R @ center
    return np.concatenate([R, t[:, None]], 1)


def camera_center(w2c: np.ndarray) -> np.ndarray:
    """Projection centre (world) of a ``[3, 4]`` world-to-camera matrix."""
    return -(w2c[:, :3].T @ w2c[:, 3])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def project(points: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(uv [N, 2], depth [N])`` of world points (pixel coordinates, COLMAP convention)."""
    pc = points @ w2c[:, :3].T + w2c[:, 3]
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
    return uv, z


def pixel_rays(K: np.ndarray, w2c: np.ndarray, width: int, height: int, ss: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Rays through an ``ss x ss`` grid of samples per pixel, row-major over ``[height*ss, width*ss]``:
    ``(origins [N, 3] (a broadcast view), unit directions [N, 3])`` in world coordinates."""
    jj, ii = np.meshgrid((np.arange(width * ss) + 0.5) / ss, (np.arange(height * ss) + 0.5) / ss)
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], 1)
    dirs_cam = pix @ np.linalg.inv(K).T
    d = dirs_cam @ w2c[:, :3]  # camera -> world rotation is R^T; row-vector form
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(camera_center(w2c), d.shape)
    return o, d


# ---------------------------------------------------------------------------- ray casting
@dataclass
class CastResult:
    t: np.ndarray
    """``[N]`` float64 hit distance along the (unit) ray, ``inf`` on a miss."""
    label: np.ndarray
    """``[N]`` int64 label of the hit triangle, -1 on a miss."""
    normal: np.ndarray
    """``[N, 3]`` float64 geometric normal of the hit triangle (as wound; not flipped to the ray)."""
    triangle: np.ndarray
    """``[N]`` int64 index of the hit triangle in :meth:`RayScene.merged` order, -1 on a miss."""

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


class RayScene:
    """Triangle-mesh parts in one open3d ``RaycastingScene``; every triangle carries an integer label.

    ``parts``: ``(vertices [V, 3], triangles [T, 3], labels)`` with ``labels`` an int (one label for
    the part) or an ``[T]`` array. Parts are added as separate geometries, in order.
    """

    def __init__(self, parts: Sequence[Tuple[np.ndarray, np.ndarray, Union[int, np.ndarray]]]):
        import open3d as o3d

        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        self._parts: List[Tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        labels_by_geom: Dict[int, np.ndarray] = {}
        offsets: Dict[int, int] = {}
        n_tri = 0
        for v, t, lab in parts:
            v = np.asarray(v, dtype=np.float64)
            t = np.asarray(t, dtype=np.int64)
            lab_arr = np.broadcast_to(np.asarray(lab, dtype=np.int64), (len(t),)).copy()
            gid = int(self._rc.add_triangles(v.astype(np.float32), t.astype(np.uint32)))
            labels_by_geom[gid] = lab_arr
            offsets[gid] = n_tri
            n_tri += len(t)
            self._parts.append((v, t, lab_arr))
        n_geom = max(labels_by_geom) + 1 if labels_by_geom else 0
        # flat lookup tables: global triangle index = offset[geometry] + primitive
        self._offset = np.zeros(n_geom + 1, dtype=np.int64)
        for gid, off in offsets.items():
            self._offset[gid] = off
        self._labels = np.zeros(0, np.int64)
        if n_tri:
            self._labels = np.concatenate([labels_by_geom[g] for g in sorted(labels_by_geom)])

    @property
    def num_triangles(self) -> int:
        return len(self._labels)

    def merged(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All parts as one mesh: ``(vertices [V, 3] float64, triangles [T, 3] int64, labels [T] int64)``."""
        vs, ts, ls = [], [], []
        n = 0
        for v, t, lab in self._parts:
            vs.append(v)
            ts.append(t + n)
            ls.append(lab)
            n += len(v)
        if not vs:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
        return np.concatenate(vs), np.concatenate(ts), np.concatenate(ls)

    def _rays(self, origins: np.ndarray, dirs: np.ndarray):
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        return self._o3d.core.Tensor(rays)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> CastResult:
        """First hits of rays ``origins [N, 3] + t dirs [N, 3]`` (``dirs`` should be unit vectors)."""
        ans = self._rc.cast_rays(self._rays(origins, dirs))
        t = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        pid = ans["primitive_ids"].numpy().astype(np.int64)
        tri = np.full(len(t), -1, dtype=np.int64)
        tri[hit] = self._offset[gid[hit]] + pid[hit]
        label = np.full(len(t), -1, dtype=np.int64)
        label[hit] = self._labels[tri[hit]]
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        return CastResult(t=t, label=label, normal=normal, triangle=tri)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: float = float("inf")) -> np.ndarray:
        """``[N]`` bool: does anything intersect the ray segment ``(0, tfar)``?"""
        ans = self._rc.test_occlusions(self._rays(origins, dirs), tfar=float(tfar))
        return ans.numpy().astype(bool)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` unsigned distance of points to the mesh."""
        q = self._o3d.core.Tensor(np.asarray(points, dtype=np.float32))
        return self._rc.compute_distance(q).numpy().astype(np.float64)


# ---------------------------------------------------------------------------- rendering
@dataclass
class HitBatch:
    """Ray hits handed to a shading function (only rays that hit something)."""

    points: np.ndarray
    """``[N, 3]`` world positions."""
    labels: np.ndarray
    """``[N]`` triangle labels."""
    normals: np.ndarray
    """``[N, 3]`` unit geometric normals, flipped to face the camera."""
    dirs: np.ndarray
    """``[N, 3]`` unit ray directions (camera -> surface)."""
    t: np.ndarray
    """``[N]`` distances from the camera."""
    pixel_angle: float
    """Angular size of one sample (radians): the sample footprint on the surface is about
    ``t * pixel_angle / |cos(incidence)|`` (use it to band-limit textures)."""

    def footprint(self, min_cos: float = 0.1) -> np.ndarray:
        cos = np.abs(np.sum(self.normals * self.dirs, axis=1))
        return self.t * self.pixel_angle / np.maximum(cos, min_cos)


ShadeFn = Callable[[HitBatch], np.ndarray]


def render_view(
    scene: RayScene,
    K: np.ndarray,
    w2c: np.ndarray,
    width: int,
    height: int,
    shade: ShadeFn,
    *,
    ss: int = 2,
    background: np.ndarray = SKY_RGB,
) -> Tuple[np.ndarray, float]:
    """Render one view: ``(uint8 image [height, width, 3], fraction of samples that hit geometry)``.

    ``ss x ss`` samples per pixel are averaged (box filter); ``shade`` returns colours in [0, 1].
    """
    o, d = pixel_rays(K, w2c, width, height, ss)
    res = scene.cast(o, d)
    hit = res.hit
    col = np.tile(np.asarray(background, dtype=np.float64), (len(d), 1))
    if hit.any():
        dh = d[hit]
        n = res.normal[hit]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n = np.where((np.sum(n * dh, axis=1) > 0)[:, None], -n, n)
        batch = HitBatch(
            points=o[hit] + res.t[hit, None] * dh,
            labels=res.label[hit],
            normals=n,
            dirs=dh,
            t=res.t[hit],
            pixel_angle=1.0 / (ss * 0.5 * (K[0, 0] + K[1, 1])),
        )
        col[hit] = shade(batch)
    img = col.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    return np.round(img * 255).astype(np.uint8), float(hit.mean())


def save_image(path: Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """PNG or JPEG (by suffix) from a uint8 ``[H, W, 3]`` array; byte-identical for identical input."""
    im = Image.fromarray(image)
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, quality=jpeg_quality, subsampling=0)
    else:
        im.save(path)


# ---------------------------------------------------------------------------- visibility-based tracks
KeepProb = Union[float, Callable[[int, np.ndarray, np.ndarray], np.ndarray]]


def observe_points(
    scene: RayScene,
    K: np.ndarray,
    w2c: np.ndarray,
    width: int,
    height: int,
    points: np.ndarray,
    normals: np.ndarray,
    rng: np.random.Generator,
    *,
    view_index: int = 0,
    keep_prob: KeepProb = 0.9,
    pixel_noise_px: float = 0.3,
    max_view_angle_deg: float = 80.0,
    depth_tol: Tuple[float, float] = (1e-3, 1e-3),
    min_depth: float = 0.1,
) -> Tuple[np.ndarray, np.ndarray]:
    """Which ``points`` (with outward ``normals``) one view observes: ``(point indices [M], noisy uv [M, 2])``.

    A point is visible when it projects inside the image at depth > ``min_depth``, faces the camera
    (angle between normal and the direction to the camera < ``max_view_angle_deg``) and the ray-cast
    depth towards it matches its distance within ``depth_tol[0] * dist + depth_tol[1]`` (not occluded).
    A visible point is "matched" with probability ``keep_prob`` (a float, or a function
    ``(view_index, cos_view_angle [N], dist [N]) -> [N]``). Observations get Gaussian pixel noise
    (clipped to the image). Exactly one ``rng.random(N)`` and one ``rng.normal(size=(N, 2))`` draw per call.
    """
    uv, z = project(points, K, w2c)
    inside = (z > min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    center = camera_center(w2c)
    to_cam = center - points
    dist = np.linalg.norm(to_cam, axis=1)
    cos_view = np.sum(to_cam * normals, axis=1) / dist
    facing = cos_view > math.cos(math.radians(max_view_angle_deg))
    d = -to_cam / dist[:, None]
    t_hit = scene.cast(np.broadcast_to(center, d.shape), d).t
    visible = inside & facing & (np.abs(t_hit - dist) < depth_tol[0] * dist + depth_tol[1])
    p = keep_prob(view_index, cos_view, dist) if callable(keep_prob) else keep_prob
    matched = rng.random(len(points)) < p
    noisy = uv + rng.normal(0, pixel_noise_px, size=uv.shape)
    noisy[:, 0] = np.clip(noisy[:, 0], 0.0, width - 1e-3)
    noisy[:, 1] = np.clip(noisy[:, 1], 0.0, height - 1e-3)
    idx = np.flatnonzero(visible & matched)
    return idx, noisy[idx]


def track_lengths(observations: Sequence[Tuple[np.ndarray, np.ndarray]], num_points: int) -> np.ndarray:
    """``[num_points]`` number of views observing each point."""
    out = np.zeros(num_points, dtype=np.int64)
    for idx, _ in observations:
        np.add.at(out, idx, 1)
    return out


def build_reconstruction(
    K: np.ndarray,
    width: int,
    height: int,
    w2cs: Sequence[np.ndarray],
    names: Sequence[str],
    observations: Sequence[Tuple[np.ndarray, np.ndarray]],
    xyz: np.ndarray,
    colors: np.ndarray,
    *,
    min_track: int = 2,
):
    """A ``pycolmap.Reconstruction``: one PINHOLE camera (id 1), image ``k`` (id ``k + 1``) named
    ``names[k]`` with pose ``w2cs[k]`` and the observations of view ``k`` as its keypoints
    (``observations[k] = (point indices, uv)``), and one 3D point (``xyz``, uint8 ``colors``) per point
    observed by at least ``min_track`` views, added in index order (ids 1, 2, ...), tracks in view order.
    Observations of dropped points are left out of the images. Returns ``(reconstruction, kept [N] bool)``.
    """
    if pycolmap is None:
        raise ModuleNotFoundError("writing the scene's COLMAP model needs pycolmap: pip install pycolmap")
    n = len(xyz)
    valid = track_lengths(observations, n) >= min_track
    rec = pycolmap.Reconstruction()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[fx, fy, cx, cy], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    # per point: list of (image_id, point2D_idx) in view order
    elements: List[List[Tuple[int, int]]] = [[] for _ in range(n)]
    for k, (w2c, (idx, uv)) in enumerate(zip(w2cs, observations)):
        keep = valid[idx]
        kept_idx = idx[keep]
        xy = np.asarray(uv, dtype=np.float64)[keep].reshape(-1, 2)
        for j, i in enumerate(kept_idx.tolist()):
            elements[i].append((k + 1, j))
        image = pycolmap.Image(name=names[k], keypoints=xy, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c))
    for i in np.flatnonzero(valid).tolist():
        track = pycolmap.Track()
        for image_id, j in elements[i]:
            track.add_element(image_id, j)
        rec.add_point3D(xyz[i], track, colors[i])
    rec.update_point_3d_errors()
    return rec, valid


def write_reconstruction(rec, path: Path, text: bool = False) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(path))
    else:
        rec.write(str(path))


# ---------------------------------------------------------------------------- files
def write_mesh_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Binary PLY of a triangle mesh (with triangle normals) through open3d."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)),
    )
    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False)


def write_point_cloud_ply(
    path: Path,
    points: np.ndarray,
    normals: Optional[np.ndarray] = None,
    int_attributes: Optional[Dict[str, np.ndarray]] = None,
) -> None:
    """Binary PLY point cloud (float32 positions / normals, extra int32 per-point properties) through
    open3d's tensor API; ``open3d.io.read_point_cloud`` reads positions and normals back."""
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    if normals is not None:
        pcd.point.normals = o3d.core.Tensor(np.ascontiguousarray(normals, dtype=np.float32))
    for name, values in (int_attributes or {}).items():
        pcd.point[name] = o3d.core.Tensor(np.ascontiguousarray(np.asarray(values, dtype=np.int32).reshape(-1, 1)))
    if not o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"open3d could not write {path}")
