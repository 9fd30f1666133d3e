"""Region-stage scaling of `stars-gs train` with the local and Ray executors.

    python benchmarks/bench_scaling.py --preset small --grid 2 2 --iterations 300 --workers 1 2   # CPU here
    python benchmarks/bench_scaling.py --preset city --grid 4 2 --iterations 7000 --workers 1 8   # 8-GPU node

Each (executor, workers) run trains the same partition from scratch into its own folder (the
partition is computed once and copied, so only the region stage differs), then merges, meshes with
the preset's voxel and scores against the scene's LiDAR. Prints wall time per stage, the region
stage's speedup over the first run and the merged mesh's F1 (equal within noise is the goal).
On GPUs a workers-N run uses N GPUs (one region process per GPU); on CPU it runs N region
processes side by side, each with cores / N threads.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small", choices=["tiny", "small", "city"])
    ap.add_argument("--scene", type=Path, default=None)
    ap.add_argument("--grid", type=int, nargs=2, default=(2, 2))
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--refine-iterations", type=int, default=0, help="0: no boundary refinement")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--executors", default="local,ray")
    ap.add_argument("--out", type=Path, default=Path("bench_out/scaling"))
    ap.add_argument("--no-mesh", action="store_true", help="skip mesh + F1 (a GPU machine without open3d)")
    args = ap.parse_args()

    from stars_gs_ns.evaluation.geometry_cli import score_mesh
    from stars_gs_ns.training.schedule import DEMO_PRESETS
    from stars_gs_ns.export.mesh import extract_mesh
    from stars_gs_ns.export.tsdf import TSDFParams
    from stars_gs_ns.site.command import Train
    from stars_gs_ns.partition.compute import PartitionConfig
    from stars_gs_ns.refine.boundary import RefineConfig

    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.scene or args.out / "scene"
    if not (scene / "sparse").exists():
        from stars_gs_ns.synthetic.aerial import make_aerial_scene

        make_aerial_scene(scene, preset=args.preset, seed=0)
    part = PartitionConfig(method="grid", grid=tuple(args.grid))
    rows, partition_dir = [], None
    for executor in args.executors.split(","):
        for n in args.workers:
            run_dir = args.out / f"{executor}_{n}"
            shutil.rmtree(run_dir, ignore_errors=True)
            if partition_dir is not None:
                shutil.copytree(partition_dir, run_dir / "partitions")
            t0 = time.time()
            merged = Train(data=scene, output_dir=run_dir, partition=part, iterations=args.iterations,
                           refine=args.refine_iterations > 0,
                           refine_config=RefineConfig(refine_iterations=max(1, args.refine_iterations)),
                           executor=executor, max_parallel=n, mesh=False, quiet=True).main()
            wall = time.time() - t0
            partition_dir = partition_dir or run_dir / "partitions"
            doc = json.loads((run_dir / "run.json").read_text())
            row = {"executor": executor, "workers": n, "wall_s": round(wall, 1),
                   "regions": len(doc["regions"]),
                   **{f"{k}_s": doc["stages"].get(k, {}).get("seconds") for k in ("partition", "regions", "refine", "merge")}}
            if not args.no_mesh:
                mesh = run_dir / "mesh.ply"
                extract_mesh(merged, mesh, TSDFParams(voxel_size=DEMO_PRESETS[args.preset][2]))
                row["f1"] = round(score_mesh(scene, mesh, run_dir / "eval").f1, 4)
            rows.append(row)
            print("RESULT", json.dumps(row), flush=True)
            (args.out / "bench_scaling.json").write_text(json.dumps(rows, indent=1))
    base = rows[0]["regions_s"]
    print(f"\n== region-stage scaling: {args.preset} preset, grid {args.grid[0]}x{args.grid[1]}, "
          f"{args.iterations} iterations per region ==")
    print(f"  {'executor':<8} {'workers':>7} {'regions s':>9} {'speedup':>7} {'refine s':>8} {'merge s':>7} "
          f"{'wall s':>7} {'F1':>6}")
    for r in rows:
        print(f"  {r['executor']:<8} {r['workers']:>7} {r['regions_s']:9.1f} {base / r['regions_s']:7.2f} "
              f"{(r['refine_s'] or 0):8.1f} {(r['merge_s'] or 0):7.1f} {r['wall_s']:7.1f} "
              f"{r.get('f1', float('nan')):6.3f}")


if __name__ == "__main__":
    main()
