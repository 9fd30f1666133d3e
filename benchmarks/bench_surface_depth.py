"""Median depth's two surfaces on both backends: gsplat (CUDA) against the pure-torch rasterizer.

    python benchmarks/bench_surface_depth.py [--gaussians 2000] [--size 160 120]

Random Gaussians in front of one camera; prints, for surface centre and ray, the share of pixels
where the two backends agree on having a surface, the max |depth difference| where both have one,
and the time per call of each backend. Runs on CPU too (torch backend only).
"""

from __future__ import annotations

import argparse
import time

import torch

from stars_gs_ns import render


def scene(n: int, width: int, height: int, device: str):
    g = torch.Generator().manual_seed(0)
    means = torch.cat([torch.rand(n, 2, generator=g) * 8 - 4, torch.rand(n, 1, generator=g) * 6 + 4], 1)
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.3 + 0.02
    scales[:, 2] *= torch.rand(n, generator=g) * 0.1  # many flat ones
    opac = torch.rand(n, generator=g) * 0.6 + 0.3
    K = torch.tensor([[[width * 0.8, 0, width / 2], [0, width * 0.8, height / 2], [0, 0, 1]]])
    kw = dict(means=means, quats=quats, scales=scales, opacities=opac, viewmats=torch.eye(4)[None], Ks=K,
              width=width, height=height)
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in kw.items()}


def timed(fn, repeats: int = 5):
    fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return out, (time.perf_counter() - t0) / repeats * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=2000)
    ap.add_argument("--size", type=int, nargs=2, default=(160, 120))
    args = ap.parse_args()
    cuda = torch.cuda.is_available()
    print(f"| surface | backend | ms/call | pixels with surface | agree on surface | max abs diff |")
    print("|---|---|---|---|---|---|")
    for surface in ("centre", "ray"):
        ref, t_ref = timed(lambda: render.median_depth("torch", surface, **scene(args.gaussians, *args.size, "cpu")), 1)
        print(f"| {surface} | torch (CPU) | {t_ref:.1f} | {float((ref > 0).float().mean()):.3f} | - | - |")
        if not cuda:
            continue
        got, t = timed(lambda: render.median_depth("gsplat", surface, **scene(args.gaussians, *args.size, "cuda")))
        got = got.cpu()
        both = (got > 0) & (ref > 0)
        agree = float(((got > 0) == (ref > 0)).float().mean())
        diff = float((got - ref).abs()[both].max()) if both.any() else float("nan")
        print(f"| {surface} | gsplat | {t:.2f} | {float((got > 0).float().mean()):.3f} | {agree:.4f} | {diff:.2e} |")


if __name__ == "__main__":
    main()
