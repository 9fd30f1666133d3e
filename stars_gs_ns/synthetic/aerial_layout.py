"""The aerial scene's street plan and what stands on it: roads, lots, buildings, the overpass,
trees and poles, and the terrain mesh whose grid lines follow the plan's edges (see `synthetic.aerial`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Tuple

import numpy as np

from stars_gs_ns.synthetic.aerial_params import (
    AerialParams, CANOPY, CONCRETE, FACADE, GRASS, METAL, PAVEMENT, ROAD, ROOF_DOME, ROOF_FLAT, ROOF_TILE,
    SOIL, TRUNK, label)
from stars_gs_ns.synthetic.aerial_terrain import (
    MeshBuilder, Terrain, inside_convex, ngon, rect, to_world, value_noise2, value_noise3)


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


def plan_layout(p: AerialParams, rng: np.random.Generator) -> Layout:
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


def add_building(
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
        poly = ngon(cx, cy, r, 40)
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
        poly = rect(cx, cy, w, d, yaw)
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
        wp = to_world(loc, cx, cy, ry)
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
            q = to_world(np.array([e0, e1, r1, r0]), cx, cy, ry)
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
        mp, wp = to_world(main_loc, cx, cy, ry), to_world(wing_loc, cx, cy, ry)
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
        poly = rect(cx, cy, w, d, yaw)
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
        q = to_world(np.array([[ox, oy]]), c[0], c[1], yaw)[0]
        metal = label(METAL, inst)
        mb.prism(rect(q[0], q[1], uw, ud, yaw), z - 0.05, z + rng.uniform(0.8, 1.8), metal, metal)


def _tree(
    mb: MeshBuilder, x: float, y: float, r: float, terr: Terrain, rng: np.random.Generator, inst: int, ico
) -> Dict[str, Any]:
    """A trunk and an irregular canopy (squashed icosphere, radii displaced by 3D value noise)."""
    g = float(terr.height(x, y))
    trunk_h = rng.uniform(1.8, 3.5)
    rz = r * rng.uniform(0.75, 1.15)
    cz = g + trunk_h + 0.8 * rz
    tr = rng.uniform(0.12, 0.25)
    mb.prism(ngon(x, y, tr, 6, rng.uniform(0, 1)), g - 0.3, cz, label(TRUNK, inst), None)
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
    mb.prism(ngon(x, y, 0.14, 8), g - 0.3, g + h, label(METAL, inst), label(METAL, inst))
    yaw = math.atan2(toward[1], toward[0])
    q = to_world(np.array([[0.8, 0.0]]), x, y, yaw)[0]
    metal = label(METAL, inst)
    mb.prism(rect(q[0], q[1], 1.8, 0.3, yaw), g + h - 0.35, g + h - 0.1, metal, metal, metal)
    return {"xy": [x, y], "height": h, "ground_z": g}


def add_overpass(mb: MeshBuilder, lay: Layout, terr: Terrain, inst: int) -> None:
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
            mb.prism(ngon(xc, yy, 0.4, 12), zmin, bottom, conc, None)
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


def place_vegetation_and_poles(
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
            elif inside_convex(fp, np.array([[x, y]]), margin=-(r + 0.8))[0]:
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


def terrain_mesh(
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
            inside = np.all([inside_convex(fp, q, margin=0.05) for q in corners], axis=0)
        keep &= ~inside
    tris = np.concatenate([np.stack([a, b, c], 1)[keep], np.stack([a, c, d], 1)[keep]])
    mats = np.concatenate([mat[keep], mat[keep]])
    # drop unused vertices
    used = np.unique(tris)
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return verts[used], remap[tris], mats
