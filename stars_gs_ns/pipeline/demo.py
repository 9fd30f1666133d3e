"""`stars-gs demo`: synthetic aerial scene -> training -> median-depth TSDF mesh -> scores.

The chain in one folder: scene/ (unless --scene-dir), train/, mesh.ply (+ mesh.png), geometry.json
and geometry.png (P/R/F1 against the scene's LiDAR) and summary.json. Only the scene is reused
when it is there (a generated scene is complete once its ground truth is written); training, mesh
and scores are redone on every call, as a demo shows the whole chain.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Optional

import torch

from stars_gs_ns.evaluation.geometry_cli import score_mesh
from stars_gs_ns.evaluation.images import evaluate_images
from stars_gs_ns.export.mesh import extract_mesh
from stars_gs_ns.export.tsdf import TSDFParams
from stars_gs_ns.pipeline.stages import ALWAYS, FileExists, Stage, run_stages
from stars_gs_ns.synthetic.aerial import make_aerial_scene
from stars_gs_ns.training.launch import train_for_demo
from stars_gs_ns.training.schedule import DEMO_PRESETS
from stars_gs_ns.utils.atomic import atomic_write_text


def scene_stage(path: Path, preset: str, seed: int) -> Stage:
    """The generated scene `preset`/`seed` at `path`, made unless its ground truth is there already
    (the demo's and the benchmark's scenes)."""
    def make(results) -> Path:
        make_aerial_scene(path, preset=preset, seed=seed)
        return Path(path) / "gt" / "meta.json"

    return Stage("scene", make, record=FileExists(Path(path) / "gt" / "meta.json"))


def run_demo(preset: str, output_dir: Path, iterations: Optional[int], seed: int, method: str, rasterizer: str,
             scene_dir: Optional[Path], max_gaussians: Optional[int], tsdf: TSDFParams) -> Dict[str, object]:
    """Run the demo chain into `output_dir`; returns (and writes, as summary.json) its summary.
    `iterations` and `tsdf.voxel_size` 0 default to the preset's (`DEMO_PRESETS`)."""
    cuda = torch.cuda.is_available()
    cpu_iters, gpu_iters, voxel = DEMO_PRESETS[preset]
    iterations = iterations if iterations is not None else (gpu_iters if cuda else cpu_iters)
    tsdf = TSDFParams(**{**vars(tsdf), "voxel_size": tsdf.voxel_size or voxel})
    out = Path(output_dir)
    scene = Path(scene_dir or out / "scene")

    def score(results):
        return {"geometry": score_mesh(scene, out / "mesh.ply", out, seed),
                "images": evaluate_images(results["train"])}

    run = run_stages([
        scene_stage(scene, preset, seed),
        Stage("train", lambda results: train_for_demo(scene, out / "train", iterations, method, rasterizer,
                                                      max_gaussians=max_gaussians)),
        Stage("mesh", lambda results: extract_mesh(results["train"], out / "mesh.ply", tsdf)),
        Stage("eval", score),
    ], record=ALWAYS)
    config, mesh_info = run["train"], run["mesh"]
    geo, images = run["eval"]["geometry"], run["eval"]["images"]
    summary = {
        "preset": preset,
        "method": method,
        "device": "cuda" if cuda else "cpu",
        "iterations": iterations,
        "max_gaussians": max_gaussians,
        "precision": round(geo.precision, 4),
        "recall": round(geo.recall, 4),
        "f1": round(geo.f1, 4),
        "tau_m": round(geo.tau, 4),
        "psnr": images.get("psnr"),
        "ssim": images.get("ssim"),
        "lpips": images.get("lpips", "unavailable"),
        "mesh_triangles": mesh_info["triangles"],
        "seconds": {k: round(v, 1) for k, v in run.seconds.items()},
        "mesh": str(out / "mesh.ply"),
        "report_png": str(out / "geometry.png"),
        "mesh_png": mesh_info["preview"],
        "config": str(config),
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    print_summary(summary)
    return summary


def print_summary(summary: Dict[str, object]) -> None:
    rows = [(k, v) for k, v in summary.items() if k not in ("seconds",)]
    width = max(len(k) for k, _ in rows)
    print(f"\nstars-gs demo ({summary['preset']}, {summary['method']}, {summary['device']})")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    print(f"  {'seconds':<{width}}  {summary['seconds']}")
    print(f"\n  look at: {summary['report_png']}   (errors against the LiDAR)")
    print(f"           {summary['mesh_png']}   (the mesh from above)")
    print(f"  viewer:  ns-viewer --load-config {summary['config']}")
