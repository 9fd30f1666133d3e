"""Everything the aerial scene derives from its parameters and seed before anything is rendered or
written: layout, objects, cameras, terrain, the ray caster and the shader (see `synthetic.aerial`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stars_gs_ns.synthetic.aerial_flight import CameraPlan, plan_cameras, view_extent
from stars_gs_ns.synthetic.aerial_layout import (
    Layout, add_building, add_overpass, place_vegetation_and_poles, plan_layout, terrain_mesh)
from stars_gs_ns.synthetic.aerial_params import AerialParams, MATERIAL_BITS
from stars_gs_ns.synthetic.aerial_shading import AerialShader
from stars_gs_ns.synthetic.aerial_terrain import MeshBuilder, Terrain
from stars_gs_ns.synthetic.common import RayScene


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
    shader: AerialShader

    @property
    def materials(self) -> np.ndarray:
        return self.labels & ((1 << MATERIAL_BITS) - 1)


def build_scene(p: AerialParams, seed: int) -> AerialScene:
    """Layout, objects, cameras and terrain for ``(p, seed)`` (no rendering, no files)."""
    rng_layout = np.random.default_rng([seed, 1])
    rng_cams = np.random.default_rng([seed, 2])
    rng_terr = np.random.default_rng([seed, 3])
    terr = Terrain.random(rng_terr, p.site_size, p.terrain_amplitude)
    lay = plan_layout(p, rng_layout)
    mb = MeshBuilder()
    inst = 0
    for lot in lay.lots:
        if lot.use in ("flat", "gabled", "wing", "dome"):
            inst += 1
            add_building(mb, lay, lot, p, terr, rng_layout, inst)
    inst += 1
    lay.overpass["instance"] = inst
    add_overpass(mb, lay, terr, inst)
    place_vegetation_and_poles(mb, lay, p, terr, rng_layout, inst)
    # cameras first, then a terrain that reaches past every image corner
    plan = plan_cameras(p, rng_cams)
    extent = 1.08 * view_extent(plan, p, -p.terrain_amplitude) + 10.0
    tv, tt, tm = terrain_mesh(lay, p, terr, extent, rng_terr)
    ov, ot, ol = mb.arrays()
    V = np.concatenate([tv, ov])
    T = np.concatenate([tt, ot + len(tv)])
    L = np.concatenate([tm, ol])
    rc = RayScene([(V, T, L)])
    shader = AerialShader(rc, lay.roads, seed, shadows=p.shadows)
    return AerialScene(p, seed, lay, terr, plan, V, T, L, extent, rc, shader)
