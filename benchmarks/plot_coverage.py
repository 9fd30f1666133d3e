"""Where two benchmark cells render no surface: median depth of the views where `--b` covers least.

    python benchmarks/plot_coverage.py --a runs/benchmark/cells/city-bench_0/stars-gs \
        --b runs/benchmark/cells/city-bench_0/full --out coverage.png

Reads the cells' depth view archives (written by `stars-gs benchmark --stage gpu`); blank = no surface.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stars_gs_ns.export.view_archive import read_view_archive

    ap = argparse.ArgumentParser()
    ap.add_argument("--a", type=Path, required=True, help="cell folder (with views/)")
    ap.add_argument("--b", type=Path, required=True, help="cell folder (with views/)")
    ap.add_argument("--views", type=int, default=3, help="how many of b's least covered views")
    ap.add_argument("--out", type=Path, default=Path("coverage.png"))
    args = ap.parse_args()
    a = [v[0] for v in read_view_archive(args.a / "views")]
    b = [v[0] for v in read_view_archive(args.b / "views")]
    worst = np.argsort([(d > 0).mean() for d in b])[: args.views]
    fig, axes = plt.subplots(2, len(worst), figsize=(4 * len(worst), 6), squeeze=False)
    for c, i in enumerate(worst):
        for r, (cell, depths) in enumerate(((args.a, a), (args.b, b))):
            d = depths[i]
            axes[r, c].imshow(np.where(d > 0, d, np.nan), cmap="viridis")
            axes[r, c].set_title(f"{cell.name}, view {i}: {100 * (d > 0).mean():.0f} % surface")
            axes[r, c].axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=70)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
