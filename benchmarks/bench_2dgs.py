"""2DGS rasterizer check (GPU): gsplat's `rasterization_2dgs` against the pure-torch reference.

    source .device/bootstrap.sh && python benchmarks/bench_2dgs.py --out $OUT
    python benchmarks/bench_2dgs.py --device cpu --n 300 --width 64 --height 48   # torch path only

Random surfels in front of a few cameras, rendered per camera (RGB+ED) by both backends. For every
output (image, alpha, expected depth, render_normals, surf_normals, distortion, median depth) and
for the gradients of a fixed random linear loss on all of them w.r.t. means, quats, scales,
opacities and colors (and gsplat's densification signal gradient_2dgs), prints the max absolute
error and the max relative error (max |torch - gsplat| / max |gsplat|). The torch reference in
float64 against itself in float32 is printed beside it as the float32 noise floor. Then the
per-step (forward + backward) time of both. Exits 1 if any output or gradient is NaN/inf.
On --device cpu gsplat is skipped (it has no CPU kernels): only the torch columns are filled.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import torch

OUTPUTS = ("image", "alpha", "depth", "render_normals", "surf_normals", "distortion", "median")
LEAVES = ("means", "quats", "scales", "opacities", "colors")


def look_at(eye: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-to-camera [4, 4] (OpenCV: +z forward, +y down), world up = -y."""
    fwd = (target - eye) / (target - eye).norm()
    right = torch.linalg.cross(fwd, torch.tensor([0.0, -1.0, 0.0], dtype=eye.dtype))
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    rot = torch.stack([right, down, fwd])
    vm = torch.eye(4, dtype=eye.dtype)
    vm[:3, :3] = rot
    vm[:3, 3] = -rot @ eye
    return vm


def random_scene(n: int, n_cams: int, width: int, height: int, seed: int):
    """Surfels in a slab in front of the cameras (float64, CPU): leaves dict, viewmats [C, 4, 4], Ks [C, 3, 3]."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    means = (u(n, 3) - 0.5) * torch.tensor([4.0, 3.0, 2.0], dtype=torch.float64) + torch.tensor([0, 0, 5.0],
                                                                                                dtype=torch.float64)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5 - 2.5)
    scales[:, 2] = 1e-6  # surfels: the third scale is ignored by both
    leaves = {"means": means, "quats": quats, "scales": scales, "opacities": u(n) * 0.9 + 0.05,
              "colors": u(n, 3)}
    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2 + 0.3], [0, f, height / 2 - 0.2], [0, 0, 1]], dtype=torch.float64)
    target = torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)
    views = [look_at(torch.tensor([1.2 * math.sin(a), 0.4 * math.cos(a), 0.0], dtype=torch.float64), target)
             for a in torch.linspace(0, 2 * math.pi, n_cams + 1)[:-1].tolist()]
    return leaves, torch.stack(views), K.expand(n_cams, 3, 3).clone()


def loss_weights(width: int, height: int, seed: int) -> Dict[str, torch.Tensor]:
    """Fixed random weights per output (float64 CPU), the same for every backend and camera."""
    g = torch.Generator().manual_seed(1000 + seed)
    shapes = {"image": 3, "alpha": 1, "depth": 1, "render_normals": 3, "surf_normals": 3, "distortion": 1, "median": 1}
    return {k: torch.rand(height, width, c, generator=g, dtype=torch.float64) for k, c in shapes.items()}


def render_one(fn: Callable, leaves: Dict[str, torch.Tensor], viewmat, K, width, height) -> Dict[str, torch.Tensor]:
    """One camera through a `rasterization_2dgs` implementation; outputs [H, W, c] plus meta."""
    rc, ra, rn, sn, rd, rm, meta = fn(
        means=leaves["means"], quats=leaves["quats"], scales=leaves["scales"], opacities=leaves["opacities"],
        colors=leaves["colors"], viewmats=viewmat[None], Ks=K[None], width=width, height=height, packed=False,
        render_mode="RGB+ED", distloss=True)
    out = {"image": rc[0, ..., :3], "alpha": ra[0], "depth": rc[0, ..., 3:4], "render_normals": rn[0],
           "surf_normals": sn.reshape(height, width, 3), "distortion": rd[0], "median": rm[0]}
    out["_meta"] = meta
    return out


def run_backend(fn: Callable, scene, weights, device: str, dtype: torch.dtype, width: int, height: int,
                collect: bool = True):
    """Render every camera, backprop sum_cam sum_outputs <w, out>; returns per-camera outputs, grads and
    gradient_2dgs grads (all float64 CPU), or None without `collect` (timing)."""
    base, viewmats, Ks = scene
    leaves = {k: v.detach().to(device=device, dtype=dtype).clone().requires_grad_(True) for k, v in base.items()}
    weights = {k: w.to(device, dtype) for k, w in weights.items()}
    views, Ks = viewmats.to(device, dtype), Ks.to(device, dtype)
    outs, densify, loss = [], [], 0.0
    for c in range(views.shape[0]):
        o = render_one(fn, leaves, views[c], Ks[c], width, height)
        loss = loss + sum((weights[k] * o[k]).sum() for k in OUTPUTS)
        outs.append(o)
    loss.backward()
    if not collect:
        return None
    for o in outs:
        meta = o.pop("_meta")
        g = meta["gradient_2dgs"].grad
        densify.append(None if g is None else g.detach().double().cpu())
    outs = [{k: v.detach().double().cpu() for k, v in o.items()} for o in outs]
    grads = {k: leaves[k].grad.detach().double().cpu() for k in LEAVES}
    return outs, grads, densify


def step_time(fn: Callable, scene, weights, device: str, width: int, height: int, reps: int) -> float:
    """Mean seconds of forward + backward of all cameras (float32), after two warm-up steps."""
    times = []
    for i in range(reps + 2):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        run_backend(fn, scene, weights, device, torch.float32, width, height, collect=False)
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    return sum(times) / len(times)


def compare(rows: Dict[str, List[float]], key: str, a: torch.Tensor, b: torch.Tensor, col: int) -> None:
    """Accumulate (max abs, max rel) of a against reference b into rows[key][col:col + 2]."""
    err = (a - b).abs().max().item() if a.numel() else 0.0
    rel = err / max(b.abs().max().item(), 1e-12) if b.numel() else 0.0
    row = rows.setdefault(key, [0.0, 0.0, 0.0, 0.0])
    row[col], row[col + 1] = max(row[col], err), max(row[col + 1], rel)


def finite(outs, grads, densify) -> List[str]:
    bad = [f"{k} (camera {c})" for c, o in enumerate(outs) for k, v in o.items() if not torch.isfinite(v).all()]
    bad += [f"grad {k}" for k, v in grads.items() if not torch.isfinite(v).all()]
    bad += [f"gradient_2dgs (camera {c})" for c, d in enumerate(densify)
            if d is not None and not torch.isfinite(d).all()]
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    ap.add_argument("--n", type=int, default=2000, help="surfels")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--reps", type=int, default=10, help="timed steps per backend")
    ap.add_argument("--out", type=Path, default=None, help="write bench_2dgs.json into this folder")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("error: no CUDA device; run on the GPU machine or pass --device cpu (torch path only)", file=sys.stderr)
        return 2

    from stars_gs_ns.render.torch_rasterizer_2dgs import rasterization_2dgs as torch_2dgs

    gsplat_2dgs = None
    if args.device == "cuda":
        from gsplat.rendering import rasterization_2dgs as gsplat_2dgs

    W, H = args.width, args.height
    rows: Dict[str, List[float]] = {}  # key -> [abs vs gsplat, rel vs gsplat, abs f32 vs f64, rel f32 vs f64]
    median_miss: List[float] = []
    problems: List[str] = []
    for seed in args.seeds:
        scene = random_scene(args.n, args.cameras, W, H, seed)
        weights = loss_weights(W, H, seed)
        t64 = run_backend(torch_2dgs, scene, weights, args.device, torch.float64, W, H)
        t32 = run_backend(torch_2dgs, scene, weights, args.device, torch.float32, W, H)
        problems += [f"torch64 seed {seed}: {b}" for b in finite(*t64)]
        problems += [f"torch32 seed {seed}: {b}" for b in finite(*t32)]
        ref = None
        if gsplat_2dgs is not None:
            ref = run_backend(gsplat_2dgs, scene, weights, args.device, torch.float32, W, H)
            problems += [f"gsplat seed {seed}: {b}" for b in finite(*ref)]
        for c in range(args.cameras):
            for k in OUTPUTS:
                a32, a64 = t32[0][c][k], t64[0][c][k]
                if k == "median":  # a discrete pick: compare where both backends picked a surfel
                    both = (a32 > 0) & (a64 > 0)
                    compare(rows, k, a32[both], a64[both], 2)
                else:
                    compare(rows, k, a32, a64, 2)
                if ref is not None:
                    g = ref[0][c][k]
                    if k == "median":
                        both = (a32 > 0) & (g > 0)
                        compare(rows, k, a32[both], g[both], 0)
                        median_miss.append(((a32 > 0) != (g > 0)).double().mean().item())
                    else:
                        compare(rows, k, a32, g, 0)
            if ref is not None and ref[2][c] is not None and t32[2][c] is not None:
                compare(rows, "grad gradient_2dgs", t32[2][c], ref[2][c], 0)
            compare(rows, "grad gradient_2dgs", t32[2][c], t64[2][c], 2)
        for k in LEAVES:
            compare(rows, f"grad {k}", t32[1][k], t64[1][k], 2)
            if ref is not None:
                compare(rows, f"grad {k}", t32[1][k], ref[1][k], 0)

    scene = random_scene(args.n, args.cameras, W, H, args.seeds[0])
    weights = loss_weights(W, H, args.seeds[0])
    timing = {"torch": step_time(torch_2dgs, scene, weights, args.device, W, H, args.reps)}
    if gsplat_2dgs is not None:
        timing["gsplat"] = step_time(gsplat_2dgs, scene, weights, args.device, W, H, args.reps)

    dev = torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu"
    print(f"\nbench_2dgs: {args.n} surfels, {W}x{H}, {args.cameras} cameras, seeds {args.seeds}, {dev}")
    hdr = ("output / gradient", "abs vs gsplat", "rel vs gsplat", "abs f32-f64", "rel f32-f64")
    print(f"  {hdr[0]:<22} {hdr[1]:>13} {hdr[2]:>13} {hdr[3]:>13} {hdr[4]:>13}")
    for k, (ea, er, fa, fr) in rows.items():
        gs = (f"{ea:13.3e} {er:13.3e}" if gsplat_2dgs is not None else f"{'-':>13} {'-':>13}")
        print(f"  {k:<22} {gs} {fa:13.3e} {fr:13.3e}")
    if median_miss:
        print(f"  median: share of pixels where one backend has no surfel and the other has: {max(median_miss):.2e}")
    step = "  step (fwd+bwd, all cameras, float32): " + ", ".join(f"{k} {1000 * v:.1f} ms" for k, v in timing.items())
    if "gsplat" in timing:
        step += f"  (torch / gsplat = {timing['torch'] / timing['gsplat']:.1f}x)"
    print(step)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_2dgs.json").write_text(json.dumps(
            {"device": dev, "n": args.n, "width": W, "height": H, "cameras": args.cameras, "seeds": args.seeds,
             "errors": {k: dict(zip(("abs_vs_gsplat", "rel_vs_gsplat", "abs_f32_f64", "rel_f32_f64"), v))
                        for k, v in rows.items()},
             "median_hit_mismatch": max(median_miss) if median_miss else None,
             "step_ms": {k: 1000 * v for k, v in timing.items()}, "problems": problems}, indent=1))
    if problems:
        print("NaN/inf found: " + "; ".join(problems))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
