"""ns-train stars-gs on CPU -> checkpoint -> eval_setup / ns-eval / ns-viewer / ns-export."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

BIN = Path(sys.executable).parent
ITERS = 100


def _run(args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run(args, capture_output=True, text=True, env=env, **kw)
    assert proc.returncode == 0, f"{args[0]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_ns_train_lists_stars_gs():
    out = _run([str(BIN / "ns-train"), "--help"]).stdout
    assert "stars-gs" in out
    opts = _run([str(BIN / "ns-train"), "stars-gs", "--help"]).stdout
    assert "--pipeline.model.rasterizer" in opts
    assert "stars-colmap" in opts  # our dataparser is registered and the default


@pytest.fixture(scope="module")
def trained(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    args = [
        str(BIN / "ns-train"), "stars-gs",
        "--data", str(tiny_scene),
        "--output-dir", str(out),
        "--experiment-name", "tiny",
        "--timestamp", "t0",
        "--max-num-iterations", str(ITERS),
        "--steps-per-save", str(ITERS),
        "--steps-per-eval-all-images", "100000",
        "--vis", "tensorboard",
        "--machine.device-type", "cpu",
        "--pipeline.model.num-downscales", "0",
        "--pipeline.model.warmup-length", "10",
        "--pipeline.model.refine-every", "20",
        "--pipeline.model.densify-grad-thresh", "1e-9",  # every visible Gaussian grows
        "--pipeline.model.stop-split-at", "50",  # ... at steps 20 and 40 only, to keep CPU time low
        "--pipeline.model.sh-degree-interval", "20",
    ]
    t0 = time.time()
    proc = _run(args, timeout=900)
    config = out / "tiny" / "stars-gs" / "t0" / "config.yml"
    assert config.exists(), proc.stdout[-2000:]
    return config, time.time() - t0


def test_checkpoint_and_densification(trained, tiny_scene):
    config, _ = trained
    ckpts = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))
    assert ckpts, "no checkpoint written"
    import method_configs.stars_gs  # noqa: F401  (what nerfstudio's method discovery imports)

    state = torch.load(ckpts[-1], map_location="cpu")  # default weights_only under torch >= 2.6
    params = {k.split(".")[-1]: v for k, v in state["pipeline"].items() if ".gauss_params." in k}
    n = params["means"].shape[0]
    for name in ("planarity", "curvature", "scales", "quats", "opacities"):
        assert params[name].shape[0] == n, name
    assert torch.all((params["planarity"] >= 0) & (params["planarity"] <= 1))

    import pycolmap

    rec = pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0"))
    seeds = sum(1 for p in rec.points3D.values() if p.track.length() >= 5)
    # refinement at steps 20 and 40 with a near-zero growth threshold must have added Gaussians
    assert n > seeds, (n, seeds)


def test_eval_setup_and_outputs(trained):
    from nerfstudio.utils.eval_utils import eval_setup

    config, _ = trained
    _, pipeline, ckpt_path, step = eval_setup(config, test_mode="test")
    model = pipeline.model
    assert type(model).__name__ == "StarsGSModel"
    assert model.backend == "torch"
    cam = pipeline.datamanager.eval_dataset.cameras[0:1].to(model.device)
    outs = model.get_outputs_for_camera(cam)
    H, W = int(cam.height), int(cam.width)
    for key, ch in (("rgb", 3), ("depth", 1), ("accumulation", 1), ("normal", 3), ("planarity", 1), ("depth_sq", 1)):
        assert outs[key].shape == (H, W, ch), key
    hit = outs["accumulation"][..., 0] > 0.5
    assert hit.float().mean() > 0.5  # the scene fills the views
    n = outs["normal_cam"][hit]
    assert torch.allclose(n.norm(dim=-1), torch.ones_like(n[:, 0]), atol=1e-4)
    # E[d^2] >= E[d]^2 (variance of depths under compositing weights is non-negative)
    assert torch.all(outs["depth_sq"][hit] + 1e-4 >= outs["depth"][hit] ** 2)
    median = model.get_median_depth(cam)
    assert median.shape == (H, W, 1)
    m = median[hit][:, 0]
    assert torch.all(m > 0)
    # median and expected depth agree on a trained opaque surface to within a few percent of depth
    rel = ((m - outs["depth"][hit][:, 0]).abs() / outs["depth"][hit][:, 0]).median()
    assert rel < 0.1, rel
    batch = pipeline.datamanager.eval_dataset[0]
    metrics, _ = model.get_image_metrics_and_images(outs, batch)
    assert "lpips" not in metrics or 0.0 <= metrics["lpips"] <= 1.0
    # training must have improved on the seed-point initialization of the same model
    meta = pipeline.datamanager.train_dataparser_outputs.metadata
    init = type(model)(config=model.config, scene_box=model.scene_box, num_train_data=model.num_train_data,
                       seed_points=(meta["points3D_xyz"], meta["points3D_rgb"])).eval()
    init_metrics, _ = init.get_image_metrics_and_images(init.get_outputs_for_camera(cam), batch)
    assert metrics["psnr"] > init_metrics["psnr"] + 2.0, (metrics, init_metrics)


def test_ns_eval_and_export(trained, tmp_path):
    config, _ = trained
    out_json = tmp_path / "eval.json"
    _run([str(BIN / "ns-eval"), "--load-config", str(config), "--output-path", str(out_json)], timeout=600)
    res = json.loads(out_json.read_text())
    assert 5.0 < res["results"]["psnr"] < 60.0 and 0.0 < res["results"]["ssim"] <= 1.0
    _run([str(BIN / "ns-export"), "gaussian-splat", "--load-config", str(config), "--output-dir", str(tmp_path)],
         timeout=600)
    from plyfile import PlyData

    ply = PlyData.read(str(tmp_path / "splat.ply"))
    names = {p.name for p in ply["vertex"].properties}
    expected = {"x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"}
    assert expected <= names, expected - names
    xyz = np.stack([ply["vertex"][c] for c in "xyz"], -1)
    assert np.isfinite(xyz).all() and len(xyz) > 100


def test_stars_gs_export_gaussians_is_ns_export_in_the_colmap_frame(trained, tiny_scene, tmp_path):
    import pycolmap
    from plyfile import PlyData
    from scipy.spatial import cKDTree

    from stars_gs_ns.export.mesh import load_run

    config, _ = trained
    _run([str(BIN / "ns-export"), "gaussian-splat", "--load-config", str(config), "--output-dir", str(tmp_path / "ns")],
         timeout=600)
    _run([str(BIN / "stars-gs"), "export", "gaussians", "--load-config", str(config), "--output-dir",
          str(tmp_path / "ours")], timeout=600)
    ns = PlyData.read(str(tmp_path / "ns" / "splat.ply"))["vertex"]
    ours = PlyData.read(str(tmp_path / "ours" / "splat.ply"))["vertex"]
    assert [p.name for p in ours.properties] == [p.name for p in ns.properties]
    assert len(ours.data) == len(ns.data)
    _, transform, scale = load_run(config)
    xyz_ns = np.stack([ns[c] for c in "xyz"], -1).astype(np.float64)
    xyz = np.stack([ours[c] for c in "xyz"], -1).astype(np.float64)
    R, t = transform[:, :3], transform[:, 3]
    assert np.allclose(scale * (xyz @ R.T + t), xyz_ns, atol=1e-4)
    assert np.allclose(ours["opacity"], ns["opacity"])
    # the Gaussians sit on the scene's SfM points, which live in the COLMAP frame
    sfm = np.array([p.xyz for p in pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0")).points3D.values()])
    extent = np.linalg.norm(sfm.max(0) - sfm.min(0))
    dist, _ = cKDTree(sfm).query(xyz)
    assert np.median(dist) < 0.05 * extent, (np.median(dist), extent)


def test_stars_gs_export_mesh_lands_on_the_sfm_points(trained, tiny_scene, tmp_path):
    """The mesh is written in the COLMAP frame: the scene's SfM points lie on it; the grid is printed."""
    import open3d as o3d
    import pycolmap
    from scipy.spatial import cKDTree

    config, _ = trained
    proc = _run([str(BIN / "stars-gs"), "export", "mesh", "--load-config", str(config), "--output-dir",
                 str(tmp_path), "--voxel-size", "0.05"], timeout=600)
    assert "TSDF grid: voxel 0.05" in proc.stdout and "GiB" in proc.stdout
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    v = np.asarray(mesh.vertices)
    sfm = np.array([p.xyz for p in pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0")).points3D.values()])
    dist, _ = cKDTree(v).query(sfm)
    assert np.median(dist) < 3 * 0.05, np.median(dist)
    info = json.loads((tmp_path / "mesh.json").read_text())
    assert info["frame"] == "colmap" and 0 < info["grid"]["blocks_allocated"] <= info["grid"]["blocks_estimated"]


def test_export_regions_colours_gaussians_by_partition(trained, tiny_scene, tmp_path):
    from plyfile import PlyData

    config, _ = trained
    parts = tmp_path / "partitions"
    _run([str(BIN / "stars-gs"), "partition", "--data", str(tiny_scene), "--output-dir", str(parts), "--k-total", "2"],
         timeout=600)
    _run([str(BIN / "stars-gs"), "export", "regions", "--load-config", str(config), "--partition", str(parts),
          "--output-dir", str(tmp_path / "out")], timeout=600)
    doc = json.loads((parts / "partitions.json").read_text())
    ply = PlyData.read(str(tmp_path / "out" / "regions.ply"))["vertex"]
    assert set(np.unique(ply["region"])) <= {r["id"] for r in doc["regions"]} and len(ply.data) > 100
    # a Gaussian inside a region's SfM bounds mostly takes that region
    xyz = np.stack([ply[c] for c in "xyz"], -1)
    r0 = doc["regions"][0]
    lo, hi = np.array(r0["bounds"][0]), np.array(r0["bounds"][1])
    inside = ((xyz >= lo) & (xyz <= hi)).all(1)
    assert inside.any() and (ply["region"][inside] == r0["id"]).mean() > 0.5
    assert (tmp_path / "out" / "regions.png").stat().st_size > 10_000


def test_ns_viewer_loads_checkpoint(trained):
    config, _ = trained
    proc = subprocess.Popen(
        [str(BIN / "ns-viewer"), "--load-config", str(config), "--viewer.websocket-port", "7391"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    seen = ""
    try:
        deadline = time.time() + 180
        while time.time() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            seen += line
            if "7391" in line or "Viewer" in line and "running" in line.lower():
                break
    finally:
        proc.kill()
        proc.wait()
    assert "Traceback" not in seen, seen[-3000:]
    assert "Loading latest checkpoint" in seen or "Done loading checkpoint" in seen, seen[-3000:]


def test_camera_recovered_from_ray_bundle():
    from nerfstudio.cameras.cameras import Cameras

    from stars_gs_ns.geometry.gaussians import quat_to_rotmat
    from stars_gs_ns.model.ray_bundle import camera_from_ray_bundle

    R = quat_to_rotmat(torch.tensor([[0.3, -0.5, 0.2, 0.8]]))[0]
    c2w = torch.cat([R, torch.tensor([[1.0], [2.0], [3.0]])], 1)[None]
    cam = Cameras(camera_to_worlds=c2w, fx=55.0, fy=57.0, cx=31.0, cy=25.0, width=64, height=48)
    rec = camera_from_ray_bundle(cam.generate_rays(camera_indices=0))
    assert torch.allclose(rec.camera_to_worlds, c2w, atol=1e-5)
    for a, b in ((rec.fx, 55.0), (rec.fy, 57.0), (rec.cx, 31.0), (rec.cy, 25.0)):
        assert abs(float(a) - b) < 1e-3
    bundle = cam.generate_rays(camera_indices=0)
    bundle.origins = bundle.origins + torch.randn_like(bundle.origins)  # not one pinhole
    with pytest.raises(ValueError, match="full-image pinhole"):
        camera_from_ray_bundle(bundle)


def test_ns_export_tsdf(trained, tmp_path):
    """nerfstudio's stock TSDF exporter works on a stars-gs checkpoint (through the ray-bundle path)."""
    config, _ = trained
    _run([str(BIN / "ns-export"), "tsdf", "--load-config", str(config), "--output-dir", str(tmp_path),
          "--resolution", "48", "--downscale-factor", "1", "--batch-size", "4", "--texture-method", "tsdf"],
         timeout=600)
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "tsdf_mesh.ply"))
    assert len(mesh.triangles) > 100
