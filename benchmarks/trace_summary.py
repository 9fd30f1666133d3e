"""Where the device time of a profiled training step goes, per CUDA stream, from Chrome traces.

    python benchmarks/bench_neighbourhood.py --modes off,graph --profile 3 --trace /tmp/tr
    python benchmarks/trace_summary.py /tmp/tr/trace_*.json --steps 3

For each trace (one per mode): per stream, the busy time (union of its kernels, memcpys and
memsets), the share of it that overlaps work on another stream, the kernel count, and the top
kernels by total time; all per step. The wall span is first device start to last device end.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
from typing import Dict, List, Tuple

_DEVICE_CATS = ("kernel", "gpu_memcpy", "gpu_memset")


def device_events(trace: dict) -> List[Tuple[int, float, float, str]]:
    """(stream, start us, end us, name) of every device-side event in a torch profiler trace."""
    out = []
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") != "X" or ev.get("cat") not in _DEVICE_CATS:
            continue
        stream = ev.get("args", {}).get("stream", ev.get("tid"))
        start = float(ev["ts"])
        out.append((int(stream), start, start + float(ev.get("dur", 0.0)), ev.get("name", "?")))
    return out


def union_length(intervals: List[Tuple[float, float]]) -> float:
    """Total length covered by [start, end) intervals."""
    total, cur_s, cur_e = 0.0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    return total + (0.0 if cur_e is None else cur_e - cur_s)


def intersect_length(a: List[Tuple[float, float]], b: List[Tuple[float, float]]) -> float:
    """Length covered by both interval sets: |A| + |B| - |A u B|."""
    return union_length(a) + union_length(b) - union_length(a + b)


def summarize(events: List[Tuple[int, float, float, str]], steps: int, top: int = 6) -> Dict:
    """Per-stream busy, overlapped and top-kernel times in ms per step."""
    by_stream: Dict[int, List] = collections.defaultdict(list)
    for stream, s, e, name in events:
        by_stream[stream].append((s, e, name))
    result = {"span_ms": 0.0, "streams": {}}
    if not events:
        return result
    result["span_ms"] = (max(e for _, _, e, _ in events) - min(s for _, s, _, _ in events)) / 1000 / steps
    for stream, evs in sorted(by_stream.items(), key=lambda kv: -len(kv[1])):
        mine = [(s, e) for s, e, _ in evs]
        others = [(s, e) for st, s, e, _ in events if st != stream]
        per_name = collections.Counter()
        for s, e, name in evs:
            per_name[name] += e - s
        result["streams"][stream] = dict(
            busy_ms=union_length(mine) / 1000 / steps,
            overlap_ms=intersect_length(mine, others) / 1000 / steps,
            count=len(evs) / steps,
            top=[(n, t / 1000 / steps) for n, t in per_name.most_common(top)],
        )
    return result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("traces", nargs="+")
    ap.add_argument("--steps", type=int, default=1, help="profiled steps in each trace")
    ap.add_argument("--top", type=int, default=6)
    args = ap.parse_args()
    for path in args.traces:
        with open(path) as f:
            res = summarize(device_events(json.load(f)), args.steps, args.top)
        print(f"\n== {os.path.basename(path)}: device span {res['span_ms']:.2f} ms/step ==")
        print(f"  {'stream':>6} {'busy ms':>8} {'overlapped':>10} {'kernels':>8}")
        for stream, st in res["streams"].items():
            print(f"  {stream:>6} {st['busy_ms']:8.2f} {st['overlap_ms']:10.2f} {st['count']:8.1f}")
            for name, ms in st["top"]:
                print(f"  {'':>6} {ms:8.3f}  {name[:90]}")


if __name__ == "__main__":
    main()
