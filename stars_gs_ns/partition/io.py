"""COLMAP sparse model -> :class:`PointSet` / :class:`Views`.

* :func:`load_colmap` reads a binary or text model with pycolmap, or with nerfstudio's COLMAP parser
  where pycolmap is not installed (both give the same result). The model folder is ``model_dir``
  (absolute, or relative to ``data_dir``) or the first of ``sparse/0``, ``colmap/sparse/0``, ``sparse``
  under ``data_dir`` that holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``).
* Views are the registered images sorted by name; ``Views.K`` is the pinhole part
  (fx, fy, cx, cy) of each camera: lens distortion (OPENCV, RADIAL, ... models) is ignored here, so
  ``Views.project`` is approximate for distorted cameras. The observation pixels in the tracks are
  COLMAP's measured keypoints, as stored (distorted image, pixel centres at +0.5).
* Points are sorted by COLMAP ``point3D_id``; the observations of a point (its track, CSR layout) are
  ordered by view index. Observations in unregistered images are dropped.
* The model is validated before it is read (:mod:`stars_gs_ns.partition.colmap_check`): truncated or
  zero-byte ``.bin`` files, cameras with focal length or size <= 0, models with fewer than two
  registered images and an image name registered twice fail at once with one line naming the file.
  Points with NaN / inf coordinates are dropped with a warning that counts them (the rest of the
  model is usable; their observations go with them).
* :func:`filter_by_track` keeps points seen in at least ``tau_track`` views.
* :func:`scene_diagonal` is the length of the axis-aligned bounding-box diagonal.
* :func:`load_partition`, :func:`load_partition_points`: a written partition folder back
  (partitions.json and the per-point arrays of regions/*.npz), for training, export and evaluation;
  :func:`partition_point_features` picks its features of given SfM points (the dataparser's seeds);
  :func:`check_partition_scene` refuses a partition made from another scene's COLMAP model.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
from nerfstudio.data.utils import colmap_parsing_utils as colmap

from stars_gs_ns.partition.colmap_check import (
    check_cameras,
    check_images,
    check_min_images,
    check_model_files,
    check_unique_names,
)
from stars_gs_ns.partition.types import PointSet, Views
from stars_gs_ns.utils.fingerprint import colmap_model_sha256

try:
    import pycolmap
except ImportError:  # e.g. a GPU machine without it: nerfstudio's reader gives the same model
    pycolmap = None

SCHEMA = "stars-gs-partitions"
SCHEMA_VERSION = 1

MODEL_CANDIDATES: Tuple[str, ...] = ("sparse/0", "colmap/sparse/0", "sparse")
_MODEL_FILES = ("cameras", "images", "points3D")


def model_format(folder: Path) -> Optional[str]:
    """'bin' / 'txt' when ``folder`` holds a COLMAP model (cameras, images, points3D), else None.
    Binary wins when both are present, matching nerfstudio's points3D reader."""
    for ext in ("bin", "txt"):
        if all((folder / f"{name}.{ext}").is_file() for name in _MODEL_FILES):
            return ext
    return None


def has_model(folder: Path) -> bool:
    """Does ``folder`` hold a COLMAP model (cameras, images, points3D; .bin or .txt)?"""
    return model_format(folder) is not None


def find_model_dir(data_dir: Path, model_dir: Optional[Path] = None) -> Path:
    """The COLMAP model folder of a scene (see the module docstring); ``ValueError`` when there is none."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(
            f"data folder {data_dir} does not exist, so there is no COLMAP model to read; "
            "pass --data with the scene folder (images/ and sparse/0 or colmap/sparse/0)"
        )
    if model_dir is not None:
        folder = Path(model_dir)
        folder = folder if folder.is_absolute() else data_dir / folder
        if not has_model(folder):
            raise ValueError(
                f"no COLMAP model in {folder}: expected cameras, images and points3D (.bin or .txt) there"
            )
        return folder
    for rel in MODEL_CANDIDATES:
        if has_model(data_dir / rel):
            return data_dir / rel
    raise ValueError(
        f"no COLMAP model found under {data_dir} (tried {', '.join(MODEL_CANDIDATES)}): "
        "expected cameras, images and points3D (.bin or .txt) in one of them; put the model there"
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
        ValueError: no model, a truncated / corrupt / unreadable model, a camera with focal length or
            size <= 0, fewer than two registered images, or no (finite) 3D point.
    """
    folder = find_model_dir(data_dir, model_dir)
    check_model_files(folder)
    if pycolmap is None:
        cams, images, pts = _read_nerfstudio(folder)
    else:
        cams, images, pts = _read_pycolmap(folder)
    if not images:
        raise ValueError(f"the COLMAP model in {folder} has no registered image")
    check_min_images(len(images), folder)
    check_unique_names([im["name"] for im in images], folder)
    _check_used_cameras(cams, images, folder)
    if len(pts[0]) == 0:
        raise ValueError(f"the COLMAP model in {folder} has no 3D points")
    pts = drop_nonfinite_points(*pts, source=folder / "points3D")

    V = len(images)
    K = np.zeros((V, 3, 3))
    w2c = np.tile(np.eye(4), (V, 1, 1))
    width = np.zeros(V, np.int64)
    height = np.zeros(V, np.int64)
    for v, im in enumerate(images):
        fx, fy, cx, cy, width[v], height[v] = cams[im["camera_id"]]
        K[v] = [[fx, 0.0, cx], [0.0, fy, cy], [0, 0, 1]]
        w2c[v, :3, :4] = im["w2c"]
    views = Views(
        names=[im["name"] for im in images],
        image_ids=np.array([im["image_id"] for im in images], np.int64),
        K=K,
        w2c=w2c,
        width=width,
        height=height,
    )
    ids, xyz, rgb = pts

    # Observations, gathered image by image (in view order), then grouped by point (stable sort).
    obs_pid, obs_view, obs_xy = [], [], []
    for v, im in enumerate(images):
        n = len(im["obs_pid"])
        if n == 0:
            continue
        obs_pid.append(im["obs_pid"])
        obs_xy.append(im["obs_xy"])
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


def _check_used_cameras(cams: dict, images: list, folder: Path) -> None:
    """Focal lengths and sizes > 0 for the cameras of the registered images (cams: id -> (fx, fy, cx, cy,
    width, height); text models are not checked by `check_model_files`)."""
    ext = "bin" if (folder / "cameras.bin").is_file() else "txt"
    check_cameras({cid: ("PINHOLE", c[4], c[5], (c[0], c[1])) for cid, c in cams.items()}, folder / f"cameras.{ext}",
                  used={im["camera_id"] for im in images})


def drop_nonfinite_points(ids: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, source: Path = Path("points3D")):
    """(ids [P'], xyz [P', 3], rgb [P', 3]) without the points whose coordinates are NaN / inf, with a
    warning that counts them; ``ValueError`` when none is left."""
    ok = np.isfinite(xyz).all(axis=1)
    bad = int((~ok).sum())
    if bad == 0:
        return ids, xyz, rgb
    if bad == len(ok):
        raise ValueError(f"all {bad} points of {source} have NaN / inf coordinates; re-run COLMAP triangulation")
    warnings.warn(f"{source}: dropped {bad} of {len(ok)} points with NaN / inf coordinates", RuntimeWarning,
                  stacklevel=3)
    return ids[ok], xyz[ok], rgb[ok]


def _read_pycolmap(folder: Path):
    """(cameras: id -> (fx, fy, cx, cy, width, height), registered images sorted by name as dicts
    with name, image_id, camera_id, w2c [3, 4], obs_pid [n], obs_xy [n, 2], points (ids ascending, xyz, rgb))."""
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises its own error types
        raise ValueError(f"could not read the COLMAP model in {folder}: {exc}") from exc
    cams = {cid: (c.focal_length_x, c.focal_length_y, c.principal_point_x, c.principal_point_y, c.width, c.height)
            for cid, c in rec.cameras.items()}
    images = []
    for im in sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name):
        p2d = im.get_observation_points2D()
        n = len(p2d)
        images.append(dict(name=im.name, image_id=im.image_id, camera_id=im.camera_id, w2c=im.cam_from_world().matrix(),
                           obs_pid=np.fromiter((q.point3D_id for q in p2d), np.int64, n),
                           obs_xy=np.array([q.xy for q in p2d], np.float64).reshape(n, 2)))
    pts = sorted(rec.points3D.items())
    ids = np.fromiter((pid for pid, _ in pts), np.int64, len(pts))
    xyz = np.array([p.xyz for _, p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for _, p in pts], np.uint8).reshape(-1, 3)
    return cams, images, (ids, xyz, rgb)


# COLMAP camera models whose first parameter is one focal length for both axes.
_ONE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"}


def _read_nerfstudio(folder: Path):
    """Same as `_read_pycolmap` through nerfstudio's COLMAP parser (every image in a model file
    is registered)."""
    try:
        ext = "." + (model_format(folder) or "txt")  # explicit: read_model would print its guess
        cameras, images_by_id, points = colmap.read_model(str(folder), ext)
    except Exception as exc:  # malformed files raise struct / value errors
        raise ValueError(f"could not read the COLMAP model in {folder}: {exc}") from exc
    cams = {}
    for cid, c in cameras.items():
        p = c.params
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if c.model in _ONE_FOCAL else (p[0], p[1], p[2], p[3])
        cams[cid] = (float(fx), float(fy), float(cx), float(cy), c.width, c.height)
    images = []
    for im in sorted(images_by_id.values(), key=lambda im: im.name):
        seen = np.asarray(im.point3D_ids, np.int64) >= 0
        w2c = np.concatenate([colmap.qvec2rotmat(im.qvec), np.asarray(im.tvec, np.float64)[:, None]], 1)
        images.append(dict(name=im.name, image_id=im.id, camera_id=im.camera_id, w2c=w2c,
                           obs_pid=np.asarray(im.point3D_ids, np.int64)[seen],
                           obs_xy=np.asarray(im.xys, np.float64).reshape(-1, 2)[seen]))
    ids = np.array(sorted(points), np.int64)
    xyz = np.array([points[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([points[i].rgb for i in ids], np.uint8).reshape(-1, 3)
    return cams, images, (ids, xyz, rgb)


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


def check_view_images(images_dir: Path, views: Views) -> None:
    """Each registered image in ``images_dir`` opens and has its camera's size (header only), so the
    masks the partition writes fit the images training will read. Skipped when the folder is absent
    (the partition itself reads no image)."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        return
    files = [images_dir / n for n in views.names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"{len(missing)} of {len(files)} registered images are missing from {images_dir} "
                         f"(e.g. {missing[0].name}); copy them there or remove {images_dir} to partition without images")
    check_images(files, list(zip(views.width.tolist(), views.height.tolist())))


def load_partition(path: Path) -> dict:
    """Read partitions.json, refusing other schemas/versions with the fix in the message."""
    path = Path(path)
    if path.is_dir():
        path = path / "partitions.json"
    doc = json.loads(path.read_text())
    if doc.get("schema") != SCHEMA or doc.get("version") != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema {doc.get('schema')!r} v{doc.get('version')} is not {SCHEMA!r} v{SCHEMA_VERSION}; "
            "re-run `stars-gs partition` to regenerate it"
        )
    return doc


def check_partition_scene(doc: dict, partition: Path, model_dir: Optional[Path], scene: Optional[Path] = None) -> None:
    """One-line ``ValueError`` when the partition ``doc`` (read from ``partition``) was computed from
    another COLMAP model than the one in ``model_dir`` (its fingerprint's ``model_sha256``); nothing to
    check for a partition without a fingerprint or a scene without a model (``model_dir`` None)."""
    want = (doc.get("fingerprint") or {}).get("model_sha256")
    if not want or model_dir is None:
        return
    got = colmap_model_sha256(model_dir)
    if got != want:
        made = f" ({doc['data_dir']})" if doc.get("data_dir") else ""
        raise ValueError(
            f"partition {partition} was made from another scene{made} than the COLMAP model in {model_dir} "
            f"(model sha256 {want[:12]} vs {got[:12]}); pass this scene's partition "
            f"(`stars-gs partition --data {scene or 'SCENE'}`) or the scene the partition was made from")


def scene_model_dir(data_dir: Path) -> Optional[Path]:
    """The COLMAP model folder of a scene (:func:`find_model_dir`), or None when it has none."""
    try:
        return find_model_dir(data_dir)
    except ValueError:
        return None


def load_partition_points(partition_dir: Path) -> Dict[str, np.ndarray]:
    """Per-point arrays of a partition folder, all regions concatenated: point_ids [N], xyz [N, 3]
    (COLMAP frame), normal [N, 3], planarity [N], curvature [N], region [N]."""
    partition_dir = Path(partition_dir)
    if partition_dir.name == "partitions.json":
        partition_dir = partition_dir.parent
    doc = load_partition(partition_dir)
    keys = ("point_ids", "xyz", "normal", "planarity", "curvature")
    parts: Dict[str, list] = {k: [] for k in keys + ("region",)}
    for region in doc["regions"]:
        f = partition_dir / "regions" / f"region_{int(region['id']):03d}.npz"
        if not f.exists():
            raise FileNotFoundError(f"{f} is missing; re-run `stars-gs partition` to regenerate the partition")
        with np.load(f) as z:
            for k in keys:
                parts[k].append(z[k])
        parts["region"].append(np.full(len(parts["xyz"][-1]), int(region["id"])))
    return {k: np.concatenate(v) for k, v in parts.items()}


def load_region_points(partition_dir: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(xyz [N, 3] COLMAP frame, region id [N]) of the points of a partition folder."""
    p = load_partition_points(partition_dir)
    return p["xyz"], p["region"]


def partition_point_features(partition_dir: Path, point_ids: np.ndarray) -> Tuple[Dict[str, np.ndarray], np.ndarray]:
    """A partition's features of the SfM points ``point_ids`` [M], matched by COLMAP point id.

    Returns:
        ("normal" [M, 3] robust normals in the COLMAP frame, "planarity" [M], "curvature" [M]; NaN
        where the partition does not hold the point), hit [M] bool: the points it holds.
    """
    point_ids = np.asarray(point_ids)
    part = load_partition_points(partition_dir)
    rows, hit = _match_ids(part["point_ids"], point_ids)
    shape = {"normal": np.full((len(point_ids), 3), np.nan), "planarity": np.full(len(point_ids), np.nan),
             "curvature": np.full(len(point_ids), np.nan)}
    for name in shape:
        shape[name][hit] = part[name][rows[hit]]
    return shape, hit


def _match_ids(ids: np.ndarray, wanted: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(rows [M] into ``ids`` [N], hit [M] bool): ids[rows[m]] == wanted[m] where hit[m]."""
    order = np.argsort(ids)
    pos = np.clip(np.searchsorted(ids, wanted, sorter=order), 0, len(order) - 1)
    rows = order[pos]
    return rows, ids[rows] == wanted


def partition_diagonal(partition_dir: Path, metadata: dict) -> float:
    """The bounding-box diagonal of all of a partition's points (the whole site, also when training
    one region of it) in the training frame p' = s (R p + t): R from the stars-colmap metadata, s
    fitted on the seed points (metadata points3D_xyz, points3D_ids) the partition also holds."""
    if "points3D_ids" not in metadata or "colmap_to_ns_rotation" not in metadata:
        raise ValueError("the scene diagonal of a partition needs the stars-colmap dataparser (COLMAP point ids)")
    part = load_partition_points(partition_dir)
    seed_ids = np.asarray(metadata["points3D_ids"])
    rows, hit = _match_ids(part["point_ids"], seed_ids)
    if hit.sum() < 2:
        raise ValueError(f"the seed points share fewer than 2 points with the partition {partition_dir}; "
                         "re-run `stars-gs partition` on this scene")
    R = np.asarray(metadata["colmap_to_ns_rotation"], np.float64)
    rotated = part["xyz"] @ R.T
    a, b = rotated[rows[hit]], np.asarray(metadata["points3D_xyz"], np.float64)[hit]
    scale = np.sqrt(((b - b.mean(0)) ** 2).sum() / max(((a - a.mean(0)) ** 2).sum(), 1e-300))
    return float(scale * scene_diagonal(rotated))
