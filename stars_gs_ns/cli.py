"""`stars-gs` command line (tyro subcommands)."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Literal, Optional, Union

import tyro
from typing_extensions import Annotated

from stars_gs_ns.evaluation.geometry_cli import EvalGeometry
from stars_gs_ns.evaluation.seams_cli import EvalSeams
from stars_gs_ns.export.gaussians import ExportGaussians
from stars_gs_ns.export.mesh import ExportMesh, ExportViews
from stars_gs_ns.export.regions import ExportRegions
from stars_gs_ns.export.tsdf import TSDFParams
from stars_gs_ns.benchmark.run import Benchmark
from stars_gs_ns.site.command import Train
from stars_gs_ns.partition.run import PartitionConfig
from stars_gs_ns.synthetic.synth_cli import Synth
from stars_gs_ns.utils.atomic import atomic_write_text

# Demo schedule per preset: (iterations on CPU, iterations on GPU, TSDF voxel in metres).
DEMO_PRESETS: Dict[str, tuple] = {
    "tiny": (150, 3000, 0.25),
    "small": (1000, 7000, 0.3),
    "city": (1000, 30000, 1.0),
    "city-bench": (500, 6000, 0.6),
}


@dataclass
class EvalImages:
    """PSNR / SSIM (and LPIPS when its weights are on disk) of a trained run on its eval split."""

    load_config: Path
    output_path: Optional[Path] = None
    """Write the metrics as JSON here (default: print only)."""

    def main(self) -> None:
        from stars_gs_ns.evaluation.images import evaluate_images

        metrics = evaluate_images(self.load_config)
        if "lpips" not in metrics:
            metrics["lpips"] = "unavailable (no local AlexNet weights)"
        for k, v in metrics.items():
            print(f"  {k:<18} {v}")
        if self.output_path is not None:
            atomic_write_text(self.output_path, json.dumps(metrics, indent=2))


@dataclass
class TinyScene:
    """Write the built-in tiny COLMAP scene (textured box on a plane; used by the tests)."""

    output_dir: Path = Path("runs/tiny-scene")
    seed: int = 0

    def main(self) -> None:
        from stars_gs_ns.synthetic.tiny import make_tiny_scene

        path = make_tiny_scene(self.output_dir, seed=self.seed)
        print(f"scene written to {path}  (train: ns-train stars-gs --data {path})")


@dataclass
class Demo:
    """The embedded default: synthetic aerial scene -> stars-gs -> median-depth TSDF mesh -> P/R/F1."""

    preset: Literal["tiny", "small", "city", "city-bench"] = "small"
    """tiny: seconds (CI); small: the CPU demo (minutes); city: GPU benchmark scale."""
    output_dir: Path = Path("runs/demo")
    """Everything goes here: scene/, train/, mesh.ply, geometry.png, summary.json."""
    iterations: Optional[int] = None
    """Training iterations (default: per preset, shorter on CPU)."""
    seed: int = 0
    method: Literal["stars-gs", "splatfacto"] = "stars-gs"
    """splatfacto trains the same model with STARS-GS features off (the baseline)."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    scene_dir: Optional[Path] = None
    """Use (or create) the scene here instead of OUTPUT_DIR/scene, e.g. to share it between methods."""
    max_gaussians: Optional[int] = None
    """Gaussian budget of the model (stars-gs only): densification never leaves more; None: no budget."""
    tsdf: TSDFParams = field(default_factory=lambda: TSDFParams(voxel_size=0.0))
    """TSDF options; voxel-size 0 means the preset's default."""

    def main(self) -> Dict[str, object]:
        import torch

        from stars_gs_ns.evaluation.images import evaluate_images
        from stars_gs_ns.export.mesh import extract_mesh
        from stars_gs_ns.synthetic.aerial import make_aerial_scene

        cuda = torch.cuda.is_available()
        cpu_iters, gpu_iters, voxel = DEMO_PRESETS[self.preset]
        iterations = self.iterations or (gpu_iters if cuda else cpu_iters)
        tsdf = TSDFParams(**{**vars(self.tsdf), "voxel_size": self.tsdf.voxel_size or voxel})
        out = self.output_dir
        times = {}
        t = time.time()
        scene = self.scene_dir or out / "scene"
        if not (scene / "gt" / "meta.json").exists():
            make_aerial_scene(scene, preset=self.preset, seed=self.seed)
        times["scene"] = time.time() - t
        t = time.time()
        config = train_for_demo(scene, out / "train", iterations, self.method, self.rasterizer,
                                max_gaussians=self.max_gaussians)
        times["train"] = time.time() - t
        t = time.time()
        mesh_info = extract_mesh(config, out / "mesh.ply", tsdf)
        times["mesh"] = time.time() - t
        t = time.time()
        geo = score_mesh(scene, out / "mesh.ply", out, self.seed)
        images = evaluate_images(config)
        times["eval"] = time.time() - t
        summary = {
            "preset": self.preset,
            "method": self.method,
            "device": "cuda" if cuda else "cpu",
            "iterations": iterations,
            "max_gaussians": self.max_gaussians,
            "precision": round(geo.precision, 4),
            "recall": round(geo.recall, 4),
            "f1": round(geo.f1, 4),
            "tau_m": round(geo.tau, 4),
            "psnr": images.get("psnr"),
            "ssim": images.get("ssim"),
            "lpips": images.get("lpips", "unavailable"),
            "mesh_triangles": mesh_info["triangles"],
            "seconds": {k: round(v, 1) for k, v in times.items()},
            "mesh": str(out / "mesh.ply"),
            "report_png": str(out / "geometry.png"),
            "mesh_png": mesh_info["preview"],
            "config": str(config),
        }
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
        print_summary(summary)
        return summary


def train_for_demo(scene: Path, output_dir: Path, iterations: int, method: str, rasterizer: str = "auto",
                   overrides: Optional[Dict[str, object]] = None, max_gaussians: Optional[int] = None) -> Path:
    """Train `method` (splatfacto, stars-2dgs, stars-gs or stars-gs-<ablation>) on a generated scene
    with the demo schedule. `max_gaussians`: the model's Gaussian budget (None: none); a variant's
    own `pipeline.model.max_gaussians` in `overrides` wins over it."""
    from stars_gs_ns.model.budget import check_max_gaussians
    from stars_gs_ns.training.ablations import method_overrides
    from stars_gs_ns.training.run import train_stars_gs

    check_max_gaussians(max_gaussians)
    if max_gaussians is not None and method == "splatfacto":
        raise ValueError("max_gaussians: the splatfacto baseline is nerfstudio's own model and has no Gaussian "
                         "budget; leave splatfacto out or drop the budget")
    extra = short_schedule(iterations)
    if method == "stars-2dgs":
        extra.update(two_dgs_schedule(iterations))
    elif method != "splatfacto":
        extra.update(neighbourhood_schedule(iterations))
        extra.update(method_overrides(method))
    if max_gaussians is not None:
        extra["pipeline.model.max_gaussians"] = max_gaussians
    extra.update(overrides or {})  # study variants: on top of the schedule
    return train_stars_gs(data=scene, output_dir=output_dir, iterations=iterations, rasterizer=rasterizer,
                          experiment_name=method, extra=extra, baseline=method == "splatfacto",
                          trainer="stars-2dgs" if method == "stars-2dgs" else "stars-gs")


STARS_REFINE_EVERY = 250
"""The paper's densification interval (section 4; the graph is updated after each)."""


def neighbourhood_schedule(iterations: int) -> Dict[str, object]:
    """The paper's schedules (neighbourhood on at 7k, ramp over 15k; surface on at 15k, ramp over
    7k; of 30k steps) scaled to `iterations`, and its densification every 250 steps (fewer on
    schedules too short for it, as `short_schedule`), with splatfacto's opacity-reset period in steps."""
    if iterations >= 30000:
        return {}
    at = lambda v: int(iterations * v / 30000)  # noqa: E731
    splat_every = short_schedule(iterations)["pipeline.model.refine_every"]
    every = int(max(10, min(STARS_REFINE_EVERY, iterations // 20)))
    return {
        "pipeline.model.nbr_start_step": at(7000),
        "pipeline.model.nbr_ramp_steps": max(1, at(15000)),
        "pipeline.model.nbr_rebuild_every": max(10, at(3000)),
        "pipeline.model.surf_start_step": at(15000),
        "pipeline.model.surf_ramp_steps": max(1, at(7000)),
        "pipeline.model.refine_every": every,
        # gsplat resets opacities every reset_alpha_every x refine_every steps: keep splatfacto's period
        "pipeline.model.reset_alpha_every": max(1, round(30 * splat_every / every)),
    }


def two_dgs_schedule(iterations: int) -> Dict[str, object]:
    """2DGS's loss schedule (distortion on at 3k, normal consistency at 7k, of 30k steps) scaled to
    `iterations`."""
    if iterations >= 30000:
        return {}
    return {
        "pipeline.model.dist_start_step": int(iterations * 3000 / 30000),
        "pipeline.model.normal_start_step": int(iterations * 7000 / 30000),
    }


def score_mesh(scene: Path, mesh: Path, output_dir: Path, seed: int = 0, split_by_planarity: bool = False,
               class_report: Optional[str] = None):
    """P/R/F1 of `mesh` against a generated scene's LiDAR (writes geometry.json/png to output_dir),
    also per class (roof, facade, ground, tree, other: `result.by_class`); `class_report` ("worst" or a
    class) also draws that class's errors (geometry_CLASS.png)."""

    meta = json.loads((scene / "gt" / "meta.json").read_text())
    # tau from the LiDAR thinned to the images' ground sample distance: a surface cannot be
    # resolved finer than a pixel on the ground, however dense the reference is
    return EvalGeometry(
        mesh=mesh, reference=scene / "gt" / "lidar.ply", crop=scene / "gt" / "meta.json",
        output_dir=output_dir, seed=seed, reference_voxel=float(meta["gsd_m"]), split_by_planarity=split_by_planarity,
        class_report=class_report,
    ).main()


def short_schedule(iterations: int) -> Dict[str, object]:
    """Splatfacto's 30k-step schedule squeezed into `iterations`.

    Densification keeps splatfacto's rhythm where it can (every 100 steps, at most 20 rounds):
    refining every few steps would double the Gaussians each time and a CPU run would drown.
    """
    if iterations >= 30000:
        return {}
    clamp = lambda v, lo, hi: int(max(lo, min(hi, v)))  # noqa: E731
    return {
        "pipeline.model.warmup_length": clamp(iterations // 15, 10, 500),
        "pipeline.model.refine_every": clamp(iterations // 20, 10, 100),
        "pipeline.model.stop_split_at": iterations // 2,
        "pipeline.model.sh_degree_interval": clamp(iterations // 6, 10, 1000),
        "pipeline.model.resolution_schedule": clamp(iterations // 6, 10, 3000),
        "pipeline.model.stop_screen_size_at": clamp(iterations // 8, 10, 4000),
    }


def print_summary(summary: Dict[str, object]) -> None:
    rows = [(k, v) for k, v in summary.items() if k not in ("seconds",)]
    width = max(len(k) for k, _ in rows)
    print(f"\nstars-gs demo ({summary['preset']}, {summary['method']}, {summary['device']})")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    print(f"  {'seconds':<{width}}  {summary['seconds']}")
    print(f"\n  look at: {summary['report_png']}   (errors against the LiDAR)")
    print(f"           {summary['mesh_png']}   (the mesh from above)")
    print(f"  viewer:  ns-viewer --load-config {summary['config']}")


@dataclass
class Partition:
    """Structure-aware scene partitioning: writes DATA/partitions/ (partitions.json, masks, preview)."""

    data: Path
    """Dataset folder with images/ and a COLMAP model (sparse/0 or colmap/sparse/0)."""
    config: Annotated[PartitionConfig, tyro.conf.arg(name="")] = field(default_factory=PartitionConfig)
    output_dir: Optional[Path] = None
    """Default: DATA/partitions."""

    def main(self) -> None:
        from stars_gs_ns.partition.run import compute_partition, write_partition
        from stars_gs_ns.partition.view_assignment import band_neighbours

        result = compute_partition(self.data, self.config)
        t0 = time.perf_counter()
        out = write_partition(result, self.data, self.config, self.output_dir)
        result.timings["write"] = time.perf_counter() - t0
        print(f"\n{self.config.method} partition of {len(result.points):,} points -> {out}")
        print(f"  {'region':>6} {'points':>8} {'views':>6} {'neighbours':>10}")
        for rid, vs in sorted(result.region_views.items()):
            nb = band_neighbours(result.bands, rid)
            print(f"  {rid:>6} {int((result.labels == rid).sum()):>8} {len(vs):>6} {str(nb):>10}")
        for b in result.bands:
            print(f"  band {b.a}-{b.b}: {len(b.point_index)} points, {len(b.views)} co-visible views")
        print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items()))
        print(f"  look at: {out / 'preview.png'}")


@dataclass
class Eval:
    """Evaluate a mesh (geometry; seams: inside the overlap bands vs away) or a trained run (images)."""

    cmd: Union[
        Annotated[EvalGeometry, tyro.conf.subcommand("geometry")],
        Annotated[EvalImages, tyro.conf.subcommand("images")],
        Annotated[EvalSeams, tyro.conf.subcommand("seams")],
    ]

    def main(self) -> None:
        self.cmd.main()


@dataclass
class Export:
    """Export a trained run."""

    cmd: Union[
        Annotated[ExportMesh, tyro.conf.subcommand("mesh")],
        Annotated[ExportViews, tyro.conf.subcommand("views")],
        Annotated[ExportGaussians, tyro.conf.subcommand("gaussians")],
        Annotated[ExportRegions, tyro.conf.subcommand("regions")],
    ]

    def main(self) -> None:
        self.cmd.main()


Commands = Union[
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Synth, tyro.conf.subcommand("synth")],
    Annotated[Partition, tyro.conf.subcommand("partition")],
    Annotated[Train, tyro.conf.subcommand("train")],
    Annotated[Benchmark, tyro.conf.subcommand("benchmark")],
    Annotated[Eval, tyro.conf.subcommand("eval")],
    Annotated[Export, tyro.conf.subcommand("export")],
    Annotated[TinyScene, tyro.conf.subcommand("tiny-scene")],
]


def entrypoint() -> None:
    try:
        # inside the try: tyro does not report a nested config's __post_init__ ValueError itself
        # (PartitionConfig is flattened into `partition` with an empty prefix)
        cmd = tyro.cli(Commands, config=(tyro.conf.OmitSubcommandPrefixes, tyro.conf.OmitArgPrefixes))
        cmd.main()
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        # input problems (StarsDataError is a ValueError) get one line, not a traceback
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entrypoint()
