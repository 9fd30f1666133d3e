"""Training unchanged on the GPU: the fixed-seed tiny-scene run of tests/test_training_unchanged.py
trained on CUDA (gsplat, the sync-free step and, with accel auto, the fused neighbourhood path),
reduced to the same per-parameter numbers, so that two checkouts can be compared on one device.

GPU runs are not bit-reproducible (gsplat's backward adds with atomics), so each checkout trains
`--repeat` times: a change leaves training alone when the distance between checkouts is of the
order of the distance between two runs of one checkout.

    python benchmarks/bench_parity.py run --out DIR --label new [--accel auto] [--repeat 2]
    PYTHONPATH=OLD_TREE python benchmarks/bench_parity.py run --out DIR --label old   # the other checkout
    python benchmarks/bench_parity.py compare DIR/new.json DIR/old.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def run(args) -> None:
    import torch

    from stars_gs_ns.synthetic.tiny import make_tiny_scene
    from test_training_unchanged import ITERATIONS, OVERRIDES, train_and_summarise

    import stars_gs_ns

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_tiny_scene(Path(tmp) / "scene")
        for i in range(args.repeat):
            t0 = time.perf_counter()
            summary = train_and_summarise(scene, Path(tmp) / f"run{i}", {**OVERRIDES, "pipeline.model.accel": args.accel},
                                          device=args.device, rasterizer="gsplat" if args.device == "cuda" else "torch",
                                          iterations=args.iterations or ITERATIONS)
            runs.append({"seconds": round(time.perf_counter() - t0, 1), "summary": summary})
    doc = {"label": args.label, "package": str(Path(stars_gs_ns.__file__).parent), "accel": args.accel,
           "device": torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu", "runs": runs}
    (out / f"{args.label}.json").write_text(json.dumps(doc, indent=1))
    print(f"{args.label}: {len(runs)} runs from {doc['package']} on {doc['device']}")


def distance(a: dict, b: dict) -> tuple:
    """(same row counts for every parameter, the largest relative difference of a parameter's sums)."""
    rows = all(a[k]["rows"] == b[k]["rows"] for k in a) and sorted(a) == sorted(b)
    rel = max(abs(a[k][s] - b[k][s]) / max(1.0, abs(a[k]["abs_sum"])) for k in a if k in b for s in ("sum", "abs_sum"))
    return rows, rel


def compare(paths) -> None:
    docs = [json.loads(Path(p).read_text()) for p in paths]
    runs = [(d["label"], i, r["summary"]) for d in docs for i, r in enumerate(d["runs"])]
    print(f"{'pair':<24} {'rows equal':>10} {'max rel diff':>13}")
    for (la, ia, a), (lb, ib, b) in itertools.combinations(runs, 2):
        rows, rel = distance(a, b)
        print(f"{f'{la}#{ia} - {lb}#{ib}':<24} {str(rows):>10} {rel:>13.2e}")
    for d in docs:
        print(f"{d['label']}: {d['device']}, accel {d['accel']}, seconds {[r['seconds'] for r in d['runs']]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", required=True)
    r.add_argument("--label", required=True)
    r.add_argument("--accel", default="auto", choices=("auto", "eager"))
    r.add_argument("--repeat", type=int, default=2)
    r.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="cpu: the torch rasterizer (a smoke run)")
    r.add_argument("--iterations", type=int, default=0, help="0: the fixture's 120 steps")
    c = sub.add_parser("compare")
    c.add_argument("files", nargs="+")
    args = ap.parse_args()
    run(args) if args.cmd == "run" else compare(args.files)


if __name__ == "__main__":
    main()
