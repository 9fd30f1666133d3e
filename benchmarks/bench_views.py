"""How the meshed depth resolution and the number of fused views change P/R/F1 for one trained run.

    python benchmarks/bench_views.py --run /tmp/ablc/full --scene /tmp/hb/city-bench_0 --strides 1,2 --downscales 1,2

RUN holds a nerfstudio run (RUN/train/*/*/latest/config.yml, as `stars-gs benchmark` writes it under its cells); SCENE is
the synthetic scene with its ground truth. Each downscale renders one view archive (cached in RUN);
each stride fuses every stride-th view of it with the same TSDF and scores the mesh. Prints a table.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main() -> None:
    from stars_gs_ns.evaluation.geometry_cli import score_mesh
    from stars_gs_ns.export.mesh import export_views, extract_mesh
    from stars_gs_ns.export.tsdf import TSDFParams

    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--strides", default="1,2")
    ap.add_argument("--downscales", default="1")
    ap.add_argument("--voxel", type=float, default=0.6)
    args = ap.parse_args()
    configs = sorted(args.run.glob("train/*/*/latest/config.yml"))
    if not configs:
        raise SystemExit(f"--run {args.run}: no train/*/*/latest/config.yml; point it at a trained run folder (e.g. a `stars-gs demo` output)")
    rows = []
    for ds in (int(x) for x in args.downscales.split(",")):
        views = args.run / f"views_ds{ds}"
        if not (views / "views.json").exists():
            export_views(configs[0], views, downscale=ds, with_rgb=False)
        index = json.loads((views / "views.json").read_text())
        for stride in (int(x) for x in args.strides.split(",")):
            sub = args.run / f"views_ds{ds}_s{stride}"
            shutil.rmtree(sub, ignore_errors=True)
            sub.mkdir()
            keep = index["views"][::stride]
            for v in keep:
                (sub / v["file"]).symlink_to((views / v["file"]).resolve())
            (sub / "views.json").write_text(json.dumps(dict(index, views=keep)))
            mesh = args.run / f"mesh_ds{ds}_s{stride}.ply"
            extract_mesh(None, mesh, TSDFParams(voxel_size=args.voxel), views=[sub])
            geo = score_mesh(args.scene, mesh, args.run / f"eval_ds{ds}_s{stride}", 0, split_by_planarity=True)
            rows.append((ds, stride, len(keep), keep[0]["size"], geo.precision, geo.recall, geo.f1))
    print(f"\n== {args.run.name}: depth resolution and fused views ==")
    print(f"  {'downscale':>9} {'stride':>6} {'views':>5} {'depth px':>9} {'P':>6} {'R':>6} {'F1':>6}")
    for ds, stride, n, (w, h), p, r, f1 in rows:
        print(f"  {ds:9d} {stride:6d} {n:5d} {f'{w}x{h}':>9} {p:6.3f} {r:6.3f} {f1:6.3f}")


if __name__ == "__main__":
    main()
