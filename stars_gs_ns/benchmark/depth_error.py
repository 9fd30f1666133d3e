"""Per-view geometry error of a cell: its fused depth archive against the exact depth.

Every archived view (the training views the cell's mesh is fused from) is compared with the true
mesh ray cast at the same camera (:func:`stars_gs_ns.benchmark.truth.truth_depth`), over the pixels
whose true surface point lies inside the scored crop (the site polygon and z range) and that have
a depth in both maps. Errors are camera z-depth differences in COLMAP-frame metres, signed
``predicted - true``: positive is *behind* the true surface (seen through it), negative *in front*
(a floater or a thick surface's near side). Normals of both maps come from their depth gradients
(central differences of the back-projected points), so both are smoothed alike.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from stars_gs_ns.evaluation.geometry import crop_points
from stars_gs_ns.export.tsdf import pixels_to_world
from stars_gs_ns.export.view_archive import read_view_archive
from stars_gs_ns.synthetic.common import RayScene
from stars_gs_ns.utils.atomic import atomic_file

FAR_M = 1.0
"""A pixel more than this many metres in front of / behind the truth counts as far off."""

EDGE_JUMP = 0.05
"""Pixels whose true depth jumps by more than this share of itself to a neighbour sit on an
occlusion edge: their depth-gradient normal is undefined, so they are left out of the normal angle."""

PICTURE_CLIP_M = 2.0
"""The error picture's colour range: +-this many metres."""


def pixel_points(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray = np.eye(4)) -> np.ndarray:
    """[H, W, 3] points of a z-depth map through the pixel centres, in the frame `w2c` maps from
    (default: the camera's own)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    return pixels_to_world(u + 0.5, v + 0.5, depth, K, w2c)


def depth_normals(depth: np.ndarray, K: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """([H, W, 3] unit normals, [H, W] defined) of a z-depth map from central differences of its
    back-projected points; defined where the pixel and its four neighbours have depth."""
    P = pixel_points(depth, K)
    n = np.zeros_like(P)
    ok = np.zeros(depth.shape, bool)
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    c = np.cross(du, dv)
    norm = np.linalg.norm(c, axis=-1)
    valid = depth > 0
    inner = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1] & (norm > 0)
    n[1:-1, 1:-1] = c / np.maximum(norm, 1e-30)[..., None]
    ok[1:-1, 1:-1] = inner
    return n, ok


def _edges(depth: np.ndarray) -> np.ndarray:
    """[H, W] bool: pixels on an occlusion edge of `depth` (see :data:`EDGE_JUMP`)."""
    edge = np.zeros(depth.shape, bool)
    jump_u = np.abs(np.diff(depth, axis=1)) > EDGE_JUMP * np.maximum(depth[:, 1:], depth[:, :-1])
    jump_v = np.abs(np.diff(depth, axis=0)) > EDGE_JUMP * np.maximum(depth[1:], depth[:-1])
    edge[:, 1:] |= jump_u
    edge[:, :-1] |= jump_u
    edge[1:] |= jump_v
    edge[:-1] |= jump_v
    return edge


def view_comparison(pred: np.ndarray, true: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                    polygon: Optional[np.ndarray], z_range: Optional[Sequence[float]]) -> Dict[str, np.ndarray]:
    """One view's pixels: ``inside`` [H, W] (true point in the crop), ``both`` [H, W] (also a
    predicted depth), ``error`` [N] signed z error of the ``both`` pixels (row-major order) and
    ``angle`` [M] degrees between the two maps' normals where both are defined off true edges."""
    true = np.asarray(true, np.float64)
    world = pixel_points(true, K, np.asarray(w2c, np.float64)).reshape(-1, 3)
    inside = ((true > 0).reshape(-1) & crop_points(world, polygon, None if z_range is None else tuple(z_range)))
    inside = inside.reshape(true.shape)
    both = inside & (pred > 0)
    error = (pred.astype(np.float64) - true)[both]
    n_pred, ok_pred = depth_normals(pred, K)
    n_true, ok_true = depth_normals(true, K)
    sel = both & ok_pred & ok_true & ~_edges(true)
    cos = np.abs(np.sum(n_pred[sel] * n_true[sel], axis=-1))
    angle = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return dict(inside=inside, both=both, error=error, angle=angle)


def error_stats(errors: np.ndarray, angles: np.ndarray, n_inside: int, taus: Dict[str, float]) -> Dict[str, Optional[float]]:
    """The row's per-view fields from the pooled signed errors [N], normal angles [M] and the
    count of in-crop true pixels: median / p95 |error|, share within each tau (``depth_within_NAME``),
    shares more than :data:`FAR_M` in front / behind, mean normal angle, and the share of in-crop
    pixels that have a predicted depth at all."""
    abs_e = np.abs(errors)
    n = len(errors)

    def share(mask) -> Optional[float]:
        return round(float(np.mean(mask)), 4) if n else None

    out: Dict[str, Optional[float]] = {
        "depth_pixels": int(n),
        "depth_found": round(n / n_inside, 4) if n_inside else None,
        "depth_abs_median": round(float(np.median(abs_e)), 4) if n else None,
        "depth_abs_p95": round(float(np.percentile(abs_e, 95)), 4) if n else None,
    }
    for name, tau in taus.items():
        out[f"depth_within_{name}"] = share(abs_e <= tau)
    out["depth_front_1m"] = share(errors < -FAR_M)
    out["depth_behind_1m"] = share(errors > FAR_M)
    out["depth_normal_deg"] = round(float(np.mean(angles)), 2) if len(angles) else None
    return out


def _picture_score(w2c: np.ndarray, centre_xy: np.ndarray) -> float:
    """Lower is a better picture view: the most nadir camera nearest the site's centre."""
    w2c = np.asarray(w2c, np.float64)
    axis = w2c[2, :3]  # optical axis in world coordinates
    centre = -w2c[:3, :3].T @ w2c[:3, 3]
    return float(axis[2]) * 1e3 + float(np.linalg.norm(centre[:2] - centre_xy))  # axis z -1 for nadir


def archive_errors(archive: Path, rays: RayScene, polygon: Optional[np.ndarray], z_range: Optional[Sequence[float]],
                   taus: Dict[str, float], picture: Optional[Path] = None, title: str = "") -> Dict[str, Optional[float]]:
    """Per-view errors of a view archive against the truth (:func:`error_stats`'s fields, pooled
    over all archived views); with `picture`, the signed error of the most nadir view nearest the
    site's centre is drawn there (:func:`write_error_picture`)."""
    from stars_gs_ns.benchmark.truth import truth_depth

    entries = json.loads((Path(archive) / "views.json").read_text())["views"]
    centre = np.zeros(2) if polygon is None else np.asarray(polygon, float).mean(axis=0)
    pick = int(np.argmin([_picture_score(e["w2c"], centre) for e in entries]))
    errors, angles, n_inside, shown = [], [], 0, None
    for i, (pred, _, K, w2c) in enumerate(read_view_archive(archive)):
        true = truth_depth(rays, K, w2c, (pred.shape[1], pred.shape[0]))
        cmp = view_comparison(pred, true, K, w2c, polygon, z_range)
        errors.append(cmp["error"].astype(np.float32))
        angles.append(cmp["angle"].astype(np.float32))
        n_inside += int(cmp["inside"].sum())
        if i == pick:
            shown = (pred, cmp, f"{i} of {len(entries)}")
    stats = error_stats(np.concatenate(errors), np.concatenate(angles), n_inside, taus)
    if picture is not None and shown is not None:
        pred, cmp, name = shown
        view_stats = error_stats(cmp["error"], cmp["angle"], int(cmp["inside"].sum()), {})
        write_error_picture(picture, pred.shape, cmp, f"{title}  view {name}", view_stats)
    return stats


def write_error_picture(path: Path, shape: Tuple[int, int], cmp: Dict[str, np.ndarray], title: str,
                        stats: Dict[str, Optional[float]]) -> Path:
    """The signed depth error of one view (diverging map clipped at +-:data:`PICTURE_CLIP_M`; red
    behind the truth, blue in front; grey: no predicted depth; black: outside the crop), atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    signed = np.full(shape, np.nan)
    signed[cmp["both"]] = cmp["error"]
    missing = cmp["inside"] & ~cmp["both"]
    H, W = shape
    fig = Figure(figsize=(2.0 + 7.0 * W / max(H, W), 1.4 + 7.0 * H / max(H, W)), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(np.zeros(shape), cmap=ListedColormap(["#1a1a1a"]), interpolation="nearest")  # outside the crop
    ax.imshow(np.where(missing, 1.0, np.nan), cmap=ListedColormap(["#9e9e9e"]), vmin=0, vmax=1, interpolation="nearest")
    im = ax.imshow(signed, cmap="RdBu_r", vmin=-PICTURE_CLIP_M, vmax=PICTURE_CLIP_M, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax, orientation="horizontal", extend="both", fraction=0.05, pad=0.03)
    cb.set_label("depth error (m): red = behind the true surface, blue = in front")
    ax.legend(handles=[Patch(color="#9e9e9e", label="no depth"), Patch(color="#1a1a1a", label="outside the crop")],
              loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_axis_off()

    def f(v, fmt):
        return "-" if v is None else fmt.format(v)

    ax.set_title(f"{title}\nmedian |err| {f(stats['depth_abs_median'], '{:.3f}')} m   p95 "
                 f"{f(stats['depth_abs_p95'], '{:.2f}')} m   > 1 m in front {f(stats['depth_front_1m'], '{:.3f}')}   "
                 f"> 1 m behind {f(stats['depth_behind_1m'], '{:.3f}')}   normals {f(stats['depth_normal_deg'], '{:.1f}')} deg",
                 fontsize=9)
    with atomic_file(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)
