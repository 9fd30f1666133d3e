"""The aerial scene's materials and labels, its parameters and presets (see `synthetic.aerial`)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Dict, Tuple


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
