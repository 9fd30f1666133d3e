"""Local shape features of a point cloud from k-nearest-neighbour covariances (numpy only)."""

from __future__ import annotations

from typing import Dict

import numpy as np
from scipy.spatial import cKDTree


def covariance_features(points: np.ndarray, k: int = 20, eps: float = 1e-12) -> Dict[str, np.ndarray]:
    """Eigen-features of each point's k-neighbourhood.

    Args:
        points: [P, 3] float array.
        k: neighbours per point (the point itself included), clipped to P.
    Returns:
        dict of [P] arrays `planarity` (l2 - l3) / l1, `curvature` l3 / (l1 + l2 + l3),
        `linearity` (l1 - l2) / l1, `sphericity` l3 / l1, and `normal` [P, 3] (the eigenvector of
        the smallest eigenvalue), with eigenvalues l1 >= l2 >= l3 of the neighbourhood covariance.
        Fewer than 3 points give zeros and +z normals.
    """
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    if n < 3:
        zeros = np.zeros(n)
        normal = np.tile([0.0, 0.0, 1.0], (n, 1))
        return dict(planarity=zeros, curvature=zeros, linearity=zeros, sphericity=zeros, normal=normal)
    k = min(k, n)
    _, idx = cKDTree(points).query(points, k=k)
    nbrs = points[idx]  # [P, k, 3]
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", centred, centred) / k
    evals, evecs = np.linalg.eigh(cov)  # ascending
    l3, l2, l1 = evals[:, 0].clip(min=0), evals[:, 1].clip(min=0), evals[:, 2].clip(min=0)
    return dict(
        planarity=(l2 - l3) / (l1 + eps),
        curvature=l3 / (l1 + l2 + l3 + eps),
        linearity=(l1 - l2) / (l1 + eps),
        sphericity=l3 / (l1 + eps),
        normal=evecs[:, :, 0],
    )
