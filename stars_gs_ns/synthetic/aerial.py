"""Procedural aerial survey scene with ground truth: images, a COLMAP model, the true mesh and an ALS-like cloud.

``make_aerial_scene(out_dir, preset="small", seed=0, **overrides)`` writes a scene that
``ns-train stars-gs --data out_dir`` trains on and that ``eval-geometry`` scores against.
The output is a pure function of ``(preset, seed, overrides)``: the same arguments give byte-identical
files (every random number comes from ``numpy.random.default_rng([seed, stage])``).

Scene (metres; world frame z-up, which is the frame of the written COLMAP model and of ``gt/``)
-------------------------------------------------------------------------------------------------
The site is the square ``[-S/2, S/2]^2`` (``site_size`` S); it is the crop polygon in ``gt/meta.json``.

* **Terrain**: a gently rolling heightfield (three long sinusoids, ``terrain_amplitude``) on a tensor
  grid that is fine inside the site and coarsens outside it, extending as far as any camera looks.
  Grid lines follow road / sidewalk / lot edges so the per-triangle materials have straight borders.
* **Roads**: a street grid (asphalt with dashed centre lines, edge lines and zebra crossings; concrete
  sidewalks with slab joints) running through the whole terrain; **bare ground** lots (soil).
* **Buildings** on lots split out of the street blocks, walls sunk into the terrain, vertical facades
  with windows per floor: ``flat`` (flat roof, rooftop units), ``wing`` (a tall block with a lower wing:
  two roof heights), ``gabled`` (two roof planes with eave / gable overhangs: the roof overlaps the walls
  in plan view) and ``dome`` (a round building with a dome: the curved roof). Every preset has each kind.
* **Overpass**: a 1 m thick deck over one road on abutments and four columns; the road under it is
  only visible obliquely (plan-view overlap; airborne LiDAR misses it).
* **Trees** (park lots and street trees): irregular canopies (noise-perturbed, squashed icospheres:
  low planarity) on trunks. **Slender structures**: street-light poles with lamp arms, bridge columns.

Every triangle carries a label ``instance << 5 | material`` (materials: :data:`MATERIALS`); textures are
procedural functions of world position: multi-octave value noise per material (band-limited by the
pixel footprint, so far-away surfaces do not alias) plus road markings, slab joints, roof tiles,
membrane seams, dome ribs and windows. Shading is a fixed sun (Lambert + ambient, with cast shadows),
identical in every view, so the images are photometrically consistent.

Cameras
-------
One PINHOLE camera (``fx = fy = width * focal_mm / sensor_width_mm``, principal point at the centre).
A **nadir grid** at ``altitude`` (serpentine flight lines along x, image top = heading) with
``forward_overlap`` / ``side_overlap``; nadir footprints stay inside the site. Four **oblique passes**
(cameras tilted ``oblique_tilt_deg`` towards +x, -x, +y, -y) whose principal rays hit the central
part of the site, spaced by ``oblique_overlap``. GPS / attitude jitter is added. ``num_views`` fixes
the total: grid spacings are scaled until the count fits, then surplus obliques are dropped evenly
(``num_views=0``: the count follows from the overlaps alone). The terrain reaches past every image
corner, so every pixel of every view sees geometry (no sky).

Sparse model (``sparse/0``): sampled surface points with visibility-based tracks
-----------------------------------------------------------------------------
"Detections" are random pixels of every view, back-projected onto the true surface by ray casting
(about ``num_points`` in all), so point density follows image coverage as in real SfM: dense on open ground
and roofs, facades mostly from obliques, more points where views overlap, few at the site edge. A point
is observed by a view when it projects into the image, faces the camera (< 80 deg) and a ray cast
from the camera towards it hits it (depth test: not occluded). Each such observation is kept
("matched") with probability ``q * sqrt(angle term) * exp(-(dtheta / 70 deg)^2) * sqrt(scale ratio)``:
``q`` a per-point distinctiveness (lower on canopies, repetitive facades, thin metal), ``dtheta`` and the
scale ratio the viewpoint and distance change from the detecting view (descriptors only match across
moderate viewpoint changes). Observations get Gaussian pixel noise (``pixel_noise_px``); the stored 3D
position gets a 3D jitter (``point_jitter_gsd`` x nadir GSD per axis, norm clipped at 3 sigma:
``gt/meta.json`` ``sparse.jitter_bound_m``). Points seen by fewer than two views are dropped.

Why this instead of running a feature matcher and mapper on the renders: it is deterministic and fast
(no SIFT extraction, matching or bundle adjustment; the poses stay exact), the true positions and
error bounds of the points are known, and since tracks come from real visibility, overlap and viewpoint
change, track lengths vary as on real surveys (``tiny``: mean ~4.5, ~40 % with track >= 5; the real
75-image ``caliterra`` model: mean 6.6, 52 %), so the ``tau_track`` filter behaves as on real data.

Ground truth (``gt/``)
----------------------
* ``mesh.ply``: the true mesh (terrain, with the parts hidden under buildings removed, and all
  objects); ``mesh_materials.npy``: uint8 material per triangle.
* ``lidar.ply``: an airborne laser scan: parallel flight lines at ``lidar_altitude`` with 30 % strip
  overlap, a dense jittered pattern of near-vertical rays (scan angle +-``lidar_scan_deg`` across
  track), first returns only, ``lidar_noise_m`` range noise, points inside the site (+2 m). Facades
  are sparse and the ground under the overpass deck and under canopies is missing, as with real ALS.
  Attributes: normals (towards the sensor) and ``material`` (int).
* ``meta.json``: seed, preset, parameters, units "m", frame "colmap", ``crop_polygon`` (the site),
  ``z_range``, scene statistics, buildings / overpass descriptions, cameras.

The scene is written to a temporary folder next to ``out_dir`` and moved in when complete: a failed
run leaves neither a half-written scene nor damage to an earlier scene in ``out_dir``. Only what the
previous generator wrote (its manifest, ``.stars_gs_scene.json``) is replaced; anything else in
``out_dir`` (a training run, notes) is kept (:mod:`stars_gs_ns.synthetic.scene_dir`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from tqdm import tqdm

from stars_gs_ns.synthetic.common import (
    SKY_RGB,
    HitBatch,
    RayScene,
    build_reconstruction,
    camera_center,
    intrinsics,
    look_at,
    observe_points,
    render_view,
    save_image,
    write_mesh_ply,
    write_point_cloud_ply,
    write_reconstruction,
)
from stars_gs_ns.synthetic.scene_dir import scene_output_dir

GENERATOR = "stars_gs_ns.synthetic.aerial"
FORMAT_VERSION = 1

# ---------------------------------------------------------------------------- materials / labels
GRASS, SOIL, ROAD, PAVEMENT, ROOF_FLAT, ROOF_TILE, FACADE, ROOF_DOME, CANOPY, TRUNK, METAL, CONCRETE = range(12)
MATERIALS: Dict[int, str] = {
    GRASS: "grass",
    SOIL: "bare_soil",
    ROAD: "road",
    PAVEMENT: "pavement",
    ROOF_FLAT: "roof_flat",
    ROOF_TILE: "roof_tiles",
    FACADE: "facade",
    ROOF_DOME: "roof_dome",
    CANOPY: "tree_canopy",
    TRUNK: "tree_trunk",
    METAL: "metal",
    CONCRETE: "concrete",
}
MATERIAL_BITS = 5  # label = instance << MATERIAL_BITS | material


def label(material: int, instance: int = 0) -> int:
    return (int(instance) << MATERIAL_BITS) | int(material)


# ---------------------------------------------------------------------------- parameters / presets
@dataclass(frozen=True)
class AerialParams:
    """Every knob of the generator; presets fill them, ``make_aerial_scene(**overrides)`` replaces any."""

    # site / layout
    site_size: float = 120.0
    """Side of the square site (m), centred on the origin; the crop polygon."""
    block_size: float = 45.0
    """Approximate street-block pitch (m)."""
    road_width: float = 8.0
    sidewalk_width: float = 2.5
    lot_max: float = 16.0
    """Lots are split until their longer side is at most this (m)."""
    setback: float = 1.5
    """Minimum distance of a building to its lot boundary (m)."""
    building_height: Tuple[float, float] = (6.0, 16.0)
    tower_fraction: float = 0.0
    """Fraction of flat-roof buildings that are towers (``tower_height``)."""
    tower_height: Tuple[float, float] = (25.0, 45.0)
    tree_spacing: float = 7.0
    """Tree spacing in park lots (m)."""
    street_tree_spacing: float = 14.0
    pole_spacing: float = 22.0
    canopy_radius: Tuple[float, float] = (1.8, 3.0)
    terrain_amplitude: float = 1.5
    terrain_cell: float = 1.0
    """Terrain grid spacing inside the site (m)."""
    # cameras
    num_views: int = 32
    """Total number of images (nadir + oblique); 0: as many as the overlaps give."""
    width: int = 200
    height: int = 150
    focal_mm: float = 35.0
    sensor_width_mm: float = 36.0
    altitude: float = 60.0
    """Flying height above z = 0 (the mean terrain height), m."""
    forward_overlap: float = 0.8
    side_overlap: float = 0.7
    oblique_tilt_deg: float = 45.0
    oblique_overlap: Tuple[float, float] = (0.6, 0.5)
    """(forward, side) overlap of the oblique passes."""
    oblique_target_fraction: float = 0.6
    """Oblique principal rays hit the central ``fraction x site_size`` square."""
    supersample: int = 2
    """Samples per pixel along each axis (box-filtered)."""
    image_format: str = "png"
    """png or jpg."""
    shadows: bool = True
    # sparse model
    num_points: int = 12000
    """Surface points sampled before the visibility test (the model keeps those seen twice)."""
    pixel_noise_px: float = 0.5
    point_jitter_gsd: float = 0.2
    """3D jitter sigma of sparse points in units of the nadir ground sampling distance."""
    # airborne LiDAR
    lidar_density: float = 20.0
    """Pulses per m^2 per flight line."""
    lidar_altitude: float = 150.0
    lidar_scan_deg: float = 18.0
    lidar_noise_m: float = 0.01


PRESETS: Dict[str, Dict[str, Any]] = {
    # CI: a few seconds. 60 m site, one crossing, ~6 buildings, 16 views at 96x72.
    "tiny": dict(
        site_size=60.0, block_size=30.0, road_width=7.0, sidewalk_width=2.0, lot_max=13.0, setback=1.2,
        building_height=(5.0, 13.0), tree_spacing=6.0, street_tree_spacing=12.0, pole_spacing=18.0,
        canopy_radius=(1.6, 2.6), terrain_amplitude=1.0, terrain_cell=1.0,
        num_views=16, width=96, height=72, altitude=50.0, forward_overlap=0.75, side_overlap=0.6,
        supersample=2, num_points=3000, lidar_density=16.0, lidar_altitude=100.0,
    ),
    # CPU demo: well under a minute. 120 m site, 4 blocks, ~12 buildings, 32 views at 200x150.
    "small": dict(
        site_size=120.0, block_size=55.0, lot_max=28.0, building_height=(6.0, 18.0),
        num_views=32, width=200, height=150, altitude=60.0, supersample=2, num_points=12000,
        lidar_density=20.0, lidar_altitude=150.0,
    ),
    # GPU benchmarks: 400 m site, ~25 blocks, dozens of buildings incl. towers, 200 views at 800x600.
    "city": dict(
        site_size=400.0, block_size=75.0, road_width=10.0, sidewalk_width=3.0, lot_max=34.0, setback=2.0,
        building_height=(7.0, 24.0), tower_fraction=0.15, tower_height=(30.0, 55.0), tree_spacing=8.0,
        street_tree_spacing=16.0, pole_spacing=28.0, canopy_radius=(2.0, 3.6), terrain_amplitude=4.0,
        terrain_cell=2.0, num_views=200, width=800, height=600, altitude=150.0, forward_overlap=0.75,
        side_overlap=0.6, supersample=1, image_format="jpg", num_points=120000, lidar_density=6.0,
        lidar_altitude=450.0,
    ),
}


# `stars-gs benchmark` scenes: the city's rules on a 240 m site (~9 blocks, towers), 100 views at
# 480x360, so three seeds train and travel to a GPU machine within a few device calls.
PRESETS["city-bench"] = dict(PRESETS["city"], site_size=240.0, num_views=100, width=480, height=360, num_points=50000)


def preset_params(preset: str = "small", **overrides: Any) -> AerialParams:
    """The parameters of ``preset`` with ``overrides`` applied (``None`` values are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    names = {f.name for f in dataclasses.fields(AerialParams)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise TypeError(f"unknown scene parameter(s) {bad}; valid: {sorted(names)}")
    kw = dict(PRESETS[preset])
    kw.update({k: v for k, v in overrides.items() if v is not None})
    p = AerialParams(**kw)
    _validate(p)
    return p


def _validate(p: AerialParams) -> None:
    if p.width < 16 or p.height < 16:
        raise ValueError(f"image size {p.width}x{p.height} is too small (>= 16x16)")
    if p.num_views != 0 and p.num_views < 5:
        raise ValueError(f"num_views={p.num_views}: need at least 5 (1 nadir + 4 oblique) or 0 for overlap-driven")
    if p.image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {p.image_format!r}")
    tallest = max(p.building_height[1], p.tower_height[1] if p.tower_fraction > 0 else 0.0)
    if p.altitude < 1.5 * tallest + 10:
        raise ValueError(
            f"altitude {p.altitude} m is too low for buildings up to {tallest} m (>= {1.5 * tallest + 10:.0f})"
        )
    fx = p.width * p.focal_mm / p.sensor_width_mm
    diag = math.degrees(math.atan(0.5 * math.hypot(p.width, p.height) / fx))
    if p.oblique_tilt_deg + diag > 84:
        raise ValueError(
            f"oblique_tilt_deg {p.oblique_tilt_deg} + half-diagonal field of view {diag:.0f} deg looks above the "
            "horizon; lower the tilt or use a longer focal_mm"
        )
    for name in ("forward_overlap", "side_overlap"):
        v = getattr(p, name)
        if not 0 <= v < 0.95:
            raise ValueError(f"{name}={v} must be in [0, 0.95)")
    if p.supersample < 1:
        raise ValueError("supersample must be >= 1")


# ---------------------------------------------------------------------------- noise / terrain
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


def _lod(feature: float, footprint: np.ndarray) -> np.ndarray:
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


# ---------------------------------------------------------------------------- mesh building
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


def _rect(cx: float, cy: float, w: float, d: float, yaw: float = 0.0) -> np.ndarray:
    """Counter-clockwise corners ``[4, 2]`` of a ``w x d`` rectangle rotated by ``yaw`` about its centre."""
    loc = np.array([[-w / 2, -d / 2], [w / 2, -d / 2], [w / 2, d / 2], [-w / 2, d / 2]])
    return _to_world(loc, cx, cy, yaw)


def _to_world(loc: np.ndarray, cx: float, cy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]])


def _ngon(cx: float, cy: float, r: float, n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def _inside_convex(poly: np.ndarray, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points strictly inside a counter-clockwise convex polygon shrunk by ``margin``."""
    inside = np.ones(len(xy), dtype=bool)
    m = len(poly)
    for i in range(m):
        a, b = poly[i], poly[(i + 1) % m]
        e = b - a
        nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward
        inside &= (xy - a) @ nrm < -margin
    return inside


# ---------------------------------------------------------------------------- layout
@dataclass
class Road:
    axis: str  # "x": runs along y at x = c ("N-S"); "y": runs along x at y = c
    c: float
    width: float
    sidewalk: float


@dataclass
class Lot:
    x0: float
    x1: float
    y0: float
    y1: float
    use: str = ""

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def d(self) -> float:
        return self.y1 - self.y0

    def overlaps(self, r: Tuple[float, float, float, float]) -> bool:
        return self.x0 < r[1] and r[0] < self.x1 and self.y0 < r[3] and r[2] < self.y1


@dataclass
class Layout:
    roads: List[Road]
    lots: List[Lot]
    overpass: Dict[str, Any]
    footprints: List[Tuple[str, np.ndarray]] = field(default_factory=list)
    """(kind, polygon) of everything standing on the terrain that hides it: 'poly' / 'circle'."""
    buildings: List[Dict[str, Any]] = field(default_factory=list)
    trees: List[Dict[str, Any]] = field(default_factory=list)
    poles: List[Dict[str, Any]] = field(default_factory=list)


def _road_positions(rng: np.random.Generator, site: float, block: float) -> List[float]:
    n = max(2, int(round(site / block)))
    pitch = site / n
    return [float(-site / 2 + i * pitch + rng.uniform(-0.08, 0.08) * pitch) for i in range(1, n)]


def _intervals(site: float, cuts: List[Tuple[float, float]], margin: float) -> List[Tuple[float, float]]:
    """Free intervals of [-site/2 + margin, site/2 - margin] between the (sorted) ``cuts``."""
    out, lo = [], -site / 2 + margin
    for a, b in sorted(cuts):
        if a - lo > 4:
            out.append((lo, a))
        lo = max(lo, b)
    hi = site / 2 - margin
    if hi - lo > 4:
        out.append((lo, hi))
    return out


def _split_lots(rng: np.random.Generator, lot: Lot, lot_max: float) -> List[Lot]:
    if max(lot.w, lot.d) <= lot_max:
        return [lot]
    f = rng.uniform(0.4, 0.6)
    if lot.w >= lot.d:
        xm = lot.x0 + f * lot.w
        parts = [Lot(lot.x0, xm, lot.y0, lot.y1), Lot(xm, lot.x1, lot.y0, lot.y1)]
    else:
        ym = lot.y0 + f * lot.d
        parts = [Lot(lot.x0, lot.x1, lot.y0, ym), Lot(lot.x0, lot.x1, ym, lot.y1)]
    return [q for p in parts for q in _split_lots(rng, p, lot_max)]


def _plan(p: AerialParams, rng: np.random.Generator) -> Layout:
    S = p.site_size
    xs = _road_positions(rng, S, p.block_size)
    ys = _road_positions(rng, S, p.block_size)
    roads = [Road("x", c, p.road_width, p.sidewalk_width) for c in xs]
    roads += [Road("y", c, p.road_width, p.sidewalk_width) for c in ys]
    hw = p.road_width / 2 + p.sidewalk_width
    x_int = _intervals(S, [(c - hw, c + hw) for c in xs], 1.0)
    y_int = _intervals(S, [(c - hw, c + hw) for c in ys], 1.0)

    # overpass: a deck along x over the N-S road nearest the centre, at the middle of a free y interval
    xr = min(xs, key=abs)
    yi = max(y_int, key=lambda iv: iv[1] - iv[0] - 0.2 * abs(iv[0] + iv[1]))
    deck_w = 8.0 if S < 100 else 10.0
    yc = 0.5 * (yi[0] + yi[1]) + rng.uniform(-0.1, 0.1) * (yi[1] - yi[0] - deck_w)
    ext = 3.0
    overpass = {
        "road_x": xr,
        "x0": xr - hw - ext,
        "x1": xr + hw + ext,
        "y0": yc - deck_w / 2,
        "y1": yc + deck_w / 2,
        "clearance": 6.0 if S < 100 else 7.0,
        "thickness": 1.0,
    }
    reserved = (overpass["x0"] - 1.5, overpass["x1"] + 1.5, overpass["y0"] - 1.5, overpass["y1"] + 1.5)

    lots: List[Lot] = []
    for xa, xb in x_int:
        for ya, yb in y_int:
            lots.extend(_split_lots(rng, Lot(xa, xb, ya, yb), p.lot_max))
    for lot in lots:
        if lot.overlaps(reserved):
            lot.use = "bare"
    free = [lot for lot in lots if not lot.use]
    order = rng.permutation(len(free))
    free = [free[i] for i in order]
    # every scene has each building kind, a park and bare ground: most demanding kinds first, each on a
    # random lot that fits it (else the best available lot, if a building still fits there at all)
    forced = ["dome", "wing", "gabled", "flat", "flat", "park"]
    if not any(lot.use == "bare" for lot in lots):
        forced.append("bare")
    for kind in forced:
        avail = [lot for lot in free if not lot.use]
        if not avail:
            break
        fit = [lot for lot in avail if _fits(kind, lot, p)]
        if fit:
            fit[0].use = kind
            continue
        key = (lambda l: min(l.w, l.d)) if kind == "dome" else (lambda l: (max(l.w, l.d), min(l.w, l.d)))
        best = max(avail, key=key)
        if min(best.w, best.d) - 2 * p.setback >= 4.0 or kind in ("park", "bare"):
            best.use = kind
    missing = sorted({"dome", "wing", "gabled", "flat"} - {lot.use for lot in lots})
    if missing:
        raise ValueError(
            f"site too small for every building kind (missing {missing}); increase site_size or lower setback"
        )
    kinds = ["flat", "gabled", "wing", "dome", "park", "bare"]
    weights = np.array([0.32, 0.26, 0.14, 0.05, 0.15, 0.08])
    for lot in free:
        if not lot.use:
            k = kinds[int(rng.choice(len(kinds), p=weights))]
            lot.use = k if _fits(k, lot, p) else ("flat" if _fits("flat", lot, p) else "park")
    return Layout(roads=roads, lots=lots, overpass=overpass)


def _fits(kind: str, lot: Lot, p: AerialParams) -> bool:
    w, d = lot.w - 2 * p.setback, lot.d - 2 * p.setback
    short, long = min(w, d), max(w, d)
    return {
        "dome": short >= 8.0,
        "wing": long >= 10.0 and short >= 5.0,
        "gabled": short >= 6.0 and long >= 7.0,
        "flat": short >= 5.0,
        "park": short >= 3.0,
        "bare": True,
    }[kind]


def _fit_rotated(w_l: float, d_l: float, yaw: float) -> float:
    """Scale s so that an ``s*w_l x s*d_l`` rectangle rotated by ``yaw`` fits a ``w_l x d_l`` box."""
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return min(w_l / (w_l * c + d_l * s), d_l / (w_l * s + d_l * c))


# ---------------------------------------------------------------------------- objects
def _add_building(
    mb: MeshBuilder, lay: Layout, lot: Lot, p: AerialParams, terr: Terrain, rng: np.random.Generator, inst: int
) -> None:
    sb = p.setback + rng.uniform(0.0, 1.2)
    w_l, d_l = max(lot.w - 2 * sb, 4.0), max(lot.d - 2 * sb, 4.0)
    cx, cy = 0.5 * (lot.x0 + lot.x1), 0.5 * (lot.y0 + lot.y1)
    kind = lot.use
    yaw = 0.0
    if kind in ("flat", "gabled") and rng.random() < 0.3:
        yaw = math.radians(rng.uniform(-14, 14))  # not aligned with the street grid
    scale = _fit_rotated(w_l, d_l, yaw)
    w, d = w_l * scale, d_l * scale
    fac, roof_flat = label(FACADE, inst), label(ROOF_FLAT, inst)
    info: Dict[str, Any] = {"type": kind, "instance": inst}
    if kind == "dome":
        r = 0.5 * min(w_l, d_l)
        poly = _ngon(cx, cy, r, 40)
        gmin, gmax = terr.range_over(poly)
        z0 = gmin - 0.5
        eave = gmax + rng.uniform(p.building_height[0], max(p.building_height[0] + 1, 0.7 * p.building_height[1]))
        mb.walls(poly, z0, eave, fac)
        hd = r * rng.uniform(0.55, 0.9)
        rings = 9
        ring_pts = []
        for k in range(rings):
            phi = 0.5 * np.pi * k / rings
            ring_pts.append(np.column_stack([cx + r * np.cos(phi) * np.cos(2 * np.pi * np.arange(40) / 40),
                                             cy + r * np.cos(phi) * np.sin(2 * np.pi * np.arange(40) / 40),
                                             np.full(40, eave + hd * np.sin(phi))]))
        verts = np.concatenate(ring_pts + [np.array([[cx, cy, eave + hd]])])
        tris = []
        for k in range(rings - 1):
            for i in range(40):
                a, b = k * 40 + i, k * 40 + (i + 1) % 40
                c_, d_ = a + 40, b + 40
                tris += [[a, b, d_], [a, d_, c_]]
        apex = rings * 40
        for i in range(40):
            tris.append([(rings - 1) * 40 + i, (rings - 1) * 40 + (i + 1) % 40, apex])
        mb.add(verts, tris, label(ROOF_DOME, inst))
        lay.footprints.append(("circle", np.array([cx, cy, r])))
        info.update(center=[cx, cy], radius=r, base_z=z0, eave_z=eave, roof_z=eave + hd, footprint=poly.tolist())
    elif kind == "gabled":
        poly = _rect(cx, cy, w, d, yaw)
        gmin, gmax = terr.range_over(poly)
        z0 = gmin - 0.5
        eave = gmax + rng.uniform(p.building_height[0], max(p.building_height[0] + 1, 0.75 * p.building_height[1]))
        pitch = math.radians(rng.uniform(25, 40))
        # ridge along the long side; on near-square footprints either way
        ridge_along_x = (w >= d) != (max(w, d) < 1.25 * min(w, d) and rng.random() < 0.5)
        L, D = (w, d) if ridge_along_x else (d, w)
        ry = yaw if ridge_along_x else yaw + math.pi / 2  # local frame: ridge along local x
        zr = eave + 0.5 * D * math.tan(pitch)
        o = rng.uniform(0.4, 0.8)
        loc = np.array([[-L / 2, -D / 2], [L / 2, -D / 2], [L / 2, D / 2], [-L / 2, D / 2]])
        wp = _to_world(loc, cx, cy, ry)
        # long walls (edges 0 and 2) up to the eave; gable walls (edges 1 and 3) are pentagons
        mb.walls(wp, z0, eave, fac, skip=(1, 3))
        for a_i, b_i in ((1, 2), (3, 0)):
            a, b = wp[a_i], wp[b_i]
            mid = 0.5 * (a + b)
            pent = [[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], eave], [mid[0], mid[1], zr], [a[0], a[1], eave]]
            mb.polygon(np.array(pent), fac)
        # roof planes with overhang o on every side
        ze = eave - o * math.tan(pitch)
        tile = label(ROOF_TILE, inst)
        for side in (-1, 1):
            e0 = np.array([-L / 2 - o, side * (D / 2 + o)])
            e1 = np.array([L / 2 + o, side * (D / 2 + o)])
            r0 = np.array([-L / 2 - o, 0.0])
            r1 = np.array([L / 2 + o, 0.0])
            q = _to_world(np.array([e0, e1, r1, r0]), cx, cy, ry)
            pts = np.column_stack([q, [ze, ze, zr, zr]])
            mb.polygon(pts if side < 0 else pts[::-1], tile)
        lay.footprints.append(("poly", wp))
        info.update(footprint=wp.tolist(), base_z=z0, eave_z=eave, roof_z=zr, pitch_deg=math.degrees(pitch), overhang=o)
    elif kind == "wing":
        # main block (tall) and a lower wing along the long axis
        along_x = w_l >= d_l
        L, D = (w_l, d_l) if along_x else (d_l, w_l)
        ry = 0.0 if along_x else math.pi / 2
        f = rng.uniform(0.5, 0.65)
        h_main = rng.uniform(0.6 * p.building_height[1], p.building_height[1])
        h_wing = h_main * rng.uniform(0.35, 0.6)
        D_wing = D * rng.uniform(0.7, 1.0)
        main_loc = np.array([[-L / 2, -D / 2], [-L / 2 + f * L, -D / 2], [-L / 2 + f * L, D / 2], [-L / 2, D / 2]])
        xs_ = -L / 2 + f * L
        wing_loc = np.array([[xs_, -D / 2], [L / 2, -D / 2], [L / 2, -D / 2 + D_wing], [xs_, -D / 2 + D_wing]])
        mp, wp = _to_world(main_loc, cx, cy, ry), _to_world(wing_loc, cx, cy, ry)
        gmin, gmax = terr.range_over(np.concatenate([mp, wp]))
        z0 = gmin - 0.5
        z_main, z_wing = gmax + h_main, gmax + h_wing
        # main's edge 1 (shared plane) starts at the wing roof where the wing touches it: split that wall
        mb.walls(mp, z0, z_main, fac, skip=(1,))
        a, b = mp[1], mp[2]
        c = wp[3]  # end of the shared segment on main's edge 1
        upper = [[a[0], a[1], z_wing], [c[0], c[1], z_wing], [c[0], c[1], z_main], [a[0], a[1], z_main]]
        mb.polygon(np.array(upper), fac)
        if D_wing < D - 1e-6:
            mb.polygon(np.array([[c[0], c[1], z0], [b[0], b[1], z0], [b[0], b[1], z_main], [c[0], c[1], z_main]]), fac)
        mb.polygon(np.column_stack([mp, np.full(4, z_main)]), roof_flat)
        mb.prism(wp, z0, z_wing, fac, roof_flat, skip=(3,))
        lay.footprints.append(("poly", mp))
        lay.footprints.append(("poly", wp))
        _rooftop_units(mb, mp, z_main, rng, inst, p)
        info.update(footprint=mp.tolist(), wing_footprint=wp.tolist(), base_z=z0, roof_z=z_main, wing_roof_z=z_wing)
    else:  # flat
        poly = _rect(cx, cy, w, d, yaw)
        gmin, gmax = terr.range_over(poly)
        z0 = gmin - 0.5
        hr = p.tower_height if rng.random() < p.tower_fraction else p.building_height
        top = gmax + rng.uniform(*hr)
        mb.prism(poly, z0, top, fac, roof_flat)
        lay.footprints.append(("poly", poly))
        _rooftop_units(mb, poly, top, rng, inst, p)
        info.update(footprint=poly.tolist(), base_z=z0, roof_z=top, yaw_deg=math.degrees(yaw))
    lay.buildings.append(info)


def _rooftop_units(
    mb: MeshBuilder, poly: np.ndarray, z: float, rng: np.random.Generator, inst: int, p: AerialParams
) -> None:
    """0-2 boxes (HVAC units, stair houses) on a flat roof ``poly`` at height ``z``."""
    c = poly.mean(0)
    ex, ey = poly[1] - poly[0], poly[3] - poly[0]
    w, d = np.linalg.norm(ex), np.linalg.norm(ey)
    yaw = math.atan2(ex[1], ex[0])
    for _ in range(int(rng.integers(0, 3))):
        uw, ud = rng.uniform(1.2, 3.0), rng.uniform(1.2, 2.5)
        if uw > w - 3 or ud > d - 3:
            continue
        ox = rng.uniform(-(w - uw) / 2 + 1, (w - uw) / 2 - 1)
        oy = rng.uniform(-(d - ud) / 2 + 1, (d - ud) / 2 - 1)
        q = _to_world(np.array([[ox, oy]]), c[0], c[1], yaw)[0]
        metal = label(METAL, inst)
        mb.prism(_rect(q[0], q[1], uw, ud, yaw), z - 0.05, z + rng.uniform(0.8, 1.8), metal, metal)


def _tree(
    mb: MeshBuilder, x: float, y: float, r: float, terr: Terrain, rng: np.random.Generator, inst: int, ico
) -> Dict[str, Any]:
    """A trunk and an irregular canopy (squashed icosphere, radii displaced by 3D value noise)."""
    g = float(terr.height(x, y))
    trunk_h = rng.uniform(1.8, 3.5)
    rz = r * rng.uniform(0.75, 1.15)
    cz = g + trunk_h + 0.8 * rz
    tr = rng.uniform(0.12, 0.25)
    mb.prism(_ngon(x, y, tr, 6, rng.uniform(0, 1)), g - 0.3, cz, label(TRUNK, inst), None)
    v, f = ico
    sq = np.array([r * rng.uniform(0.85, 1.15), r * rng.uniform(0.85, 1.15), rz])
    n = value_noise3(v * 1.6 + rng.uniform(0, 100, 3), seed=int(rng.integers(1 << 20)))
    disp = 1.0 + 0.55 * (n - 0.5) + rng.uniform(-0.06, 0.06, len(v))
    verts = v * disp[:, None] * sq + np.array([x, y, cz])
    mb.add(verts, f, label(CANOPY, inst))
    return {"center": [x, y, cz], "radius": r, "ground_z": g}


def _pole(
    mb: MeshBuilder, x: float, y: float, toward: np.ndarray, terr: Terrain, rng: np.random.Generator, inst: int
) -> Dict[str, Any]:
    """A street light: thin octagonal pole with a lamp arm pointing ``toward`` the road."""
    g = float(terr.height(x, y))
    h = rng.uniform(7.0, 9.0)
    mb.prism(_ngon(x, y, 0.14, 8), g - 0.3, g + h, label(METAL, inst), label(METAL, inst))
    yaw = math.atan2(toward[1], toward[0])
    q = _to_world(np.array([[0.8, 0.0]]), x, y, yaw)[0]
    metal = label(METAL, inst)
    mb.prism(_rect(q[0], q[1], 1.8, 0.3, yaw), g + h - 0.35, g + h - 0.1, metal, metal, metal)
    return {"xy": [x, y], "height": h, "ground_z": g}


def _add_overpass(mb: MeshBuilder, lay: Layout, terr: Terrain, inst: int) -> None:
    o = lay.overpass
    xs = np.linspace(o["x0"], o["x1"], 9)
    ys = np.linspace(o["y0"], o["y1"], 5)
    g = terr.height(*np.meshgrid(xs, ys))
    bottom = float(g.max()) + o["clearance"]
    top = bottom + o["thickness"]
    deck = np.array([[o["x0"], o["y0"]], [o["x1"], o["y0"]], [o["x1"], o["y1"]], [o["x0"], o["y1"]]])
    conc = label(CONCRETE, inst)
    mb.prism(deck, bottom, top, conc, conc, conc)
    # abutments (solid walls under both ends) and four columns at the road edges
    zmin = float(g.min()) - 0.5
    for xa, xb in ((o["x0"], o["x0"] + 1.5), (o["x1"] - 1.5, o["x1"])):
        ab = np.array([[xa, o["y0"]], [xb, o["y0"]], [xb, o["y1"]], [xa, o["y1"]]])
        mb.walls(ab, zmin, bottom, conc)
        lay.footprints.append(("poly", ab))
    w = lay.roads[0].width
    for side in (-1, 1):
        for yy in (o["y0"] + 0.25 * (o["y1"] - o["y0"]), o["y0"] + 0.75 * (o["y1"] - o["y0"])):
            xc = o["road_x"] + side * (w / 2 + 0.8)
            mb.prism(_ngon(xc, yy, 0.4, 12), zmin, bottom, conc, None)
    o.update(deck_bottom_z=bottom, deck_top_z=top, deck_polygon=deck.tolist())


def _icosphere(subdivisions: int) -> Tuple[np.ndarray, np.ndarray]:
    """Unit icosphere ``(vertices [V, 3], outward triangles [T, 3])`` from open3d."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0).subdivide_midpoint(number_of_iterations=subdivisions)
    v = np.asarray(m.vertices, dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.asarray(m.triangles, dtype=np.int64)
    c = v[f].mean(1)
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    inward = np.sum(nrm * c, axis=1) < 0
    f[inward] = f[inward][:, ::-1]
    return v, f


def _place_vegetation_and_poles(
    mb: MeshBuilder, lay: Layout, p: AerialParams, terr: Terrain, rng: np.random.Generator, inst0: int
) -> int:
    """Park and street trees, street lights; returns the last instance id used."""
    ico = _icosphere(2)
    inst = inst0
    S = p.site_size
    o = lay.overpass
    occupied: List[Tuple[float, float, float]] = []  # (x, y, radius) of trees / poles

    def blocked(x: float, y: float, r: float) -> bool:
        if not (-S / 2 + r < x < S / 2 - r and -S / 2 + r < y < S / 2 - r):
            return True
        if o["x0"] - r - 1 < x < o["x1"] + r + 1 and o["y0"] - r - 1 < y < o["y1"] + r + 1:
            return True
        for kind, fp in lay.footprints:
            if kind == "circle":
                if math.hypot(x - fp[0], y - fp[1]) < fp[2] + r + 0.8:
                    return True
            elif _inside_convex(fp, np.array([[x, y]]), margin=-(r + 0.8))[0]:
                return True
        return any(math.hypot(x - a, y - b) < r + c for a, b, c in occupied)

    r_lo, r_hi = p.canopy_radius
    for lot in lay.lots:
        if lot.use != "park":
            continue
        sp = p.tree_spacing
        nx, ny = max(1, int(lot.w // sp)), max(1, int(lot.d // sp))
        for i in range(nx):
            for j in range(ny):
                r = rng.uniform(r_lo, r_hi)
                x = lot.x0 + (i + 0.5) * lot.w / nx + rng.uniform(-0.25, 0.25) * sp
                y = lot.y0 + (j + 0.5) * lot.d / ny + rng.uniform(-0.25, 0.25) * sp
                x = float(np.clip(x, lot.x0 + r * 0.6, lot.x1 - r * 0.6))
                y = float(np.clip(y, lot.y0 + r * 0.6, lot.y1 - r * 0.6))
                if rng.random() < 0.15 or blocked(x, y, 0.7 * r):
                    continue
                inst += 1
                lay.trees.append(_tree(mb, x, y, r, terr, rng, inst, ico) | {"where": "park"})
                occupied.append((x, y, 0.7 * r))
    # street trees on the outer sidewalk edge and street lights on the kerb, alternating sides
    cross = {"x": [r.c for r in lay.roads if r.axis == "y"], "y": [r.c for r in lay.roads if r.axis == "x"]}
    for road in lay.roads:
        hw = road.width / 2
        for what, spacing in (("tree", p.street_tree_spacing), ("pole", p.pole_spacing)):
            offset = hw + road.sidewalk + (0.6 if what == "tree" else -0.5 * road.sidewalk)
            start = rng.uniform(0, spacing)
            for k, s in enumerate(np.arange(-S / 2 + start, S / 2, spacing)):
                if any(abs(s - c) < hw + road.sidewalk + 3.0 for c in cross[road.axis]):
                    continue  # keep intersections clear
                side = 1 if k % 2 == 0 else -1
                x, y = (road.c + side * offset, s) if road.axis == "x" else (s, road.c + side * offset)
                if what == "tree":
                    r = rng.uniform(r_lo, 0.5 * (r_lo + r_hi))
                    if rng.random() < 0.2 or blocked(x, y, 0.8 * r):
                        continue
                    inst += 1
                    lay.trees.append(_tree(mb, x, y, r, terr, rng, inst, ico) | {"where": "street"})
                    occupied.append((x, y, 0.8 * r))
                else:
                    if blocked(x, y, 1.0):
                        continue
                    toward = np.array([-side, 0.0]) if road.axis == "x" else np.array([0.0, -side])
                    inst += 1
                    lay.poles.append(_pole(mb, x, y, toward, terr, rng, inst))
                    occupied.append((x, y, 1.0))
    return inst


# ---------------------------------------------------------------------------- terrain mesh
def _axis_coords(S: float, extent: float, cell: float, features: List[float]) -> np.ndarray:
    inner = S / 2 + 0.15 * S
    base = list(np.arange(-inner, inner + 1e-9, cell))
    step, x = cell, inner
    outer = []
    while x < extent:
        step = min(step * 1.3, max(20.0, extent / 25))
        x += step
        outer.append(x)
    feats = [f for f in features if abs(f) < extent]
    base = [b for b in base if all(abs(b - f) > 0.3 * cell for f in feats)]
    xs = np.unique(np.round(np.concatenate([base, [-v for v in outer], outer, feats]), 6))
    return xs


def _terrain_mesh(
    lay: Layout, p: AerialParams, terr: Terrain, extent: float, rng: np.random.Generator
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heightfield over ``[-extent, extent]^2``: ``(vertices, triangles, materials)``, cells under buildings removed."""
    S = p.site_size
    fx, fy = [], []
    for r in lay.roads:
        lst = fx if r.axis == "x" else fy
        for e in (r.width / 2, r.width / 2 + r.sidewalk):
            lst += [r.c - e, r.c + e]
    for lot in lay.lots:
        if lot.use == "bare":
            fx += [lot.x0, lot.x1]
            fy += [lot.y0, lot.y1]
    xs = _axis_coords(S, extent, p.terrain_cell, fx)
    ys = _axis_coords(S, extent, p.terrain_cell, fy)
    X, Y = np.meshgrid(xs, ys)  # [ny, nx]
    Z = terr.height(X, Y)
    nx, ny = len(xs), len(ys)
    verts = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    a = (j * nx + i).ravel()
    b, c, d = a + 1, a + nx + 1, a + nx
    cxm = 0.5 * (xs[:-1] + xs[1:])
    cym = 0.5 * (ys[:-1] + ys[1:])
    CX, CY = np.meshgrid(cxm, cym)
    CX, CY = CX.ravel(), CY.ravel()
    mat = np.full(len(a), GRASS, dtype=np.int64)
    far = (np.abs(CX) > S / 2) | (np.abs(CY) > S / 2)
    fields = value_noise2(CX / 90.0, CY / 90.0, int(rng.integers(1 << 20)))
    mat[far & (fields > 0.75)] = SOIL
    for lot in lay.lots:
        if lot.use == "bare":
            mat[(CX > lot.x0) & (CX < lot.x1) & (CY > lot.y0) & (CY < lot.y1)] = SOIL
    for r in lay.roads:
        off = np.abs((CX if r.axis == "x" else CY) - r.c)
        mat[(off < r.width / 2 + r.sidewalk) & (mat != ROAD)] = PAVEMENT
    for r in lay.roads:
        off = np.abs((CX if r.axis == "x" else CY) - r.c)
        mat[off < r.width / 2] = ROAD
    # drop cells hidden under buildings (all four corners inside a footprint)
    keep = np.ones(len(a), dtype=bool)
    corners = [verts[k][:, :2] for k in (a, b, c, d)]
    for kind, fp in lay.footprints:
        if kind == "circle":
            r_in = fp[2] * math.cos(math.pi / 40) - 0.05  # inscribed radius of the 40-gon
            inside = np.all([np.hypot(q[:, 0] - fp[0], q[:, 1] - fp[1]) < r_in for q in corners], axis=0)
        else:
            inside = np.all([_inside_convex(fp, q, margin=0.05) for q in corners], axis=0)
        keep &= ~inside
    tris = np.concatenate([np.stack([a, b, c], 1)[keep], np.stack([a, c, d], 1)[keep]])
    mats = np.concatenate([mat[keep], mat[keep]])
    # drop unused vertices
    used = np.unique(tris)
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return verts[used], remap[tris], mats


# ---------------------------------------------------------------------------- cameras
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


def _plan_cameras(p: AerialParams, rng: np.random.Generator) -> CameraPlan:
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


def _view_extent(plan: CameraPlan, p: AerialParams, z_ground: float) -> float:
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


# ---------------------------------------------------------------------------- shading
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
                paint = np.maximum(paint, np.where(lane, _lod(0.15, f), 0.0))
                paint = np.maximum(paint, np.where(zebra, _lod(0.5, f), 0.0))
            paint = np.maximum(paint, 0.0)
            idx = np.flatnonzero(m)
            sel = paint > 0
            blend(idx[sel], (0.88, 0.88, 0.84), 0.9 * paint[sel])
        m = mat == PAVEMENT
        if m.any():
            j = (_line_dist(x[m], 1.2) < 0.025) | (_line_dist(y[m], 1.2) < 0.025)
            s = np.where(j, 0.5 * _lod(0.06, fp[m]), 0.0)
            blend(np.flatnonzero(m), (0.35, 0.35, 0.34), s)
        m = mat == ROOF_FLAT
        if m.any():
            seam = (_line_dist(x[m], 4.0) < 0.02) | (_line_dist(y[m], 4.0) < 0.02)
            blend(np.flatnonzero(m), (0.35, 0.34, 0.33), np.where(seam, 0.6 * _lod(0.16, fp[m]), 0.0))
        m = mat == ROOF_TILE
        if m.any():
            row = np.floor(z[m] / 0.22)
            col_ = _frac(u[m] / 0.32 + 0.5 * (row % 2))
            gap = (_frac(z[m] / 0.22) < 0.22) | (col_ < 0.1)
            shade_row = 0.08 * (row % 3 == 0)
            s = np.where(gap, 0.45 * _lod(0.05, fp[m]), 0.0) + shade_row * _lod(0.22, fp[m])
            blend(np.flatnonzero(m), (0.15, 0.08, 0.06), np.clip(s, 0, 1))
        m = mat == FACADE
        if m.any():
            fz = _frac(z[m] / 3.2)
            fu = _frac(u[m] / 2.6)
            win = (fz > 0.33) & (fz < 0.85) & (fu > 0.2) & (fu < 0.72)
            glass = np.column_stack([0.20 + 0.10 * n1[m], 0.26 + 0.10 * n1[m], 0.33 + 0.12 * n1[m]])
            s = np.where(win, _lod(0.9, fp[m]), 0.0)
            idx = np.flatnonzero(m)
            col[idx] = col[idx] * (1 - s[:, None]) + glass * s[:, None]
            band = np.abs(fz - 0.02) < 0.03
            blend(idx, (0.55, 0.52, 0.48), np.where(band, 0.6 * _lod(0.1, fp[m]), 0.0))
        m = mat == ROOF_DOME
        if m.any():
            rib = (_frac(u[m] / 1.4) < 0.08) | (_frac(z[m] / 1.1) < 0.07)
            blend(np.flatnonzero(m), (0.22, 0.38, 0.33), np.where(rib, 0.7 * _lod(0.1, fp[m]), 0.0))
        m = mat == CONCRETE
        if m.any():
            jt = _frac((x[m] + u[m]) / 1.5) < 0.03
            blend(np.flatnonzero(m), (0.45, 0.45, 0.44), np.where(jt, 0.5 * _lod(0.05, fp[m]), 0.0))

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


# ---------------------------------------------------------------------------- sparse points / lidar
def _detect_points(
    scene: RayScene, plan: "CameraPlan", width: int, height: int, n_total: int, region: float, rng: np.random.Generator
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


def _lidar(scene: RayScene, p: AerialParams, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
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


# ---------------------------------------------------------------------------- main entry point
def _r(x, nd: int = 4):
    """JSON-friendly rounding of floats / arrays (keeps meta.json small and stable)."""
    if isinstance(x, dict):
        return {k: _r(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_r(v, nd) for v in x]
    if isinstance(x, np.ndarray):
        return _r(x.tolist(), nd)
    if isinstance(x, (float, np.floating)):
        return round(float(x), nd)
    if isinstance(x, np.integer):
        return int(x)
    return x


@dataclass
class AerialScene:
    """Everything :func:`make_aerial_scene` derives from ``(params, seed)`` before writing files."""

    params: AerialParams
    seed: int
    layout: Layout
    terrain: Terrain
    cameras: CameraPlan
    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray
    """``[T]`` per-triangle label ``instance << MATERIAL_BITS | material``."""
    terrain_extent: float
    raycaster: RayScene
    shader: "AerialShader"

    @property
    def materials(self) -> np.ndarray:
        return self.labels & ((1 << MATERIAL_BITS) - 1)


def build_scene(p: AerialParams, seed: int) -> AerialScene:
    """Layout, objects, cameras and terrain for ``(p, seed)`` (no rendering, no files)."""
    rng_layout = np.random.default_rng([seed, 1])
    rng_cams = np.random.default_rng([seed, 2])
    rng_terr = np.random.default_rng([seed, 3])
    terr = Terrain.random(rng_terr, p.site_size, p.terrain_amplitude)
    lay = _plan(p, rng_layout)
    mb = MeshBuilder()
    inst = 0
    for lot in lay.lots:
        if lot.use in ("flat", "gabled", "wing", "dome"):
            inst += 1
            _add_building(mb, lay, lot, p, terr, rng_layout, inst)
    inst += 1
    lay.overpass["instance"] = inst
    _add_overpass(mb, lay, terr, inst)
    _place_vegetation_and_poles(mb, lay, p, terr, rng_layout, inst)
    # cameras first, then a terrain that reaches past every image corner
    plan = _plan_cameras(p, rng_cams)
    extent = 1.08 * _view_extent(plan, p, -p.terrain_amplitude) + 10.0
    tv, tt, tm = _terrain_mesh(lay, p, terr, extent, rng_terr)
    ov, ot, ol = mb.arrays()
    V = np.concatenate([tv, ov])
    T = np.concatenate([tt, ot + len(tv)])
    L = np.concatenate([tm, ol])
    rc = RayScene([(V, T, L)])
    shader = AerialShader(rc, lay.roads, seed, shadows=p.shadows)
    return AerialScene(p, seed, lay, terr, plan, V, T, L, extent, rc, shader)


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


def make_aerial_scene(
    out_dir: Union[str, Path],
    *,
    preset: str = "small",
    seed: int = 0,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """Write the procedural aerial scene (see the module docstring) to ``out_dir`` and return it.

    ``preset``: "tiny" | "small" | "city" | "city-bench" (:data:`PRESETS`); ``overrides``: any :class:`AerialParams`
    field (``num_views``, ``width``, ``height``, ``altitude``, ...; ``None`` values are ignored).
    ``progress``: tqdm progress bars on stderr. Same arguments -> byte-identical files.
    """
    p = preset_params(preset, **overrides)
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    out = Path(out_dir)
    with scene_output_dir(out, GENERATOR, ("images", "sparse", "gt")) as tmp:
        sc = build_scene(p, seed)
        plan, V, T, L = sc.cameras, sc.vertices, sc.triangles, sc.labels
        lay, extent = sc.layout, sc.terrain_extent

        # ---- images ----
        img_dir = tmp / "images"
        img_dir.mkdir()
        names: List[str] = []
        hit_frac: List[float] = []
        bar = tqdm(plan.w2cs, desc=f"aerial[{preset}] rendering", unit="view", disable=not progress, leave=False)
        for k, w2c in enumerate(bar):
            img, frac = render_view(
                sc.raycaster, plan.K, w2c, p.width, p.height, sc.shader, ss=p.supersample, background=SKY_RGB
            )
            name = f"img_{k:04d}_{plan.kinds[k]}.{p.image_format}"
            save_image(img_dir / name, img)
            names.append(name)
            hit_frac.append(frac)
        bar.close()

        # ---- sparse model ----
        rec, sparse_info = sparse_model(sc, names, progress=progress)
        write_reconstruction(rec, tmp / "sparse" / "0")

        # ---- ground truth ----
        gt = tmp / "gt"
        gt.mkdir()
        write_mesh_ply(gt / "mesh.ply", V, T)
        np.save(gt / "mesh_materials.npy", sc.materials.astype(np.uint8))
        lp, ln, lm = _lidar(sc.raycaster, p, np.random.default_rng([seed, 5]))
        write_point_cloud_ply(gt / "lidar.ply", lp, ln, {"material": lm})

        S2 = p.site_size / 2
        in_site = (np.abs(V[:, 0]) <= S2) & (np.abs(V[:, 1]) <= S2)
        z_range = [float(np.floor(V[in_site, 2].min() - 1.0)), float(np.ceil(V[in_site, 2].max() + 1.0))]
        by_type: Dict[str, int] = {}
        for b in lay.buildings:
            by_type[b["type"]] = by_type.get(b["type"], 0) + 1
        mat_area = _material_areas(V, T, L, S2)
        meta = {
            "generator": GENERATOR,
            "format_version": FORMAT_VERSION,
            "preset": preset,
            "seed": int(seed),
            "params": dataclasses.asdict(p),
            "units": "m",
            "frame": "colmap",
            "up": [0.0, 0.0, 1.0],
            "crop_polygon": [[-S2, -S2], [S2, -S2], [S2, S2], [-S2, S2]],
            "z_range": z_range,
            "site_size": p.site_size,
            "terrain_extent": extent,
            "image_size": [p.width, p.height],
            "num_cameras": len(plan.w2cs),
            "camera": {"model": "PINHOLE", "width": p.width, "height": p.height,
                       "params": [plan.K[0, 0], plan.K[1, 1], plan.K[0, 2], plan.K[1, 2]]},
            "gsd_m": sparse_info["gsd_m"],
            "sun_direction": SUN.tolist(),
            "materials": {str(k): v for k, v in MATERIALS.items()},
            "stats": {
                "num_buildings": len(lay.buildings),
                "buildings_by_type": dict(sorted(by_type.items())),
                "num_trees": len(lay.trees),
                "num_poles": len(lay.poles),
                "num_overpasses": 1,
                "num_roads": len(lay.roads),
                "num_lots": len(lay.lots),
                "num_triangles": int(len(T)),
                "num_nadir": int(sum(k == "nadir" for k in plan.kinds)),
                "num_oblique": int(sum(k != "nadir" for k in plan.kinds)),
                "num_sparse_points": sparse_info["num_points"],
                "num_sparse_points_track_ge_5": sparse_info["num_track_ge_5"],
                "mean_track_length": sparse_info["mean_track_length"],
                "num_lidar_points": int(len(lp)),
                "min_hit_fraction": float(min(hit_frac)),
                "site_area_by_material_m2": mat_area,
            },
            "sparse": sparse_info,
            "lidar": {"altitude_m": p.lidar_altitude, "scan_angle_deg": p.lidar_scan_deg,
                      "pulse_density_per_line_m2": p.lidar_density, "range_noise_m": p.lidar_noise_m,
                      "returns": "first"},
            "overpass": lay.overpass,
            "buildings": lay.buildings,
            "trees": lay.trees,
            "poles": lay.poles,
            "roads": [dataclasses.asdict(r) for r in lay.roads],
            "cameras": [
                {"name": n, "kind": k, "center": camera_center(w)} for n, k, w in zip(names, plan.kinds, plan.w2cs)
            ],
        }
        (gt / "meta.json").write_text(json.dumps(_r(meta), indent=1))
    return out


def _material_areas(V: np.ndarray, T: np.ndarray, L: np.ndarray, half: float) -> Dict[str, float]:
    tri = V[T]
    cen = tri.mean(1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = (np.abs(cen[:, 0]) <= half) & (np.abs(cen[:, 1]) <= half)
    mat = L & ((1 << MATERIAL_BITS) - 1)
    return {MATERIALS[k]: round(float(area[m & (mat == k)].sum()), 1) for k in MATERIALS}
