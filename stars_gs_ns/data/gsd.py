"""Ground sample distance (GSD) of an image set: the length one image pixel covers on the surface.

For each view: the median depth (along the optical axis) of the SfM points it observes, divided by
its focal length in pixels; the GSD is the median of that over the views. In COLMAP units (metres
for a georeferenced or metric model), at the resolution of the COLMAP cameras.
"""

from __future__ import annotations

import numpy as np

from stars_gs_ns.partition.types import PointSet, Views


def view_ground_sample_distances(points: PointSet, views: Views) -> np.ndarray:
    """[V] median depth / focal length (pixels, the mean of fx and fy) of each view, over the points it
    observes in front of it; NaN for a view that observes none."""
    out = np.full(len(views.names), np.nan)
    if len(points.track_views) == 0:
        return out
    owner = np.repeat(np.arange(len(points.xyz)), points.track_length)
    v = points.track_views
    R, t = views.w2c[v, :3, :3], views.w2c[v, :3, 3]
    z = np.einsum("tj,tj->t", R[:, 2, :], points.xyz[owner]) + t[:, 2]
    focal = 0.5 * (views.K[:, 0, 0] + views.K[:, 1, 1])
    for view in np.unique(v):
        depths = z[(v == view) & (z > 0)]
        if len(depths):
            out[view] = float(np.median(depths)) / float(focal[view])
    return out


def ground_sample_distance(points: PointSet, views: Views) -> float:
    """The images' GSD: the median over views of :func:`view_ground_sample_distances`. ``ValueError``
    when no view observes a point in front of it."""
    per_view = view_ground_sample_distances(points, views)
    if not np.isfinite(per_view).any():
        raise ValueError("no view observes an SfM point in front of it, so the ground sample distance is unknown; "
                         "pass --voxel-size")
    return float(np.nanmedian(per_view))
