"""Tests for the procedural aerial scene generator (:mod:`stars_gs_ns.synthetic.aerial`), preset ``tiny``."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict

import numpy as np
import pycolmap
import pytest
from PIL import Image

import stars_gs_ns.synthetic.aerial as aerial
from stars_gs_ns.synthetic.aerial import FACADE, MATERIALS, make_aerial_scene, preset_params
from stars_gs_ns.synthetic.common import SKY_RGB, RayScene, pixel_rays

SEED = 0


def file_hashes(root: Path) -> Dict[str, str]:
    files = [f for f in sorted(root.rglob("*")) if f.is_file()]
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def leftovers(folder: Path):
    return [p.name for p in folder.iterdir() if ".tmp" in p.name or ".old" in p.name]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "tiny", preset="tiny", seed=SEED, progress=False)


@pytest.fixture(scope="module")
def meta(scene) -> dict:
    return json.loads((scene / "gt" / "meta.json").read_text())


@pytest.fixture(scope="module")
def rec(scene):
    return pycolmap.Reconstruction(str(scene / "sparse" / "0"))


@pytest.fixture(scope="module")
def gt(scene) -> RayScene:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(scene / "gt" / "mesh.ply"))
    mats = np.load(scene / "gt" / "mesh_materials.npy").astype(np.int64)
    tris = np.asarray(mesh.triangles)
    assert len(mats) == len(tris) > 1000
    return RayScene([(np.asarray(mesh.vertices), tris, mats)])


@pytest.fixture(scope="module")
def lidar(scene):
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(scene / "gt" / "lidar.ply"))
    pts = pcd.point.positions.numpy().astype(np.float64)
    nrm = pcd.point.normals.numpy().astype(np.float64)
    mat = pcd.point["material"].numpy().ravel()
    assert len(pts) == len(nrm) == len(mat) > 10000
    return pts, nrm, mat


def cameras(rec):
    """(name, K, w2c [3, 4], pycolmap camera, image) per image, in name order."""
    out = []
    for im in sorted(rec.images.values(), key=lambda im: im.name):
        cam = rec.cameras[im.camera_id]
        out.append((im.name, cam.calibration_matrix(), im.cam_from_world().matrix(), cam, im))
    return out


def ground_hit(gt: RayScene, K, w2c, uv: np.ndarray) -> np.ndarray:
    """World points where the rays through pixels ``uv`` [N, 2] first hit the GT mesh (nan on a miss)."""
    d = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T @ w2c[:, :3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = -(w2c[:, :3].T @ w2c[:, 3])
    res = gt.cast(np.broadcast_to(c, d.shape), d)
    return np.where(res.hit[:, None], c + np.where(res.hit, res.t, 0)[:, None] * d, np.nan)


def in_polygon(poly: np.ndarray, xy: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Points inside a counter-clockwise convex polygon grown by ``tol``."""
    ok = np.ones(len(xy), dtype=bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        e = b - a
        n = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        ok &= (xy - a) @ n <= tol
    return ok


# ---------------------------------------------------------------------------- files, determinism
def test_output_layout(scene, meta, rec):
    images = sorted((scene / "images").glob("*.png"))
    assert len(images) == 16 == meta["num_cameras"] == rec.num_images()
    assert {Image.open(f).size for f in images} == {(96, 72)}
    assert sorted(im.name for im in rec.images.values()) == [f.name for f in images]
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (scene / "sparse" / "0" / name).is_file()
    for name in ("mesh.ply", "lidar.ply", "meta.json", "mesh_materials.npy"):
        assert (scene / "gt" / name).is_file()
    assert meta["units"] == "m" and meta["frame"] == "colmap" and meta["seed"] == SEED and meta["preset"] == "tiny"
    assert meta["image_size"] == [96, 72]
    poly = np.array(meta["crop_polygon"])
    assert poly.shape[1] == 2 and len(poly) >= 3
    zmin, zmax = meta["z_range"]
    assert zmin < zmax
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (96, 72)
    kinds = [c["kind"] for c in meta["cameras"]]
    assert kinds.count("nadir") >= 2 and {"oblique_px", "oblique_nx", "oblique_py", "oblique_ny"} <= set(kinds)
    assert not leftovers(scene.parent)


def test_same_seed_identical_other_seed_different(scene, tmp_path):
    ref = file_hashes(scene)
    again = file_hashes(make_aerial_scene(tmp_path / "again", preset="tiny", seed=SEED, progress=False))
    assert again == ref
    other = file_hashes(make_aerial_scene(tmp_path / "other", preset="tiny", seed=SEED + 1, progress=False))
    assert set(other) >= {"gt/mesh.ply", "gt/lidar.ply", "sparse/0/points3D.bin"}
    differ = [k for k in ref if other.get(k) != ref[k]]
    for key in ("gt/mesh.ply", "gt/lidar.ply", "gt/meta.json", "sparse/0/points3D.bin", "sparse/0/images.bin"):
        assert key in differ
    images = [k for k in ref if k.startswith("images/")]
    assert sum(k in differ for k in images) == len(images)


# ---------------------------------------------------------------------------- cameras
def test_every_camera_sees_the_scene(scene, rec, gt, meta):
    half = meta["site_size"] / 2
    sky = np.round(SKY_RGB * 255).astype(np.uint8)
    for name, K, w2c, cam, _ in cameras(rec):
        o, d = pixel_rays(K, w2c, cam.width, cam.height, 1)
        res = gt.cast(o, d)
        assert res.hit.mean() > 0.98, name
        p = o[res.hit] + res.t[res.hit, None] * d[res.hit]
        on_site = (np.abs(p[:, 0]) <= half) & (np.abs(p[:, 1]) <= half)
        assert on_site.mean() > 0.3, f"{name} sees little of the site"
        img = np.asarray(Image.open(scene / "images" / name).convert("RGB"))
        assert np.all(img == sky, axis=2).mean() < 0.02, f"{name} is mostly background"
        assert img.std() > 15, f"{name} has no texture"
        # enough high-frequency detail for photometric training
        gx = np.abs(np.diff(img.astype(np.float64).mean(axis=2), axis=1))
        assert np.median(gx) > 1.0, name


def test_crop_polygon_covers_cameras(rec, gt, meta):
    poly = np.array(meta["crop_polygon"])
    for name, K, w2c, cam, _ in cameras(rec):
        kind = next(c["kind"] for c in meta["cameras"] if c["name"] == name)
        center_hit = ground_hit(gt, K, w2c, np.array([[cam.width / 2, cam.height / 2]]))
        assert in_polygon(poly, center_hit[:, :2], tol=1.0).all(), f"{name} does not look at the site"
        if kind == "nadir":  # the whole nadir footprint lies inside the crop polygon
            corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height]], dtype=np.float64)
            hit = ground_hit(gt, K, w2c, corners)
            assert in_polygon(poly, hit[:, :2], tol=2.0).all(), f"{name} footprint leaves the crop polygon"
    # and the crop polygon is covered by the images: every site point seen (unoccluded) by >= 3 views
    lo, hi = poly.min(0) + 1.0, poly.max(0) - 1.0
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 25), np.linspace(lo[1], hi[1], 25))
    top = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 500.0)])
    res = gt.cast(top, np.tile([0.0, 0.0, -1.0], (len(top), 1)))
    assert res.hit.all()
    pts = top + res.t[:, None] * np.array([0.0, 0.0, -1.0])
    seen = np.zeros(len(pts), dtype=int)
    for _, K, w2c, cam, _ in cameras(rec):
        pc = pts @ w2c[:, :3].T + w2c[:, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        inside = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        c = -(w2c[:, :3].T @ w2c[:, 3])
        d = pts - c
        dist = np.linalg.norm(d, axis=1)
        t = gt.cast(np.broadcast_to(c, d.shape), d / dist[:, None]).t
        seen += inside & (np.abs(t - dist) < 0.05)
    assert (seen >= 3).mean() > 0.9, np.bincount(seen)


# ---------------------------------------------------------------------------- sparse model
@pytest.fixture
def no_prompt(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("dataparser prompted interactively")

    monkeypatch.setattr("rich.prompt.Confirm.ask", fail)
    monkeypatch.setattr("nerfstudio.data.dataparsers.colmap_dataparser.Confirm.ask", fail)


def test_model_loads_in_dataparser(scene, rec, no_prompt):
    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig

    cfg = StarsColmapDataParserConfig(data=scene)
    assert cfg.tau_track == 5
    out = cfg.setup().get_dataparser_outputs("train")
    md = out.metadata
    track = np.array([p.track.length() for p in rec.points3D.values()])
    n_kept = int((track >= 5).sum())
    assert len(md["points3D_ids"]) == n_kept > 500
    assert (md["points3D_track_length"].numpy() >= 5).all()
    # realistic, varied track lengths
    assert 3.0 < track.mean() < 15.0
    assert track.min() >= 2 and track.max() >= 10 and track.std() > 1.5
    assert 0.3 < (track >= 5).mean() < 0.95
    assert len(out.image_filenames) >= 12 and all(Path(f).is_file() for f in out.image_filenames)


def test_sparse_points_near_mesh_with_noise(rec, gt, meta):
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    dist = gt.distance(xyz)
    bound = meta["sparse"]["jitter_bound_m"]
    sigma = meta["sparse"]["jitter_sigma_m"]
    assert 0 < bound < 0.5
    assert dist.max() < bound + 1e-3
    assert np.median(dist) > 0.2 * sigma  # the jitter is really there
    err = np.array([p.error for p in rec.points3D.values()])
    assert 0.2 < np.mean(err) < 3.0  # pixel noise + 3D jitter, reprojection still consistent


def test_observations_are_visible_pixels(rec, gt):
    """Each observation's ray (through the noisy 2D point) passes close to its 3D point."""
    for _, K, w2c, cam, im in cameras(rec)[:4]:
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        assert len(obs) > 50
        uv = np.array([o[0] for o in obs])
        xyz = np.array([o[1] for o in obs])
        proj = np.array([cam.img_from_cam(w2c[:, :3] @ x + w2c[:, 3]) for x in xyz])
        assert np.median(np.linalg.norm(proj - uv, axis=1)) < 2.0


# ---------------------------------------------------------------------------- ground truth
def test_lidar_in_colmap_frame(rec, gt, lidar):
    """Project GT LiDAR points with the COLMAP cameras; the ray-cast depth of gt/mesh.ply through that pixel
    matches the point's depth for the (visible) points."""
    pts, _, mat = lidar
    for name, K, w2c, cam, im in cameras(rec)[::3]:
        pc = pts @ w2c[:, :3].T + w2c[:, 3]
        front = pc[:, 2] > 0.5
        uv = np.array(cam.img_from_cam(pc[front]))  # pycolmap's projection
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        q, uv = pts[front][inside], uv[inside]
        assert len(q) > 1000, name
        sel = np.random.default_rng(0).choice(len(q), size=min(4000, len(q)), replace=False)
        q, uv, mat_q = q[sel], uv[sel], mat[front][inside][sel]
        rays = np.array(cam.cam_from_img(uv))  # normalized image coordinates
        d = np.column_stack([rays, np.ones(len(rays))]) @ w2c[:, :3]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = im.projection_center()
        res = gt.cast(np.broadcast_to(c, d.shape), d)
        diff = np.abs(res.t - np.linalg.norm(q - c, axis=1))
        visible = diff < 0.5
        assert visible.mean() > 0.4, name
        assert np.median(diff[visible]) < 0.02, name
        assert (diff[visible] < 0.05).mean() > 0.95, name
        # ... and on the same surface: the material of the mesh triangle hit matches the point's
        assert (res.label[visible] == mat_q[visible]).mean() > 0.99, name


def test_lidar_like_airborne_scan(lidar, gt, meta):
    pts, nrm, mat = lidar
    poly = np.array(meta["crop_polygon"])
    assert in_polygon(poly, pts[:, :2], tol=2.5).all()
    zmin, zmax = meta["z_range"]
    assert pts[:, 2].min() >= zmin and pts[:, 2].max() <= zmax
    # first returns of a near-vertical scan lie on the mesh and facades are sparse
    assert np.percentile(gt.distance(pts), 95) < 0.04
    vertical = np.abs(nrm[:, 2]) < 0.3
    areas = meta["stats"]["site_area_by_material_m2"]
    facade_share = areas[MATERIALS[FACADE]] / sum(areas.values())
    assert facade_share > 0.15
    assert vertical.mean() < 0.25 * facade_share
    assert (mat == FACADE).mean() < 0.25 * facade_share
    area = np.prod(poly.max(0) - poly.min(0))
    assert len(pts) / area > 8  # dense


def test_scene_contents(meta, lidar, gt):
    pts, nrm, _ = lidar
    stats = meta["stats"]
    for kind in ("flat", "wing", "gabled", "dome"):
        assert stats["buildings_by_type"].get(kind, 0) >= 1, kind
    assert stats["num_trees"] >= 3 and stats["num_poles"] >= 1 and stats["num_overpasses"] == 1
    assert len(meta["roads"]) >= 2

    def in_footprint(b, key="footprint", shrink=1.0):
        return in_polygon(np.array(b[key]), pts[:, :2], tol=-shrink)

    # LiDAR returns on flat roofs at several distinct heights
    heights = []
    for b in meta["buildings"]:
        for key, zkey in (("footprint", "roof_z"), ("wing_footprint", "wing_roof_z")):
            if b["type"] in ("flat", "wing") and key in b:
                on_roof = in_footprint(b, key) & (np.abs(pts[:, 2] - b[zkey]) < 0.08)
                if on_roof.sum() >= 10:
                    heights.append(b[zkey])
    assert len(np.unique(np.round(np.array(heights) / 1.0))) >= 3, heights
    # curved dome roof: returns above the eave with varying height and tilted normals
    dome = next(b for b in meta["buildings"] if b["type"] == "dome")
    r = np.hypot(pts[:, 0] - dome["center"][0], pts[:, 1] - dome["center"][1])
    on_dome = (r < dome["radius"] - 0.3) & (pts[:, 2] > dome["eave_z"] + 0.05)
    assert on_dome.sum() > 50
    assert np.ptp(pts[on_dome, 2]) > 0.5 * (dome["roof_z"] - dome["eave_z"])
    assert np.std(nrm[on_dome, 2]) > 0.05
    # gabled roofs: sloped returns (normals neither vertical nor horizontal)
    gab = next(b for b in meta["buildings"] if b["type"] == "gabled")
    on_gab = in_footprint(gab) & (pts[:, 2] > gab["eave_z"] - 0.5)
    assert on_gab.sum() > 30 and np.median(np.abs(nrm[on_gab, 2])) < 0.93
    # trees: canopy returns well above ground
    tree = meta["trees"][0]
    near = np.hypot(pts[:, 0] - tree["center"][0], pts[:, 1] - tree["center"][1]) < 0.5 * tree["radius"]
    assert near.any() and pts[near, 2].max() > tree["ground_z"] + 2.0


def test_overpass_hides_the_ground_from_lidar(meta, lidar, gt):
    pts, _, _ = lidar
    o = meta["overpass"]
    assert o["deck_bottom_z"] > o["deck_top_z"] - 1.5
    x0, x1 = o["x0"] + 2.0, o["x1"] - 2.0
    y0, y1 = o["y0"] + 2.0, o["y1"] - 2.0
    under = (pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1)
    on_deck = under & (np.abs(pts[:, 2] - o["deck_top_z"]) < 0.1)
    below = under & (pts[:, 2] < o["deck_bottom_z"] - 0.5)
    assert on_deck.sum() > 100
    assert below.sum() <= 0.01 * on_deck.sum()
    # ... although the mesh has ground (the road) under the deck
    gx, gy = np.meshgrid(np.linspace(x0, x1, 10), np.linspace(y0, y1, 5))
    org = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, o["deck_bottom_z"] - 0.2)])
    res = gt.cast(org, np.tile([0.0, 0.0, -1.0], (len(org), 1)))
    assert res.hit.all() and (res.t > 3.0).all()
    assert {int(v) for v in res.label} & {aerial.ROAD, aerial.PAVEMENT}


# ---------------------------------------------------------------------------- options, atomic writes, CLI
def test_overrides_and_atomic_replacement(scene, tmp_path, monkeypatch):
    out = make_aerial_scene(tmp_path / "s", preset="tiny", seed=3, num_views=9, width=64, height=48, progress=False)
    meta = json.loads((out / "gt" / "meta.json").read_text())
    assert meta["num_cameras"] == 9 and meta["params"]["num_views"] == 9
    assert {Image.open(f).size for f in (out / "images").iterdir()} == {(64, 48)}
    before = file_hashes(out)

    calls = {"n": 0}
    real = aerial.save_image

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(aerial, "save_image", flaky)
    with pytest.raises(KeyboardInterrupt):
        make_aerial_scene(out, preset="tiny", seed=4, progress=False)
    assert file_hashes(out) == before and not leftovers(tmp_path)
    monkeypatch.setattr(aerial, "save_image", real)

    # a folder that holds something else is never replaced
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        make_aerial_scene(other, preset="tiny", progress=False)
    assert (other / "notes.txt").read_text() == "keep me" and not leftovers(tmp_path)

    with pytest.raises(TypeError, match="unknown scene parameter"):
        preset_params("tiny", num_veiws=3)
    with pytest.raises(ValueError, match="unknown preset"):
        preset_params("huge")
    assert preset_params("tiny", width=None).width == preset_params("tiny").width


def test_synth_cli(tmp_path, capsys):
    import tyro

    from stars_gs_ns.synthetic.synth_cli import Synth

    args = ["--output-dir", str(tmp_path / "cli"), "--preset", "tiny", "--num-views", "8", "--no-progress"]
    cmd = tyro.cli(Synth, args=args)
    assert cmd.num_views == 8 and cmd.width is None
    cmd.main()
    text = capsys.readouterr().out
    assert f"ns-train stars-gs --data {tmp_path / 'cli'}" in text
    assert "mean track length" in text and "GT LiDAR points" in text
    assert len(list((tmp_path / "cli" / "images").iterdir())) == 8
