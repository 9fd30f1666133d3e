"""Issue B baseline table: splatfacto vs stars-gs on a generated scene with ground truth.

Both methods train on the same scene and go through the same median-depth TSDF extraction and the
same CityGaussianV2-style P/R/F1 against the scene's airborne-LiDAR cloud.

One machine with a GPU and open3d:

    python benchmarks/bench_baseline.py --preset city --iterations 7000 --out bench_out

A GPU machine without open3d (the device kit has no room for its wheel) and a CPU machine with it:

    # GPU: train, score images, render median-depth view archives (no open3d needed)
    python benchmarks/bench_baseline.py --stage gpu --scene SCENE --iterations 7000 --work W --out $OUT
    # CPU: fuse the archives into meshes and score them against SCENE/gt
    python benchmarks/bench_baseline.py --stage mesh --scene SCENE --work W --out bench_out

SCENE is made by `stars-gs synth --preset city` (open3d ray casting, so on the CPU machine).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def gpu_stage_parallel(scene: Path, work: Path, methods, iterations: int, downscale: int, preset: str):
    """One process per method, all at once on the one GPU (small scenes leave it mostly idle).

    Train times then include the other runs' contention: compare them only within one such call.
    Each finished method's row is kept even if another one fails or the call is cut short.
    """
    import signal

    # a `timeout` around this script must not leave orphaned trainings writing behind it
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    procs = {}
    try:
        return _run_parallel(procs, scene, work, methods, iterations, downscale, preset)
    finally:
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.kill()


def _run_parallel(procs, scene, work, methods, iterations, downscale, preset):
    for m in methods:
        cmd = [sys.executable, __file__, "--stage", "gpu", "--scene", str(scene), "--work", str(work),
               "--methods", m, "--downscale", str(downscale), "--preset", preset, "--rows-file",
               str(work / f"gpu_rows_{m}.json"), "--out", str(work / f"out_{m}")]
        cmd += ["--iterations", str(iterations)] if iterations else []
        log = open(work / f"log_{m}.txt", "w")
        procs[m] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log)
    rows, failed = [], []
    for m, (proc, log) in procs.items():
        rc = proc.wait()
        log.close()
        if rc != 0:
            failed.append(f"{m} (rc {rc}, log {work / f'log_{m}.txt'})")
            continue
        rows += json.loads((work / f"gpu_rows_{m}.json").read_text())
        print("RESULT", json.dumps(rows[-1]), flush=True)
        (work / "gpu_rows.json").write_text(json.dumps(rows, indent=2))  # survives a cut-short call
    if failed:
        print("FAILED:", ", ".join(failed), flush=True)
    for r in rows:
        r["concurrent_with"] = len(methods)
    return rows


def gpu_stage(scene: Path, work: Path, methods, iterations: int, downscale: int, preset: str):
    import torch

    from stars_gs_ns.cli import DEMO_PRESETS, train_for_demo
    from stars_gs_ns.evaluation.images import evaluate_images
    from stars_gs_ns.export.mesh import export_views

    from offline import splatfacto_offline

    splatfacto_offline()
    iterations = iterations or DEMO_PRESETS[preset][1]
    rows = []
    for method in methods:
        t = time.time()
        config = train_for_demo(scene, work / "train", iterations, method)
        train_s = time.time() - t
        images = evaluate_images(config)
        views = export_views(config, work / f"views_{method}", downscale=downscale, with_rgb=False)
        rows.append(dict(method=method, iterations=iterations, psnr=images.get("psnr"), ssim=images.get("ssim"),
                         train_s=round(train_s, 1), render=views,
                         device=torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"))
        print("RESULT", json.dumps(rows[-1]), flush=True)
    return rows


def mesh_stage(scene: Path, work: Path, rows, out: Path, voxel: float, seed: int):
    from stars_gs_ns.cli import score_mesh
    from stars_gs_ns.export.mesh import extract_mesh
    from stars_gs_ns.export.tsdf import TSDFParams

    for r in rows:
        method = r["method"]
        mesh = work / f"mesh_{method}.ply"
        info = extract_mesh(None, mesh, TSDFParams(voxel_size=voxel), views=[work / f"views_{method}"])
        geo = score_mesh(scene, mesh, work / f"eval_{method}", seed, split_by_planarity=True)
        shutil.copy(work / f"eval_{method}" / "geometry.png", out / f"geometry_{method}.png")
        r.update(precision=round(geo.precision, 4), recall=round(geo.recall, 4), f1=round(geo.f1, 4),
                 tau_m=round(geo.tau, 4), voxel=voxel, triangles=info["triangles"], fuse_s=info["seconds"],
                 by_planarity=geo.by_planarity)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stage", default="all", choices=["all", "gpu", "mesh"])
    ap.add_argument("--preset", default="city", choices=["tiny", "small", "city"])
    ap.add_argument("--scene", type=Path, default=None, help="generated scene (default: generate --preset)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default="splatfacto,stars-gs")
    ap.add_argument("--downscale", type=int, default=2, help="render median depth at 1/downscale resolution")
    ap.add_argument("--voxel", type=float, default=None, help="TSDF voxel (m); default: the preset's")
    ap.add_argument("--work", type=Path, default=None, help="runs and view archives (default: a temp folder)")
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--parallel", action="store_true",
                    help="GPU stage: train all methods at once, one process each (train times then contend)")
    ap.add_argument("--rows-file", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    from stars_gs_ns.cli import DEMO_PRESETS

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_baseline_"))
    work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.scene or work / "scene"
    if not (scene / "sparse").exists():
        from stars_gs_ns.synthetic.aerial import make_aerial_scene

        make_aerial_scene(scene, preset=args.preset, seed=args.seed)
    if args.stage in ("all", "gpu"):
        methods = args.methods.split(",")
        from stars_gs_ns.training.ablations import METHODS

        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise SystemExit(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
        stage = gpu_stage_parallel if args.parallel and len(methods) > 1 else gpu_stage
        rows = stage(scene, work, methods, args.iterations, args.downscale, args.preset)
        (args.rows_file or work / "gpu_rows.json").write_text(json.dumps(rows, indent=2))
        (args.out / "bench_baseline_gpu.json").write_text(json.dumps(rows, indent=2))
    else:
        rows = json.loads((work / "gpu_rows.json").read_text())
    if args.stage == "gpu":
        print(f"\n== {args.preset}: images and median-depth rendering ({rows[0]['device']}) ==")
        print(f"  {'method':<26} {'iters':>6} {'PSNR':>6} {'SSIM':>6} {'train s':>8} {'depth ms/view':>14} {'size':>9}")
        for r in rows:
            size = "x".join(map(str, r["render"]["size"]))
            print(f"  {r['method']:<26} {r['iterations']:>6} {r['psnr']:6.2f} {r['ssim']:6.3f} {r['train_s']:8.0f} "
                  f"{r['render']['ms_per_view']:14.1f} {size:>9}")
        return
    rows = mesh_stage(scene, work, rows, args.out, args.voxel or DEMO_PRESETS[args.preset][2], args.seed)
    (args.out / "bench_baseline.json").write_text(json.dumps(rows, indent=2))
    print(f"\n== {args.preset} preset, seed {args.seed}: P/R/F1 vs LiDAR (tau {rows[0]['tau_m']} m, "
          f"voxel {rows[0]['voxel']} m; trained on {rows[0]['device']}) ==")
    print(f"  {'method':<26} {'iters':>6} {'P':>6} {'R':>6} {'F1':>6} {'PSNR':>6} {'SSIM':>6} {'train s':>8}")
    for r in rows:
        print(f"  {r['method']:<26} {r['iterations']:>6} {r['precision']:6.3f} {r['recall']:6.3f} {r['f1']:6.3f} "
              f"{r['psnr']:6.2f} {r['ssim']:6.3f} {r['train_s']:8.0f}")
    print("  by planarity (median split of the LiDAR's k-NN planarity): F1 low / high")
    for r in rows:
        b = r["by_planarity"]
        print(f"  {r['method']:<26} {b['low']['f1']:6.3f} / {b['high']['f1']:6.3f}")


if __name__ == "__main__":
    main()
