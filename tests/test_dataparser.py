"""Tests for the stars-colmap dataparser, the frame transforms and the tiny synthetic scene."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

import stars_gs_ns.data.dataparser as dp_module
from stars_gs_ns.data.dataparser import StarsColmapDataParser, StarsColmapDataParserConfig
from stars_gs_ns.data.transforms import (
    from_colmap_frame,
    load_dataparser_transform,
    mesh_from_colmap_frame,
    mesh_to_colmap_frame,
    to_colmap_frame,
)
from stars_gs_ns.utils.errors import StarsDataError

CALITERRA = Path("/work/shared/data/caliterra")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _no_prompt(monkeypatch):
    """nerfstudio's parser asks on stdin before downscaling; ours must never get there."""

    def fail(*args, **kwargs):
        raise AssertionError("dataparser prompted interactively")

    monkeypatch.setattr("rich.prompt.Confirm.ask", fail)
    monkeypatch.setattr("nerfstudio.data.dataparsers.colmap_dataparser.Confirm.ask", fail)


def parse(data: Path, split: str = "train", **kwargs):
    parser = StarsColmapDataParserConfig(data=data, **kwargs).setup()
    assert isinstance(parser, StarsColmapDataParser)
    return parser, parser.get_dataparser_outputs(split)


def colmap_points(model_dir: Path):
    rec = pycolmap.Reconstruction(str(model_dir))
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    track = np.array([rec.points3D[i].track.length() for i in ids], dtype=np.int64)
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    rgb = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8)
    return rec, ids, track, xyz, rgb


def copy_scene(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def error_message(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, "StarsDataError messages must be one line"
    return msg


# ---------------------------------------------------------------------------- points: ids, tracks, filter
@pytest.mark.parametrize("tau", [0, 3, 5, 8])
def test_track_filter_matches_pycolmap(tiny_scene, tau):
    _, out = parse(tiny_scene, tau_track=tau)
    _, ids, track, _, rgb = colmap_points(tiny_scene / "sparse" / "0")
    md = out.metadata
    expected = track >= tau
    got_ids = md["points3D_ids"].numpy()
    assert md["points3D_ids"].dtype == torch.int64 and md["points3D_track_length"].dtype == torch.int64
    assert len(got_ids) == int(expected.sum())
    assert len(np.unique(got_ids)) == len(got_ids)
    np.testing.assert_array_equal(np.sort(got_ids), ids[expected])
    # every per-point array is filtered the same way and stays aligned with the ids
    pos = np.searchsorted(ids, got_ids)
    np.testing.assert_array_equal(md["points3D_track_length"].numpy(), track[pos])
    np.testing.assert_array_equal(md["points3D_num_points2D"].numpy(), track[pos])
    np.testing.assert_array_equal(md["points3D_rgb"].numpy(), rgb[pos])
    for key in ("points3D_xyz", "points3D_error"):
        assert md[key].shape[0] == len(got_ids)
    assert (md["points3D_track_length"] >= tau).all()


def test_tiny_scene_tracks_vary(tiny_scene):
    _, _, track, _, _ = colmap_points(tiny_scene / "sparse" / "0")
    assert 0.5 < (track >= 5).mean() < 1.0  # the default filter keeps most points, drops some
    assert track.min() >= 2 and track.max() <= 10
    assert (tiny_scene / "gt" / "mesh.ply").is_file()
    assert len(list((tiny_scene / "images").glob("*.png"))) == 10


def test_max_2d_matches_arrays_filtered_too(tiny_scene):
    _, out = parse(tiny_scene, max_2D_matches_per_3D_point=-1)
    md = out.metadata
    n = md["points3D_ids"].shape[0]
    assert md["points3D_image_ids"].shape[0] == n and md["points3D_points2D_xy"].shape[0] == n
    n_obs = (md["points3D_image_ids"] >= 0).sum(dim=1)
    np.testing.assert_array_equal(n_obs.numpy(), md["points3D_track_length"].numpy())


# ---------------------------------------------------------------------------- layouts / formats
def _relayout(src: Path, dst: Path, src_model: str, dst_model: str) -> Path:
    copy_scene(src, dst)
    target = dst / dst_model
    if Path(src_model) != Path(dst_model):
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(dst / src_model), str(target))
        for d in (dst / "colmap", dst / "sparse"):  # drop now-empty parents
            if d.is_dir() and not any(d.rglob("*.*")):
                shutil.rmtree(d)
    return dst


@pytest.mark.parametrize("fmt", ["bin", "txt"])
@pytest.mark.parametrize("layout", ["sparse/0", "colmap/sparse/0"])
def test_layouts_and_formats(tiny_scene, tiny_scene_text, tmp_path, fmt, layout):
    src, src_model = (tiny_scene, "sparse/0") if fmt == "bin" else (tiny_scene_text, "colmap/sparse/0")
    scene = _relayout(src, tmp_path / "scene", src_model, layout)
    assert (scene / layout / f"points3D.{fmt}").is_file()
    parser, out = parse(scene)
    assert parser.model_dir == scene / layout
    _, ids, track, xyz, _ = colmap_points(scene / layout)
    np.testing.assert_array_equal(np.sort(out.metadata["points3D_ids"].numpy()), ids[track >= 5])
    assert len(out.image_filenames) == 8  # 10 views, eval every 8th
    # explicit colmap_path (same folder) also works
    _, out2 = parse(scene, colmap_path=Path(layout))
    torch.testing.assert_close(out2.metadata["points3D_xyz"], out.metadata["points3D_xyz"])


def test_text_and_binary_models_agree(tiny_scene, tiny_scene_text):
    _, a = parse(tiny_scene)
    _, b = parse(tiny_scene_text)
    np.testing.assert_array_equal(a.metadata["points3D_ids"].numpy(), b.metadata["points3D_ids"].numpy())
    torch.testing.assert_close(a.metadata["points3D_xyz"], b.metadata["points3D_xyz"], atol=1e-4, rtol=0)
    torch.testing.assert_close(a.cameras.camera_to_worlds, b.cameras.camera_to_worlds, atol=1e-4, rtol=0)


def test_explicit_colmap_path_wins(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    for pid in sorted(rec.points3D.keys())[::2]:
        rec.delete_point3D(pid)
    (scene / "colmap" / "sparse" / "0").mkdir(parents=True)
    rec.write(str(scene / "colmap" / "sparse" / "0"))  # a different model in the ns-process-data layout
    n_small = sum(p.track.length() >= 5 for p in rec.points3D.values())

    parser, out = parse(scene)  # default: nerfstudio's colmap/sparse/0 first
    assert parser.model_dir == scene / "colmap" / "sparse" / "0"
    assert len(out.metadata["points3D_ids"]) == n_small
    parser, out = parse(scene, colmap_path=Path("sparse/0"))
    assert parser.model_dir == scene / "sparse" / "0"
    assert len(out.metadata["points3D_ids"]) > n_small
    # an explicit path that does not exist is an error, even though other models exist
    with pytest.raises(StarsDataError) as ei:
        parse(scene, colmap_path=Path("sparse/1"))
    msg = error_message(ei)
    assert str(scene / "sparse" / "1") in msg and "--colmap-path" in msg


# ---------------------------------------------------------------------------- frames
def test_frame_round_trip(tiny_scene, tmp_path):
    _, out = parse(tiny_scene)
    path = tmp_path / "dataparser_transforms.json"
    out.save_dataparser_transform(path)  # nerfstudio's own writer
    T, s = load_dataparser_transform(path)
    assert T.shape == (3, 4) and isinstance(s, float)
    np.testing.assert_allclose(T, out.dataparser_transform.numpy(), atol=1e-7)

    rec, ids, _, xyz, _ = colmap_points(tiny_scene / "sparse" / "0")
    got_ids = out.metadata["points3D_ids"].numpy()
    ref = xyz[np.searchsorted(ids, got_ids)]
    ns_xyz = out.metadata["points3D_xyz"].numpy().astype(np.float64)
    np.testing.assert_allclose(to_colmap_frame(ns_xyz, T, s), ref, atol=1e-4)
    np.testing.assert_allclose(from_colmap_frame(ref, T, s), ns_xyz, atol=1e-5)
    np.testing.assert_allclose(to_colmap_frame(from_colmap_frame(ref, T, s), T, s), ref, atol=1e-9)

    # camera centres map back to COLMAP's projection centres too
    by_name = {im.name: im for im in rec.images.values()}
    centers = out.cameras.camera_to_worlds[:, :3, 3].numpy().astype(np.float64)
    expected = np.array([by_name[f.name].projection_center() for f in out.image_filenames])
    np.testing.assert_allclose(to_colmap_frame(centers, T, s), expected, atol=1e-4)


def test_mesh_transforms(tiny_scene):
    import open3d as o3d
    import trimesh

    T = np.array([[0.0, -1.0, 0.0, 0.3], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.1]])
    s = 0.25
    mesh = o3d.io.read_triangle_mesh(str(tiny_scene / "gt" / "mesh.ply"))
    v0 = np.asarray(mesh.vertices).copy()
    ns = mesh_from_colmap_frame(mesh, T, s)
    np.testing.assert_allclose(np.asarray(ns.vertices), from_colmap_frame(v0, T, s))
    np.testing.assert_allclose(np.asarray(mesh.vertices), v0)  # input untouched
    back = mesh_to_colmap_frame(ns, T, s)
    np.testing.assert_allclose(np.asarray(back.vertices), v0, atol=1e-9)

    tmesh = trimesh.Trimesh(vertices=v0, faces=np.asarray(mesh.triangles), process=False)
    np.testing.assert_allclose(mesh_to_colmap_frame(tmesh, T, s).vertices, to_colmap_frame(v0, T, s))

    tm = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    np.testing.assert_allclose(
        mesh_to_colmap_frame(tm, T, s).vertex["positions"].numpy(), to_colmap_frame(v0, T, s), atol=1e-5
    )


# ---------------------------------------------------------------------------- downscaling
def _tmp_leftovers(scene: Path):
    return [p.name for p in scene.iterdir() if ".tmp" in p.name]


def test_downscale_folder_created(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    _, out = parse(scene, downscale_factor=2)
    folder = scene / "images_2"
    assert folder.is_dir() and not _tmp_leftovers(scene)
    files = sorted(folder.glob("*.png"))
    assert len(files) == 10  # all views, not just the train split
    for f in files:
        assert Image.open(f).size == (32, 24)
    assert all(Path(f).parent == folder for f in out.image_filenames)
    assert int(out.cameras.width[0]) == 32 and int(out.cameras.height[0]) == 24
    # second run reuses the folder
    _, out = parse(scene, downscale_factor=2, eval_mode="all")
    assert len(out.image_filenames) == 10


def test_auto_downscale_creates_folder(tiny_scene, tmp_path, monkeypatch):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    monkeypatch.setattr(dp_module, "MAX_AUTO_RESOLUTION", 40)  # 64 px wide -> factor 2 like a 3200 px image
    _, out = parse(scene)
    assert Image.open(next((scene / "images_2").glob("*.png"))).size == (32, 24)
    assert int(out.cameras.width[0]) == 32 and not _tmp_leftovers(scene)


def test_interrupted_downscale_leaves_nothing(tiny_scene, tmp_path, monkeypatch):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    calls = {"n": 0}
    real_save = Image.Image.save

    def flaky_save(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return real_save(self, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "save", flaky_save)
    with pytest.raises(KeyboardInterrupt):
        parse(scene, downscale_factor=2)
    assert not (scene / "images_2").exists() and not _tmp_leftovers(scene)


def test_incomplete_downscaled_folder_is_an_error(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    (scene / "images_2").mkdir()
    with pytest.raises(StarsDataError) as ei:
        parse(scene, downscale_factor=2)
    msg = error_message(ei)
    assert "images_2" in msg and "delete" in msg


# ---------------------------------------------------------------------------- clear errors
def test_error_missing_model(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    shutil.rmtree(scene / "sparse")
    with pytest.raises(StarsDataError) as ei:
        parse(scene)
    msg = error_message(ei)
    assert "No COLMAP model" in msg
    for tried in ("colmap/sparse/0", "sparse/0"):
        assert str(scene / tried) in msg
    assert "--colmap-path" in msg


def test_error_missing_images_folder(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    shutil.rmtree(scene / "images")
    with pytest.raises(StarsDataError) as ei:
        parse(scene)
    msg = error_message(ei)
    assert str(scene / "images") in msg and "does not exist" in msg and "--images-path" in msg


def test_error_missing_image_files(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    (scene / "images" / "view_003.png").unlink()
    with pytest.raises(StarsDataError) as ei:
        parse(scene)
    msg = error_message(ei)
    assert "1 of 10" in msg and "view_003.png" in msg


def test_error_empty_model(tiny_scene, tmp_path):
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    shutil.rmtree(scene / "sparse" / "0")
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[55.0, 55.0, 32.0, 24.0], camera_id=1)
    )
    (scene / "sparse" / "0").mkdir()
    rec.write(str(scene / "sparse" / "0"))
    with pytest.raises(StarsDataError) as ei:
        parse(scene)
    msg = error_message(ei)
    assert "no registered images" in msg and str(scene / "sparse" / "0") in msg


def test_error_no_points_after_filter(tiny_scene):
    _, _, track, _, _ = colmap_points(tiny_scene / "sparse" / "0")
    with pytest.raises(StarsDataError) as ei:
        parse(tiny_scene, tau_track=100)
    msg = error_message(ei)
    assert f"all {len(track)} points" in msg and "tau_track=100" in msg
    assert f"stars-colmap --tau-track {track.max()}" in msg


def test_spec_import_and_cli_flag(tiny_scene):
    """The entry point imports without datamanagers, registers via nerfstudio's discovery (the circular
    import scenario) and `stars-colmap --tau-track N` is the CLI path the error message recommends."""
    code = (
        "import sys\n"
        "import stars_gs_ns.data.dataparser_spec as spec\n"
        "assert not [m for m in sys.modules if 'datamanagers' in m], 'spec pulled in a datamanager'\n"
        "import tyro\n"
        "from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig\n"
        "from nerfstudio.configs.dataparser_configs import all_dataparsers\n"
        "assert type(all_dataparsers['stars-colmap']).__name__ == 'StarsColmapDataParserConfig'\n"
        f"cfg = tyro.cli(FullImageDatamanagerConfig, args=['stars-colmap', '--data', {str(tiny_scene)!r}, "
        "'--tau-track', '2'])\n"
        "assert cfg.dataparser.tau_track == 2, cfg.dataparser\n"
        "print('ok')\n"
    )
    env = dict(os.environ)
    env["NERFSTUDIO_DATAPARSER_CONFIGS"] = "stars-colmap=stars_gs_ns.data.dataparser_spec:stars_colmap"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-3000:]


# ---------------------------------------------------------------------------- real scene
@pytest.mark.skipif(not (CALITERRA / "sparse" / "0").is_dir(), reason="caliterra scene not available")
def test_caliterra_real_scene():
    # sparse/0 from pycolmap 4.2.1 also has rigs.bin / frames.bin; nerfstudio's reader ignores them.
    parser, out = parse(CALITERRA, downscale_factor=2, eval_mode="all")
    assert parser.model_dir == CALITERRA / "sparse" / "0"
    assert len(out.image_filenames) == 75
    assert all(Path(f).parent.name == "images_2" for f in out.image_filenames)
    assert int(out.cameras.width[0]) == 800 and int(out.cameras.height[0]) == 600
    w, h = Image.open(out.image_filenames[0]).size
    assert (w, h) == (800, 600)
    md = out.metadata
    track = md["points3D_track_length"].numpy()
    assert (track >= 5).all() and len(track) > 1000
    rec = pycolmap.Reconstruction(str(CALITERRA / "sparse" / "0"))
    assert len(track) == sum(p.track.length() >= 5 for p in rec.points3D.values())
    ids = md["points3D_ids"].numpy()[:50]
    np.testing.assert_array_equal(track[:50], [rec.points3D[int(i)].track.length() for i in ids])
    assert not [p for p in CALITERRA.iterdir() if ".tmp" in p.name]


def test_only_a_downscaled_copy_is_used_without_a_factor(tiny_scene, tmp_path):
    """A scene shipped with images_2/ (and images_4/) but no images/: with no --downscale-factor the
    finest copy is used, with the intrinsics scaled to it, instead of an error."""
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    parse(scene, downscale_factor=2)
    parse(scene, downscale_factor=4)
    shutil.rmtree(scene / "images")
    parser, out = parse(scene, eval_mode="all")
    assert parser.config.downscale_factor == 2
    assert all(Path(f).parent.name == "images_2" for f in out.image_filenames) and len(out.image_filenames) == 10
    assert int(out.cameras.width[0]) == 32 and int(out.cameras.height[0]) == 24
    assert Image.open(out.image_filenames[0]).size == (32, 24)
