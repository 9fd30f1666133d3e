"""Mapping between nerfstudio's normalised world frame and the original COLMAP frame.

nerfstudio's COLMAP dataparser re-orients, centres and scales the scene. A point ``p`` of the COLMAP
model ends up in the training frame as::

    p' = s * (T @ [p; 1])          T: 3x4 ("transform"), s: float ("scale")

and ``T`` / ``s`` are written to ``dataparser_transforms.json`` next to the checkpoint as
``{"transform": T (3x4 nested list), "scale": s}``. The functions here invert that mapping so that
Gaussians, depth points or extracted meshes can be compared with the SfM model or ground truth in
COLMAP's (metric, for georeferenced models) frame.

Pure numpy; no nerfstudio import. open3d / trimesh are only touched through the objects passed in.
"""

from __future__ import annotations

import copy
import json
import os
from typing import Any, Tuple, Union

import numpy as np

PathLike = Union[str, os.PathLike]


def _as_3x4(transform: Any) -> np.ndarray:
    T = np.asarray(transform, dtype=np.float64)
    if T.shape == (4, 4):
        T = T[:3, :]
    if T.shape != (3, 4):
        raise ValueError(f"dataparser transform must be 3x4 (or 4x4), got shape {T.shape}")
    return T


def _as_points(points: Any) -> np.ndarray:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must have shape [N, 3], got {P.shape}")
    return P


def load_dataparser_transform(path: PathLike) -> Tuple[np.ndarray, float]:
    """Read ``dataparser_transforms.json`` and return ``(T [3, 4] float64, s float)``."""
    with open(path, "r", encoding="utf-8") as f:
        data = json.load(f)
    if "transform" not in data or "scale" not in data:
        raise ValueError(f"{path} is not a nerfstudio dataparser_transforms.json (needs 'transform' and 'scale')")
    return _as_3x4(data["transform"]), float(data["scale"])


def from_colmap_frame(points: Any, transform: Any, scale: float) -> np.ndarray:
    """COLMAP frame -> nerfstudio frame: ``s * (R p + t)``. ``points`` is [N, 3]; returns float64 [N, 3]."""
    T = _as_3x4(transform)
    P = _as_points(points)
    return float(scale) * (P @ T[:, :3].T + T[:, 3])


def to_colmap_frame(points: Any, transform: Any, scale: float) -> np.ndarray:
    """nerfstudio frame -> COLMAP frame (inverse of :func:`from_colmap_frame`). Returns float64 [N, 3].

    The 3x3 part is inverted with a linear solve, so it need not be a pure rotation.
    """
    T = _as_3x4(transform)
    P = _as_points(points)
    if scale == 0:
        raise ValueError("dataparser scale is 0; the transform cannot be inverted")
    q = P / float(scale) - T[:, 3]
    return np.linalg.solve(T[:, :3], q.T).T


def _linear_part(transform: Any, scale: float, to_colmap: bool) -> np.ndarray:
    T = _as_3x4(transform)
    A = float(scale) * T[:, :3]
    return np.linalg.inv(A) if to_colmap else A


def _map_normals(normals: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Normals transform with the inverse transpose of the linear part; re-normalised."""
    n = normals @ np.linalg.inv(A)  # == (A^-T n^T)^T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def transform_geometry(geometry: Any, transform: Any, scale: float, *, to_colmap: bool = True, inplace: bool = False):
    """Map a mesh / point cloud between frames; returns the transformed geometry (a copy unless ``inplace``).

    Supports ``trimesh.Trimesh`` / ``trimesh.PointCloud``, open3d legacy ``TriangleMesh`` / ``PointCloud``
    and open3d tensor ``o3d.t.geometry.TriangleMesh`` / ``PointCloud``. Vertex (and stored vertex /
    triangle) normals are transformed as normals. ``to_colmap=True`` maps nerfstudio -> COLMAP.
    """
    fwd = to_colmap_frame if to_colmap else from_colmap_frame
    A = _linear_part(transform, scale, to_colmap)
    module = type(geometry).__module__ or ""

    if module.startswith("trimesh"):
        g = geometry if inplace else geometry.copy()
        g.vertices = fwd(np.asarray(g.vertices), transform, scale)
        if np.linalg.det(A) < 0 and hasattr(g, "faces"):
            g.faces = np.asarray(g.faces)[:, ::-1]  # keep outward orientation under a reflection
        return g

    if module.startswith("open3d") and hasattr(geometry, "vertex") and hasattr(geometry, "to_legacy"):
        # open3d tensor geometry (o3d.t.geometry.*): attributes live in TensorMaps.
        import open3d as o3d  # local import: only needed for tensor geometries

        g = geometry if inplace else geometry.clone()
        pos = g.vertex["positions"]
        g.vertex["positions"] = o3d.core.Tensor(fwd(pos.numpy(), transform, scale).astype(pos.numpy().dtype))
        for tm in (g.vertex, getattr(g, "triangle", None)):
            if tm is not None and "normals" in tm:
                nrm = tm["normals"].numpy()
                tm["normals"] = o3d.core.Tensor(_map_normals(nrm.astype(np.float64), A).astype(nrm.dtype))
        return g

    if module.startswith("open3d"):
        # open3d legacy geometry: Vector3dVector views are writable through np.asarray.
        g = geometry if inplace else copy.deepcopy(geometry)
        if hasattr(g, "vertices"):
            pts = np.asarray(g.vertices)
        elif hasattr(g, "points"):
            pts = np.asarray(g.points)
        else:
            raise TypeError(f"unsupported open3d geometry {type(geometry).__name__}")
        pts[:] = fwd(pts, transform, scale)
        for name in ("vertex_normals", "triangle_normals", "normals"):
            if hasattr(g, name) and len(getattr(g, name)) > 0:
                nrm = np.asarray(getattr(g, name))
                nrm[:] = _map_normals(nrm, A)
        if np.linalg.det(A) < 0 and hasattr(g, "triangles"):
            tri = np.asarray(g.triangles)
            tri[:] = tri[:, ::-1].copy()
        return g

    raise TypeError(
        f"unsupported geometry type {type(geometry).__module__}.{type(geometry).__name__}; "
        "pass a trimesh or open3d mesh / point cloud, or transform its vertices with to_colmap_frame"
    )


def mesh_to_colmap_frame(mesh: Any, transform: Any, scale: float, *, inplace: bool = False):
    """Map an open3d / trimesh mesh (or point cloud) from nerfstudio's frame to the COLMAP frame."""
    return transform_geometry(mesh, transform, scale, to_colmap=True, inplace=inplace)


def mesh_from_colmap_frame(mesh: Any, transform: Any, scale: float, *, inplace: bool = False):
    """Map an open3d / trimesh mesh (or point cloud) from the COLMAP frame to nerfstudio's frame."""
    return transform_geometry(mesh, transform, scale, to_colmap=False, inplace=inplace)
