"""The site frame: where "up" is in a COLMAP model (numpy only).

A COLMAP model is in an arbitrary frame unless it was georeferenced, but the partition needs a
vertical (its XY seed columns, beta_z, the roof "up" test, the band radius and the grid baseline
work on horizontal coordinates), and so do the top-down pictures. An aerial site is much wider
than it is tall, so its thinnest principal axis is the vertical; the cameras, which fly above it,
pick the sign. :func:`site_frame` gives these axes; :class:`SiteFrame` maps points, directions and
cameras between the COLMAP frame and the site frame ``p_site = R (p_colmap - origin)``.

The estimate is a function of the geometry alone (rotation-equivariant): rotating the model by Q
rotates the axes by Q, so a rotated copy of a model has the same site coordinates and hence the same
partition. For that, the outlier trimming uses a percentile box in the principal frame of the points
(not in the input's axes), and the first horizontal axis takes the sign that makes the points'
third moment along it positive.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Tuple

import numpy as np

from stars_gs_ns.partition.types import PointSet, Views


def _principal_axes(points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(eigenvectors [3, 3] as columns, eigenvalues ascending; centroid [3]) of points [M, 3]."""
    origin = points.mean(0)
    _, vecs = np.linalg.eigh(np.cov((points - origin).T))
    return vecs, origin


def _core(points: np.ndarray, passes: int = 2) -> np.ndarray:
    """Points [M', 3] inside the 1st-99th percentile box of their own principal frame (re-fitted
    ``passes`` times): SfM outliers and mesh floaters would otherwise tilt the axes."""
    core = points
    for _ in range(passes):
        vecs, origin = _principal_axes(core)
        local = (points - origin) @ vecs
        lo, hi = np.percentile(local, [1, 99], axis=0)
        inside = np.all((local >= lo) & (local <= hi), axis=1)
        if inside.sum() < 3:
            break
        core = points[inside]
    return core


def site_frame(points: np.ndarray, cameras: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Orthonormal site axes from the points' principal axes: two horizontal axes and "up".

    Args:
        points: [M, 3] surface or SfM points (M >= 3).
        cameras: [C, 3] camera centres, or None. Up points towards their mean; without them its
            sign is arbitrary.
    Returns:
        axes [3, 3] (rows: first horizontal axis (the longest extent), second horizontal axis, up;
        right-handed), origin [3] (the centroid of the trimmed points, see :func:`_core`).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    core = _core(points)
    core = core if len(core) >= 3 else points
    vecs, origin = _principal_axes(core)
    # eigh sorts eigenvalues ascending: the last two eigenvectors span the ground, the first is up
    up, e1 = vecs[:, 0], vecs[:, 2]
    if cameras is not None and len(cameras) and float((np.asarray(cameras).mean(0) - origin) @ up) < 0:
        up = -up
    if float((((core - origin) @ e1) ** 3).sum()) < 0:  # a sign from the geometry, not from eigh
        e1 = -e1
    return np.stack([e1, np.cross(up, e1), up]), origin


@dataclass(frozen=True)
class SiteFrame:
    """``p_site = rotation @ (p_colmap - origin)``; rotation [3, 3] rows: two horizontal axes and up,
    in COLMAP coordinates. ``method``: how it was found ("cameras" or "colmap": COLMAP's own axes)."""

    rotation: np.ndarray
    origin: np.ndarray
    method: str = "cameras"

    @classmethod
    def identity(cls) -> "SiteFrame":
        """COLMAP's own axes (z up), e.g. for a georeferenced model."""
        return cls(np.eye(3), np.zeros(3), "colmap")

    @classmethod
    def estimate(cls, points: np.ndarray, cameras: Optional[np.ndarray]) -> "SiteFrame":
        """:func:`site_frame` of points [M, 3] with the cameras [C, 3] on the "up" side."""
        axes, origin = site_frame(points, cameras)
        return cls(axes, origin, "cameras")

    @property
    def up(self) -> np.ndarray:
        """[3] the vertical in COLMAP coordinates."""
        return self.rotation[2]

    def to_site(self, xyz: np.ndarray) -> np.ndarray:
        """[N, 3] COLMAP points -> site coordinates."""
        return (np.asarray(xyz, np.float64) - self.origin) @ self.rotation.T

    def to_colmap(self, xyz: np.ndarray) -> np.ndarray:
        """[N, 3] site coordinates -> COLMAP points."""
        return np.asarray(xyz, np.float64) @ self.rotation + self.origin

    def directions_to_site(self, d: np.ndarray) -> np.ndarray:
        """[N, 3] COLMAP directions (normals) -> site frame."""
        return np.asarray(d, np.float64) @ self.rotation.T

    def directions_to_colmap(self, d: np.ndarray) -> np.ndarray:
        """[N, 3] site-frame directions -> COLMAP frame."""
        return np.asarray(d, np.float64) @ self.rotation

    def points_to_site(self, points: PointSet) -> PointSet:
        """The PointSet with xyz in site coordinates (ids, colours, tracks unchanged)."""
        return replace(points, xyz=self.to_site(points.xyz))

    def views_to_site(self, views: Views) -> Views:
        """The Views with world-to-camera matrices [V, 4, 4] taking site coordinates (same pixels)."""
        colmap_from_site = np.eye(4)
        colmap_from_site[:3, :3] = self.rotation.T
        colmap_from_site[:3, 3] = self.origin
        return replace(views, w2c=views.w2c @ colmap_from_site)

    def to_dict(self) -> dict:
        """JSON form (partitions.json ``site_frame``)."""
        return {"rotation": self.rotation.tolist(), "origin": self.origin.tolist(), "up": self.up.tolist(),
                "method": self.method, "convention": "p_site = rotation @ (p_colmap - origin); rows: axis 1, axis 2, up"}

    @classmethod
    def from_dict(cls, doc: Optional[dict]) -> "SiteFrame":
        """Inverse of :meth:`to_dict`; None (a partitions.json without the field) -> :meth:`identity`."""
        if not doc:
            return cls.identity()
        return cls(np.asarray(doc["rotation"], np.float64), np.asarray(doc["origin"], np.float64),
                   str(doc.get("method", "cameras")))
