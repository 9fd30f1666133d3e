"""Joint per-point features for structure-aware partitioning (numpy / scipy only; no nerfstudio).

Step 2 of docs/method.md's chain: for every SfM point

* **Local shape** from the covariance of its neighbourhood: the ``k`` nearest points (the point itself
  included) that lie within ``r_max`` (default ``0.005 * scene diagonal``). With eigenvalues
  l1 >= l2 >= l3 (clipped at 0): planarity (l2 - l3) / l1, curvature l3 / (l1 + l2 + l3),
  linearity (l1 - l2) / l1, sphericity l3 / l1 (each denominator + eps), and e3 the eigenvector of l3.
* **Robust normal** N_P: multi-view normals (:mod:`stars_gs_ns.partition.normals`) fused with the
  projection weights into N_view, then blended with the sign-fixed e3 by planarity
  (:func:`~stars_gs_ns.partition.normals.fuse_normals`).
* **Colour** in CIELab (:func:`rgb_to_lab`).

Sparse neighbourhoods: density floor and fallback
-------------------------------------------------
``r_max = 0.005 * scene diagonal`` (the paper's value) assumes a dense cloud. Sparse SfM clouds are
much sparser than that scale: after the track filter, on the real ``caliterra`` model (23,757 points,
diagonal 18.1 m, r_max 9 cm) the median point has 13 neighbours inside r_max, 5.6 % have fewer than
3 and only 29 % have the full k = 20; on the synthetic ``small`` scene (3,575 points, diagonal 178 m,
r_max 0.89 m) the median is 2, 51 % have fewer than 3 and none has 20. Small neighbourhoods give poor
shape: against the true surface normals of ``small``, e3 from 3-4 neighbours is off by 12.5 deg
(median), from 5-9 by 5.6 deg, whereas the 20 nearest give 0.8 deg; with 3 points l3 = 0 exactly, so
every such point looks like a perfect plane (curvature 0). Two rules, both on by default in
:func:`joint_features`:

1. **Density floor** (``density_quantile = 0.75``): the radius is
   ``max(r_max, Q_0.75(distance to the k-th nearest neighbour))``, i.e. never smaller than the radius
   holding k points for three points in four. On a cloud dense at the 0.005-diagonal scale this leaves
   r_max unchanged; on sparse clouds the radius still cuts the neighbourhoods of isolated points and
   structure borders, which is what the limit is for. Radius used: caliterra 0.16 m (0.0089 diagonal;
   median 20 neighbours, 1.1 % with fewer than 3); ``small`` 4.2 m (0.0236 diagonal; 2.0 %). e3 error
   against the true normals of ``small`` (median / p90 / mean, deg): 0.8 / 2.2 / 2.6, against
   3.4 / 28.2 / 10.1 for the bare r_max with a 3-neighbour rule and 0.8 / 2.7 / 3.2 for plain kNN; on a
   5x denser ``small`` (17,758 points): 1.7 / 3.6 / 2.6 against 3.4 / 11.4 / 5.9 and 1.5 / 3.4 / 2.5.
   ``density_quantile=None`` keeps the bare radius.
2. **Fallback** for a point with fewer than ``min_neighbours`` (default 5, itself included) inside the
   radius: ``fallback="knn"`` (default) uses its k nearest neighbours without the radius limit, i.e. the
   shape at the scale the cloud is sampled at there; ``fallback="isotropic"`` marks it structureless
   (planarity = linearity = 0, curvature = 1/3, sphericity = 1, e3 = N_view), so its robust normal is
   the view normal alone. With the density floor few points fall back (2-3 %) and both give the same
   N_P errors; with the bare r_max on ``small`` (51 % below 3 neighbours) ``isotropic`` gives 9.7 deg
   median N_P error against 6.6 for ``knn`` (view-direction prior).

``Features.neighbours`` is the count inside the radius used (itself included); ``meta`` records
``r_max_nominal`` (the 0.005-diagonal value or the one passed), ``r_max`` (the radius used) and
``n_fallback`` (points the fallback rule was applied to).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np
from scipy.spatial import cKDTree

from stars_gs_ns.partition.io import scene_diagonal
from stars_gs_ns.partition.normals import fuse_normals, view_direction_normals, view_normals
from stars_gs_ns.partition.types import Features, PointSet, Views

FALLBACKS = ("knn", "isotropic")
_CHUNK = 65536  # points per covariance / eigh batch (memory ~ chunk * k * 3 * 8 bytes per array)
DENSITY_QUANTILE = 0.75
"""The density floor's default quantile (module docstring)."""
_DENSITY_SAMPLE = 65536  # points whose k-th neighbour distance sets the density floor (all below this)


# ---------------------------------------------------------------------------- neighbourhoods
def neighbourhoods(
    xyz: np.ndarray,
    k: int = 20,
    r_max: Optional[float] = None,
    min_neighbours: int = 5,
    fallback: str = "knn",
    density_quantile: Optional[float] = None,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Optional[float]]:
    """Radius-limited kNN: the ``k`` nearest points (itself included) within the radius.

    Args:
        xyz: [P, 3] points.
        k: neighbours per point, clipped to P.
        r_max: radius limit; None for plain kNN.
        min_neighbours: points with fewer neighbours inside the radius follow ``fallback``.
        fallback: ``"knn"`` keeps all k nearest for them; ``"isotropic"`` keeps only those inside.
        density_quantile: q in (0, 1] raises the radius to at least the q-quantile over points of the
            distance to the k-th nearest neighbour (the density floor); None keeps ``r_max``.
    Returns:
        idx [P, k] int64 neighbour indices (nearest first), used [P, k] bool (neighbours that enter the
        covariance), count [P] int64 neighbours inside the radius, fell_back [P] bool, and the radius
        used (None for plain kNN).
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"unknown fallback {fallback!r}; choose one of {', '.join(FALLBACKS)}")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    k = max(1, min(int(k), n))
    if n == 0:
        e = np.zeros((0, k), np.int64)
        return e, e.astype(bool), np.zeros(0, np.int64), np.zeros(0, bool), r_max
    tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)
    if r_max is None:
        _, idx = tree.query(xyz, k=k, workers=-1)
        idx = idx.reshape(n, k).astype(np.int64)
        return idx, np.ones((n, k), bool), np.full(n, k, np.int64), np.zeros(n, bool), None
    r_max = float(r_max)
    if density_quantile is not None:
        # k-th neighbour distances of every point, or of an evenly strided sample of 65,536+ points
        step = max(1, n // _DENSITY_SAMPLE)
        dk = tree.query(xyz[::step], k=k, workers=-1)[0].reshape(-1, k)[:, -1]
        # just above the quantile: it is the distance of some neighbour pair, which must not be in or out
        # by rounding (a rotated copy of the model would otherwise get other neighbourhoods)
        r_max = max(r_max, float(np.quantile(dk, float(density_quantile))) * (1.0 + 1e-9))
    # the k nearest within r_max are the k nearest, filtered by distance; a bounded query prunes more
    dist, idx = tree.query(xyz, k=k, distance_upper_bound=r_max, workers=-1)
    dist, idx = dist.reshape(n, k), idx.reshape(n, k).astype(np.int64)
    inside = np.isfinite(dist)
    inside[:, 0] = True  # the point itself (always at distance 0)
    idx = np.where(inside, idx, np.arange(n)[:, None])  # unused slots point at the point itself
    count = inside.sum(axis=1).astype(np.int64)
    fell_back = count < min(int(min_neighbours), k)
    used = inside
    if fallback == "knn" and fell_back.any():
        rows = np.flatnonzero(fell_back)
        idx[rows] = tree.query(xyz[rows], k=k, workers=-1)[1].reshape(-1, k)
        used[rows] = True
    return idx, used, count, fell_back, r_max


def _eigen(xyz: np.ndarray, idx: np.ndarray, used: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Eigenvalues [P, 3] (ascending, clipped at 0) and eigenvectors [P, 3, 3] (columns) of the
    covariance of each point's used neighbours."""
    n = len(xyz)
    evals = np.zeros((n, 3))
    evecs = np.zeros((n, 3, 3))
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        w = used[s:e].astype(np.float64)[:, :, None]  # [c, k, 1]
        nb = (xyz[idx[s:e]] - xyz[s:e, None, :]) * w  # relative to the point: no cancellation far from 0
        cnt = w.sum(axis=1)  # [c, 1]
        mean = nb.sum(axis=1) / cnt
        c = (nb - mean[:, None, :]) * w
        cov = np.matmul(c.transpose(0, 2, 1), c) / cnt[:, :, None]
        ev, V = np.linalg.eigh(cov)
        evals[s:e], evecs[s:e] = ev.clip(min=0.0), V
    return evals, evecs


def shape_features(evals: np.ndarray, eps: float = 1e-12) -> Dict[str, np.ndarray]:
    """planarity, curvature, linearity, sphericity [P] from eigenvalues [P, 3] in ascending order."""
    l3, l2, l1 = evals[:, 0], evals[:, 1], evals[:, 2]
    return dict(
        planarity=(l2 - l3) / (l1 + eps),
        curvature=l3 / (l1 + l2 + l3 + eps),
        linearity=(l1 - l2) / (l1 + eps),
        sphericity=l3 / (l1 + eps),
    )


def local_shape(
    xyz: np.ndarray,
    k: int = 20,
    r_max: Optional[float] = None,
    min_neighbours: int = 5,
    fallback: str = "knn",
    eps: float = 1e-12,
    density_quantile: Optional[float] = None,
) -> Dict[str, np.ndarray]:
    """Radius-limited covariance features (the core of :func:`covariance_features` / :func:`joint_features`).

    Returns a dict of [P] arrays ``planarity``, ``curvature``, ``linearity``, ``sphericity``,
    ``neighbours`` (count inside the radius), ``fell_back`` (bool) and ``e3`` [P, 3], ``eigenvalues``
    [P, 3] (l1, l2, l3: descending), and ``radius`` (the radius used, see :func:`neighbourhoods`). Points that fell back with ``fallback="isotropic"`` get the isotropic
    values (0, 1/3, 0, 1) and e3 from whatever neighbours they have (callers replace it).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    # Work in a spatially coherent order (kd-tree leaf order): queries and gathers hit the cache.
    perm = cKDTree(xyz, balanced_tree=False, compact_nodes=False).indices if len(xyz) > _CHUNK else np.arange(len(xyz))
    xs = xyz[perm]
    idx, used, count, fell_back, radius = neighbourhoods(xs, k, r_max, min_neighbours, fallback, density_quantile)
    evals_s, evecs_s = _eigen(xs, idx, used)
    evals, evecs = np.empty_like(evals_s), np.empty_like(evecs_s)
    evals[perm], evecs[perm] = evals_s, evecs_s
    count_s, fb_s = count, fell_back
    count, fell_back = np.empty_like(count_s), np.empty_like(fb_s)
    count[perm], fell_back[perm] = count_s, fb_s
    out = shape_features(evals, eps)
    if fallback == "isotropic" and fell_back.any():
        for key, val in (("planarity", 0.0), ("curvature", 1.0 / 3.0), ("linearity", 0.0), ("sphericity", 1.0)):
            out[key][fell_back] = val
    out.update(e3=evecs[:, :, 0].copy(), eigenvalues=evals[:, ::-1].copy(), neighbours=count, fell_back=fell_back)
    out["radius"] = radius
    return out


def covariance_features(
    points: np.ndarray, k: int = 20, eps: float = 1e-12, r_max: Optional[float] = None, min_neighbours: int = 5,
    density_quantile: Optional[float] = None,
) -> Dict[str, np.ndarray]:
    """Eigen-features of each point's k-neighbourhood (optionally limited to ``r_max``, with the ``knn``
    fallback of the module docstring).

    Args:
        points: [P, 3] float array.
        k: neighbours per point (the point itself included), clipped to P.
        r_max: radius limit; None (default) for plain kNN.
        density_quantile: the density floor of the radius (module docstring); None: the bare r_max.
    Returns:
        dict of [P] arrays `planarity` (l2 - l3) / l1, `curvature` l3 / (l1 + l2 + l3),
        `linearity` (l1 - l2) / l1, `sphericity` l3 / l1, and `normal` [P, 3] (the eigenvector of
        the smallest eigenvalue), with eigenvalues l1 >= l2 >= l3 of the neighbourhood covariance.
        Fewer than 3 points give zeros and +z normals.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = points.shape[0]
    if n < 3:
        zeros = np.zeros(n)
        normal = np.tile([0.0, 0.0, 1.0], (n, 1))
        return dict(planarity=zeros, curvature=zeros, linearity=zeros, sphericity=zeros, normal=normal)
    f = local_shape(points, k=k, r_max=r_max, min_neighbours=min_neighbours, fallback="knn", eps=eps,
                    density_quantile=density_quantile)
    return dict(
        planarity=f["planarity"],
        curvature=f["curvature"],
        linearity=f["linearity"],
        sphericity=f["sphericity"],
        normal=f["e3"],
    )


# ---------------------------------------------------------------------------- colour
# sRGB primaries / D65 white (IEC 61966-2-1): linear sRGB -> CIE XYZ.
_SRGB_TO_XYZ = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
_D65_WHITE = _SRGB_TO_XYZ.sum(axis=1)  # XYZ of RGB = (1, 1, 1): (0.95047, 1.0, 1.08883)


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIELab (D65) of sRGB colours, in numpy (no opencv).

    Args:
        rgb: [..., 3] uint8 (0..255) or float in [0, 1].
    Returns:
        [..., 3] float64 (L in [0, 100], a, b): sRGB decoding (linear below 0.04045, else
        ((c + 0.055) / 1.055)^2.4), XYZ with the sRGB/D65 matrix, Lab with the D65 white of that matrix
        (so greys have a = b = 0 exactly) and the CIE f(t) (cube root above (6/29)^3, linear below).
    """
    rgb = np.asarray(rgb)
    c = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else np.asarray(rgb, np.float64)
    c = np.clip(c, 0.0, 1.0)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = lin @ _SRGB_TO_XYZ.T / _D65_WHITE
    d = 6.0 / 29.0
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], axis=-1)


# ---------------------------------------------------------------------------- joint features
def joint_features(
    points: PointSet,
    views: Views,
    k: int = 20,
    r_max: Optional[float] = None,
    normal_source: str = "view-direction",
    delta: float = 1.0,
    images_dir: Optional[Union[str, Path]] = None,
    cache_dir: Optional[Union[str, Path]] = None,
    min_neighbours: int = 5,
    fallback: str = "knn",
    r_max_factor: float = 0.005,
    density_quantile: Optional[float] = DENSITY_QUANTILE,
    device: Optional[str] = None,
) -> Features:
    """Joint features of every point (shape, robust normal, Lab colour).

    Args:
        points, views: from :func:`stars_gs_ns.partition.io.load_colmap` (usually track-filtered).
        k: neighbours per point (itself included).
        r_max: nominal neighbourhood radius; default ``r_max_factor * scene_diagonal(points.xyz)``
            (the bounding-box diagonal of the points given). The radius used is raised to the density
            floor unless ``density_quantile`` is None (module docstring).
        normal_source: ``"view-direction"``, ``"normal-maps:DIR"`` or ``"depth-anything-v2:CHECKPOINT"``
            (see :func:`stars_gs_ns.partition.normals.view_normals`).
        delta: pixels added to the distance from the principal point in the view weights.
        images_dir, cache_dir, device: for the depth-anything-v2 source.
        min_neighbours, fallback, density_quantile: the sparse-neighbourhood rules of the module docstring.
    Returns:
        :class:`Features`; ``meta`` holds ``diagonal``, ``r_max_nominal``, ``r_max`` (used), ``k``, ``n_fallback``, ``fallback``,
        ``neighbours_median``, ``normal_source``, ``n_obs``, ``n_obs_invalid`` (prior normals missing at
        an observation, replaced by the view direction) and ``n_no_view`` (points without any observation:
        N_view = 0, N_P = e3).
    """
    xyz = np.asarray(points.xyz, dtype=np.float64)
    diagonal = scene_diagonal(xyz)
    if r_max is None:
        r_max = r_max_factor * diagonal
    shape = local_shape(
        xyz, k=k, r_max=r_max, min_neighbours=min_neighbours, fallback=fallback, density_quantile=density_quantile
    )

    obs_n, valid = view_normals(points, views, normal_source, images_dir=images_dir, cache_dir=cache_dir, device=device)
    n_invalid = int((~valid).sum())
    if n_invalid:
        obs_n = obs_n.copy()
        obs_n[~valid] = view_direction_normals(points, views)[~valid]
    pp = views.K[points.track_views, :2, 2] if len(points.track_views) else np.zeros((0, 2))
    e3 = shape["e3"]
    fell_back = shape["fell_back"]
    n_view, n_p = fuse_normals(obs_n, points.track_xy, pp, points.track_offsets, e3, shape["planarity"], delta)
    if fallback == "isotropic" and fell_back.any():
        # structureless points: e3 := N_view (planarity 0, so N_P = N_view already)
        e3 = e3.copy()
        sel = fell_back & (np.linalg.norm(n_view, axis=1) > 0)
        e3[sel] = n_view[sel]

    meta: Dict[str, object] = dict(
        diagonal=diagonal,
        r_max_nominal=float(r_max),
        r_max=float(shape["radius"]) if shape["radius"] is not None else float(r_max),
        r_max_factor=r_max_factor,
        density_quantile=density_quantile,
        k=int(k),
        min_neighbours=int(min_neighbours),
        fallback=fallback,
        n_fallback=int(fell_back.sum()),
        neighbours_median=float(np.median(shape["neighbours"])) if len(xyz) else 0.0,
        normal_source=normal_source,
        n_obs=int(len(valid)),
        n_obs_invalid=n_invalid,
        n_no_view=int((points.track_length == 0).sum()),
        delta=float(delta),
    )
    return Features(
        planarity=shape["planarity"],
        curvature=shape["curvature"],
        linearity=shape["linearity"],
        sphericity=shape["sphericity"],
        e3=e3,
        normal=n_p,
        view_normal=n_view,
        lab=rgb_to_lab(points.rgb),
        neighbours=shape["neighbours"],
        meta=meta,
    )
