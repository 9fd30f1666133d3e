"""Helpers for benchmark runs on the GPU machine, which has no network, and for bringing its cells home.

    python benchmarks/offline.py unpack FILES_DIR ROOT

joins the split packs (``NAME__METHOD.tar.xz.part00``, ...) that ``benchmarks/device_benchmark.sh``
wrote and unpacks every pack in FILES_DIR under the benchmark root ROOT (``/tmp/hbench``, where the
cells' recorded paths point); then run ``stars-gs benchmark --stage mesh --out ROOT ...``.

    python benchmarks/offline.py rows ROOT SCENE METHODS FILE [KEY=VALUE ...]

writes the scored cells of METHODS (comma-separated) as the rows of ``benchmarks/results/FILE``, each
with a ``provenance`` dict of the KEY=VALUE pairs (commit=..., gpu=..., gpu_command=..., note=...);
written to a temporary file, then renamed.
"""

import json
import sys
from pathlib import Path

from stars_gs_ns.benchmark.transport import unpack_cells
from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto


def splatfacto_offline() -> None:
    """splatfacto downloads AlexNet for LPIPS when it is built; stand it in offline."""
    offline_lpips_for_splatfacto()


def rows(root: str, scene: str, methods: str, out: str, provenance: dict) -> int:
    """Writes the scored rows; returns how many."""
    from stars_gs_ns.benchmark.run import collect
    from stars_gs_ns.utils.atomic import atomic_write_text

    names = [m.strip() for m in methods.split(",") if m.strip()]
    found = collect(Path(root), [scene], names)
    missing = sorted(set(names) - {r["method"] for r in found})
    if missing:
        raise ValueError(f"no cell under {root}/cells/{scene} for {', '.join(missing)}: unpack or mesh them first")
    unscored = [r["method"] for r in found if r.get("f1") is None]
    if unscored:
        raise ValueError(f"{', '.join(unscored)} not scored yet: run stars-gs benchmark --stage mesh first")
    for r in found:
        r["provenance"] = dict(provenance)
    atomic_write_text(Path(out), json.dumps(found, indent=1))
    return len(found)


USAGE = ("usage: python benchmarks/offline.py unpack FILES_DIR ROOT\n"
         "       python benchmarks/offline.py rows ROOT SCENE METHODS FILE [KEY=VALUE ...]")


def main(argv) -> int:
    if len(argv) >= 5 and argv[0] == "rows":
        bad = [a for a in argv[5:] if "=" not in a]
        if bad:
            print(f"error: provenance {bad[0]!r}: write KEY=VALUE (e.g. commit=abc1234)", file=sys.stderr)
            return 2
        try:
            n = rows(*argv[1:5], dict(a.split("=", 1) for a in argv[5:]))
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        print(f"{n} row(s) written to {argv[4]}")
        return 0
    if len(argv) != 3 or argv[0] != "unpack":
        print(USAGE, file=sys.stderr)
        return 2
    try:
        names = unpack_cells(argv[1], argv[2])
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"unpacked {len(names)} pack(s) under {argv[2]}: {', '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
