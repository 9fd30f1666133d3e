"""Training overhead of the neighbourhood and surface terms: stars-gs steps with the neighbourhood constraints and/or the surface
regularizer on vs off, equal Gaussian count.

    python benchmarks/bench_neighbourhood.py --gaussians 1000000 --steps 50      # GPU
    python benchmarks/bench_neighbourhood.py --gaussians 20000 --steps 5 --width 160 --height 120   # CPU smoke
    python benchmarks/bench_neighbourhood.py --modes off,graph --profile 5      # + operator tables
    python benchmarks/bench_neighbourhood.py --modes off,graph --steps 20 --rounds 5   # modes interleaved

A synthetic 2.5D surface (ground + boxes) of N seed points, one nadir camera; densification is off
so both variants keep exactly N Gaussians. Each step: render, loss (+ L_nor/L_tan), backward,
Adam (+ provisional-update modulation). Prints ms/step for each mode and its ratio to `off` (with
--rounds, medians over rounds in which the modes take turns, and the range of the ratio), the
operators launched per step (device-independent), the one-off graph build time and the first
step's time (which includes torch.compile on CUDA). Modes: off; graph (accel auto, the default:
L_nor/L_tan with their gradients and the modulation, their two edge passes in hand-written Triton
kernels over the graph's adjacency and the rest through torch.compile, replayed from CUDA graphs on
a second CUDA stream); graph-eager (accel eager: torch ops only, one stream); depth-normal; surface;
graph+surface. --check trains graph against graph-eager and compares the results. --phases splits the step into host and device time per phase and lists its syncs.
"""

from __future__ import annotations

import argparse
import time

import torch


def surface(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    z = torch.zeros(n)
    for cx, cy, h in ((-0.4, -0.3, 0.3), (0.3, 0.2, 0.5), (0.5, -0.5, 0.2)):
        inside = ((xy[:, 0] - cx).abs() < 0.15) & ((xy[:, 1] - cy).abs() < 0.15)
        z[inside] = h
    return torch.cat([xy, z[:, None] + 0.002 * torch.randn(n, 1, generator=g)], 1)


VARIANTS = {
    "off": dict(mode="off", surface_reg="none"),
    "graph": dict(mode="graph", surface_reg="none", accel="auto"),
    "graph-eager": dict(mode="graph", surface_reg="none", accel="eager"),
    "depth-normal": dict(mode="depth-normal", surface_reg="none"),
    "surface": dict(mode="off", surface_reg="adaptive"),
    "graph+surface": dict(mode="graph", surface_reg="adaptive", accel="auto"),
}


def make_model(n: int, mode: str, device: str, **overrides):
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    torch.manual_seed(0)
    xyz = surface(n)
    rgb = (torch.rand(n, 3) * 255).to(torch.uint8)
    variant = dict(VARIANTS[mode])
    nbr = NeighbourhoodConfig(mode=variant.pop("mode"), start=0, ramp=1, rebuild_every=0)
    settings = dict(surf_start_step=0, surf_ramp_steps=1, warmup_length=10**9, refine_every=10**9, num_downscales=0,
                    sh_degree=3, neighbourhood=nbr, **variant)
    cfg = StarsGSModelConfig(**{**settings, **overrides})
    model = cfg.setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                      seed_points=(xyz, rgb)).to(device)
    return model, Optimizers(stars_gs_optimizers(10**6), model.get_param_groups())


def camera(W: int, H: int, device: str):
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.tensor([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.5]]])
    f = 0.5 * W / 0.45
    return Cameras(camera_to_worlds=c2w, fx=f, fy=f, cx=W / 2, cy=H / 2, width=W, height=H).to(device)


def prepare_mode(n: int, mode: str, W: int, H: int, device: str) -> dict:
    """A model of `mode` past its first steps: graph built, kernels compiled, allocator warm."""
    model, opts = make_model(n, mode, device)
    st = dict(mode=mode, model=model, opts=opts, cam=camera(W, H, device),
              image=torch.full((H, W, 3), 0.5, device=device), device=device, step=1, times=[])
    sync = _sync(device)
    model.train()
    sync()
    t0 = time.perf_counter()
    model.step_cb(opts, 1)  # builds the graph on the first active step (gsplat resets opacities at step 0)
    sync()
    st["build_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _render_and_step(model, opts, st["cam"], st["image"], 1)
    sync()
    st["first_s"] = time.perf_counter() - t0  # includes torch.compile on CUDA
    time_steps(st, 2)  # warm-up: allocator, kernels
    st["times"].clear()
    return st


def _sync(device: str):
    return torch.cuda.synchronize if device == "cuda" else (lambda: None)


def time_steps(st: dict, steps: int) -> float:
    """Mean ms of `steps` more steps (synchronized around each); appended to st['times']."""
    sync, model, opts = _sync(st["device"]), st["model"], st["opts"]
    total = 0.0
    for _ in range(steps):
        st["step"] += 1
        sync()
        t0 = time.perf_counter()
        model.step_cb(opts, st["step"])
        _render_and_step(model, opts, st["cam"], st["image"], st["step"])
        sync()
        total += time.perf_counter() - t0
    st["times"].append(1000 * total / steps)
    return st["times"][-1]


def finish_mode(st: dict, profile: int = 0, phases: int = 0, trace: str = "") -> dict:
    """Operator count, optional profile and phase split of a timed mode; its table row."""
    model, opts, cam, image, mode, device = (st[k] for k in ("model", "opts", "cam", "image", "mode", "device"))
    nxt = st["step"] + 1
    ops = count_ops(model, opts, cam, image, nxt)
    if profile:
        _profile(model, opts, cam, image, mode, profile, nxt + 1, trace)
    split = phase_times(model, opts, cam, image, phases, nxt + 1 + profile) if phases else None
    if phases:
        syncs = list_syncs(model, opts, cam, image, nxt + 1 + profile + phases)
        print(f"-- {mode}: host-device syncs in one step: " + (", ".join(f"{n}x {w}" for w, n in syncs) or "none"))
    if "graph" in mode and device == "cuda":  # what actually ran: a failed compile or capture falls back
        print(f"-- {mode}: fast path {model.neighbourhood.fast_path}")
    edges = 0 if model.neighbourhood.graph is None else len(model.neighbourhood.graph.edges)
    return dict(mode=mode, times=list(st["times"]), build_s=st["build_s"] if "graph" in mode else 0.0, edges=edges,
                ops=ops, first_s=st["first_s"], phases=split)


def run_modes(n: int, modes: list, steps: int, rounds: int, W: int, H: int, device: str, profile: int = 0,
              phases: int = 0, trace: str = "") -> list:
    """Every mode prepared first, then `rounds` rounds of `steps` timed steps each, the modes taking
    turns within a round: a slow spell of the host then hits all modes of that round, and each
    round gives its own ratio to `off`."""
    states = [prepare_mode(n, m, W, H, device) for m in modes]
    for _ in range(rounds):
        for st in states:
            time_steps(st, steps)
    rows = [finish_mode(st, profile, phases, trace) for st in states]
    for st in states:
        st.clear()  # free the models
    return rows


def summarize(rows: list) -> list:
    """Per mode: median ms over rounds, and the median, min and max over rounds of the ratio to
    `off` (rows[0]) in the same round."""
    import statistics

    base = rows[0]["times"]
    for r in rows:
        ratios = [t / b for t, b in zip(r["times"], base)]
        r.update(ms=statistics.median(r["times"]), ratio=statistics.median(ratios), lo=min(ratios), hi=max(ratios))
    return rows


PHASES = ("render", "loss", "backward", "optimizer", "zero_grad", "strategy")


def _render_and_step(model, opts, cam, image, step: int, mark=lambda name: None) -> dict:
    """The training step after `model.step_cb`: render, loss, backward, optimizers, strategy.
    `mark(phase)` is called after each of PHASES. Returns the loss dict."""
    out = model.get_outputs(cam)
    mark("render")
    losses = model.get_loss_dict(out, {"image": image})
    mark("loss")
    sum(losses.values()).backward()
    mark("backward")
    model.optimizer_step(opts.optimizer_step_all)
    mark("optimizer")
    opts.zero_grad_all()
    mark("zero_grad")
    model.step_post_backward(step)
    mark("strategy")
    return losses


def list_syncs(model, opts, cam, image, step: int) -> list:
    """Host-device synchronizations in one step (CUDA only), as (count, 'file:line') of the Python
    frame that caused each: torch's sync debug mode warns on every one."""
    import collections
    import warnings

    if not torch.cuda.is_available():
        return []
    where = collections.Counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            model.step_cb(opts, step)
            _render_and_step(model, opts, cam, image, step)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    for w in caught:
        if "synchroniz" in str(w.message):
            where[f"{w.filename.split('site-packages/')[-1]}:{w.lineno}"] += 1
    return sorted(where.items(), key=lambda kv: -kv[1])


def phase_times(model, opts, cam, image, steps: int, first_step: int) -> dict:
    """Per phase of the step, mean host milliseconds (perf_counter, no added sync: a phase that
    waits for the device inside, e.g. at a `.item()`, shows the wait) and device milliseconds
    (CUDA events between the phase's launches). Host >> device: launch-bound; the reverse: the
    phase's kernels queue behind earlier work."""
    host = {p: 0.0 for p in ("step_cb",) + PHASES}
    dev = dict(host)
    cuda = torch.cuda.is_available()
    for step in range(first_step, first_step + steps):
        stamps, events = [], []

        def mark(name):
            stamps.append((name, time.perf_counter()))
            if cuda:
                e = torch.cuda.Event(enable_timing=True)
                e.record()
                events.append(e)

        mark("start")
        model.step_cb(opts, step)
        mark("step_cb")
        _render_and_step(model, opts, cam, image, step, mark)
        if cuda:
            torch.cuda.synchronize()
        for k in range(1, len(stamps)):
            name = stamps[k][0]
            host[name] += 1000 * (stamps[k][1] - stamps[k - 1][1]) / steps
            if cuda:
                dev[name] += events[k - 1].elapsed_time(events[k]) / steps
    return dict(host=host, device=dev)


def count_ops(model, opts, cam, image, step: int) -> int:
    """Operators launched from Python in one training step (device-independent: on a GPU each is
    at least one kernel launch; compiled regions count only their few eager operators)."""
    from torch.profiler import profile

    with profile() as prof:
        model.step_cb(opts, step)
        _render_and_step(model, opts, cam, image, step)
    return sum(1 for e in prof.events() if e.name.startswith("aten::")
               and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")))


def _profile(model, opts, cam, image, mode: str, steps: int, first_step: int, trace: str = "") -> None:
    """Top operators by device time over `steps` more steps (where the extra milliseconds go);
    `trace`: also write a Chrome trace there (a folder; one file per mode)."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    with profile(activities=acts) as prof:
        for step in range(first_step, first_step + steps):
            model.step_cb(opts, step)
            _render_and_step(model, opts, cam, image, step)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
    if trace:
        import os

        os.makedirs(trace, exist_ok=True)
        prof.export_chrome_trace(os.path.join(trace, f"trace_{mode}.json"))
    key = "self_cuda_time_total" if torch.cuda.is_available() else "self_cpu_time_total"
    print(f"\n-- profile {mode}, {steps} steps --")
    print(prof.key_averages().table(sort_by=key, row_limit=14, max_name_column_width=48))


def check_compile(n: int, steps: int, W: int, H: int, device: str) -> None:
    """accel auto (graph) against accel eager (graph-eager): same start, same steps. Without
    densification the runs must agree to float rounding (index_add's atomics sum in any order, and
    fused kernels round differently); with densification every 10 steps the compiled code is reused
    for the new shapes and training must go on."""
    cam, image = camera(W, H, device), torch.full((H, W, 3), 0.5, device=device)
    print(f"\n== accel auto vs eager, {n:,} Gaussians ==")
    print(f"  {'run':<30} {'steps':>5} {'Gaussians':>10} {'L_nor':>9} {'L_tan':>9} {'max |d means|':>14} "
          f"{'max |d quats|':>14}")
    for label, extra in (("fixed count", {}),
                         ("densify every 10", dict(warmup_length=5, refine_every=10, stop_split_at=10**9,
                                                   densify_grad_thresh=1e-7))):
        runs = {}
        for mode in ("graph-eager", "graph"):
            model, opts = make_model(n, mode, device, **extra)
            model.train()
            torch.manual_seed(1)
            for step in range(1, steps + 1):
                model.step_cb(opts, step)
                _render_and_step(model, opts, cam, image, step)
            runs[mode] = (model, model.neighbourhood._ahead.terms[:2])  # (L_nor, L_tan) of the last step
        ref = runs["graph-eager"][0]
        for mode, (m, l) in runs.items():
            # after densification the counts may differ by a few (rounding decides borderline
            # Gaussians), and rows no longer correspond: no per-row difference then
            same = ref.num_points == m.num_points
            dm = f"{(ref.means - m.means).abs().max().item():14.3e}" if same else f"{'(counts differ)':>14}"
            dq = f"{(ref.quats - m.quats).abs().max().item():14.3e}" if same else f"{'-':>14}"
            print(f"  {label + ' ' + mode:<30} {steps:5d} {m.num_points:10,} {l[0].item():9.3e} "
                  f"{l[1].item():9.3e} {dm} {dq}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--steps", type=int, default=50, help="timed steps per mode and round")
    ap.add_argument("--rounds", type=int, default=1,
                    help="rounds in which the modes take turns; ms/step and ratio are medians over rounds")
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--profile", type=int, default=0, help="also profile this many steps per mode")
    ap.add_argument("--phases", type=int, default=0, help="also time the step's phases (host and device) over this many steps")
    ap.add_argument("--trace", default="", help="with --profile: write Chrome traces into this folder")
    ap.add_argument("--check", action="store_true", help="also compare accel auto (graph) with accel eager (graph-eager); compiles only on a GPU")
    ap.add_argument("--modes", default=",".join(VARIANTS), help=f"comma-separated subset of {', '.join(VARIANTS)} ('off' first)")
    args = ap.parse_args()
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = sorted(set(modes) - set(VARIANTS))
    if bad or modes[:1] != ["off"]:
        raise SystemExit(f"--modes: unknown {bad} or 'off' not first; choose from {', '.join(VARIANTS)}")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    rows = summarize(run_modes(args.gaussians, modes, args.steps, args.rounds, args.width, args.height, device,
                               args.profile, args.phases, args.trace))
    name = torch.cuda.get_device_name(0) if device == "cuda" else "cpu"
    print(f"\n== neighbourhood overhead, {args.gaussians:,} Gaussians, {args.width}x{args.height}, {name}, "
          f"{args.rounds} round(s) of {args.steps} steps ==")
    print(f"  {'mode':<14} {'ms/step':>8} {'ratio':>6} {'ratio range':>12} {'ops/step':>9} {'edges':>10} "
          f"{'graph build s':>14} {'first step s':>13}")
    for r in rows:
        print(f"  {r['mode']:<14} {r['ms']:8.2f} {r['ratio']:6.3f} {r['lo']:5.3f}-{r['hi']:<6.3f} {r['ops']:9d} "
              f"{r['edges']:>10,} {r['build_s']:14.3f} {r['first_s']:13.3f}")
    if args.phases:
        print(f"\n  per phase, ms (host / device), mean of {args.phases} steps")
        names = ("step_cb",) + PHASES
        print(f"  {'mode':<14} " + " ".join(f"{p:>15}" for p in names))
        for r in rows:
            ph = r["phases"]
            print(f"  {r['mode']:<14} " + " ".join(f"{ph['host'][p]:7.2f}/{ph['device'][p]:<7.2f}" for p in names))
    if args.check:
        check_compile(min(args.gaussians, 200_000), 30, args.width, args.height, device)


if __name__ == "__main__":
    main()
