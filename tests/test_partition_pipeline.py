"""`stars-gs partition` end to end on a synthetic aerial scene: outputs, masks, determinism, errors."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition


@pytest.fixture(scope="module")
def aerial(tmp_path_factory):
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0, progress=False)


def _hash_tree(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("method", ["structure", "grid", "density"])
def test_partition_outputs(aerial, tmp_path, method):
    cfg = PartitionConfig(method=method, k_total=8 if method == "density" else 12)
    result = compute_partition(aerial, cfg, progress=False)
    out = write_partition(result, aerial, cfg, tmp_path / "partitions", progress=False)
    doc = load_partition(out)
    assert doc["method"] == method and doc["n_points"] == len(result.points)
    ids = np.concatenate([np.asarray(r["point_ids"]) for r in doc["regions"]])
    assert len(ids) == len(np.unique(ids)) == len(result.points)  # every point in exactly one region
    for region in doc["regions"]:
        assert region["views"], f"region {region['id']} has no views"
        attrs = np.load(out / region["attributes"])
        assert np.array_equal(attrs["point_ids"], np.asarray(region["point_ids"]))
        assert attrs["planarity"].shape == attrs["curvature"].shape == (region["n_points"],)
        assert np.allclose(np.linalg.norm(attrs["normal"], axis=1), 1.0, atol=1e-5)
        # the hull mask covers the region's projected points in each of its views
        v = result.views.names.index(region["views"][0])
        mask = cv2.imread(str(out / region["masks"][region["views"][0]]), cv2.IMREAD_GRAYSCALE)
        assert mask.shape == (int(result.views.height[v]), int(result.views.width[v]))
        uv, z = result.views.project(v, attrs["xyz"])
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < mask.shape[1] - 0.5) & (uv[:, 1] >= 0) & (
            uv[:, 1] < mask.shape[0] - 0.5)
        px = np.round(uv[inside]).astype(int).clip(0, [mask.shape[1] - 1, mask.shape[0] - 1])
        assert (mask[px[:, 1], px[:, 0]] > 0).mean() > 0.99
    for band in doc["bands"]:
        a, b = band["regions"]
        assert a in doc["regions"][a]["neighbours"] or b in doc["regions"][a]["neighbours"]
        assert band["n_points"] > 0
    assert (out / "regions.ply").stat().st_size > 0 and (out / "preview.png").stat().st_size > 10_000


def test_offsite_pixels_join_every_region_mask(aerial, tmp_path):
    """Pixels outside the hull of all SfM points are in every region's mask (nobody else fits
    them); inside it, the mask is the region's own hull, as it is everywhere with the option off."""
    from stars_gs_ns.partition.view_assignment import hull_mask, project_region

    result = compute_partition(aerial, PartitionConfig(grid=(2, 1), method="grid"), progress=False)
    on = load_partition(write_partition(result, aerial, PartitionConfig(grid=(2, 1), method="grid"),
                                        tmp_path / "on", progress=False))
    off_cfg = PartitionConfig(grid=(2, 1), method="grid", offsite_in_every_region=False)
    off = load_partition(write_partition(result, aerial, off_cfg, tmp_path / "off", progress=False))
    views = result.views
    checked = 0
    for r_on, r_off in zip(on["regions"], off["regions"]):
        for name in r_on["views"]:
            v = views.names.index(name)
            site = hull_mask(project_region(views, v, result.points.xyz)[0], int(views.width[v]),
                             int(views.height[v])) > 0
            m_on = cv2.imread(str(tmp_path / "on" / r_on["masks"][name]), cv2.IMREAD_GRAYSCALE) > 0
            m_off = cv2.imread(str(tmp_path / "off" / r_off["masks"][name]), cv2.IMREAD_GRAYSCALE) > 0
            assert m_on[~site].all()
            assert np.array_equal(m_on[site], m_off[site])
            checked += int((~site).any())
    assert checked > 0  # the tiny scene's views do see beyond its SfM points


def test_partition_is_deterministic_and_atomic(aerial, tmp_path):
    cfg = PartitionConfig()
    first = write_partition(compute_partition(aerial, cfg, progress=False), aerial, cfg, tmp_path / "a",
                            progress=False)
    h1 = _hash_tree(first)
    second = write_partition(compute_partition(aerial, cfg, progress=False), aerial, cfg, tmp_path / "a",
                             progress=False)
    assert _hash_tree(second) == h1
    assert not any(p.name.startswith(".a.") for p in tmp_path.iterdir())  # no temp/old folders left


def test_partition_errors(aerial, tmp_path):
    with pytest.raises(ValueError, match="k-total"):
        compute_partition(aerial, PartitionConfig(k_total=10**6), progress=False)
    with pytest.raises(ValueError, match="--view-threshold must be in"):  # refused before any work
        PartitionConfig(view_threshold=1.01)
    bad = tmp_path / "partitions.json"
    bad.write_text(json.dumps({"schema": "something-else", "version": 0}))
    with pytest.raises(ValueError, match="re-run `stars-gs partition`"):
        load_partition(bad)


def test_partition_cli(aerial, tmp_path):
    data = tmp_path / "scene"
    shutil.copytree(aerial, data)
    proc = subprocess.run([str(Path(sys.executable).parent / "stars-gs"), "partition", "--data", str(data)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (data / "partitions" / "partitions.json").exists()
    assert "preview.png" in proc.stdout and "band" in proc.stdout
    bad = subprocess.run([str(Path(sys.executable).parent / "stars-gs"), "partition", "--data", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=300)
    errors = [line for line in bad.stderr.splitlines() if "error:" in line]
    assert bad.returncode == 2 and len(errors) == 1 and "Traceback" not in bad.stderr
    assert "nope does not exist" in errors[0] and "COLMAP model" in errors[0]  # checked before any work
