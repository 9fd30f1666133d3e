"""The aerial scene's flight plan: a nadir grid and four oblique passes (see `synthetic.aerial`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from stars_gs_ns.synthetic.aerial_params import AerialParams
from stars_gs_ns.synthetic.common import camera_center, intrinsics, look_at


@dataclass
class CameraPlan:
    K: np.ndarray
    w2cs: List[np.ndarray]
    kinds: List[str]
    targets: np.ndarray  # [N, 3] intended principal-ray ground points
    scale: float


def _grid(range_len: float, spacing: float) -> np.ndarray:
    if range_len <= 1e-6:
        return np.zeros(1)
    n = int(math.ceil(range_len / spacing - 1e-9)) + 1
    return np.linspace(-range_len / 2, range_len / 2, n)


def _camera_grids(p: AerialParams, fx: float, s: float):
    """Grid coordinates of the nadir exposures and the oblique principal-ray targets for spacing scale ``s``."""
    S, H = p.site_size, p.altitude
    Wg, Lg = H * p.width / fx, H * p.height / fx  # nadir footprint across / along track
    xs = _grid(max(S - 1.04 * Lg, 0.0), Lg * (1 - p.forward_overlap) * s)
    ys = _grid(max(S - 1.04 * Wg, 0.0), Wg * (1 - p.side_overlap) * s)
    tilt = math.radians(p.oblique_tilt_deg)
    v = math.atan(0.5 * p.height / fx)
    Lo = H * (math.tan(tilt + v) - math.tan(tilt - v))  # oblique footprint along the view direction
    Wo = H / math.cos(tilt) * p.width / fx  # ... and across it, at the principal point
    R = p.oblique_target_fraction * S
    along = _grid(R, Lo * (1 - p.oblique_overlap[0]) * s)
    across = _grid(R, Wo * (1 - p.oblique_overlap[1]) * s)
    return xs, ys, along, across


def _camera_count(p: AerialParams, fx: float, s: float) -> int:
    xs, ys, along, across = _camera_grids(p, fx, s)
    return len(xs) * len(ys) + 4 * len(along) * len(across)


def _camera_layout(p: AerialParams, fx: float, s: float) -> List[Tuple[str, np.ndarray, np.ndarray]]:
    """(kind, centre, target) of every exposure for grid-spacing scale ``s`` (no jitter), in flight order."""
    H = p.altitude
    xs, ys, along, across = _camera_grids(p, fx, s)
    out = []
    for j, y in enumerate(ys):  # serpentine nadir lines along x
        line = xs if j % 2 == 0 else xs[::-1]
        for x in line:
            out.append(("nadir" if j % 2 == 0 else "nadir_r", np.array([x, y, H]), np.array([x, y, 0.0])))
    tilt = math.radians(p.oblique_tilt_deg)
    passes = (
        ("oblique_px", (1.0, 0.0)),
        ("oblique_nx", (-1.0, 0.0)),
        ("oblique_py", (0.0, 1.0)),
        ("oblique_ny", (0.0, -1.0)),
    )
    for name, dvec in passes:
        dvec = np.array(dvec)
        perp = np.array([-dvec[1], dvec[0]])
        for j, c in enumerate(across):
            line = along if j % 2 == 0 else along[::-1]
            for a in line:
                tgt = a * dvec + c * perp
                ctr = tgt - dvec * H * math.tan(tilt)
                out.append((name, np.array([ctr[0], ctr[1], H]), np.array([tgt[0], tgt[1], 0.0])))
    return out


def plan_cameras(p: AerialParams, rng: np.random.Generator) -> CameraPlan:
    fx = p.width * p.focal_mm / p.sensor_width_mm
    K = intrinsics(fx, fx, p.width / 2.0, p.height / 2.0)
    s = 1.0
    if p.num_views:
        lo, hi = 0.05, 64.0  # count(lo) >= count(hi); find the largest s with count >= num_views
        if _camera_count(p, fx, lo) < p.num_views:
            raise ValueError(f"num_views={p.num_views} is more than this layout can place; raise the overlaps")
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            if _camera_count(p, fx, mid) >= p.num_views:
                lo = mid
            else:
                hi = mid
        s = lo
    layout = _camera_layout(p, fx, s)
    if p.num_views and len(layout) > p.num_views:
        extra = len(layout) - p.num_views
        obl = [i for i, e in enumerate(layout) if e[0].startswith("oblique")]
        pool = obl if len(obl) >= extra + 2 else list(range(len(layout)))
        pos = np.floor(np.linspace(0, len(pool) - 1, extra + 2)[1:-1] + 0.5).astype(int)
        drop = {pool[i] for i in pos}
        assert len(drop) == extra, (len(drop), extra)
        layout = [e for i, e in enumerate(layout) if i not in drop]
    w2cs, kinds, targets = [], [], []
    H = p.altitude
    for kind, ctr, tgt in layout:
        ctr = ctr + np.array([*rng.normal(0, 0.004 * H, 2), rng.normal(0, 0.005 * H)])
        tgt = tgt + np.array([*rng.normal(0, math.tan(math.radians(0.8)) * H, 2), 0.0])
        if kind.startswith("nadir"):
            heading = np.array([1.0, 0.0]) if kind == "nadir" else np.array([-1.0, 0.0])
            yaw = rng.normal(0, math.radians(1.5))
            c, s_ = math.cos(yaw), math.sin(yaw)
            up = np.array([c * heading[0] - s_ * heading[1], s_ * heading[0] + c * heading[1], 0.0])
        else:
            up = np.array([0.0, 0.0, 1.0])
        w2cs.append(look_at(ctr, tgt, up))
        kinds.append("nadir" if kind.startswith("nadir") else kind)
        targets.append(tgt)
    return CameraPlan(K=K, w2cs=w2cs, kinds=kinds, targets=np.array(targets), scale=s)


def view_extent(plan: CameraPlan, p: AerialParams, z_ground: float) -> float:
    """Largest |x| or |y| where an image corner ray meets the plane ``z = z_ground``."""
    Kinv = np.linalg.inv(plan.K)
    corners = np.array([[0, 0, 1], [p.width, 0, 1], [0, p.height, 1], [p.width, p.height, 1.0]]) @ Kinv.T
    m = p.site_size / 2
    for w2c in plan.w2cs:
        d = corners @ w2c[:, :3]
        c = camera_center(w2c)
        t = (z_ground - c[2]) / np.minimum(d[:, 2], -1e-3)
        q = c + t[:, None] * d
        m = max(m, float(np.abs(q[:, :2]).max()))
    return m
