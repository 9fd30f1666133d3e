"""Foundation benchmark (GPU): torch rasterizer vs gsplat, and stars-gs vs splatfacto training.

    python benchmarks/bench_foundation.py --data .device/data/caliterra --out $OUT --iterations 7000

Part 1 renders random scenes with both rasterizers and reports the max relative error of image,
alpha, depth, median depth and of the gradients. Part 2 trains splatfacto and stars-gs on the same
COLMAP scene in this one process, one after the other, and reports the mean step time (CUDA
synchronized, first 100 steps excluded), wall time and eval PSNR/SSIM. Prints a table last.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from offline import splatfacto_offline


def random_scene(n: int, seed: int, device: str):
    g = torch.Generator(device="cpu").manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([4.0, 3.0, 2.0]) + torch.tensor([0, 0, 5.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.5 - 2.5)
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n, 5, generator=g)
    view = torch.eye(4)[None]
    K = torch.tensor([[[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]])
    return [t.to(device) for t in (means, quats, scales, opac, colors, view, K)]


def compare_rasterizers(seeds=(0, 1, 2), n=3000):
    from gsplat.rendering import rasterization as gs_rast

    from stars_gs_ns.render import median_depth
    from stars_gs_ns.render.torch_rasterizer import rasterization as torch_rast

    W, H = 320, 240
    worst = {}

    def upd(key, a, b):
        rel = ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()
        worst[key] = max(worst.get(key, 0.0), rel)

    for seed in seeds:
        outs = {}
        for name, fn in (("gsplat", gs_rast), ("torch", torch_rast)):
            means, quats, scales, opac, colors, view, K = random_scene(n, seed, "cuda")
            leaves = [t.requires_grad_() for t in (means, quats, scales, opac, colors)]
            img, alpha, meta = fn(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                                  viewmats=view, Ks=K, width=W, height=H, packed=False, render_mode="RGB+ED")
            w = torch.linspace(0.5, 1.5, img.numel(), device="cuda").view_as(img)
            ((img * w).sum() + alpha.sum()).backward()
            outs[name] = dict(img=img[..., :5].detach(), depth=img[..., 5:].detach(), alpha=alpha.detach(),
                              grads=[t.grad for t in leaves])
            with torch.no_grad():
                try:
                    outs[name]["median"] = median_depth(name, means=means, quats=quats, scales=scales,
                                                        opacities=opac, viewmats=view, Ks=K, width=W, height=H)
                except Exception as err:  # report and go on to the training part
                    worst["median depth ERROR " + name] = float("nan")
                    print(f"median depth ({name}) failed: {err!r}")
                    outs[name]["median"] = None
        a, b = outs["torch"], outs["gsplat"]
        upd("image", a["img"], b["img"])
        upd("alpha", a["alpha"], b["alpha"])
        upd("depth (ED)", a["depth"], b["depth"])
        if a["median"] is not None and b["median"] is not None:
            both = (a["median"] > 0) & (b["median"] > 0)
            upd("median depth", a["median"][both], b["median"][both])
            worst["median depth: share of pixels hit/miss differ"] = max(
                worst.get("median depth: share of pixels hit/miss differ", 0.0),
                ((a["median"] > 0) != (b["median"] > 0)).float().mean().item())
        for gname, ga, gb in zip(("means", "quats", "scales", "opacities", "colors"), a["grads"], b["grads"]):
            upd(f"grad {gname}", ga, gb)
    return worst


def channel_cost(n=300_000, W=800, H=600, reps=30):
    """gsplat forward+backward ms for splatfacto's 4 channels (RGB+ED) vs our 9 (RGB, z, z^2, normal,
    planarity): what rendering the geometry channels during training would cost."""
    from gsplat.rendering import rasterization as gs_rast

    means, quats, scales, opac, _, view, K = random_scene(n, 0, "cuda")
    K = K.clone()
    K[0, 0, 2], K[0, 1, 2], K[0, 0, 0], K[0, 1, 1] = W / 2, H / 2, 700.0, 700.0
    scales = scales * 0.3
    out = {}
    for label, D in (("4 channels", 4), ("9 channels", 9)):
        colors = torch.rand(n, D, device="cuda", requires_grad=True)
        times = []
        for i in range(reps + 5):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            img, alpha, _ = gs_rast(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                                    viewmats=view, Ks=K, width=W, height=H, packed=False)
            img.sum().backward()
            torch.cuda.synchronize()
            if i >= 5:
                times.append(time.perf_counter() - t0)
        out[f"{label} fwd+bwd ms ({n // 1000}k G, {W}x{H})"] = 1000 * sum(times) / len(times)
    return out


class StepTimer:
    """Wraps Trainer.train_iteration to time each step with CUDA synchronization, recording the
    Gaussian count it ran with; steps in `profile_window` run under torch.profiler (and are left
    out of the timing)."""

    def __init__(self, trainer, profile_window=None):
        self.times, self.counts, self.profile = [], [], None
        inner = trainer.train_iteration
        model = trainer.pipeline.model
        sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
        lo, hi = profile_window or (-1, -1)
        prof = None

        def timed(step):
            nonlocal prof
            if step == lo:
                prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU,
                                                          torch.profiler.ProfilerActivity.CUDA])
                prof.__enter__()
            n = model.num_points
            sync()
            t0 = time.perf_counter()
            out = inner(step)
            sync()
            if prof is None:
                self.times.append(time.perf_counter() - t0)
                self.counts.append(n)
            if step == hi - 1 and prof is not None:
                prof.__exit__(None, None, None)
                self.profile = "\n".join(
                    prof.key_averages().table(sort_by=key, row_limit=18)
                    for key in ("self_cuda_time_total", "cpu_time_total"))
                prof = None
            return out

        trainer.train_iteration = timed

    def cost_fit(self, skip: int = 100):
        """Least-squares step time = a + b * N over the timed steps: (a in ms, b in ms per 1M Gaussians)."""
        skip = skip if len(self.times) > 2 * skip else 0
        t = torch.tensor(self.times[skip:], dtype=torch.float64) * 1000
        n = torch.tensor(self.counts[skip:], dtype=torch.float64) / 1e6
        A = torch.stack([torch.ones_like(n), n], 1)
        a, b = torch.linalg.lstsq(A, t[:, None]).solution[:, 0].tolist()
        return a, b, float(n.mean() * 1e6)


def train_and_eval(config, label: str, out: Path, profile_window=None):
    config.set_timestamp()
    config.output_dir = Path(tempfile.gettempdir()) / "bench_runs"  # keep $OUT small: only the report returns
    config.experiment_name = label
    config.vis = "tensorboard"
    config.steps_per_eval_image = 10**9
    config.steps_per_eval_all_images = 10**9
    config.steps_per_eval_batch = 10**9
    config.steps_per_save = 10**9
    config.save_only_latest_checkpoint = True
    t0 = time.time()
    config.save_config()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    timer = StepTimer(trainer, profile_window)
    trainer.train()
    wall = time.time() - t0
    trainer.pipeline.eval()
    metrics = trainer.pipeline.get_average_eval_image_metrics(step=config.max_num_iterations)
    steps = timer.times[100:] or timer.times
    fixed_ms, ms_per_mg, mean_g = timer.cost_fit()
    if timer.profile:
        (out / f"profile_{label.replace(' ', '_')}.txt").write_text(timer.profile)
    res = dict(
        method=label,
        ms_per_step=1000 * sum(steps) / len(steps),
        median_ms_per_step=1000 * sorted(steps)[len(steps) // 2],
        wall_s=wall,
        psnr=float(metrics["psnr"]),
        ssim=float(metrics["ssim"]),
        gaussians=int(trainer.pipeline.model.num_points),
        mean_gaussians=mean_g,
        fixed_ms=fixed_ms,
        ms_per_million=ms_per_mg,
    )
    res["config"] = str(config.get_base_dir() / "config.yml")
    del trainer
    torch.cuda.empty_cache()
    return res


def _sfm_points(data: Path):
    import numpy as np
    from nerfstudio.data.utils.colmap_parsing_utils import read_points3D_binary

    points = read_points3D_binary(str(data / "sparse" / "0" / "points3D.bin"))  # no pycolmap on the device
    return np.array([p.xyz for p in points.values() if len(p.image_ids) >= 5])


def _sanity_params(pts):
    import numpy as np

    from stars_gs_ns.export.tsdf import TSDFParams

    extent = float(np.linalg.norm(np.percentile(pts, 95, 0) - np.percentile(pts, 5, 0)))
    return TSDFParams(voxel_size=extent / 400, weight_threshold=2.0)


def mesh_sanity(config_path: str, data: Path, out: Path, views: Path = None):
    """Mesh a run and score it against its own SfM points (no GT for real scenes: a pipeline check).

    Without open3d (the GPU machine) the views' median depths go to out/views_caliterra instead;
    `--mesh-views out/views_caliterra` fuses and scores them on a machine that has it.
    """
    import importlib.util

    from stars_gs_ns.evaluation.geometry import evaluate_geometry
    from stars_gs_ns.export.mesh import export_views, extract_mesh

    pts = _sfm_points(data)
    params = _sanity_params(pts)
    if views is None and importlib.util.find_spec("open3d") is None:
        return {"views": export_views(Path(config_path), out / "views_caliterra", downscale=2, with_rgb=False)}
    mesh_path = Path(tempfile.gettempdir()) / "bench_mesh.ply"
    if views is not None:
        info = extract_mesh(None, mesh_path, params, views=[views])
    else:
        info = extract_mesh(Path(config_path), mesh_path, params)
    r = evaluate_geometry(_load_mesh(mesh_path), pts)
    return dict(voxel=params.voxel_size, triangles=info["triangles"], mesh_s=info["seconds"],
                precision=r.precision, recall=r.recall, f1=r.f1, tau=r.tau)


def _load_mesh(path: Path):
    import numpy as np
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.triangles)


def configs(data: Path, iterations: int):
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.dataparsers.colmap_dataparser import ColmapDataParserConfig

    from method_configs.stars_gs import stars_gs_trainer_config
    from stars_gs_ns.training.ablations import ablation
    from stars_gs_ns.training.launch import with_options, with_parts

    def common(cfg):
        cfg.max_num_iterations = iterations
        cfg.pipeline.datamanager.data = data
        cfg.data = data
        return cfg

    splat = common(method_configs["splatfacto"])
    splat.pipeline.datamanager.dataparser = ColmapDataParserConfig(
        colmap_path=Path("sparse/0"), downscale_factor=2, load_3D_points=True)
    yield "splatfacto", splat

    def stars(switch=lambda m: m, **options):
        cfg = common(stars_gs_trainer_config())
        cfg = with_parts(cfg, model=switch(cfg.pipeline.model))
        return with_options(cfg, {"pipeline.datamanager.dataparser.downscale_factor": 2, **options})

    skeleton = ablation("stars-gs-skeleton")  # the neighbourhood organization and the surface terms off
    all_points = {"pipeline.datamanager.dataparser.tau_track": 0}
    yield "stars-gs", stars()
    yield "stars-gs skeleton", stars(skeleton)
    yield "stars-gs skeleton tau_track=0", stars(skeleton, **all_points)
    # same seed points as splatfacto (no track-length filter): separates the skeleton's per-step
    # cost from the effect of the filtered initialisation on the number of Gaussians
    yield "stars-gs tau_track=0", stars(**all_points)
    yield "stars-gs +geometry channels", stars(**{"pipeline.model.geometry_channels_in_training": True})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--iterations", type=int, default=7000)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--only", default=None,
                    help="comma-separated method labels to train, in this order; repeat labels to alternate runs")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--skip-raster", action="store_true")
    ap.add_argument("--profile", default=None, metavar="A:B",
                    help="run steps A..B-1 of each training under torch.profiler; tables go to OUT/profile_*.txt")
    ap.add_argument("--mesh-views", type=Path, default=None,
                    help="only fuse + score a Caliterra view archive written by an earlier run without open3d")
    args = ap.parse_args()
    if args.mesh_views is not None:
        print("MESH", json.dumps(mesh_sanity("", args.data, args.out, views=args.mesh_views)))
        return
    args.out.mkdir(parents=True, exist_ok=True)
    if args.child:
        splatfacto_offline()
        cfg = dict(configs(args.data, args.iterations))[args.child]
        window = tuple(int(v) for v in args.profile.split(":")) if args.profile else None
        Path(args.child_out).write_text(json.dumps(train_and_eval(cfg, args.child, args.out, window)))
        return
    report = {"device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"}
    if not args.skip_raster:
        report["rasterizer_max_rel_err"] = compare_rasterizers()
        report["channel_cost"] = channel_cost()
    if not args.skip_train:
        labels = [label for label, _ in configs(args.data, args.iterations)]
        order = args.only.split(",") if args.only else labels
        unknown = set(order) - set(labels)
        if unknown:
            raise SystemExit(f"unknown method labels {sorted(unknown)}; choose from {labels}")
        report["training"] = []
        for i, label in enumerate(order):
            # one process per run: no allocator, thread or GC state carried from an earlier run,
            # and repeating a label in --only (A,B,A,B) shows run-order effects
            out_json = Path(tempfile.gettempdir()) / f"bench_child_{i}.json"
            cmd = [sys.executable, __file__, "--data", str(args.data), "--out", str(args.out), "--iterations",
                   str(args.iterations), "--child", label, "--child-out", str(out_json)]
            cmd += ["--profile", args.profile] if args.profile and i < len(set(order)) else []
            subprocess.run(cmd, check=True)
            report["training"].append(json.loads(out_json.read_text()))
            print("RESULT", json.dumps(report["training"][-1]), flush=True)
            (args.out / "bench_foundation.json").write_text(json.dumps(report, indent=2))
        stars = [r for r in report["training"] if r["method"] == "stars-gs"]
        if stars:  # after the timed runs, so a slow mesh never costs the comparison
            try:
                report["mesh_vs_sfm_points"] = mesh_sanity(stars[0]["config"], args.data, args.out)
            except Exception as err:
                report["mesh_vs_sfm_points"] = {"error": repr(err)}
            print("MESH", json.dumps(report["mesh_vs_sfm_points"]), flush=True)
    (args.out / "bench_foundation.json").write_text(json.dumps(report, indent=2))
    if "rasterizer_max_rel_err" in report:
        print(f"\n== torch rasterizer vs gsplat ({report['device']}), max relative error ==")
        for k, v in report["rasterizer_max_rel_err"].items():
            print(f"  {k:<45} {v:.2e}")
    if "channel_cost" in report:
        print("\n== gsplat cost of the geometry channels ==")
        for k, v in report["channel_cost"].items():
            print(f"  {k:<45} {v:.2f}")
    if "training" in report:
        print_training_table(report["training"], args.iterations, args.data.name)


def print_training_table(rows, iterations: int, scene: str) -> None:
    """One line per run, then per method the mean over its runs; ratios against the first method.

    per-G divides by the mean Gaussian count over the timed steps (step cost scales with it);
    fixed / per-1M are the least-squares fit step = fixed + per-1M x N over those steps.
    """
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    mean = lambda rs, k: sum(r[k] for r in rs) / len(rs)  # noqa: E731
    base_label = rows[0]["method"]
    base, base_med = mean(by[base_label], "ms_per_step"), mean(by[base_label], "median_ms_per_step")
    base_g = base / mean(by[base_label], "mean_gaussians")
    print(f"\n== training, {iterations} iterations on {scene} (run order as listed) ==")
    print(f"  {'method':<28} {'ms/step':>8} {'median':>7} {'ratio':>6} {'med.r':>6} {'per-G':>6} {'fixed':>6} "
          f"{'per-1M':>7} {'wall s':>7} {'PSNR':>6} {'SSIM':>6} {'mean #G':>8} {'final #G':>8}")
    lines = [(r["method"], [r]) for r in rows]
    if len(rows) > len(by):
        lines += [(f"{label} (mean of {len(rs)})", rs) for label, rs in by.items()]
    for name, rs in lines:
        ms, med, g = mean(rs, "ms_per_step"), mean(rs, "median_ms_per_step"), mean(rs, "mean_gaussians")
        print(f"  {name:<28} {ms:8.2f} {med:7.2f} {ms / base:6.3f} {med / base_med:6.3f} {ms / g / base_g:6.3f} "
              f"{mean(rs, 'fixed_ms'):6.2f} {mean(rs, 'ms_per_million'):7.2f} {mean(rs, 'wall_s'):7.0f} "
              f"{mean(rs, 'psnr'):6.2f} {mean(rs, 'ssim'):6.3f} {int(g):8d} {int(mean(rs, 'gaussians')):8d}")


if __name__ == "__main__":
    main()
