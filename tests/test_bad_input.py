"""Bad input fails fast with one line naming the file or flag and the fix.

Broken copies of the tiny aerial scene: zero-byte / truncated COLMAP files, focal length 0, one
registered image, NaN points, resized and corrupt images; out-of-range numbers of the partition,
dataparser and export configs; NaN mesh vertices in `eval geometry`; a missing --data folder.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
from stars_gs_ns.partition import io
from stars_gs_ns.partition.colmap_check import ColmapModelError
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition
from stars_gs_ns.utils.errors import StarsDataError

STARS_GS = str(Path(sys.executable).parent / "stars-gs")


@pytest.fixture(scope="module")
def aerial(tmp_path_factory):
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0, progress=False)


@pytest.fixture(autouse=True)
def _no_prompt(monkeypatch):
    monkeypatch.setattr("rich.prompt.Confirm.ask", lambda *a, **k: (_ for _ in ()).throw(AssertionError("prompted")))


def copy(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst, ignore=shutil.ignore_patterns("partitions"))
    return dst


def model(scene: Path) -> Path:
    return scene / "sparse" / "0"


def one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def parse(data: Path, **kwargs):
    return StarsColmapDataParserConfig(data=data, **kwargs).setup().get_dataparser_outputs("train")


# ---------------------------------------------------------------------------- model files
@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin"])
@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_truncated_or_empty_model_file_fails_fast_naming_it(aerial, tmp_path, name, damage):
    scene = copy(aerial, tmp_path / "scene")
    f = model(scene) / name
    data = f.read_bytes()
    f.write_bytes(b"" if damage == "empty" else data[: len(data) // 2 + 3])
    t0 = time.perf_counter()
    with pytest.raises(ColmapModelError) as exc:
        io.load_colmap(scene)
    msg = one_line(exc)
    assert str(f) in msg and "re-export the model from COLMAP" in msg
    with pytest.raises(StarsDataError) as exc:
        parse(scene, tau_track=0)
    assert str(f) in one_line(exc)
    assert time.perf_counter() - t0 < 10


def test_truncated_points_cli_exits_2_in_seconds(aerial, tmp_path):
    """Was: ~2 min and 17 GB, then std::bad_alloc (the tiny scene here: killed after 60 s)."""
    scene = copy(aerial, tmp_path / "scene")
    f = model(scene) / "points3D.bin"
    f.write_bytes(f.read_bytes()[:-1000])
    proc = subprocess.run([STARS_GS, "partition", "--data", str(scene)], capture_output=True, text=True, timeout=120)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr
    assert "points3D.bin is truncated" in errors[0]
    assert not (scene / "partitions").exists()


def _rewrite(scene: Path, edit) -> None:
    rec = pycolmap.Reconstruction(str(model(scene)))
    edit(rec)
    rec.write(str(model(scene)))


def test_zero_focal_length_is_refused(aerial, tmp_path):
    """Was: exit 0 with focal 0 (partition: all-ones masks; training: fx = 0)."""
    scene = copy(aerial, tmp_path / "scene")

    def zero_focal(rec):
        for cam in rec.cameras.values():
            cam.params = np.array([0.0, 0.0, cam.params[2], cam.params[3]])

    _rewrite(scene, zero_focal)
    with pytest.raises(ColmapModelError, match="cameras.bin gives camera 1 .*focal length 0"):
        io.load_colmap(scene)
    with pytest.raises(StarsDataError, match="focal length 0"):
        parse(scene)


def _one_image_model(scene: Path) -> None:
    from stars_gs_ns.synthetic.common import build_reconstruction

    rec = pycolmap.Reconstruction(str(model(scene)))
    im = rec.images[sorted(rec.images)[0]]
    cam = rec.cameras[im.camera_id]
    K = np.array([[cam.params[0], 0, cam.params[2]], [0, cam.params[1], cam.params[3]], [0, 0, 1]])
    seen = [p for p in im.points2D if p.has_point3D()]
    xyz = np.array([rec.points3D[p.point3D_id].xyz for p in seen])
    rgb = np.array([rec.points3D[p.point3D_id].color for p in seen])
    one, _ = build_reconstruction(K, cam.width, cam.height, [im.cam_from_world().matrix()], [im.name],
                                  [(np.arange(len(seen)), np.array([p.xy for p in seen]))], xyz, rgb, min_track=1)
    shutil.rmtree(model(scene))
    model(scene).mkdir(parents=True)
    one.write(str(model(scene)))


def test_model_with_one_image_is_refused(aerial, tmp_path):
    """Was: ZeroDivisionError in nerfstudio's pose scaling; a one-view partition (exit 0)."""
    scene = copy(aerial, tmp_path / "scene")
    _one_image_model(scene)
    with pytest.raises(ColmapModelError, match="1 registered image.*at least 2"):
        io.load_colmap(scene)
    with pytest.raises(StarsDataError, match="1 registered image.*at least 2"):
        parse(scene, tau_track=0)


def test_nan_points_are_dropped_with_a_count(aerial, tmp_path):
    """Was: `data must be finite` from scipy (partition), sklearn's NaN error at model init (ns-train)."""
    scene = copy(aerial, tmp_path / "scene")
    n = len(pycolmap.Reconstruction(str(model(scene))).points3D)

    def nan_points(rec):
        for pid in sorted(rec.points3D)[:5]:
            rec.points3D[pid].xyz = np.array([np.nan, 0.0, np.inf])

    _rewrite(scene, nan_points)
    with pytest.warns(RuntimeWarning, match=f"dropped 5 of {n} points with NaN / inf"):
        points, _ = io.load_colmap(scene)
    assert len(points) == n - 5 and np.isfinite(points.xyz).all()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = compute_partition(scene, PartitionConfig(), progress=False)
    assert np.isfinite(result.points.xyz).all()
    out = parse(scene, tau_track=0)
    xyz = out.metadata["points3D_xyz"].numpy()
    assert len(xyz) == n - 5 and np.isfinite(xyz).all()


# ---------------------------------------------------------------------------- images
def _image(scene: Path, i: int = 3) -> Path:
    return sorted((scene / "images").glob("*.png"))[i]


def test_resized_image_is_named(aerial, tmp_path):
    """Was: partition exit 0 (masks of the camera's size); ns-train AssertionError in the image cache."""
    scene = copy(aerial, tmp_path / "scene")
    img = _image(scene)
    Image.open(img).resize((48, 36)).save(img)
    with pytest.raises(ValueError, match=f"image {img} is 48x36 pixels but its COLMAP camera is 96x72") as exc:
        compute_partition(scene, PartitionConfig(), progress=False)
    one_line(exc)
    with pytest.raises(StarsDataError, match=f"image {img} is 48x36 pixels"):
        parse(scene)


def test_corrupt_image_is_named(aerial, tmp_path):
    """Was: UnidentifiedImageError / `OSError: image file is truncated` from PIL in the cache."""
    scene = copy(aerial, tmp_path / "scene")
    img = _image(scene)
    img.write_bytes(b"not a png")
    with pytest.raises(ValueError, match=f"cannot read image {img}"):
        compute_partition(scene, PartitionConfig(), progress=False)
    with pytest.raises(StarsDataError, match=f"cannot read image {img}"):
        parse(scene)


def test_truncated_image_data_is_named_when_the_cache_fails(aerial, tmp_path):
    """A PNG whose header is intact but whose pixels are cut: found only when decoded (training's
    image cache), then named instead of PIL's bare `image file is truncated`."""
    from stars_gs_ns.data.datamanager import _name_unreadable_image, first_unreadable_image

    scene = copy(aerial, tmp_path / "scene")
    img = _image(scene)
    img.write_bytes(img.read_bytes()[: img.stat().st_size // 3])
    files = sorted((scene / "images").glob("*.png"))
    assert first_unreadable_image(files)[0] == img
    with pytest.raises(StarsDataError, match=f"cannot decode image {img}"):
        with _name_unreadable_image(files):
            with Image.open(img) as im:
                im.load()


# ---------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("kwargs, flag", [
    (dict(tau_track=-3), "--tau-track"), (dict(knn=0), "--knn"), (dict(knn=-1), "--knn"),
    (dict(r_max_fraction=-1.0), "--r-max-fraction"), (dict(band_grow=-1.0), "--band-grow"),
    (dict(max_region_fraction=0.0), "--max-region-fraction"), (dict(k_total=0), "--k-total"),
    (dict(beta_z=-1.0), "--beta-z"), (dict(grid=(0, 2)), "--grid"), (dict(view_threshold=-0.1), "--view-threshold"),
    (dict(normal_source="bogus"), "--normal-source"),
])
def test_partition_numbers_are_checked_in_the_config(kwargs, flag):
    with pytest.raises(ValueError, match=flag) as exc:
        PartitionConfig(**kwargs)
    one_line(exc)


def test_partition_cli_refuses_a_bad_number_before_any_work(tmp_path, capsys, monkeypatch):
    """Was: `--tau-track -3` ran (keeping every point); now one line, exit 2, nothing read."""
    from stars_gs_ns.cli import entrypoint

    for flags in (["--tau-track", "-3"], ["--knn", "0"], ["--max-region-fraction", "0"]):
        monkeypatch.setattr(sys, "argv", ["stars-gs", "partition", "--data", str(tmp_path / "nope"), *flags])
        with pytest.raises(SystemExit) as exc:
            entrypoint()
        err = capsys.readouterr().err
        assert exc.value.code == 2 and f"error: {flags[0]} must be" in err and "Traceback" not in err


def test_dataparser_tau_track_is_checked_in_the_config(tmp_path):
    with pytest.raises(StarsDataError, match="--tau-track must be an integer >= 0"):
        StarsColmapDataParserConfig(data=tmp_path, tau_track=-3)


def test_export_mesh_numbers_are_checked_before_the_model_load(tmp_path):
    from stars_gs_ns.export.mesh import ExportMesh, ExportViews
    from stars_gs_ns.export.tsdf import TSDFParams

    cfg = tmp_path / "config.yml"
    cfg.write_text("not loaded")  # would take ~10 s to load if it were a run; the checks come first
    cases = [
        (lambda: ExportMesh(load_config=(cfg,), downscale=0), "--downscale must be an integer >= 1"),
        (lambda: ExportMesh(load_config=(cfg,), view_stride=0), "--view-stride must be an integer >= 1"),
        (lambda: ExportMesh(load_config=(cfg,), params=TSDFParams(voxel_size=0.0)), "--voxel-size must be a positive"),
        (lambda: ExportMesh(load_config=(cfg,), params=TSDFParams(voxel_size=-1.0)), "--voxel-size must be a positive"),
        (lambda: TSDFParams(sdf_trunc=-1.0), "--sdf-trunc must be a positive distance"),
        (lambda: TSDFParams(alpha_min=2.0), "--alpha-min"),
        (lambda: ExportMesh(load_config=(tmp_path / "missing.yml",)), "--load-config .* does not exist"),
        (lambda: ExportViews(load_config=cfg, downscale=0), "--downscale"),
        (lambda: ExportViews(load_config=cfg, median_threshold=1.0), "--median-threshold must be between 0 and 1"),
        (lambda: ExportViews(load_config=cfg, median_threshold=0.0), "--median-threshold must be between 0 and 1"),
    ]
    for make, match in cases:
        with pytest.raises(ValueError, match=match):
            make()


# ---------------------------------------------------------------------------- eval geometry, --data
def test_eval_geometry_warns_about_nan_vertices():
    from stars_gs_ns.evaluation.geometry import evaluate_geometry

    g = np.linspace(0, 10, 21)
    xx, yy = np.meshgrid(g, g)
    verts = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    idx = np.arange(xx.size).reshape(21, 21)
    faces = np.r_[np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()],
                  np.c_[idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()]]
    verts[[50, 51]] = np.nan
    ref = np.random.default_rng(0).uniform([0, 0, 0], [10, 10, 0], (3000, 3))
    with pytest.warns(RuntimeWarning, match=r"2 vertices with NaN / inf coordinates; \d+ of 800 faces"):
        evaluate_geometry((verts, faces), ref, tau=0.3)


def test_missing_data_folder_says_so(tmp_path):
    with pytest.raises(ValueError) as exc:
        io.find_model_dir(tmp_path / "nope")
    msg = one_line(exc)
    assert f"data folder {tmp_path / 'nope'} does not exist" in msg and "--data" in msg and "model_dir" not in msg
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError) as exc:
        io.find_model_dir(tmp_path / "empty")
    assert "model_dir" not in one_line(exc)
