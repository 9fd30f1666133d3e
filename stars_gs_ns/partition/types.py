"""Data passed between the partition stages (numpy only; no nerfstudio)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np


@dataclass
class PointSet:
    """SfM points in the COLMAP frame with their tracks (CSR layout).

    xyz [P, 3] float64; rgb [P, 3] uint8; ids [P] int64 COLMAP point ids;
    track_offsets [P + 1] int64: observations of point p are rows track_offsets[p]:track_offsets[p+1]
    of track_views [T] int64 (index into Views, not the COLMAP image id) and track_xy [T, 2] float64
    (pixel coordinates of the observation).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    ids: np.ndarray
    track_offsets: np.ndarray
    track_views: np.ndarray
    track_xy: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def track_length(self) -> np.ndarray:
        return np.diff(self.track_offsets)

    def observation_rows(self, index: np.ndarray) -> np.ndarray:
        """Track rows [T'] (into track_views / track_xy) of the points `index` [N], in that order."""
        index = np.asarray(index, np.int64)
        lengths = self.track_length[index]
        starts = np.zeros(len(index), np.int64)
        starts[1:] = np.cumsum(lengths)[:-1]
        return np.arange(int(lengths.sum()), dtype=np.int64) + np.repeat(self.track_offsets[index] - starts, lengths)

    def subset(self, mask: np.ndarray) -> "PointSet":
        """Points where `mask` [P] bool is true, tracks kept."""
        idx = np.flatnonzero(mask)
        offsets = np.concatenate([[0], np.cumsum(self.track_length[idx])]).astype(np.int64)
        rows = self.observation_rows(idx)
        return PointSet(self.xyz[idx], self.rgb[idx], self.ids[idx], offsets, self.track_views[rows], self.track_xy[rows])


@dataclass
class Views:
    """Registered images: names [V] (file names relative to images/), image_ids [V] COLMAP ids,
    K [V, 3, 3], w2c [V, 4, 4] world-to-camera (OpenCV axes, COLMAP frame), width [V], height [V]."""

    names: List[str]
    image_ids: np.ndarray
    K: np.ndarray
    w2c: np.ndarray
    width: np.ndarray
    height: np.ndarray

    def __len__(self) -> int:
        return len(self.names)

    @property
    def centers(self) -> np.ndarray:
        """Camera centres [V, 3] in the world frame."""
        R, t = self.w2c[:, :3, :3], self.w2c[:, :3, 3]
        return -np.einsum("vji,vj->vi", R, t)

    def project(self, v: int, xyz: np.ndarray) -> tuple:
        """Pixel coordinates [N, 2] and depths [N] of world points in view v (pinhole)."""
        cam = xyz @ self.w2c[v, :3, :3].T + self.w2c[v, :3, 3]
        z = cam[:, 2]
        uv = cam[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
        uv = uv @ self.K[v, :2, :2].T + self.K[v, :2, 2]
        return uv, z


@dataclass
class Features:
    """Per-point joint features. All [P] unless noted.

    planarity (l2 - l3)/l1, curvature l3/(l1 + l2 + l3), linearity (l1 - l2)/l1, sphericity l3/l1,
    e3 [P, 3] eigenvector of the smallest eigenvalue, normal [P, 3] the robust normal N_P,
    view_normal [P, 3] the fused multi-view normal N_view, lab [P, 3] CIELab colour,
    neighbours [P] number of neighbours used (within r_max).
    """

    planarity: np.ndarray
    curvature: np.ndarray
    linearity: np.ndarray
    sphericity: np.ndarray
    e3: np.ndarray
    normal: np.ndarray
    view_normal: np.ndarray
    lab: np.ndarray
    neighbours: np.ndarray
    meta: Dict[str, object] = field(default_factory=dict)


@dataclass
class Region:
    """One region of a partition: indices into the PointSet, plus what training needs."""

    rid: int
    point_index: np.ndarray
    normal: np.ndarray
    bounds: np.ndarray  # [2, 3] min/max corner
    views: List[int] = field(default_factory=list)
    neighbours: List[int] = field(default_factory=list)
    seed_index: Optional[int] = None
