"""`stars-gs` command line (tyro subcommands)."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Literal, Optional, Union

import tyro
from typing_extensions import Annotated

from stars_gs_ns.benchmark.run import Benchmark
from stars_gs_ns.evaluation.geometry_cli import EvalGeometry
from stars_gs_ns.evaluation.floaters import EvalFloaters
from stars_gs_ns.evaluation.images import evaluate_images
from stars_gs_ns.evaluation.seams_cli import EvalSeams
from stars_gs_ns.export.gaussians import ExportGaussians
from stars_gs_ns.export.mesh import ExportMesh, ExportViews
from stars_gs_ns.export.regions import ExportRegions
from stars_gs_ns.export.tsdf import TSDFParams, crop_error
from stars_gs_ns.model.budget import check_max_gaussians
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition
from stars_gs_ns.partition.view_assignment import band_neighbours
from stars_gs_ns.pipeline.demo import run_demo
from stars_gs_ns.site.command import Train
from stars_gs_ns.synthetic.synth_cli import Synth
from stars_gs_ns.synthetic.tiny import make_tiny_scene
from stars_gs_ns.utils.atomic import atomic_write_text
from stars_gs_ns.utils.paths import check_input_dir, check_output_dir, os_error_line


@dataclass
class EvalImages:
    """PSNR / SSIM (and LPIPS when its weights are on disk) of a trained run on its eval split."""

    load_config: Path
    output_path: Optional[Path] = None
    """Write the metrics as JSON here (default: print only)."""
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names (see
    `stars-gs export mesh --help`)."""

    def main(self) -> None:
        metrics = evaluate_images(self.load_config, self.trust_config)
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
    """Scene folder; as for synth, regenerating replaces only the previous scene's files (.stars_gs_scene.json)."""
    seed: int = 0

    def __post_init__(self) -> None:
        check_output_dir(self.output_dir, "--output-dir")

    def main(self) -> None:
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
    """Training iterations, >= 1 (default: per preset, shorter on CPU)."""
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

    def __post_init__(self) -> None:
        # before the scene and the training: what would only fail at the mesh or after training
        if self.iterations is not None and (isinstance(self.iterations, bool) or self.iterations < 1):
            raise ValueError(f"--iterations {self.iterations}: must be >= 1 (leave it out for the preset's default)")
        check_max_gaussians(self.max_gaussians)
        check_output_dir(self.output_dir, "--output-dir")
        if self.scene_dir is not None and not (self.scene_dir / "gt" / "meta.json").exists():  # else only read
            check_output_dir(self.scene_dir, "--scene-dir")
        for msg in filter(None, [crop_error(self.tsdf.crop)]):
            raise ValueError(msg)

    def main(self) -> Dict[str, object]:
        return run_demo(self.preset, self.output_dir, self.iterations, self.seed, self.method, self.rasterizer,
                        self.scene_dir, self.max_gaussians, self.tsdf)


@dataclass
class Partition:
    """Structure-aware scene partitioning: writes DATA/partitions/ (partitions.json, masks, preview)."""

    data: Path
    """Dataset folder with images/ and a COLMAP model (sparse/0 or colmap/sparse/0)."""
    config: Annotated[PartitionConfig, tyro.conf.arg(name="")] = field(default_factory=PartitionConfig)
    output_dir: Optional[Path] = None
    """Default: DATA/partitions."""

    def __post_init__(self) -> None:
        check_input_dir(self.data, "--data", "images/ and a COLMAP model (sparse/0 or colmap/sparse/0)")
        out = self.output_dir if self.output_dir is not None else Path(self.data) / "partitions"
        check_output_dir(out, "--output-dir" if self.output_dir is not None else "--data (default output)")

    # a Ctrl-C leaves no partial partition: it is written to a temporary folder, then renamed
    interrupted_note = "nothing written (the partition is replaced only when complete)"

    def main(self) -> None:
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
    """Evaluate a mesh (geometry; seams: inside the overlap bands vs away) or a trained run (images;
    floaters: which Gaussians its wrong depths come from)."""

    cmd: Union[
        Annotated[EvalGeometry, tyro.conf.subcommand("geometry")],
        Annotated[EvalImages, tyro.conf.subcommand("images")],
        Annotated[EvalFloaters, tyro.conf.subcommand("floaters")],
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


def _value_errors_as_raised():
    """Context in which a command's own `__post_init__` ValueError leaves `tyro.cli` as a ValueError
    (printed on one line by `entrypoint`) instead of inside tyro's box. It uses tyro's parse-error
    hook, a private tyro API: where this tyro lacks it, tyro's box stays."""
    try:
        from tyro import _errors
        hook, failure = _errors.on_parse_error, _errors.InstantiationFailure
    except (ImportError, AttributeError):
        return contextlib.nullcontext()

    def handle(event) -> None:
        if isinstance(event, failure):
            raise ValueError(event.message)

    return hook(handle)


def entrypoint() -> None:
    cmd = None
    try:
        # inside the try: tyro does not report a nested config's __post_init__ ValueError itself
        # (PartitionConfig is flattened into `partition` with an empty prefix)
        with _value_errors_as_raised():
            cmd = tyro.cli(Commands, config=(tyro.conf.OmitSubcommandPrefixes, tyro.conf.OmitArgPrefixes))
        cmd.main()
    except KeyboardInterrupt:
        note = getattr(cmd, "interrupted_note", "outputs written so far are kept; rerun the command to redo the rest")
        print(f"interrupted; {note}", file=sys.stderr)
        sys.exit(130)
    except (ValueError, OSError) as err:
        # input problems (StarsDataError is a ValueError) and unwritable or clashing paths get one
        # line, not a traceback
        line = os_error_line(err) if isinstance(err, OSError) else None
        print(f"error: {line or ' '.join(str(err).split())}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entrypoint()
