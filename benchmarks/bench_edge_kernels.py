"""The graph's two per-step edge passes: Triton kernels (`neighbourhood.kernels`) against the same
functions through torch.compile (Inductor) and eager torch, on the real graph of the overhead
benchmark's scene, side by side in one process.

    python benchmarks/bench_edge_kernels.py --gaussians 1000000          # GPU
    TRITON_INTERPRET=1 python benchmarks/bench_edge_kernels.py --gaussians 5000 --reps 2   # CPU smoke

Prints device ms per call (CUDA events, mean of --reps after warm-up) and the largest difference
of each result from eager torch with int64 edges. The Triton kernels read the graph's adjacency
(`kernels.adjacency`, its build time printed once).
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from stars_gs_ns.geometry.gaussians import gaussian_normals
from stars_gs_ns.neighbourhood import kernels, losses
from stars_gs_ns.neighbourhood.accel import CompiledOnCuda


def _time(fn, reps: int, device: str) -> float:
    fn()
    if device != "cuda":
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return 1000 * (time.perf_counter() - t0) / reps
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(reps):
        fn()
    end.record()
    torch.cuda.synchronize()
    return start.elapsed_time(end) / reps


def _max_diff(a, b) -> float:
    a = a if isinstance(a, (tuple, list)) else (a,)
    b = b if isinstance(b, (tuple, list)) else (b,)
    return max(float((x.float() - y.float()).abs().max()) for x, y in zip(a, b))


def main() -> None:
    from bench_neighbourhood import make_model

    ap = argparse.ArgumentParser()
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--blocks", type=int, nargs="*", default=[64, 256],
                    help="also time the Triton passes with these nodes-per-program")
    args = ap.parse_args()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, opts = make_model(args.gaussians, "graph", device)
    model.train()
    model.step_cb(opts, 1)  # builds the graph
    edges64 = model.neighbourhood.graph.edges
    edges32 = edges64.to(torch.int32)
    means = model.means.detach()
    n = len(means)
    t0 = time.perf_counter()
    adj = kernels.adjacency(edges64, n)
    if device == "cuda":
        torch.cuda.synchronize()
    adj_ms = 1000 * (time.perf_counter() - t0)
    normals = F.normalize(gaussian_normals(model.quats.detach(), torch.exp(model.scales.detach())), dim=-1)
    scale = model.neighbourhood.graph.length_scale
    ref_losses = losses.graph_losses_and_grads(means, normals, edges64, scale)
    ref_sums = kernels.neighbour_sums_torch(normals, edges64)
    compiled_losses = CompiledOnCuda(losses.graph_losses_and_grads)
    compiled_sums = CompiledOnCuda(kernels.neighbour_sums_torch)
    rows = []
    for label, edges in (("int64", edges64), ("int32", edges32)):
        rows += [
            (f"losses+grads eager {label}", lambda e=edges: losses.graph_losses_and_grads(means, normals, e, scale), ref_losses),
            (f"losses+grads compiled {label}", lambda e=edges: compiled_losses(means, normals, e, scale), ref_losses),
            (f"neighbour sums eager {label}", lambda e=edges: kernels.neighbour_sums_torch(normals, e), ref_sums),
            (f"neighbour sums compiled {label}", lambda e=edges: compiled_sums(normals, e), ref_sums),
        ]
    rows += [
        ("losses+grads triton adjacency", lambda: kernels.graph_losses_and_grads(means, normals, adj, scale), ref_losses),
        ("neighbour sums triton adjacency", lambda: kernels.neighbour_sums(normals, adj), ref_sums),
    ]
    name = torch.cuda.get_device_name(0) if device == "cuda" else "cpu"
    print(f"\n== edge passes, {args.gaussians:,} Gaussians, {len(edges64):,} edges, {name}, "
          f"Triton kernels {'on' if kernels.usable(means.device) else 'off (torch fallback)'}; "
          f"adjacency built in {adj_ms:.1f} ms ==")
    print(f"  {'pass':<34} {'ms/call':>8} {'max |diff| to eager int64':>26}")
    for label, fn, ref in rows:
        ms = _time(fn, args.reps, device)
        print(f"  {label:<34} {ms:8.3f} {_max_diff(fn(), ref):26.3e}")
    default = kernels._BLOCK
    for block in (b for b in args.blocks if b != default):
        kernels._BLOCK = block  # nodes per Triton program
        for label, fn, ref in rows:
            if "triton" in label:
                ms = _time(fn, args.reps, device)
                print(f"  {label + f' block {block}':<34} {ms:8.3f} {_max_diff(fn(), ref):26.3e}")
    kernels._BLOCK = default


if __name__ == "__main__":
    main()
