"""The aerial scene's synthetic SfM model: detections back-projected onto the true surface and
visibility-based tracks (see `synthetic.aerial`, "Sparse model")."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from tqdm import tqdm

from stars_gs_ns.synthetic.aerial_flight import CameraPlan
from stars_gs_ns.synthetic.aerial_params import CANOPY, FACADE, MATERIAL_BITS, METAL
from stars_gs_ns.synthetic.aerial_scene import AerialScene
from stars_gs_ns.synthetic.common import RayScene, build_reconstruction, camera_center, observe_points


def _detect_points(
    scene: RayScene, plan: CameraPlan, width: int, height: int, n_total: int, region: float, rng: np.random.Generator
):
    """"Feature detections": uniformly random pixels of every view, back-projected onto the surface by ray
    casting (front faces within ``|x|, |y| < region``). Point density thus follows image coverage as in
    real SfM (open ground and roofs dense, facades mostly from obliques, more points where views overlap).
    Returns ``(points [N, 3], outward unit normals [N, 3], labels [N], detecting view [N])``."""
    n_per = int(math.ceil(n_total / len(plan.w2cs)))
    Kinv = np.linalg.inv(plan.K)
    pts, nrm, lab, src = [], [], [], []
    for k, w2c in enumerate(plan.w2cs):
        uv = rng.random((n_per, 2)) * np.array([width, height])
        d = np.column_stack([uv, np.ones(n_per)]) @ Kinv.T @ w2c[:, :3]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(camera_center(w2c), d.shape)
        res = scene.cast(o, d)
        t = np.where(res.hit, res.t, 0.0)
        q = o + t[:, None] * d
        n = res.normal / np.maximum(np.linalg.norm(res.normal, axis=1, keepdims=True), 1e-12)
        ok = res.hit & (np.abs(q[:, 0]) < region) & (np.abs(q[:, 1]) < region) & (np.sum(n * d, axis=1) < 0)
        pts.append(q[ok])
        nrm.append(n[ok])
        lab.append(res.label[ok])
        src.append(np.full(int(ok.sum()), k, dtype=np.int64))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(lab), np.concatenate(src)


VIEWPOINT_SIGMA_DEG = 70.0
"""Matching probability falls as exp(-(angle / sigma)^2) with the viewpoint change from the detecting view."""
_DISTINCT = np.full(16, 1.0)
_DISTINCT[CANOPY] = 0.55  # leaves: weak, unstable features
_DISTINCT[FACADE] = 0.8  # repetitive windows
_DISTINCT[METAL] = 0.6


def sparse_model(sc: AerialScene, names: Sequence[str], progress: bool = False):
    """The synthetic SfM model (see the module docstring): ``(pycolmap.Reconstruction, info dict)``."""
    p, plan = sc.params, sc.cameras
    rng = np.random.default_rng([sc.seed, 4])
    region = p.site_size / 2 + 0.15 * p.site_size
    pts, nrm, plab, src = _detect_points(sc.raycaster, plan, p.width, p.height, p.num_points, region, rng)
    pmat = plab & ((1 << MATERIAL_BITS) - 1)
    quality = rng.uniform(0.7, 1.0, len(pts)) * _DISTINCT[pmat]
    centers = np.array([camera_center(w) for w in plan.w2cs])
    to_src = centers[src] - pts
    d_src = np.linalg.norm(to_src, axis=1)
    to_src /= d_src[:, None]
    sig = math.radians(VIEWPOINT_SIGMA_DEG)

    def keep_prob(view: int, cos_view: np.ndarray, dist: np.ndarray) -> np.ndarray:
        # matching survives moderate viewpoint / scale changes relative to the detecting view only
        to_k = (centers[view] - pts) / np.maximum(dist, 1e-9)[:, None]
        ang = np.arccos(np.clip(np.sum(to_k * to_src, axis=1), -1.0, 1.0))
        scale = np.minimum(dist, d_src) / np.maximum(np.maximum(dist, d_src), 1e-9)
        g = np.clip((cos_view - 0.17) / 0.4, 0.0, 1.0)
        return quality * np.sqrt(g) * np.exp(-((ang / sig) ** 2)) * np.sqrt(scale)

    obs = []
    bar = tqdm(plan.w2cs, desc="aerial tracks", unit="view", disable=not progress, leave=False)
    for k, w2c in enumerate(bar):
        obs.append(
            observe_points(
                sc.raycaster, plan.K, w2c, p.width, p.height, pts, nrm, rng,
                view_index=k, keep_prob=keep_prob, pixel_noise_px=p.pixel_noise_px,
                max_view_angle_deg=80.0, depth_tol=(2e-4, 0.02),
            )
        )
    gsd = p.altitude / plan.K[0, 0]
    sigma = p.point_jitter_gsd * gsd
    e = rng.normal(0, sigma, pts.shape)
    en = np.linalg.norm(e, axis=1, keepdims=True)
    e = np.where(en > 3 * sigma, e * (3 * sigma / np.maximum(en, 1e-12)), e)
    colors = sc.shader.albedo(pts, nrm, plab, np.zeros(len(pts))) * sc.shader.light(pts, nrm)[:, None]
    colors = np.clip(np.round(colors * 255), 0, 255).astype(np.uint8)
    rec, valid = build_reconstruction(plan.K, p.width, p.height, plan.w2cs, names, obs, pts + e, colors, min_track=2)
    tracks = np.array([pt.track.length() for pt in rec.points3D.values()], dtype=np.int64)
    info = {
        "num_detections": int(len(pts)),
        "num_points": int(valid.sum()),
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "num_track_ge_5": int((tracks >= 5).sum()),
        "gsd_m": gsd,
        "jitter_sigma_m": sigma,
        "jitter_bound_m": 3 * sigma,
        "pixel_noise_px": p.pixel_noise_px,
        "viewpoint_sigma_deg": VIEWPOINT_SIGMA_DEG,
        "min_track": 2,
    }
    return rec, info
