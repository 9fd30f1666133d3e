"""Multi-view depth consistency: keep a pixel's depth only where other views see the same surface.

A 3DGS layer's median depth is speckled: some pixels land a metre or more behind (or in front of)
the surface, each where a different Gaussian of the layer crosses T = 0.5, so a speckle seldom agrees
with what the neighbouring views see at the same place. For every pixel of a view, its surface point is
projected into the `neighbours` nearest views (camera centres); the point is consistent with a view
when that view's depth at the projected pixel equals the point's depth in that view within
`rel_tol` of it. Pixels consistent with fewer than `min_views` views are dropped before fusion (the
geometric check of multi-view stereo fusion, applied to rendered depth).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Callable, Iterator, Sequence, Union

import numpy as np

from stars_gs_ns.export.tsdf import pixels_to_world
from stars_gs_ns.export.view_archive import View, camera_centre, read_view, view_entries


FOOTPRINTS = 3.0
"""The tolerance's floor in pixel footprints (depth / focal length): inactive wherever rel_tol is more
(a focal length over 300 pixels at 1 %), e.g. city-bench's 467-pixel views."""


def world_points(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray):
    """Pixel rows, columns [M] and world points [M, 3] of the pixels with depth > 0."""
    v, u = np.nonzero(depth > 0)
    return v, u, pixels_to_world(u, v, depth[v, u], K, w2c)


def agrees(points: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, rel_tol: float,
           abs_tol: float = 0.0):
    """Whether each world point [M, 3] is seen by the view (depth [H, W], K, w2c) at its own depth.

    Returns (seen [M] bool: projects inside the view onto a pixel with depth, agrees [M] bool: and that
    depth is the point's camera z within max(rel_tol x z, abs_tol, FOOTPRINTS pixel footprints at z) of
    it). Nearest pixel, no interpolation: the footprint floor covers what a pixel's width of a slanted
    surface spans in depth, which on coarse images (tens of pixels across) exceeds a 1 % tolerance.
    """
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    u = np.round(K[0, 0] * cam[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * cam[:, 1] / zs + K[1, 2]).astype(np.int64)
    H, W = depth.shape
    seen = front & (u >= 0) & (v >= 0) & (u < W) & (v < H)
    there = np.zeros(len(z))
    there[seen] = depth[v[seen], u[seen]]
    seen &= there > 0
    tol = np.maximum(np.maximum(rel_tol, FOOTPRINTS / K[0, 0]) * z, abs_tol)
    return seen, seen & (np.abs(there - z) <= tol)


def consistent_depth(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, others: Sequence[View],
                     min_views: int, rel_tol: float, abs_tol: float = 0.0) -> np.ndarray:
    """The view's depth [H, W] with 0 where fewer than `min_views` of the `others` views agree."""
    v, u, points = world_points(depth, K, w2c)
    count = np.zeros(len(points), np.int32)
    for other in others:
        count += agrees(points, other[0], other[2], other[3], rel_tol, abs_tol)[1]
    out = np.zeros_like(depth)
    keep = count >= min_views
    out[v[keep], u[keep]] = depth[v[keep], u[keep]]
    return out


def nearest_views(centres: np.ndarray, i: int, n: int) -> np.ndarray:
    """Indices of the `n` camera centres [V, 3] nearest centre i (i itself excluded)."""
    dist = np.linalg.norm(centres - centres[i], axis=1)
    dist[i] = np.inf
    return np.argsort(dist, kind="stable")[: min(n, len(centres) - 1)]


def filter_views(get_view: Callable[[int], View], w2cs: Sequence[np.ndarray], min_views: int, rel_tol: float = 0.01,
                 neighbours: int = 8, cache: int = 32, abs_tol: float = 0.0) -> Iterator[View]:
    """Yield every view (0..len(w2cs)-1) with its inconsistent pixels' depth set to 0. `w2cs`: the
    views' world-to-camera matrices (they pick the neighbours, without decoding a view). `abs_tol`:
    the tolerance's floor (the TSDF voxel when fusing: nearer depths than that fuse alike anyway).

    `get_view(i)` reads view i; at most `cache` decoded views are held at once (neighbours are
    read again when they fell out), so memory stays flat in the number of views.
    """
    check_consistency(min_views, rel_tol, neighbours)
    held: "OrderedDict[int, View]" = OrderedDict()

    def view(i: int) -> View:
        if i in held:
            held.move_to_end(i)
        else:
            held[i] = get_view(i)
            while len(held) > max(cache, neighbours + 1):
                held.popitem(last=False)
        return held[i]

    centres = np.array([camera_centre(np.asarray(w)) for w in w2cs])
    for i in range(len(centres)):
        depth, rgb, K, w2c = view(i)
        others = [view(int(j)) for j in nearest_views(centres, i, neighbours)]
        yield consistent_depth(depth, K, w2c, others, min_views, rel_tol, abs_tol), rgb, K, w2c


def filter_archive(archives: Union[str, Path, Sequence[Union[str, Path]]], min_views: int, rel_tol: float = 0.01,
                   neighbours: int = 8, abs_tol: float = 0.0) -> Iterator[View]:
    """:func:`filter_views` over the views of one or more view archives (`stars-gs export views`),
    checked against each other."""
    if isinstance(archives, (str, Path)):
        archives = [archives]
    pairs = [(a, e) for a in archives for e in view_entries(a)]
    return filter_views(lambda i: read_view(*pairs[i]), [e["w2c"] for _, e in pairs], min_views, rel_tol, neighbours,
                        abs_tol=abs_tol)


def check_consistency(min_views: int, rel_tol: float, neighbours: int) -> None:
    """ValueError naming the flag that is out of range."""
    if isinstance(min_views, bool) or not isinstance(min_views, int) or min_views < 0:
        raise ValueError(f"--consistent-views must be an integer >= 0 (0: no check), got {min_views}")
    if not 0 < rel_tol < 1:
        raise ValueError(f"--consistency-tol must be between 0 and 1 (a share of the depth), got {rel_tol}")
    if isinstance(neighbours, bool) or not isinstance(neighbours, int) or neighbours < max(1, min_views):
        raise ValueError(f"--consistency-neighbours must be an integer >= --consistent-views (and >= 1), "
                         f"got {neighbours}")
