"""The plan `stars-gs train` prints (and writes to OUTPUT_DIR/plan.json) before it trains anything.

Per region: its views and SfM points (after the track filter, the region's seed points), an
estimate of the Gaussians it will grow and of the GPU memory its training needs; for the run: the
total steps and a rough ETA. A plan whose regions cannot fit the GPU is refused (:func:`check_fits`)
with the flag that fixes it. Everything here is a pure function of numbers, except
:func:`query_gpu_memory` (asks the GPU) and :func:`write_plan` (writes a file).

Gaussians per region (:func:`estimate_gaussians`): with a budget (``--max-gaussians N``, enforced
by the model's densification), ``min(N, growth estimate)``; without, the growth estimate

    G = points x growth_factor(rounds),  growth_factor(r) = min(2^r, max(1, 6.0 sqrt(r / 8)))

where r is the number of densification rounds of the region's schedule (steps that are multiples
of refine_every after warmup_length and before stop_split_at; each round at most doubles the
Gaussians). Calibration (benchmarks/results/*.json, 2,000-step schedule: r = 8 rounds):
Caliterra (real, 23,757 SfM points after tau_track 5): stars-gs 142,879 Gaussians = 6.0x,
splatfacto 138,911 = 5.8x; city-bench seeds 0/1/2 (synthetic, 41,265 / 40,959 / 40,551 points):
stars-gs 88,942 / 89,039 / 88,877 = 2.2x. The factor takes the largest (6.0 at 8 rounds). Longer
schedules are extrapolated with sqrt(r / 8) (30,000 steps: 57 rounds -> 16x), which is *not*
calibrated: no benchmark ran densification that long; 10-30x the SfM points is the usual outcome
of 3DGS-style 30k-step training. Pass --max-gaussians to bound it instead of trusting it.

GPU memory per region (:func:`region_gpu_bytes`), in bytes:

    M = 1.15 (3072 G + 320 P_max + I + 320 MiB) + 512 MiB

- 3072 B per Gaussian (sh_degree 3, 59 optimized floats): parameters + structure attributes
  244, gradients 236, Adam's two moments 472, densification state 12, the copy a densification
  step makes of parameters and moments 716, gsplat's per-step buffers (projections and their
  gradients ~200, tile intersections and their sort buffers ~400), the neighbourhood graph
  (~6.5 kept edges per Gaussian: indices, CSR adjacency, edge temporaries, kNN build) ~700,
  surface-regularization temporaries ~100: 3,080, rounded to 3 KiB.
- 320 B per pixel of the largest training image (P_max, train resolution: one image per step):
  the rendered channels (RGB, depth, normal, alpha, ...) and their gradients, the L1/SSIM and
  surface-loss temporaries, the float copy of the ground truth.
- I: the region's images cached on the GPU: nerfstudio's full-image datamanager caches train and
  eval images on the GPU (`cache_images="gpu"`, as uint8 here: 3 B per pixel) unless the region
  has more than 500 train images (~7/8 of its views; then they stay in pinned CPU memory and I = 0),
  plus the region's hull mask (bool, 1 B per pixel) attached to each.
- 320 MiB of library workspace (cuBLAS, Triton/Inductor kernels), 1.15 for the caching
  allocator's fragmentation (reserved over allocated), and 512 MiB for the process's CUDA context
  (in the GPU's used memory, not in torch's counters).
Check against the benchmark peaks (torch.cuda.max_memory_allocated, H100): city-bench stars-gs
(89k Gaussians, 100 views at 480x360, no masks) measured 0.63-0.67 GiB, the bracket of the formula
gives 0.67 GiB; Caliterra stars-gs (143k, 75 views at 800x600) measured 0.75 GiB, formula 0.97 GiB.
The full estimate (with 1.15 and the context) is 1.3 and 1.6 GiB: on the safe side at this size.

Steps and ETA: regions x iterations + adjacent pairs x refine_iterations (pairs: 0 with
--no-refine). ETA = ceil(regions to train / regions at once) x iterations x s_train + pairs to
refine x refine_iterations x s_refine, with assumed per-step times (rough: they grow with the
Gaussians and the image size): GPU 0.06 s per training step (city-bench stars-gs on an H100:
2,000 steps in 102-119 s, start-up and evaluations included), 0.1 s per refinement step
(Caliterra: 4 pairs x 100 steps in 43 s, model loading included); CPU 1.0 s and 2.0 s (Caliterra at
400x300 on 2 cores: 600 steps in 557 s).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, Iterable, Mapping, Optional, Sequence, Tuple

import torch

from stars_gs_ns.utils.atomic import atomic_write_text

SCHEMA = "stars-gs-plan"

# ---------------------------------------------------------------- constants (see the module docstring)
GROWTH_AT_CALIBRATION = 6.0
"""Gaussians per SfM point after CALIBRATION_ROUNDS densification rounds (Caliterra, stars-gs)."""
CALIBRATION_ROUNDS = 8
"""Densification rounds of the 2,000-step schedule the benchmark rows were trained with."""
BYTES_PER_GAUSSIAN = 3072
BYTES_PER_PIXEL_STEP = 320
"""Per pixel of the largest training image: render buffers, gradients, loss temporaries."""
CACHED_BYTES_PER_PIXEL = 3
"""uint8 RGB (method_configs/stars_gs.py: cache_images_type="uint8")."""
MASK_BYTES_PER_PIXEL = 1
"""The region's hull mask (bool), cached with each image."""
WORKSPACE_BYTES = 320 * 2**20
FRAGMENTATION = 1.15
CUDA_CONTEXT_BYTES = 512 * 2**20
GPU_CACHE_MAX_TRAIN_IMAGES = 500
"""nerfstudio caches the images on the CPU instead when a dataset has more train images."""
TRAIN_FRACTION = 7 / 8
"""The dataparser's eval_interval 8: 7 of 8 views train."""
MAX_AUTO_RESOLUTION = 1600
"""nerfstudio's automatic downscale: the longest side <= this."""
SECONDS_PER_STEP = {"cuda": 0.06, "cpu": 1.0}
SECONDS_PER_REFINE_STEP = {"cuda": 0.1, "cpu": 2.0}


class PlanDoesNotFit(ValueError):
    """A region's estimated GPU memory exceeds what the GPU has (one line, with the fix)."""


# ---------------------------------------------------------------- Gaussians
def densify_rounds(warmup_length: int, refine_every: int, stop_split_at: int) -> int:
    """Densification rounds: steps s with warmup_length < s < stop_split_at and s % refine_every == 0
    (gsplat's DefaultStrategy refines on those steps)."""
    every = max(1, int(refine_every))
    if stop_split_at <= warmup_length + 1:
        return 0
    return max(0, (int(stop_split_at) - 1) // every - int(warmup_length) // every)


def growth_factor(rounds: int) -> float:
    """Gaussians per seed point after `rounds` densification rounds: 6.0 sqrt(rounds / 8), at
    least 1 and at most 2^rounds (each round at most doubles)."""
    if rounds <= 0:
        return 1.0
    return float(min(2.0 ** rounds, max(1.0, GROWTH_AT_CALIBRATION * math.sqrt(rounds / CALIBRATION_ROUNDS))))


def estimate_gaussians(points: int, rounds: int, max_gaussians: Optional[int] = None) -> Tuple[int, str]:
    """(estimated Gaussians, "growth" or "budget"): the growth estimate, capped by the budget."""
    grown = int(math.ceil(max(0, int(points)) * growth_factor(rounds)))
    if max_gaussians is not None and int(max_gaussians) < grown:
        return int(max_gaussians), "budget"
    return grown, "growth"


# ---------------------------------------------------------------- images
def downscale_factor(max_side: int, configured: Optional[int] = None, max_auto: int = MAX_AUTO_RESOLUTION) -> int:
    """The dataparser's image downscale: `configured` when set, else the smallest power of 2 that
    brings the longest side to <= max_auto (nerfstudio's automatic choice)."""
    if configured is not None:
        return max(1, int(configured))
    df = 1
    while max_side / df > max_auto:
        df *= 2
    return df


def train_pixels(width: int, height: int, factor: int, scale: float = 1.0) -> int:
    """Pixels of one image at training resolution (nerfstudio: floor of size / factor, then the
    datamanager's camera_res_scale_factor)."""
    w, h = int(width) // max(1, int(factor)), int(height) // max(1, int(factor))
    return int(int(w * scale) * int(h * scale))


def images_on_gpu(views: int, cache_images: str = "gpu") -> bool:
    """Whether nerfstudio keeps the region's images on the GPU (at most 500 train images)."""
    return cache_images == "gpu" and math.ceil(views * TRAIN_FRACTION) <= GPU_CACHE_MAX_TRAIN_IMAGES


# ---------------------------------------------------------------- memory
def region_gpu_bytes(gaussians: int, max_pixels: int, total_pixels: int, on_gpu: bool = True,
                     masks: bool = True) -> int:
    """Estimated GPU memory [bytes] of training one region (the formula of the module docstring).

    Args:
        gaussians: estimated Gaussians.
        max_pixels: training-resolution pixels of the region's largest view (one image per step).
        total_pixels: training-resolution pixels of all its views (the image cache).
        on_gpu: whether its images are cached on the GPU (:func:`images_on_gpu`).
        masks: whether each cached image carries a hull mask (region training does).
    """
    per_px = CACHED_BYTES_PER_PIXEL + (MASK_BYTES_PER_PIXEL if masks else 0)
    cached = int(total_pixels) * per_px if on_gpu else 0
    step = BYTES_PER_PIXEL_STEP * int(max_pixels)
    return int(FRAGMENTATION * (BYTES_PER_GAUSSIAN * int(gaussians) + step + cached + WORKSPACE_BYTES)
               + CUDA_CONTEXT_BYTES)


def gaussians_that_fit(budget_bytes: float, max_pixels: int, total_pixels: int, on_gpu: bool = True,
                       masks: bool = True) -> int:
    """The most Gaussians whose :func:`region_gpu_bytes` stays <= budget_bytes (0 when even none
    fits), rounded down to two significant digits (a flag value one can type)."""
    base = region_gpu_bytes(0, max_pixels, total_pixels, on_gpu, masks)
    n = int((budget_bytes - base) / (FRAGMENTATION * BYTES_PER_GAUSSIAN))
    while n > 0 and region_gpu_bytes(n, max_pixels, total_pixels, on_gpu, masks) > budget_bytes:  # rounding
        n -= 1
    if n <= 0:
        return 0
    digits = max(0, len(str(n)) - 2)
    return (n // 10**digits) * 10**digits


# ---------------------------------------------------------------- the plan
def build_plan(regions: Sequence[Mapping], view_pixels: Mapping[str, int], *, iterations: int, rounds: int,
               pairs: Sequence[Tuple[int, int]], refine_iterations: int, refine: bool = True,
               max_gaussians: Optional[int] = None, done: Optional[Mapping[int, int]] = None,
               pairs_done: Iterable[Tuple[int, int]] = (), device: str = "cpu", parallel: int = 1,
               regions_per_gpu: int = 1, cache_images: str = "gpu", partition: Optional[Mapping] = None,
               seconds_per_step: Optional[float] = None, seconds_per_refine_step: Optional[float] = None) -> Dict:
    """The plan (a JSON-ready dict) of a partition.

    Args:
        regions: the partition's regions (partitions.json "regions": id, views, point_ids or n_points).
        view_pixels: view name -> pixels at training resolution.
        iterations: training steps per region; rounds: its densification rounds (:func:`densify_rounds`).
        pairs: adjacent region pairs (the refinement's); refine: False with --no-refine.
        max_gaussians: the per-model budget (None: none).
        done: region id -> Gaussians of regions already trained (resumed; not trained again).
        pairs_done: pairs already refined.
        device: "cuda" or "cpu" (the per-step times); parallel: regions trained at once;
        regions_per_gpu: regions sharing one GPU at a time.
        cache_images: the datamanager's cache_images ("gpu" or "cpu").
        partition: what the refusal needs to name the region-count flag: {"method", "k_total",
            "grid", "cap" (the small-site rule's maximum or None), "force_regions"}.
    """
    done = dict(done or {})
    rows = []
    for r in regions:
        rid = int(r["id"])
        names = list(r.get("views", []))
        px = [int(view_pixels[n]) for n in names if n in view_pixels]
        points = int(r["n_points"]) if "n_points" in r else len(r.get("point_ids", []))
        on_gpu = images_on_gpu(len(names), cache_images)
        if rid in done:
            gaussians, source = int(done[rid]), "trained"
        else:
            gaussians, source = estimate_gaussians(points, rounds, max_gaussians)
        mem = region_gpu_bytes(gaussians, max(px, default=0), sum(px), on_gpu)
        rows.append({"id": rid, "views": len(names), "points": points, "gaussians": gaussians, "source": source,
                     "gpu_bytes": mem, "gpu_gib": round(mem / 2**30, 2), "images_on_gpu": on_gpu,
                     "max_image_pixels": max(px, default=0), "pixels": int(sum(px)),
                     "state": "done" if rid in done else "todo"})
    pairs = [tuple(int(v) for v in p) for p in pairs] if refine else []
    finished = {tuple(int(v) for v in p) for p in pairs_done}
    todo_regions = sum(1 for r in rows if r["state"] == "todo")
    todo_pairs = sum(1 for p in pairs if p not in finished)
    sps = SECONDS_PER_STEP[device] if seconds_per_step is None else float(seconds_per_step)
    spr = SECONDS_PER_REFINE_STEP[device] if seconds_per_refine_step is None else float(seconds_per_refine_step)
    waves = math.ceil(todo_regions / max(1, int(parallel)))
    eta = waves * iterations * sps + todo_pairs * refine_iterations * spr
    return {
        "schema": SCHEMA, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "regions": rows,
        "pairs": [list(p) for p in pairs],
        "iterations": int(iterations), "refine_iterations": int(refine_iterations) if refine else 0,
        "densify_rounds": int(rounds), "growth_factor": round(growth_factor(rounds), 3),
        "max_gaussians": max_gaussians,
        "steps_total": len(rows) * int(iterations) + len(pairs) * (int(refine_iterations) if refine else 0),
        "steps_remaining": todo_regions * int(iterations) + todo_pairs * (int(refine_iterations) if refine else 0),
        "device": device, "parallel": int(parallel), "regions_per_gpu": int(regions_per_gpu),
        "seconds_per_step": sps, "seconds_per_refine_step": spr, "eta_s": round(eta, 1),
        "partition": dict(partition or {}),
        "gpu": None, "check": "not checked",
        "constants": {"bytes_per_gaussian": BYTES_PER_GAUSSIAN, "bytes_per_pixel_step": BYTES_PER_PIXEL_STEP,
                      "cached_bytes_per_pixel": CACHED_BYTES_PER_PIXEL + MASK_BYTES_PER_PIXEL,
                      "workspace_bytes": WORKSPACE_BYTES, "fragmentation": FRAGMENTATION,
                      "cuda_context_bytes": CUDA_CONTEXT_BYTES},
    }


def _region_flag(partition: Mapping, ratio: float) -> str:
    """The partition flag that asks for about `ratio` times the regions (with --force-regions when
    the small-site rule would lower it again)."""
    method = partition.get("method", "structure")
    cap, forced = partition.get("cap"), bool(partition.get("force_regions"))
    if method == "grid":
        m, n = (int(v) for v in partition.get("grid", (1, 1)))
        target = max(m * n + 1, math.ceil(m * n * ratio))
        m2, n2 = m, n
        while m2 * n2 < target:  # grow the shorter side first
            if n2 < m2:
                n2 += 1
            else:
                m2 += 1
        flag, count = f"--grid {m2} {n2}", m2 * n2
    else:
        k = int(partition.get("k_total", 1))
        count = max(k + 1, math.ceil(k * ratio))
        flag = f"--k-total {count}"
    if cap is not None and not forced and count > int(cap):
        flag += f" --force-regions (the small-site rule allows {int(cap)})"
    return flag


def check_fits(plan: Dict, gpu_bytes: float) -> None:
    """Raise PlanDoesNotFit (one line) when a region still to train needs more than its share of
    `gpu_bytes` (the GPU's free memory / regions_per_gpu): it names the region, its estimate, the
    GPU's memory and the fix (`--max-gaussians N` with an N that fits by the same formula, or more
    regions with the partition's flag). Regions already trained are not checked."""
    share = float(gpu_bytes) / max(1, int(plan.get("regions_per_gpu", 1)))
    todo = [r for r in plan["regions"] if r["state"] == "todo"]
    over = [r for r in todo if r["gpu_bytes"] > share]
    if not over:
        return
    worst = max(over, key=lambda r: r["gpu_bytes"])
    shared = (f" per region ({plan['regions_per_gpu']} regions share one GPU at once, --max-parallel)"
              if plan.get("regions_per_gpu", 1) > 1 else "")
    fixes = []
    fit = min(gaussians_that_fit(share, r["max_image_pixels"], r["pixels"], r["images_on_gpu"]) for r in over)
    if fit > 0:
        fixes.append(f"--max-gaussians {fit}")
    floor = region_gpu_bytes(0, worst["max_image_pixels"], 0, False)  # no Gaussians, no cached image
    if floor < share:
        ratio = worst["gpu_bytes"] / share
        fixes.append(f"more regions ({_region_flag(plan.get('partition') or {}, ratio)})")
    if plan.get("regions_per_gpu", 1) > 1:
        fixes.append("fewer regions at once (--max-parallel)")
    advice = (f"rerun with {' or '.join(fixes)}" if fixes else
              f"use a GPU with more free memory (a region needs at least {floor / 2**30:.1f} GiB: CUDA context, "
              "workspace, one image's buffers)")
    others = f" ({len(over)} regions do not fit)" if len(over) > 1 else ""
    raise PlanDoesNotFit(
        f"region {worst['id']} needs about {worst['gpu_bytes'] / 2**30:.2f} GiB of GPU memory "
        f"({worst['gaussians']:,} Gaussians {'capped by --max-gaussians' if worst['source'] == 'budget' else 'estimated'},"
        f" {worst['views']} views), more than the {share / 2**30:.2f} GiB free on the GPU{shared}{others}; "
        f"{advice}")


# ---------------------------------------------------------------- output
def _eta(seconds: float) -> str:
    s = int(round(seconds))
    h, m = divmod(s // 60, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s % 60:02d}s" if m else f"{s}s")


def plan_table(plan: Mapping) -> str:
    """The plan as a text table (one row per region, then the totals)."""
    lines = [f"{'region':>6} {'views':>6} {'SfM pts':>9} {'Gaussians':>11} {'GPU GiB':>8}  state"]
    for r in plan["regions"]:
        g = f"{r['gaussians']:,}" + ("*" if r["source"] == "budget" else "")
        lines.append(f"{r['id']:>6} {r['views']:>6} {r['points']:>9,} {g:>11} {r['gpu_gib']:>8.2f}  "
                     f"{'trained' if r['state'] == 'done' else 'to train'}")
    mg = plan.get("max_gaussians")
    notes = ["* = capped by --max-gaussians" if mg is not None else
             f"Gaussians: {plan['growth_factor']:g} x SfM points ({plan['densify_rounds']} densification rounds; "
             "rough, --max-gaussians bounds it)"]
    pairs = len(plan["pairs"])
    lines.append(f"steps: {len(plan['regions'])} regions x {plan['iterations']:,} + {pairs} pairs x "
                 f"{plan['refine_iterations']:,} refinement = {plan['steps_total']:,} "
                 f"({plan['steps_remaining']:,} to run)")
    lines.append(f"ETA ~{_eta(plan['eta_s'])} on {plan['device']} (rough: assumed {plan['seconds_per_step']:g} s per "
                 f"training step, {plan['seconds_per_refine_step']:g} s per refinement step, {plan['parallel']} "
                 "region(s) at once)")
    lines.append(f"GPU memory: {plan['check']}")
    return "\n".join(lines + notes)


def write_plan(path: Path, plan: Mapping) -> Path:
    """Write the plan as JSON atomically (serialized first: a plan that cannot be written leaves the
    file that was there untouched)."""
    text = json.dumps(plan, indent=1)
    atomic_write_text(Path(path), text)
    return Path(path)


# ---------------------------------------------------------------- the GPU
def query_gpu_memory(timeout_s: float = 60.0) -> Optional[Tuple[int, int]]:
    """(free, total) bytes of the visible GPU with the least free memory (torch.cuda.mem_get_info),
    or None without CUDA. Asked in a short child process, so that this process (the orchestrator)
    creates no CUDA context that would hold GPU memory while the regions train."""
    if not torch.cuda.is_available():
        return None
    code = ("import json, torch; print(json.dumps([torch.cuda.mem_get_info(i) "
            "for i in range(torch.cuda.device_count())]))")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s,
                             env=dict(os.environ), check=True).stdout
        info = json.loads(out.strip().splitlines()[-1])
    except (subprocess.SubprocessError, OSError, ValueError, IndexError):
        return None
    if not info:
        return None
    free, total = min(info, key=lambda ft: ft[0])
    return int(free), int(total)
