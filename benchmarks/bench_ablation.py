"""Ablation of issues D and E on a generated scene: skeleton / D only / E only / full, same schedule.

    python benchmarks/bench_ablation.py --preset small --iterations 1000 --variants skeleton,full   # CPU, ~6 min each
    python benchmarks/bench_ablation.py --preset city --iterations 7000 --variants full              # GPU + open3d

Each variant trains stars-gs with the demo schedule (D and E scaled to the run length), meshes it
with the preset's TSDF voxel and scores it against the scene's LiDAR (CityGaussianV2 P/R/F1), then
prints one table. Variants run one after another in this process; give one per call to split them
over machines or time limits.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

# the issue D/E ablation grid, as stars-gs method names (stars_gs_ns.training.ablations)
VARIANTS = {
    "skeleton": "stars-gs-skeleton",
    "d_only": "stars-gs-no-surface",
    "e_only": "stars-gs-no-neighbourhood",
    "full": "stars-gs",
    "uniform": "stars-gs-uniform-surface",
    "depth_normal": "stars-gs-depth-normal",
    "random_init": "stars-gs-random-init",
}


def run_variant(scene: Path, out: Path, variant: str, iterations: int, voxel: float, seed: int) -> dict:
    from stars_gs_ns.cli import score_mesh, train_for_demo
    from stars_gs_ns.evaluation.images import evaluate_images
    from stars_gs_ns.export.mesh import extract_mesh
    from stars_gs_ns.export.tsdf import TSDFParams

    t = time.time()
    config = train_for_demo(scene, out / "train", iterations, VARIANTS[variant])
    train_s = time.time() - t
    extract_mesh(config, out / f"mesh_{variant}.ply", TSDFParams(voxel_size=voxel))
    geo = score_mesh(scene, out / f"mesh_{variant}.ply", out / f"eval_{variant}", seed, split_by_planarity=True)
    images = evaluate_images(config)
    return dict(variant=variant, precision=geo.precision, recall=geo.recall, f1=geo.f1, psnr=images.get("psnr"),
                f1_low=geo.by_planarity["low"]["f1"], f1_high=geo.by_planarity["high"]["f1"], train_s=train_s)


def main() -> None:
    from stars_gs_ns.cli import DEMO_PRESETS

    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small", choices=["tiny", "small", "city", "city-bench"])
    ap.add_argument("--scene", type=Path, default=None, help="generated scene (default: generate --preset)")
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--variants", default="skeleton,d_only,e_only,full")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_ablation_"))
    scene = args.scene or out / "scene"
    if not (scene / "sparse").exists():
        from stars_gs_ns.synthetic.aerial import make_aerial_scene

        make_aerial_scene(scene, preset=args.preset, seed=args.seed)
    rows = []
    for v in args.variants.split(","):
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; choose from {sorted(VARIANTS)}")
        rows.append(run_variant(scene, out, v, args.iterations, DEMO_PRESETS[args.preset][2], args.seed))
        print("RESULT", json.dumps(rows[-1]), flush=True)
    print(f"\n== D/E ablation, {args.preset} preset, {args.iterations} iterations ==")
    print(f"  {'variant':<10} {'P':>6} {'R':>6} {'F1':>6} {'F1 low':>7} {'F1 high':>8} {'PSNR':>6} {'train s':>8}")
    for r in rows:
        print(f"  {r['variant']:<10} {r['precision']:6.3f} {r['recall']:6.3f} {r['f1']:6.3f} {r['f1_low']:7.3f} "
              f"{r['f1_high']:8.3f} {r['psnr']:6.2f} {r['train_s']:8.0f}")


if __name__ == "__main__":
    main()
