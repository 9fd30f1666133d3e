"""A tiny deterministic COLMAP scene for tests and the CPU demo.

Scene (units: metres, world frame z-up; this is also the frame of the written COLMAP model):

* ground plane ``z = 0`` over ``[-14, 14] x [-14, 14]`` (no view sees past its edge);
* a box standing on it, ``[-1.0, 1.0] x [-0.75, 0.75] x [0, 1.2]`` (top and four sides, no bottom);
* both surfaces carry a procedural, high-frequency colour texture (sums of sines with periods of
  ~0.3-2 m, different per surface) so photometric training has signal everywhere; rays that miss
  the geometry get a constant sky colour.

Cameras (one shared PINHOLE camera, ~60 deg horizontal field of view, principal point at the image
centre): ``num_views - 2`` cameras on a ring of radius 3.5 m at 5.5 m height looking obliquely at the box
(``num_views - 1`` when ``num_views < 6``), plus two (one) near-nadir views from ~7 m. Every view sees
the box and the ground around it.

Output layout in ``out_dir``::

    images/view_XXX.png   rendered RGB images (2x2 supersampled ray casting with open3d)
    sparse/0/             COLMAP model written by pycolmap (binary, or text with text_model=True);
                          ``model_dir`` changes this sub-path, e.g. "colmap/sparse/0"
    gt/mesh.ply           the true mesh (ground + box) in the COLMAP/world frame
    gt/scene.json         scene parameters (box / ground extents, camera centres, units)
    .stars_gs_scene.json  the files written (:mod:`stars_gs_ns.synthetic.scene_dir`)

Sparse points are sampled on the true surface (a third on the box, the rest on the ground within
4.5 m of the box centre; exact positions, no 3D noise). A point is observed by a view when it projects
inside the image, faces the camera (viewing angle < 80 deg) and the ray-cast depth along that pixel
matches its depth (not occluded); each such observation survives a random "matching failure" with
probability 0.9 and gets Gaussian pixel noise (sigma 0.3 px). Points seen by fewer than 2 views are
dropped, so track lengths range from 2 to ``num_views``: box sides are seen by few ring views (tracks
2-3), ground and box top by most views (tracks 5-10); with the defaults ~70% have track >= 5.
``seed`` drives the camera jitter, point sampling, matching failures and pixel noise.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List, Tuple, Union

import numpy as np

from stars_gs_ns.synthetic.common import (
    SKY_RGB,
    RayScene,
    build_reconstruction,
    camera_center,
    intrinsics,
    look_at,
    observe_points,
    render_view,
    save_image,
    write_mesh_ply,
    write_reconstruction,
)
from stars_gs_ns.synthetic.scene_dir import scene_output_dir

GENERATOR = "stars_gs_ns.synthetic.tiny"

# ---- scene constants (metres) ----
GROUND_HALF = 14.0  # wide enough that no view sees past it (no sky in aerial views)
BOX_MIN = np.array([-1.0, -0.75, 0.0])
BOX_MAX = np.array([1.0, 0.75, 1.2])
H_FOV_DEG = 60.0
RING_RADIUS = 3.5
RING_HEIGHT = 5.5
NADIR_HEIGHT = 7.0
LOOK_AT = np.array([0.0, 0.0, 0.4])
GROUND_POINT_RADIUS = 4.5
PIXEL_NOISE_PX = 0.3
KEEP_OBSERVATION_PROB = 0.9
MAX_VIEW_ANGLE_DEG = 80.0

SURFACE_GROUND = 0
SURFACE_BOX = 1


def _box_faces() -> List[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(origin, edge_u, edge_v) for the 5 visible box faces, with edge_u x edge_v pointing outward."""
    x0, y0, z0 = BOX_MIN
    x1, y1, z1 = BOX_MAX
    dx, dy, dz = BOX_MAX - BOX_MIN
    ex, ey, ez = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
    return [
        (np.array([x0, y0, z1]), ex, ey),  # top (+z)
        (np.array([x0, y0, z0]), ez, ey),  # -x
        (np.array([x1, y0, z0]), ey, ez),  # +x
        (np.array([x0, y0, z0]), ex, ez),  # -y
        (np.array([x0, y1, z0]), ez, ex),  # +y
    ]


def _quad_tris(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    verts = np.stack([o, o + u, o + u + v, o + v])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    return verts, tris


def _meshes() -> Dict[int, Tuple[np.ndarray, np.ndarray]]:
    """Vertices / triangles (outward / upward facing) per surface id."""
    g = GROUND_HALF
    ground = _quad_tris(np.array([-g, -g, 0.0]), np.array([2 * g, 0, 0]), np.array([0, 2 * g, 0]))
    verts, tris = [], []
    for o, u, v in _box_faces():
        qv, qt = _quad_tris(o, u, v)
        tris.append(qt + 4 * len(verts))
        verts.append(qv)
    box = (np.concatenate(verts), np.concatenate(tris))
    return {SURFACE_GROUND: ground, SURFACE_BOX: box}


def _texture(points: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """Procedural colour in [0, 1] for world points on a given surface (vectorised)."""
    p = np.asarray(points, dtype=np.float64)
    out = np.empty((len(p), 3))
    tau = 2 * np.pi
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    g = surface == SURFACE_GROUND
    if g.any():
        xg, yg = x[g], y[g]
        checker = ((np.floor(xg) + np.floor(yg)) % 2) * 0.12
        r = 0.42 + 0.22 * np.sin(tau * xg / 1.3) * np.sin(tau * yg / 1.1) + 0.12 * np.sin(tau * (xg + 2 * yg) / 1.4)
        gr = 0.48 + 0.2 * np.sin(tau * (xg - yg) / 0.9) + 0.1 * np.cos(tau * yg / 0.6) + checker
        b = 0.30 + 0.15 * np.cos(tau * xg / 2.0) + 0.12 * np.sin(tau * (2 * xg - yg) / 1.5)
        out[g] = np.stack([r, gr, b], 1)
    bx = ~g
    if bx.any():
        xb, yb, zb = x[bx], y[bx], z[bx]
        s = xb + yb  # varies along every vertical face and the top
        stripes = 0.15 * (np.floor(zb / 0.3) % 2)
        r = 0.70 + 0.2 * np.sin(tau * s / 0.6) * np.cos(tau * zb / 0.7) + stripes
        gr = 0.32 + 0.18 * np.sin(tau * (xb - yb + zb) / 0.5)
        b = 0.22 + 0.15 * np.cos(tau * (s - zb) / 0.8) + 0.1 * np.sin(tau * zb / 0.45)
        out[bx] = np.stack([r, gr, b], 1)
    return np.clip(out, 0.0, 1.0)


def _cameras(num_views: int, rng: np.random.Generator) -> List[np.ndarray]:
    n_nadir = 2 if num_views >= 6 else 1
    n_ring = num_views - n_nadir
    poses = []
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(n_ring):
        a = phase + 2 * np.pi * i / n_ring + rng.normal(0, 0.05)
        h = RING_HEIGHT + rng.normal(0, 0.2)
        c = np.array([RING_RADIUS * np.cos(a), RING_RADIUS * np.sin(a), h])
        poses.append(look_at(c, LOOK_AT + rng.normal(0, 0.1, 3), np.array([0.0, 0.0, 1.0])))
    nadir_offsets = [np.array([0.9, 0.5]), np.array([-0.7, -0.6])][:n_nadir]
    for off in nadir_offsets:
        c = np.array([off[0], off[1], NADIR_HEIGHT + rng.normal(0, 0.2)])
        target = np.array([0.3 * off[0], 0.3 * off[1], 0.0])  # slight tilt: "near" nadir
        poses.append(look_at(c, target, np.array([0.0, 1.0, 0.0])))
    return poses


def _sample_surface(num_points: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, outward normals and surface ids: 1/3 on the box (area-weighted over faces), 2/3 on the ground."""
    n_box = num_points // 3
    n_ground = num_points - n_box
    faces = _box_faces()
    areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in faces])
    face_idx = rng.choice(len(faces), size=n_box, p=areas / areas.sum())
    uv = rng.uniform(0.02, 0.98, size=(n_box, 2))  # keep off the edges
    box_pts = np.empty((n_box, 3))
    box_nrm = np.empty((n_box, 3))
    for k, (o, u, v) in enumerate(faces):
        m = face_idx == k
        box_pts[m] = o + uv[m, :1] * u + uv[m, 1:] * v
        nrm = np.cross(u, v)
        box_nrm[m] = nrm / np.linalg.norm(nrm)
    # ground points in a disc around the box (what most views see), outside the box footprint
    gpts = []
    while sum(len(a) for a in gpts) < n_ground:
        cand = rng.uniform(-GROUND_POINT_RADIUS, GROUND_POINT_RADIUS, size=(2 * n_ground, 2))
        inside_box = np.all((cand >= BOX_MIN[:2] - 0.02) & (cand <= BOX_MAX[:2] + 0.02), axis=1)
        cand = cand[(np.linalg.norm(cand, axis=1) <= GROUND_POINT_RADIUS) & ~inside_box]
        gpts.append(cand)
    g2 = np.concatenate(gpts)[:n_ground]
    ground_pts = np.concatenate([g2, np.zeros((n_ground, 1))], 1)
    ground_nrm = np.tile([0.0, 0.0, 1.0], (n_ground, 1))
    pts = np.concatenate([box_pts, ground_pts])
    nrm = np.concatenate([box_nrm, ground_nrm])
    sid = np.concatenate([np.full(n_box, SURFACE_BOX), np.full(n_ground, SURFACE_GROUND)])
    return pts, nrm, sid


def _shade(hits) -> np.ndarray:
    return _texture(hits.points, hits.labels)


def make_tiny_scene(
    out_dir: Union[str, Path],
    *,
    seed: int = 0,
    num_views: int = 10,
    width: int = 64,
    height: int = 48,
    num_points: int = 600,
    text_model: bool = False,
    model_dir: str = "sparse/0",
) -> Path:
    """Write the tiny scene described in the module docstring to ``out_dir`` and return ``out_dir``.

    Deterministic for a given set of arguments. ``model_dir`` is the model sub-path relative to
    ``out_dir`` ("sparse/0" is COLMAP's layout, "colmap/sparse/0" is what ns-process-data writes).
    An earlier scene in ``out_dir`` is replaced, but only what its generator wrote (the manifest rule
    of :mod:`stars_gs_ns.synthetic.scene_dir`); a failed run leaves it as it was.
    """
    if num_views < 3:
        raise ValueError("make_tiny_scene needs num_views >= 3")
    out = Path(out_dir)
    if not model_dir or Path(model_dir).is_absolute() or ".." in Path(model_dir).parts:
        raise ValueError(f"model_dir must be a relative path inside the scene, got {model_dir!r}")
    entries = ("images", Path(model_dir).parts[0], "gt")
    with scene_output_dir(out, GENERATOR, entries) as tmp:
        _write_tiny_scene(tmp, seed, num_views, width, height, num_points, text_model, model_dir)
    return out


def _write_tiny_scene(out_dir: Path, seed: int, num_views: int, width: int, height: int, num_points: int,
                      text_model: bool, model_dir: str) -> None:
    """Render the images and write the COLMAP model and ground truth into the empty folder ``out_dir``."""
    rng = np.random.default_rng(seed)

    # ---- geometry and ray-casting scene (one geometry per surface, labelled with the surface id) ----
    meshes = _meshes()
    scene = RayScene([(v, t, sid) for sid, (v, t) in meshes.items()])

    fx = fy = 0.5 * width / math.tan(math.radians(H_FOV_DEG) / 2)
    K = intrinsics(fx, fy, width / 2.0, height / 2.0)
    w2cs = _cameras(num_views, rng)
    centers = [camera_center(P) for P in w2cs]

    # ---- render images (2x2 supersampling; COLMAP pixel convention: pixel centres at +0.5) ----
    img_dir = out_dir / "images"
    img_dir.mkdir()
    names = []
    for k, P in enumerate(w2cs):
        img, _ = render_view(scene, K, P, width, height, _shade, ss=2, background=SKY_RGB)
        name = f"view_{k:03d}.png"
        save_image(img_dir / name, img)
        names.append(name)

    # ---- sparse points and visibility-based tracks ----
    pts, nrm, sid = _sample_surface(num_points, rng)
    observations = [
        observe_points(
            scene, K, P, width, height, pts, nrm, rng,
            view_index=k,
            keep_prob=KEEP_OBSERVATION_PROB,
            pixel_noise_px=PIXEL_NOISE_PX,
            max_view_angle_deg=MAX_VIEW_ANGLE_DEG,
        )
        for k, P in enumerate(w2cs)
    ]

    # ---- COLMAP model (points seen by >= 2 views) ----
    colors = np.round(_texture(pts, sid) * 255).astype(np.uint8)
    rec, valid = build_reconstruction(K, width, height, w2cs, names, observations, pts, colors, min_track=2)
    write_reconstruction(rec, out_dir / model_dir, text=text_model)

    # ---- ground truth ----
    gt = out_dir / "gt"
    gt.mkdir()
    all_v, all_t, _ = scene.merged()
    write_mesh_ply(gt / "mesh.ply", all_v, all_t)
    info = {
        "units": "metres",
        "up": [0.0, 0.0, 1.0],
        "ground": {"z": 0.0, "half_extent": GROUND_HALF},
        "box": {"min": BOX_MIN.tolist(), "max": BOX_MAX.tolist()},
        "camera": {"model": "PINHOLE", "width": width, "height": height, "params": [fx, fy, K[0, 2], K[1, 2]]},
        "camera_centers": {names[k]: centers[k].tolist() for k in range(len(w2cs))},
        "num_points": int(valid.sum()),
        "seed": seed,
    }
    (gt / "scene.json").write_text(json.dumps(info, indent=2))
