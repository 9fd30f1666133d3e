"""The aerial scene's airborne laser scan, first returns only (see `synthetic.aerial`, "Ground truth")."""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np

from stars_gs_ns.synthetic.aerial_params import AerialParams, MATERIAL_BITS
from stars_gs_ns.synthetic.common import RayScene


def lidar_scan(scene: RayScene, p: AerialParams, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    S = p.site_size
    half = S / 2 + 2.0
    Hl = p.lidar_altitude
    th = math.radians(p.lidar_scan_deg)
    swath_half = Hl * math.tan(th)
    spacing = 2 * swath_half * 0.7
    n_lines = int(math.ceil((2 * half - 2 * swath_half) / spacing - 1e-9)) + 1 if half > swath_half else 1
    ys = np.linspace(-half + swath_half, half - swath_half, n_lines) if n_lines > 1 else np.zeros(1)
    ds = 1.0 / math.sqrt(p.lidar_density)
    s_along = np.arange(-half, half + 1e-9, ds)
    n_ang = int(math.ceil(2 * swath_half / ds)) + 1
    angles = np.linspace(-th, th, n_ang)
    pts, nrms, mats = [], [], []
    for yl in ys:
        S_, A_ = np.meshgrid(s_along, angles, indexing="ij")
        S_ = S_.ravel() + rng.uniform(-0.4, 0.4, S_.size) * ds
        A_ = A_.ravel() + rng.uniform(-0.4, 0.4, A_.size) * (angles[1] - angles[0] if n_ang > 1 else 0.0)
        pitch = rng.normal(0, math.radians(0.3), S_.size)
        z_sensor = Hl + rng.normal(0, 0.05)
        o = np.column_stack([S_, np.full(S_.size, yl), np.full(S_.size, z_sensor)])
        d = np.column_stack([np.sin(pitch), np.sin(A_) * np.cos(pitch), -np.cos(A_) * np.cos(pitch)])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        res = scene.cast(o, d)
        t = res.t + rng.normal(0, p.lidar_noise_m, len(res.t)) if p.lidar_noise_m > 0 else res.t
        q = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
        keep = res.hit & (np.abs(q[:, 0]) <= half) & (np.abs(q[:, 1]) <= half)
        n = res.normal[keep]
        n = np.where((np.sum(n * d[keep], axis=1) > 0)[:, None], -n, n)
        pts.append(q[keep])
        nrms.append(n)
        mats.append(res.label[keep] & ((1 << MATERIAL_BITS) - 1))
    return np.concatenate(pts), np.concatenate(nrms), np.concatenate(mats)
