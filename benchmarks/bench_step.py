"""Where a training step's time goes (GPU): nerfstudio's own loop, stage by stage, at a fixed Gaussian count.

    python benchmarks/bench_step.py --data /tmp/hbench/scenes/city-bench_0 --gaussians 130000,250000,1000000 \
        --variants splatfacto,stars-gs:eager,stars-gs --out $OUT

Each variant is set up once as the benchmark trains it (`training.launch.demo_config`, 10k-step
schedule; `stars-gs:eager` is stars-gs with `accel eager`: nerfstudio's stock step, the before of
the speed work), started at step START (6,000: full resolution, SH degree 3, stars-gs's graph and
surface terms on). For each count its Gaussians are resampled to exactly N (rows repeated with a
jitter, optimizers and strategy state rebuilt) and densification and opacity resets are put out of
reach, then nerfstudio's `Trainer.train` runs WARMUP steps, TIMED steps (mean wall ms per step,
CUDA synchronized at both ends; each stage's host wall time is clocked too, and what no stage holds is
"loop (unlabelled)") and PROFILED steps under torch.profiler with every stage wrapped in
a record_function. Per stage: host ms (exclusive), device ms (kernels it launched), launches and
host syncs per step. Device busy = device ms per step (union of kernels) / timed wall ms.
Writes step_profile.json (all of it) and step_speed_rows.json (benchmarks/results/step_speed.json rows).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import torch

from trace_summary import union_length

from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto

LAUNCHES = ("cudaLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernel", "cuLaunchKernelEx", "cudaGraphLaunch",
            "cudaMemcpyAsync", "cudaMemsetAsync", "cudaLaunchCooperativeKernel")
SYNC_WORDS = ("Synchronize", "cudaMemcpy ", "cudaMemcpy2D")


def build_trainer(data: Path, out: Path, method: str, accel: str, rasterizer: str = "auto"):
    from stars_gs_ns.training.launch import demo_config

    offline_lpips_for_splatfacto()  # splatfacto builds LPIPS at set-up: no download on an offline machine
    config = demo_config(data, out, 10000, method, rasterizer, overrides={} if method == "splatfacto" else
                         {"pipeline.model.accel": accel})
    if not torch.cuda.is_available():
        config.machine.device_type = "cpu"
    config.viewer.quit_on_train_completion = True
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.save_checkpoint = lambda step: None  # the bench measures steps, not checkpoint writes
    return trainer


@torch.no_grad()
def resize(trainer, n: int, seed: int = 0) -> None:
    """Exactly `n` Gaussians: the current rows repeated (cyclically) with a jitter of a tenth of their
    size, then the optimizers, the strategy state and the model's graph rebuilt for them."""
    model = trainer.pipeline.model
    params = model.gauss_params
    cur = params["means"].shape[0]
    g = torch.Generator(device="cpu").manual_seed(seed)
    rows = torch.cat((torch.arange(min(cur, n)), torch.randint(cur, (max(0, n - cur),), generator=g))).to(model.device)
    new = {}
    for k, v in params.items():
        t = v.data[rows].clone()
        if k == "means" and n > cur:
            jitter = torch.randn(t.shape, generator=g).to(t.device) * 0.1 * torch.exp(params["scales"].data[rows])
            t[cur:] += jitter[cur:]
        new[k] = torch.nn.Parameter(t, requires_grad=v.requires_grad)
    model.gauss_params = torch.nn.ParameterDict(new)
    trainer.optimizers.__init__(trainer.optimizers.config, trainer.pipeline.get_param_groups(), model)
    model.strategy_state = model.strategy.initialize_state(scene_scale=1.0)
    model.neighbourhood.graph = None  # rebuilt over the new Gaussians at the next step
    # no densification or reset inside the measurement; the per-step statistics still run
    model.strategy.refine_every = model.strategy.reset_every = 10**9
    model.strategy.refine_stop_iter = 10**9


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def run_steps(trainer, start: int, steps: int) -> float:
    trainer._start_step = start
    trainer.config.max_num_iterations = steps
    sync()
    t0 = time.perf_counter()
    trainer.train()
    sync()
    return time.perf_counter() - t0


class StageClock:
    """Host wall time per stage, exclusive of the stages nested in it (perf_counter, no syncs): the
    timed steps' own split, eval images and every other step the profiled window may miss included."""

    def __init__(self) -> None:
        self.ms: Dict[str, float] = collections.defaultdict(float)
        self._stack: List[list] = []

    @contextlib.contextmanager
    def __call__(self, label: str):
        t0 = time.perf_counter()
        self._stack.append([label, 0.0])
        try:
            yield
        finally:
            _, inner = self._stack.pop()
            dt = time.perf_counter() - t0
            self.ms[label] += (dt - inner) * 1000
            if self._stack:
                self._stack[-1][1] += dt

    def per_step(self, steps: int, wall_s: float) -> Dict[str, float]:
        out = {k: round(v / steps, 3) for k, v in sorted(self.ms.items(), key=lambda kv: -kv[1])}
        out["loop (unlabelled)"] = round((wall_s * 1000 - sum(self.ms.values())) / steps, 3)
        return out


@contextlib.contextmanager
def stage_labels(trainer, span=torch.profiler.record_function):
    """Every stage of the loop wrapped in `span(label)` (a record_function, or a StageClock),
    restored afterwards."""
    from nerfstudio.utils import writer

    undo = []

    def wrap(obj, attr, label):
        fn = getattr(obj, attr, None)
        if fn is None:
            return

        def wrapped(*a, **k):
            with span(label):
                return fn(*a, **k)

        had = attr in vars(obj) if hasattr(obj, "__dict__") else False
        setattr(obj, attr, wrapped)
        undo.append((obj, attr, fn, had))

    model, dm, opt = trainer.pipeline.model, trainer.pipeline.datamanager, trainer.optimizers
    wrap(dm, "next_train", "data")
    wrap(model, "get_outputs", "forward (render)")
    wrap(model.strategy, "step_pre_backward", "strategy pre-backward")
    wrap(model, "get_metrics_dict", "metrics")
    wrap(model, "get_loss_dict", "loss")
    wrap(model.ssim, "forward", "ssim")
    nb = getattr(model, "neighbourhood", None)
    if nb is not None:
        wrap(nb, "step_begin", "neighbourhood step_begin")
        wrap(nb, "loss", "neighbourhood loss")
        wrap(nb, "metrics", "neighbourhood metrics")
    wrap(opt, "zero_grad_some", "zero_grad")
    wrap(opt, "optimizer_scaler_step_some", "optimizer step")
    wrap(opt, "scheduler_step_all", "schedulers")
    wrap(trainer, "eval_iteration", "eval (every 100 steps)")
    for cb in trainer.callbacks:
        wrap(cb, "func", "callback " + getattr(cb.func, "__name__", "?"))
    for name in ("put_scalar", "put_dict", "put_time", "write_out_storage"):
        wrap(writer, name, "writer")
    backward = torch.Tensor.backward

    def bw(self, *a, **k):
        with span("backward"):
            return backward(self, *a, **k)

    torch.Tensor.backward = bw
    try:
        yield
    finally:
        torch.Tensor.backward = backward
        for obj, attr, fn, had in reversed(undo):
            if had:
                setattr(obj, attr, fn)
            else:
                delattr(obj, attr)


def breakdown(trace: dict, steps: int) -> Dict:
    """Per stage (innermost record_function): host ms exclusive, device ms, launches, syncs, per step."""
    evs = [e for e in trace["traceEvents"] if e.get("ph") == "X"]
    ann = sorted((e for e in evs if e.get("cat") == "user_annotation"), key=lambda e: (e["tid"], e["ts"], -e["dur"]))
    runtime = [e for e in evs if e.get("cat") in ("cuda_runtime", "cuda_driver")]
    device = [e for e in evs if e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset")]
    host_tids = {e["tid"] for e in ann}
    # exclusive host time of each annotation
    stats = collections.defaultdict(lambda: {"host_ms": 0.0, "device_ms": 0.0, "launches": 0, "syncs": 0})
    by_tid = collections.defaultdict(list)
    for e in ann:
        by_tid[e["tid"]].append(e)
    spans = []  # (tid, start, end, label) innermost-first lookup
    for tid, lst in by_tid.items():
        stack: List[dict] = []
        for e in lst:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                stats[stack[-1]["name"]]["host_ms"] -= e["dur"] / 1000
            stats[e["name"]]["host_ms"] += e["dur"] / 1000
            stack.append(e)
            spans.append((tid, e["ts"], e["ts"] + e["dur"], e["name"], e["dur"]))
    spans.sort(key=lambda s: s[4])  # innermost (shortest) first

    def label(tid, ts):
        for t, s, en, name, _ in spans:
            if t == tid and s <= ts < en:
                return name
        return "loop (other)"

    corr = {}
    for e in runtime:
        name = e.get("name", "")
        lab = label(e["tid"], e["ts"]) if e["tid"] in host_tids else "other threads"
        c = e.get("args", {}).get("correlation")
        if c is not None:
            corr[c] = lab
        if name.startswith(LAUNCHES):
            stats[lab]["launches"] += 1
        if any(w in name + " " for w in SYNC_WORDS):
            stats[lab]["syncs"] += 1
    intervals = []
    for e in device:
        lab = corr.get(e.get("args", {}).get("correlation"), "unattributed")
        stats[lab]["device_ms"] += e["dur"] / 1000
        intervals.append((e["ts"], e["ts"] + e["dur"]))
    busy = union_length(intervals)
    out = {k: {kk: round(vv / steps, 3) if isinstance(vv, float) else round(vv / steps, 2) for kk, vv in v.items()}
           for k, v in stats.items()}
    return {"stages": out, "device_busy_ms": round(busy / 1000 / steps, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--gaussians", default="130000,250000,1000000")
    ap.add_argument("--variants", default="splatfacto,stars-gs:eager,stars-gs")
    ap.add_argument("--start", type=int, default=6000)
    ap.add_argument("--rasterizer", default="auto", help="torch: the CPU smoke run")
    ap.add_argument("--warmup", type=int, default=40)
    ap.add_argument("--timed", type=int, default=200)
    ap.add_argument("--profiled", type=int, default=10)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--commit", default=None, help="recorded in the rows (default: git rev-parse of the checkout)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    counts = [int(x) for x in args.gaussians.split(",")]
    commit = args.commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                           text=True).stdout.strip()
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu (a smoke run: no timings)"
    activities = [torch.profiler.ProfilerActivity.CPU] + (
        [torch.profiler.ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    results = []
    for variant in args.variants.split(","):
        method, _, accel = variant.partition(":")
        trainer = build_trainer(args.data, Path(tempfile.mkdtemp()), method, accel or "auto", args.rasterizer)
        step = args.start
        for n in counts:
            resize(trainer, n)
            run_steps(trainer, step, args.warmup)
            step += args.warmup
            clock = StageClock()
            with stage_labels(trainer, clock):
                wall = run_steps(trainer, step, args.timed)
            step += args.timed
            trainer.pipeline.model.train()
            with stage_labels(trainer), torch.profiler.profile(activities=activities) as prof:
                run_steps(trainer, step, args.profiled)
            step += args.profiled
            path = args.out / f"trace_{variant.replace(':', '_')}_{n}.json"
            prof.export_chrome_trace(str(path))
            prof_b = breakdown(json.loads(path.read_text()), args.profiled)
            path.unlink()  # tens of MiB: the breakdown is what comes back
            model = trainer.pipeline.model
            row = {"variant": variant, "gaussians": int(model.means.shape[0]),
                   "width": int(trainer.pipeline.datamanager.train_dataset.cameras.width[0]),
                   "height": int(trainer.pipeline.datamanager.train_dataset.cameras.height[0]),
                   "step_ms": round(wall / args.timed * 1000, 3), "device": device, "commit": commit, **prof_b}
            row["device_busy"] = round(row["device_busy_ms"] / row["step_ms"], 3)
            row["timed_host_ms"] = clock.per_step(args.timed, wall)
            results.append(row)
            print(f"{variant:<16} N={row['gaussians']:>8}  step {row['step_ms']:7.2f} ms  device {row['device_busy_ms']:6.2f}"
                  f" ms  busy {row['device_busy']:.2f}", flush=True)
            (args.out / "step_profile.json").write_text(json.dumps(results, indent=1))
        del trainer
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    # the table
    for r in results:
        print(f"\n== {r['variant']}  N={r['gaussians']}  step {r['step_ms']} ms  device busy {r['device_busy']}")
        print(f"  {'stage':<34}{'host ms':>9}{'device ms':>11}{'launches':>10}{'syncs':>7}")
        for name, s in sorted(r["stages"].items(), key=lambda kv: -kv[1]["host_ms"]):
            print(f"  {name:<34}{s['host_ms']:9.3f}{s['device_ms']:11.3f}{s['launches']:10.1f}{s['syncs']:7.1f}")
        print(f"  timed steps, host wall ms per step by stage (no profiler; waits included where the host waits):")
        for name, ms in r["timed_host_ms"].items():
            print(f"    {name:<34}{ms:9.3f}")
    rows = []
    for n in counts:
        by = {r["variant"]: r for r in results if abs(r["gaussians"] - n) <= 1}
        base = by.get("splatfacto")
        for v, r in by.items():
            if v == "splatfacto" or base is None:
                continue
            rows.append({"gaussians": n, "width": r["width"], "height": r["height"], "device": device, "commit": commit,
                         "variant": v, "splatfacto_ms": base["step_ms"], "stars_gs_ms": r["step_ms"],
                         "ratio": round(r["step_ms"] / base["step_ms"], 3), "device_busy": r["device_busy"],
                         "splatfacto_device_busy": base["device_busy"]})
            print(f"N={n:>8} {v:<16} {r['step_ms']:7.2f} ms vs splatfacto {base['step_ms']:7.2f} ms: "
                  f"{rows[-1]['ratio']:.3f}x  busy {r['device_busy']:.2f}")
    (args.out / "step_speed_rows.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    sys.exit(main())
