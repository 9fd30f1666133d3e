"""Helpers for benchmark runs on the GPU machine, which has no network, and for bringing its cells home.

    python benchmarks/offline.py unpack FILES_DIR ROOT

joins the split packs (``NAME__METHOD.tar.xz.part00``, ...) that ``benchmarks/device_benchmark.sh``
wrote and unpacks every pack in FILES_DIR under the benchmark root ROOT (``/tmp/hbench``, where the
cells' recorded paths point); then run ``stars-gs benchmark --stage mesh --out ROOT ...``.
"""

import sys

from stars_gs_ns.benchmark.transport import unpack_cells
from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto


def splatfacto_offline() -> None:
    """splatfacto downloads AlexNet for LPIPS when it is built; stand it in offline."""
    offline_lpips_for_splatfacto()


def main(argv) -> int:
    if len(argv) != 3 or argv[0] != "unpack":
        print("usage: python benchmarks/offline.py unpack FILES_DIR ROOT", file=sys.stderr)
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
