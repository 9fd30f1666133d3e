"""COLMAP sparse model -> :class:`PointSet` / :class:`Views` (pycolmap; numpy only, no nerfstudio).

* :func:`load_colmap` reads a binary or text model with pycolmap. The model folder is ``model_dir``
  (absolute, or relative to ``data_dir``) or the first of ``sparse/0``, ``colmap/sparse/0``, ``sparse``
  under ``data_dir`` that holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``).
* Views are the registered images sorted by name; ``Views.K`` is the pinhole part
  (fx, fy, cx, cy) of each camera: lens distortion (OPENCV, RADIAL, ... models) is ignored here, so
  ``Views.project`` is approximate for distorted cameras. The observation pixels in the tracks are
  COLMAP's measured keypoints, as stored (distorted image, pixel centres at +0.5).
* Points are sorted by COLMAP ``point3D_id``; the observations of a point (its track, CSR layout) are
  ordered by view index. Observations in unregistered images are dropped.
* :func:`filter_by_track` keeps points seen in at least ``tau_track`` views.
* :func:`scene_diagonal` is the length of the axis-aligned bounding-box diagonal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from stars_gs_ns.partition.types import PointSet, Views

MODEL_CANDIDATES: Tuple[str, ...] = ("sparse/0", "colmap/sparse/0", "sparse")
_MODEL_FILES = ("cameras", "images", "points3D")


def _has_model(folder: Path) -> bool:
    return any(all((folder / f"{name}.{ext}").is_file() for name in _MODEL_FILES) for ext in ("bin", "txt"))


def find_model_dir(data_dir: Path, model_dir: Optional[Path] = None) -> Path:
    """The COLMAP model folder of a scene (see the module docstring); ``ValueError`` when there is none."""
    data_dir = Path(data_dir)
    if model_dir is not None:
        folder = Path(model_dir)
        folder = folder if folder.is_absolute() else data_dir / folder
        if not _has_model(folder):
            raise ValueError(
                f"no COLMAP model in {folder}: expected cameras, images and points3D (.bin or .txt) there"
            )
        return folder
    for rel in MODEL_CANDIDATES:
        if _has_model(data_dir / rel):
            return data_dir / rel
    raise ValueError(
        f"no COLMAP model found under {data_dir} (tried {', '.join(MODEL_CANDIDATES)}): "
        "expected cameras, images and points3D (.bin or .txt); pass model_dir to point at it"
    )


def load_colmap(data_dir: Path, model_dir: Optional[Path] = None) -> Tuple[PointSet, Views]:
    """Read a COLMAP sparse model into ``(PointSet, Views)``.

    Args:
        data_dir: scene folder.
        model_dir: model folder, absolute or relative to ``data_dir``; auto-detected when None.
    Returns:
        ``PointSet`` (xyz float64 [P, 3], rgb uint8 [P, 3], ids int64 [P] ascending, tracks in CSR
        with ``track_views`` indexing ``Views`` and ``track_xy`` the observation pixels) and ``Views``
        (registered images sorted by name).
    Raises:
        ValueError: no model, an unreadable model, no registered image or no 3D point.
    """
    import pycolmap

    folder = find_model_dir(data_dir, model_dir)
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises its own error types
        raise ValueError(f"could not read the COLMAP model in {folder}: {exc}") from exc

    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise ValueError(f"the COLMAP model in {folder} has no registered image")
    if rec.num_points3D() == 0:
        raise ValueError(f"the COLMAP model in {folder} has no 3D points")

    V = len(images)
    K = np.zeros((V, 3, 3))
    w2c = np.tile(np.eye(4), (V, 1, 1))
    width = np.zeros(V, np.int64)
    height = np.zeros(V, np.int64)
    for v, im in enumerate(images):
        cam = rec.cameras[im.camera_id]
        K[v] = [[cam.focal_length_x, 0.0, cam.principal_point_x], [0.0, cam.focal_length_y, cam.principal_point_y], [0, 0, 1]]
        w2c[v, :3, :4] = im.cam_from_world().matrix()
        width[v], height[v] = cam.width, cam.height
    views = Views(
        names=[im.name for im in images],
        image_ids=np.array([im.image_id for im in images], np.int64),
        K=K,
        w2c=w2c,
        width=width,
        height=height,
    )

    pts = sorted(rec.points3D.items())
    ids = np.fromiter((pid for pid, _ in pts), np.int64, len(pts))
    xyz = np.array([p.xyz for _, p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for _, p in pts], np.uint8).reshape(-1, 3)

    # Observations, gathered image by image (in view order), then grouped by point (stable sort).
    obs_pid, obs_view, obs_xy = [], [], []
    for v, im in enumerate(images):
        p2d = im.get_observation_points2D()
        n = len(p2d)
        if n == 0:
            continue
        obs_pid.append(np.fromiter((q.point3D_id for q in p2d), np.int64, n))
        obs_xy.append(np.array([q.xy for q in p2d], np.float64).reshape(n, 2))
        obs_view.append(np.full(n, v, np.int64))
    if obs_pid:
        pid, view, xy = np.concatenate(obs_pid), np.concatenate(obs_view), np.concatenate(obs_xy)
    else:
        pid, view, xy = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    pidx = np.searchsorted(ids, pid)
    known = (pidx < len(ids)) & (ids[np.minimum(pidx, len(ids) - 1)] == pid)
    pidx, view, xy = pidx[known], view[known], xy[known]
    order = np.argsort(pidx, kind="stable")
    offsets = np.zeros(len(ids) + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(pidx, minlength=len(ids)))
    points = PointSet(xyz=xyz, rgb=rgb, ids=ids, track_offsets=offsets, track_views=view[order], track_xy=xy[order])
    return points, views


def filter_by_track(points: PointSet, tau_track: int = 5, min_points: int = 3) -> PointSet:
    """Points observed in at least ``tau_track`` views (``tau_track <= 1`` keeps all).

    Raises ``ValueError`` when fewer than ``min_points`` remain.
    """
    lengths = points.track_length
    keep = lengths >= tau_track
    n = int(keep.sum())
    if n < min_points:
        raise ValueError(
            f"only {n} of {len(points)} SfM points have track length >= tau_track={tau_track} "
            f"(longest track {int(lengths.max()) if len(lengths) else 0}); lower tau_track or use a denser model"
        )
    return points if n == len(points) else subset_points(points, keep)


def subset_points(points: PointSet, mask: np.ndarray) -> PointSet:
    """The points where ``mask`` [P] bool is true, tracks kept (:meth:`PointSet.subset`)."""
    return points.subset(mask)


def scene_diagonal(xyz: np.ndarray, quantile: float = 0.0) -> float:
    """Length of the bounding-box diagonal of ``xyz`` [P, 3]. With ``quantile`` q > 0 the box spans the
    q and 1 - q quantiles per axis (robust to stray points). 0.0 for fewer than two points."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) < 2:
        return 0.0
    if quantile > 0:
        lo, hi = np.quantile(xyz, [quantile, 1.0 - quantile], axis=0)
    else:
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return float(np.linalg.norm(hi - lo))
