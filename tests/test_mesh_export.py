"""Median-depth TSDF: analytic fusion, camera frames, and the demo end to end (preset tiny)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stars_gs_ns.export.tsdf import TSDFParams, colmap_camera_from_ns, fuse_views


def _look_down(center, K, W, H, plane_z=0.0):
    """Analytic depth of the plane z = plane_z for a camera at `center` looking straight down."""
    # OpenCV camera looking along world -z: x_cam = x, y_cam = -y, z_cam = -z
    w2c = np.eye(4)
    w2c[:3, :3] = np.diag([1.0, -1.0, -1.0])
    w2c[:3, 3] = -w2c[:3, :3] @ center
    depth = np.full((H, W), center[2] - plane_z, np.float32)
    return depth, w2c


def test_fuse_flat_plane_from_three_cameras():
    W, H = 80, 60
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    views = []
    for c in ([0.0, 0.0, 5.0], [0.5, 0.0, 5.0], [0.0, 0.5, 5.0]):
        depth, w2c = _look_down(np.array(c), K, W, H)
        views.append((depth, np.full((H, W, 3), 0.5, np.float32), K, w2c))
    mesh = fuse_views(iter(views), TSDFParams(voxel_size=0.1, weight_threshold=2.0, min_cluster_triangles=10))
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    assert np.abs(v[:, 2]).max() < 0.06  # the zero crossing sits on the plane (within ~half a voxel)
    # footprint: the views overlap over about +-3.3 m in x and +-2.5 m in y at 5 m
    assert v[:, 0].min() < -2.5 and v[:, 0].max() > 2.5 and v[:, 1].min() < -1.8 and v[:, 1].max() > 1.8


def test_weight_threshold_drops_single_view_geometry():
    W, H = 40, 30
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    depth, w2c = _look_down(np.array([0.0, 0.0, 4.0]), K, W, H)
    views = [(depth, np.zeros((H, W, 3), np.float32), K, w2c)]
    seen_once = fuse_views(iter(views), TSDFParams(voxel_size=0.1, weight_threshold=0.5))
    assert len(seen_once.triangles) > 0
    with pytest.raises(ValueError, match="no views"):
        fuse_views(iter([]), TSDFParams(voxel_size=0.1))
    strict = fuse_views(iter(views), TSDFParams(voxel_size=0.1, weight_threshold=2.0))
    assert len(strict.triangles) == 0


def test_cameras_map_back_to_colmap_poses(tiny_scene):
    """Our nerfstudio->COLMAP camera mapping reproduces pycolmap's cam_from_world exactly."""
    import pycolmap

    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig

    out = StarsColmapDataParserConfig(data=tiny_scene).setup().get_dataparser_outputs("train")
    T = out.dataparser_transform.numpy()
    s = float(out.dataparser_scale)
    rec = pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0"))
    by_name = {img.name: img for img in rec.images.values()}
    for i, fname in enumerate(out.image_filenames):
        ours = colmap_camera_from_ns(out.cameras.camera_to_worlds[i].numpy(), T, s)
        ref = by_name[Path(fname).name].cam_from_world()
        ref = ref.matrix() if hasattr(ref, "matrix") else ref
        assert np.allclose(ours[:3, :], np.asarray(ref), atol=1e-4), fname


def test_demo_tiny_end_to_end(tmp_path):
    """`stars-gs demo --preset tiny`: scene -> training -> mesh -> P/R/F1 + report, in CI."""
    out = tmp_path / "demo"
    proc = subprocess.run(
        [str(Path(sys.executable).parent / "stars-gs"), "demo", "--preset", "tiny", "--output-dir", str(out),
         "--iterations", "120"],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for key in ("precision", "recall", "f1", "psnr", "ssim", "mesh_triangles"):
        assert key in summary
    assert 0.0 <= summary["f1"] <= 1.0 and summary["mesh_triangles"] > 0
    assert summary["psnr"] > 12.0
    geo = json.loads((out / "geometry.json").read_text())
    assert abs(geo["f1"] - summary["f1"]) < 1e-3
    assert (out / "geometry.png").stat().st_size > 10_000
    assert summary["mesh_png"] == str(out / "mesh.png") and (out / "mesh.png").stat().st_size > 10_000
    # the mesh lies in the COLMAP frame of the scene: most of it inside the site's crop box
    import open3d as o3d

    meta = json.loads((out / "scene" / "gt" / "meta.json").read_text())
    poly = np.asarray(meta["crop_polygon"])
    v = np.asarray(o3d.io.read_triangle_mesh(str(out / "mesh.ply")).vertices)
    inside = (v[:, 0] >= poly[:, 0].min()) & (v[:, 0] <= poly[:, 0].max()) & (v[:, 1] >= poly[:, 1].min()) & (
        v[:, 1] <= poly[:, 1].max())
    assert inside.mean() > 0.8
    assert "f1" in proc.stdout and "geometry.png" in proc.stdout
