"""How the aerial scene is rendered: procedural albedo per material under a fixed sun, with cast
shadows (see `synthetic.aerial`)."""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from stars_gs_ns.synthetic.aerial_layout import Road
from stars_gs_ns.synthetic.aerial_params import (
    CANOPY, CONCRETE, FACADE, GRASS, MATERIAL_BITS, METAL, PAVEMENT, ROAD, ROOF_DOME, ROOF_FLAT, ROOF_TILE,
    SOIL, TRUNK)
from stars_gs_ns.synthetic.aerial_terrain import fbm, lod
from stars_gs_ns.synthetic.common import HitBatch, RayScene


SUN = np.array([math.cos(math.radians(50)) * math.cos(math.radians(-35)),
                math.cos(math.radians(50)) * math.sin(math.radians(-35)),
                math.sin(math.radians(50))])
AMBIENT = 0.42

_BASE = np.zeros((16, 3))
_AMP1 = np.zeros((16, 3))
_AMP2 = np.zeros((16, 3))
for _m, _b, _a1, _a2 in (
    (GRASS, (0.30, 0.42, 0.18), (0.16, 0.18, 0.08), (0.10, 0.06, 0.03)),
    (SOIL, (0.52, 0.42, 0.30), (0.20, 0.16, 0.12), (0.08, 0.08, 0.08)),
    (ROAD, (0.27, 0.27, 0.28), (0.10, 0.10, 0.10), (0.05, 0.05, 0.04)),
    (PAVEMENT, (0.63, 0.61, 0.57), (0.14, 0.14, 0.13), (0.05, 0.05, 0.06)),
    (ROOF_FLAT, (0.55, 0.53, 0.50), (0.18, 0.17, 0.16), (0.06, 0.05, 0.05)),
    (ROOF_TILE, (0.60, 0.31, 0.21), (0.14, 0.09, 0.07), (0.08, 0.06, 0.04)),
    (FACADE, (0.80, 0.74, 0.64), (0.12, 0.11, 0.10), (0.06, 0.05, 0.05)),
    (ROOF_DOME, (0.36, 0.58, 0.50), (0.12, 0.14, 0.12), (0.07, 0.08, 0.06)),
    (CANOPY, (0.19, 0.34, 0.13), (0.18, 0.24, 0.10), (0.08, 0.10, 0.04)),
    (TRUNK, (0.36, 0.26, 0.17), (0.10, 0.08, 0.06), (0.04, 0.04, 0.03)),
    (METAL, (0.52, 0.54, 0.57), (0.08, 0.08, 0.08), (0.04, 0.04, 0.04)),
    (CONCRETE, (0.68, 0.67, 0.64), (0.14, 0.14, 0.13), (0.05, 0.05, 0.05)),
):
    _BASE[_m], _AMP1[_m], _AMP2[_m] = _b, _a1, _a2
# how strongly the per-object colour tint applies (buildings vary a lot, infrastructure little)
_TINT = np.full(16, 0.3)
_TINT[[FACADE, ROOF_FLAT, ROOF_TILE]] = 1.0
_TINT[CANOPY] = 0.6
_OCT1 = (0.06, 0.15, 0.4, 1.1, 3.0)
_OCT2 = (0.3, 2.0, 8.0, 25.0)


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _line_dist(x: np.ndarray, period: float) -> np.ndarray:
    """Distance (in periods) to the nearest grid line ``x = k * period``."""
    f = _frac(x / period)
    return np.minimum(f, 1 - f)


class AerialShader:
    """Procedural albedo (per material, world coordinates) x fixed sun (Lambert + ambient, cast shadows)."""

    def __init__(self, scene: Optional[RayScene], roads: Sequence[Road], seed: int, shadows: bool = True):
        self.scene = scene
        self.roads = list(roads)
        self.seed = int(seed) * 101 + 5
        self.shadows = shadows and scene is not None
        rng = np.random.default_rng([seed, 99])
        self.tints = 1.0 + 0.3 * (rng.random((1 << 12, 3)) - 0.5)
        self.tints[0] = 1.0
        # a few roof-tile palettes (terracotta, brown, slate grey) chosen per building
        self.tile_pal = np.array([[0.60, 0.31, 0.21], [0.45, 0.30, 0.22], [0.38, 0.39, 0.42], [0.66, 0.40, 0.26]])
        self.tile_idx = rng.integers(0, len(self.tile_pal), 1 << 12)

    def albedo(self, pts: np.ndarray, geo_n: np.ndarray, lab: np.ndarray, fp: np.ndarray) -> np.ndarray:
        mat = lab & ((1 << MATERIAL_BITS) - 1)
        inst = (lab >> MATERIAL_BITS) & ((1 << 12) - 1)
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        # orientation-independent surface parametrisation (a, b)
        nz = np.abs(geo_n[:, 2])
        flip = np.where(geo_n[:, 0] + 1e-7 * geo_n[:, 1] < 0, -1.0, 1.0)
        th = np.column_stack([-geo_n[:, 1] * flip, geo_n[:, 0] * flip])
        th /= np.maximum(np.linalg.norm(th, axis=1, keepdims=True), 1e-9)
        u = x * th[:, 0] + y * th[:, 1]
        horiz = nz >= 0.55
        a = np.where(horiz, x, u)
        b = np.where(horiz, y, z)
        n1 = fbm(a, b, fp, _OCT1, self.seed)
        n2 = fbm(a + 311.0, b - 127.0, fp, _OCT2, self.seed + 50)
        base = _BASE[mat].copy()
        tiles = mat == ROOF_TILE
        if tiles.any():
            base[tiles] = self.tile_pal[self.tile_idx[inst[tiles]]]
        tint = 1.0 + (self.tints[inst] - 1.0) * _TINT[mat][:, None]
        col = base * tint + _AMP1[mat] * n1[:, None] + _AMP2[mat] * n2[:, None]
        self._patterns(col, mat, x, y, z, u, fp, n1)
        return np.clip(col, 0.0, 1.0)

    def _patterns(self, col, mat, x, y, z, u, fp, n1) -> None:
        def blend(mask, target, strength):
            col[mask] = col[mask] * (1 - strength[:, None]) + np.asarray(target) * strength[:, None]

        m = mat == ROAD
        if m.any():
            xr, yr, f = x[m], y[m], fp[m]
            paint = np.zeros(m.sum())
            roads_x = [r for r in self.roads if r.axis == "x"]
            roads_y = [r for r in self.roads if r.axis == "y"]
            for r in self.roads:
                off, along = (xr - r.c, yr) if r.axis == "x" else (yr - r.c, xr)
                inr = np.abs(off) < r.width / 2
                others = roads_y if r.axis == "x" else roads_x
                cross_d = np.min([np.abs(along - o.c) for o in others], axis=0) if others else np.full(len(off), 1e9)
                in_cross = cross_d < others[0].width / 2 if others else np.zeros(len(off), bool)
                centre = (np.abs(off) < 0.08) & (_frac(along / 6.0) < 0.5)
                edge = np.abs(np.abs(off) - (r.width / 2 - 0.35)) < 0.07
                lane = (centre | edge) & inr & ~in_cross
                hw = others[0].width / 2 if others else 0
                zebra = inr & (cross_d > hw + 0.8) & (cross_d < hw + 3.8)
                zebra &= (np.abs(off) < r.width / 2 - 0.3) & (_frac(off / 1.0) < 0.5)
                paint = np.maximum(paint, np.where(lane, lod(0.15, f), 0.0))
                paint = np.maximum(paint, np.where(zebra, lod(0.5, f), 0.0))
            paint = np.maximum(paint, 0.0)
            idx = np.flatnonzero(m)
            sel = paint > 0
            blend(idx[sel], (0.88, 0.88, 0.84), 0.9 * paint[sel])
        m = mat == PAVEMENT
        if m.any():
            j = (_line_dist(x[m], 1.2) < 0.025) | (_line_dist(y[m], 1.2) < 0.025)
            s = np.where(j, 0.5 * lod(0.06, fp[m]), 0.0)
            blend(np.flatnonzero(m), (0.35, 0.35, 0.34), s)
        m = mat == ROOF_FLAT
        if m.any():
            seam = (_line_dist(x[m], 4.0) < 0.02) | (_line_dist(y[m], 4.0) < 0.02)
            blend(np.flatnonzero(m), (0.35, 0.34, 0.33), np.where(seam, 0.6 * lod(0.16, fp[m]), 0.0))
        m = mat == ROOF_TILE
        if m.any():
            row = np.floor(z[m] / 0.22)
            col_ = _frac(u[m] / 0.32 + 0.5 * (row % 2))
            gap = (_frac(z[m] / 0.22) < 0.22) | (col_ < 0.1)
            shade_row = 0.08 * (row % 3 == 0)
            s = np.where(gap, 0.45 * lod(0.05, fp[m]), 0.0) + shade_row * lod(0.22, fp[m])
            blend(np.flatnonzero(m), (0.15, 0.08, 0.06), np.clip(s, 0, 1))
        m = mat == FACADE
        if m.any():
            fz = _frac(z[m] / 3.2)
            fu = _frac(u[m] / 2.6)
            win = (fz > 0.33) & (fz < 0.85) & (fu > 0.2) & (fu < 0.72)
            glass = np.column_stack([0.20 + 0.10 * n1[m], 0.26 + 0.10 * n1[m], 0.33 + 0.12 * n1[m]])
            s = np.where(win, lod(0.9, fp[m]), 0.0)
            idx = np.flatnonzero(m)
            col[idx] = col[idx] * (1 - s[:, None]) + glass * s[:, None]
            band = np.abs(fz - 0.02) < 0.03
            blend(idx, (0.55, 0.52, 0.48), np.where(band, 0.6 * lod(0.1, fp[m]), 0.0))
        m = mat == ROOF_DOME
        if m.any():
            rib = (_frac(u[m] / 1.4) < 0.08) | (_frac(z[m] / 1.1) < 0.07)
            blend(np.flatnonzero(m), (0.22, 0.38, 0.33), np.where(rib, 0.7 * lod(0.1, fp[m]), 0.0))
        m = mat == CONCRETE
        if m.any():
            jt = _frac((x[m] + u[m]) / 1.5) < 0.03
            blend(np.flatnonzero(m), (0.45, 0.45, 0.44), np.where(jt, 0.5 * lod(0.05, fp[m]), 0.0))

    def light(self, pts: np.ndarray, n_view: np.ndarray) -> np.ndarray:
        """``[N]`` irradiance factor for normals facing the viewer."""
        ndl = n_view @ SUN
        lit = ndl > 0
        if self.shadows and lit.any():
            q = pts[lit] + 0.03 * n_view[lit] + 0.02 * SUN
            occ = self.scene.occluded(q, np.broadcast_to(SUN, q.shape))
            tmp = np.ones(lit.sum())
            tmp[occ] = 0.0
            vis = np.zeros(len(pts))
            vis[lit] = tmp
        else:
            vis = lit.astype(np.float64)
        return AMBIENT + (1 - AMBIENT) * np.maximum(ndl, 0.0) * vis

    def __call__(self, h: HitBatch) -> np.ndarray:
        fp = h.footprint()
        return np.clip(self.albedo(h.points, h.normals, h.labels, fp) * self.light(h.points, h.normals)[:, None], 0, 1)
