"""Band-limited value noise, the terrain heightfield and the triangle-mesh builder of the aerial scene
(see `synthetic.aerial`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


def _hash2(i: np.ndarray, j: np.ndarray, seed: int) -> np.ndarray:
    h = (i * 73856093) ^ (j * 19349663) ^ (seed * 83492791)
    h = h ^ (h >> 13)
    h = h * 0x5BD1E995
    h = h ^ (h >> 15)
    return h & 0xFFFF


_TABLE = np.random.default_rng(20240611).random(1 << 16)


def value_noise2(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit feature size (vectorised, deterministic)."""
    fa, fb = np.floor(a), np.floor(b)
    ia, ib = fa.astype(np.int64), fb.astype(np.int64)
    u, v = a - fa, b - fb
    u = u * u * (3 - 2 * u)
    v = v * v * (3 - 2 * v)
    n00 = _TABLE[_hash2(ia, ib, seed)]
    n10 = _TABLE[_hash2(ia + 1, ib, seed)]
    n01 = _TABLE[_hash2(ia, ib + 1, seed)]
    n11 = _TABLE[_hash2(ia + 1, ib + 1, seed)]
    x0 = n00 + (n10 - n00) * u
    x1 = n01 + (n11 - n01) * u
    return x0 + (x1 - x0) * v


def value_noise3(p: np.ndarray, seed: int) -> np.ndarray:
    """3D value noise in [0, 1] (used for canopy shapes; few points)."""
    f = np.floor(p)
    i = f.astype(np.int64)
    w = p - f
    w = w * w * (3 - 2 * w)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = _hash2(i[:, 0] + dx, _hash2(i[:, 1] + dy, i[:, 2] + dz, seed), seed + 1)
                wx = w[:, 0] if dx else 1 - w[:, 0]
                wy = w[:, 1] if dy else 1 - w[:, 1]
                wt = wx * wy * (w[:, 2] if dz else 1 - w[:, 2])
                out += wt * _TABLE[h]
    return out


def fbm(a: np.ndarray, b: np.ndarray, footprint: np.ndarray, wavelengths: Sequence[float], seed: int) -> np.ndarray:
    """Band-limited fractal value noise, roughly zero-mean in [-0.5, 0.5]: octaves finer than ~2 samples
    of ``footprint`` (m) fade out, so distant surfaces show the local mean instead of aliasing."""
    out = np.zeros(len(a))
    total = 0.0
    for k, lam in enumerate(wavelengths):
        amp = lam ** 0.35
        total += amp
        w = np.clip((lam / np.maximum(footprint, 1e-6) - 1.5) / 1.5, 0.0, 1.0)
        if not w.any():
            continue
        m = w > 0
        n = value_noise2(a[m] / lam + 17.3 * k, b[m] / lam - 9.1 * k, seed + k)
        out[m] += amp * w[m] * (n - 0.5)
    return out / total * 2.0


def lod(feature: float, footprint: np.ndarray) -> np.ndarray:
    """Visibility weight of a pattern with feature size ``feature`` (m): 1 when well resolved, 0 when sub-sample."""
    return np.clip(feature / np.maximum(footprint, 1e-6) - 0.5, 0.0, 1.0)


@dataclass
class Terrain:
    amplitude: float
    waves: np.ndarray  # [K, 4]: amplitude, kx, ky, phase

    @staticmethod
    def random(rng: np.random.Generator, site: float, amplitude: float) -> "Terrain":
        k = 3
        lam = rng.uniform(0.7, 2.0, size=k) * site
        ang = rng.uniform(0, np.pi, size=k)
        amp = rng.uniform(0.5, 1.0, size=k)
        amp = amp / amp.sum() * amplitude
        kx, ky = 2 * np.pi * np.cos(ang) / lam, 2 * np.pi * np.sin(ang) / lam
        waves = np.stack([amp, kx, ky, rng.uniform(0, 2 * np.pi, k)], 1)
        return Terrain(amplitude, waves)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = np.zeros(np.broadcast(x, y).shape)
        for a, kx, ky, ph in self.waves:
            h = h + a * np.sin(kx * x + ky * y + ph)
        return h

    def range_over(self, pts_xy: np.ndarray) -> Tuple[float, float]:
        h = self.height(pts_xy[:, 0], pts_xy[:, 1])
        return float(h.min()), float(h.max())


class MeshBuilder:
    """Accumulates triangles (outward / upward facing, counter-clockwise seen from outside) with labels."""

    def __init__(self) -> None:
        self.verts: List[np.ndarray] = []
        self.tris: List[np.ndarray] = []
        self.labels: List[np.ndarray] = []
        self.n = 0

    def add(self, verts: np.ndarray, tris: np.ndarray, lab) -> None:
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self.verts.append(verts)
        self.tris.append(tris + self.n)
        self.labels.append(np.broadcast_to(np.asarray(lab, dtype=np.int64), (len(tris),)).copy())
        self.n += len(verts)

    def polygon(self, pts: np.ndarray, lab: int) -> None:
        """Convex planar polygon, vertices counter-clockwise seen from the side the normal points to."""
        m = len(pts)
        self.add(pts, [[0, i, i + 1] for i in range(1, m - 1)], lab)

    def walls(
        self,
        poly: np.ndarray,
        z0: float,
        z1: float,
        lab: int,
        skip: Sequence[int] = (),
        z0_edge: Optional[Dict[int, float]] = None,
    ) -> None:
        """Vertical walls over the edges of a counter-clockwise (from above) polygon ``[M, 2]``, outward."""
        m = len(poly)
        for i in range(m):
            if i in skip:
                continue
            zb = z0 if z0_edge is None or i not in z0_edge else z0_edge[i]
            a, b = poly[i], poly[(i + 1) % m]
            self.polygon(np.array([[a[0], a[1], zb], [b[0], b[1], zb], [b[0], b[1], z1], [a[0], a[1], z1]]), lab)

    def prism(
        self,
        poly: np.ndarray,
        z0: float,
        z1: float,
        wall_lab: int,
        top_lab: Optional[int],
        bottom_lab: Optional[int] = None,
        **kw,
    ) -> None:
        """Walls plus optional top (up) and bottom (down) caps of a convex counter-clockwise polygon."""
        self.walls(poly, z0, z1, wall_lab, **kw)
        if top_lab is not None:
            self.polygon(np.column_stack([poly, np.full(len(poly), z1)]), top_lab)
        if bottom_lab is not None:
            self.polygon(np.column_stack([poly[::-1], np.full(len(poly), z0)]), bottom_lab)

    def arrays(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.verts), np.concatenate(self.tris), np.concatenate(self.labels)


def rect(cx: float, cy: float, w: float, d: float, yaw: float = 0.0) -> np.ndarray:
    """Counter-clockwise corners ``[4, 2]`` of a ``w x d`` rectangle rotated by ``yaw`` about its centre."""
    loc = np.array([[-w / 2, -d / 2], [w / 2, -d / 2], [w / 2, d / 2], [-w / 2, d / 2]])
    return to_world(loc, cx, cy, yaw)


def to_world(loc: np.ndarray, cx: float, cy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]])


def ngon(cx: float, cy: float, r: float, n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def inside_convex(poly: np.ndarray, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points strictly inside a counter-clockwise convex polygon shrunk by ``margin``."""
    inside = np.ones(len(xy), dtype=bool)
    m = len(poly)
    for i in range(m):
        a, b = poly[i], poly[(i + 1) % m]
        e = b - a
        nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward
        inside &= (xy - a) @ nrm < -margin
    return inside
