"""Issue B baseline table (GPU): splatfacto vs stars-gs on a synthetic scene with ground truth.

    python benchmarks/bench_baseline.py --preset city --iterations 7000 --out $OUT

Both methods train on the same generated scene and go through the same median-depth TSDF
extraction and the same CityGaussianV2-style P/R/F1 against the scene's airborne-LiDAR cloud.
Runs live in a temporary folder; only the table (JSON) and the two geometry PNGs land in --out.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="city", choices=["tiny", "small", "city"])
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default="splatfacto,stars-gs")
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    args = ap.parse_args()

    from stars_gs_ns.cli import Demo

    work = Path(tempfile.mkdtemp(prefix="bench_baseline_"))
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for method in args.methods.split(","):
        demo = Demo(preset=args.preset, output_dir=work / method, iterations=args.iterations, seed=args.seed,
                    method=method, scene_dir=work / "scene")
        summary = demo.main()
        shutil.copy(work / method / "geometry.png", args.out / f"geometry_{method}.png")
        rows.append(summary)
        (args.out / "bench_baseline.json").write_text(json.dumps(rows, indent=2))
    print(f"\n== {args.preset} preset, seed {args.seed}: P/R/F1 vs LiDAR (tau {rows[0]['tau_m']} m) ==")
    print(f"  {'method':<12} {'iters':>6} {'P':>6} {'R':>6} {'F1':>6} {'PSNR':>6} {'SSIM':>6} {'train s':>8}")
    for r in rows:
        print(f"  {r['method']:<12} {r['iterations']:>6} {r['precision']:6.3f} {r['recall']:6.3f} {r['f1']:6.3f} "
              f"{r['psnr']:6.2f} {r['ssim']:6.3f} {r['seconds']['train']:8.0f}")


if __name__ == "__main__":
    main()
