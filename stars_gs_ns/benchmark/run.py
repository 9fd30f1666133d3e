"""`stars-gs benchmark --scenes ... --methods ... --out DIR`.

Every (scene, method) cell is trained with the same seed and schedule, rendered into a median-depth
view archive, meshed with the scene's TSDF parameters (identical for all methods) and scored:
P/R/F1 against the scene's LiDAR (also split by planarity) where the scene has ground truth,
PSNR/SSIM(/LPIPS) on the eval split, training time, Gaussian count and peak GPU memory. Scenes
with ground truth are also scored under a fine protocol (`benchmark.protocol`: a second mesh at a
voxel tied to the ground sample distance, tau from the LiDAR's spacing; fields `*_fine`), with the
distances' percentiles both ways and the per-view depth errors against the ray-cast true mesh
(`benchmark.depth_error`; fields `depth_*`), and the `gt-depth` cell fuses that exact depth: the
ceiling row. Each cell is two stages of `pipeline.stages` (`Benchmark.cell_stages`) that write
`cells/SCENE/METHOD/{train,geometry}.json` atomically, each file a row with its key; a stage whose
file holds the key of the same settings is not redone, so an interrupted benchmark resumes. `--stage gpu` trains and
renders only (a GPU machine without open3d), `--stage mesh` fuses and scores what it rendered,
`--stage report` only rewrites the report (results.json, results.md, f1.png, maps/).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import torch

from stars_gs_ns.benchmark.depth_error import archive_errors
from stars_gs_ns.benchmark.methods import Method, archive_only, get_method, parse_methods
from stars_gs_ns.benchmark.protocol import crop_box, fine_protocol
from stars_gs_ns.benchmark.report import copy_class_maps, f1_plot, markdown
from stars_gs_ns.benchmark.truth import training_cameras, truth_scene, truth_views
from stars_gs_ns.evaluation.geometry import SCORING_VERSION
from stars_gs_ns.evaluation.geometry_cli import score_mesh, worst_class
from stars_gs_ns.evaluation.images import evaluate_images
from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto
from stars_gs_ns.export.consistency import filter_archive
from stars_gs_ns.export.mesh import default_voxel, export_views, extract_mesh
from stars_gs_ns.export.mesh_preview import PreviewFrame, write_mesh_preview
from stars_gs_ns.export.tsdf import TSDFParams
from stars_gs_ns.export.view_archive import camera_centres, view_coverage, write_view_archive
from stars_gs_ns.merge.ownership import PREFIX
from stars_gs_ns.model.budget import check_max_gaussians
from stars_gs_ns.partition.io import load_colmap
from stars_gs_ns.partition.compute import PartitionConfig
from stars_gs_ns.pipeline.demo import scene_stage
from stars_gs_ns.pipeline.stages import ALWAYS, RowFile, Stage, read_json, run_stages
from stars_gs_ns.refine.boundary import RefineConfig
from stars_gs_ns.site.command import Train
from stars_gs_ns.training.launch import train_for_demo
from stars_gs_ns.training.schedule import DEMO_PRESETS
from stars_gs_ns.utils.atomic import atomic_write_text
from stars_gs_ns.utils.checkpoints import load_checkpoint
from stars_gs_ns.utils.fingerprint import config_key


@dataclass
class Scene:
    name: str
    path: Path
    preset: Optional[str]
    """Synthetic preset (tiny/small/city) or None for a real COLMAP folder."""

    @property
    def has_gt(self) -> bool:
        return (self.path / "gt" / "meta.json").exists()


def _total_steps(cell: Path, iters: int) -> Optional[int]:
    """Training steps of all regions of a region cell (the partition may give fewer regions than
    --grid asks for); None when the cell's run.json does not say."""
    doc = read_json(cell / "run" / "run.json") or {}
    return iters * len(doc["regions"]) if doc.get("regions") else None


def parse_scene(spec: str, out: Path) -> Scene:
    """`PRESET:SEED` (generated under OUT/scenes) or `NAME=PATH` / `PATH` (a COLMAP folder)."""
    if ":" in spec and spec.split(":")[0] in DEMO_PRESETS:
        preset, seed = spec.split(":", 1)
        if not seed.isdigit():
            raise ValueError(f"scene {spec!r}: the seed after ':' must be an integer, e.g. city:1")
        return Scene(f"{preset}_{seed}", out / "scenes" / f"{preset}_{seed}", preset)
    name, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"scene {spec!r}: {path} is not a folder; give PRESET:SEED (tiny, small, city) or a COLMAP folder")
    return Scene(name or path.name, path, None)


def ensure_scene(scene: Scene) -> None:
    """A generated scene made unless it is there (a COLMAP folder is only read)."""
    if scene.preset is not None:
        run_stages([scene_stage(scene.path, scene.preset, int(scene.name.rsplit("_", 1)[1]))])


@dataclass
class Benchmark:
    """Train, mesh and score every (scene, method) cell; write results.json, results.md and plots."""

    scenes: Tuple[str, ...] = ("city:0", "city:1", "city:2")
    """PRESET:SEED (synthetic with ground truth: tiny, small, city, city-bench) or [NAME=]PATH (COLMAP folder,
    images only)."""
    methods: Optional[str] = None
    """Comma-separated (default all): gt-depth, splatfacto, 2dgs, surfels, stars-gs, no-neighbourhood, depth-normal,
    no-surface, uniform-surface, grid, density, no-refine, full. A study variant of a single-model method is
    METHOD+OPTION=VALUE (a model option or a dotted config path), e.g. stars-gs+neighbourhood.lambda_max=0.1.
    gt-depth is a generated scene's true mesh ray cast at the training cameras, fused and scored like the
    others: the ceiling (CPU, no training; made by --stage all or mesh)."""
    out: Path = Path("runs/benchmark")
    iterations: Optional[int] = None
    """Steps per model (and per region unless --region-iterations); default: the preset's demo schedule."""
    region_iterations: Optional[int] = None
    """Steps per region for region methods; default: --iterations."""
    refine_iterations: Optional[int] = None
    """Boundary-refinement steps per pair; default iterations / 10 (the paper's 3k of 30k)."""
    region_parallel: Optional[int] = None
    """Regions trained at once by region methods (local executor; default one per GPU). More than
    the GPUs share them: e.g. 4 on one GPU trains a 2x2 partition side by side. Timing only: the
    cells' results and keys do not depend on it."""
    grid: Tuple[int, int] = (2, 2)
    """Cells of the grid partition; the structure and density partitions use as many regions."""
    downscale: int = 1
    """Median depth rendered at 1/downscale resolution for the meshes. 2 makes the view archives
    4x smaller for transport but changes the ranking: flattened (stars-gs) Gaussians lose F1 at half
    resolution and gain it at full (benchmarks/RESULTS.md)."""
    depth: Literal["median", "expected"] = "median"
    """The depth every cell is meshed from (one choice for all methods): the median (T = 0.5
    crossing) or the expected depth."""
    voxel_size: float = 0.0
    """TSDF voxel (COLMAP units); 0: the preset's, or 1/400 of the SfM extent for real scenes."""
    consistent_views: int = TSDFParams.consistent_views
    """Every cell's multi-view depth check before fusion (`stars-gs export mesh --consistent-views`,
    the same for all methods; 0: none). Part of the mesh key when not 0. A cell whose
    `+export.consistent_views` already filtered its archive is fused without a second check."""
    stage: Literal["all", "gpu", "mesh", "report"] = "all"
    seed: int = 0
    max_gaussians: Optional[int] = None
    """Gaussian budget of every model: each single model and each region model of a region method
    prunes its lowest-opacity Gaussians down to it after densifying (a merged region run holds up
    to regions x N). Part of the cells' keys; a variant's own +max_gaussians=N wins. Default: none."""

    def __post_init__(self):
        check_max_gaussians(self.max_gaussians)
        for flag, n in (("--iterations", self.iterations), ("--region-iterations", self.region_iterations),
                        ("--refine-iterations", self.refine_iterations)):
            if n is not None and n < 1:
                raise ValueError(f"{flag} {n}: must be >= 1 (leave it out for the default)")

    def main(self) -> Path:
        out = Path(self.out)
        out.mkdir(parents=True, exist_ok=True)
        scenes = [parse_scene(s, out) for s in self.scenes]
        methods = parse_methods(self.methods)
        unbudgeted = [m.name for m in methods if m.model == "splatfacto" and self._max_gaussians(m) is not None]
        if unbudgeted and self.stage in ("all", "gpu"):
            raise ValueError(f"--max-gaussians: {', '.join(unbudgeted)} (nerfstudio's own splatfacto) has no "
                             "Gaussian budget; leave it out of --methods or drop --max-gaussians")
        real = [s.name for s in scenes if s.preset is None]
        if real and self.methods is not None and any(m.kind == "truth" for m in methods):
            raise ValueError(f"--methods gt-depth needs a generated scene with its true mesh (PRESET:SEED); "
                             f"{', '.join(real)} has none: leave gt-depth out for real scenes")
        for scene in scenes:
            if self.stage in ("all", "gpu") or (self.stage == "mesh" and any(m.kind == "truth" for m in methods)):
                ensure_scene(scene)
            for method in methods:
                run_stages(self.cell_stages(scene, method, out / "cells" / scene.name / method.name))
        return write_report(out, [s.name for s in scenes], [m.name for m in methods])

    # ------------------------------------------------------------------ cells
    def _iterations(self, scene: Scene, method: Optional[Method] = None) -> int:
        if method is not None and method.kind == "regions":
            if method.steps == "total":  # the single model's steps, shared by the regions
                return max(1, self._iterations(scene) // (self.grid[0] * self.grid[1]))
            if self.region_iterations:
                return self.region_iterations
        if self.iterations:
            return self.iterations
        cpu, gpu, _ = DEMO_PRESETS[scene.preset or "city"]
        return gpu if torch.cuda.is_available() else cpu

    def _max_gaussians(self, method: Method) -> Optional[int]:
        """The budget of `method`'s models: its variant's own max_gaussians, else --max-gaussians."""
        return method.option("max_gaussians", self.max_gaussians)

    def _train_key(self, scene: Scene, method: Method) -> str:
        depth = [] if self.depth == "median" else [self.depth]  # median cells keep their keys
        cap = self._max_gaussians(method)
        budget = [] if cap is None else [{"max_gaussians": cap}]  # unbudgeted cells keep their keys
        fields = {k: v for k, v in vars(method).items()  # old keys stay; export options change no training
                  if not (k == "steps" and v == "per-region") and k != "export"}
        return config_key([fields, str(scene.path), self._iterations(scene, method), self.refine_iterations, self.grid,
                     self.downscale, self.seed, *depth, *budget])

    def cell_stages(self, scene: Scene, method: Method, cell: Path) -> List[Stage]:
        """The stages of one cell that --stage asks for: its view archive (trained and rendered, an
        export variant's from its base cell's model, or the exact depth's ray cast) into train.json,
        then its meshes and scores into geometry.json (when train.json is there)."""
        stages: List[Stage] = []
        if method.kind == "truth":  # the exact depth: CPU, no training, beside the GPU cells at home
            if scene.preset is None or self.stage not in ("all", "mesh"):
                return []
            stages.append(self._truth_stage(scene, method, cell))
        elif self.stage in ("all", "gpu") or (self.stage == "mesh" and archive_only(method)):
            stages.extend(self._train_stages(scene, method, cell))
        if self.stage in ("all", "mesh"):
            stages.append(self._mesh_stage(scene, method, cell))
        return stages

    def train_cell(self, scene: Scene, method: Method, cell: Path) -> dict:
        """One cell's train.json row (trained and rendered unless it is there for these settings)."""
        return run_stages(self._train_stages(scene, method, cell))["train"]

    def _train_stages(self, scene: Scene, method: Method, cell: Path) -> List[Stage]:
        if method.export:
            return self._export_stages(scene, method, cell)
        key = self._train_key(scene, method)
        iters = self._iterations(scene, method)
        return [Stage("train", lambda results: self._trained_row(scene, method, cell, key, iters), key=key,
                      record=RowFile(cell / "train.json"),
                      banner=f"\n== {scene.name} / {method.name}: training ({iters} iterations) ==")]

    def _trained_row(self, scene: Scene, method: Method, cell: Path, key: str, iters: int) -> dict:
        """Train `method` on `scene`, render its view archive; the cell's train.json row."""
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        t0 = time.time()
        config, peak = self._train(scene, method, cell, iters)
        train_s = time.time() - t0
        if torch.cuda.is_available():
            peak = max(peak or 0.0, torch.cuda.max_memory_allocated() / 2**30)
        images = evaluate_images(config)
        views = export_views(config, cell / "views", downscale=self.downscale, with_rgb=False, depth=self.depth)
        return {"key": key, "scene": scene.name, "method": method.name, "iterations": iters,
                "region_iterations": iters if method.kind == "regions" else None,
                "total_steps": _total_steps(cell, iters) if method.kind == "regions" else iters,
                "max_gaussians": self._max_gaussians(method), "train_s": round(train_s, 1),
                "gaussians": _gaussian_count(config), "peak_gpu_gib": None if peak is None else round(peak, 2),
                "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu",
                "config": str(config), "views": views["archive"], **images}

    def _export_stages(self, scene: Scene, method: Method, cell: Path) -> List[Stage]:
        """A cell of `+export.*` options: its base cell's model (trained first if it is not) rendered
        into this cell's view archive with those options, or, for archive-only options (the depth
        consistency check), the base cell's archive filtered, no model; train.json is the base's, re-keyed."""
        base = get_method(method.base)
        base_cell = cell.parent / base.name
        if archive_only(method) and self.stage == "mesh":  # at home: the base's archive, never a training
            def base_archive(results) -> dict:
                base_row = read_json(base_cell / "train.json")
                if not base_row or not base_row.get("views"):
                    raise ValueError(f"{method.name}: its base cell {base_cell} has no view archive; "
                                     "train it first (--stage gpu) or unpack it")
                return base_row

            base_stage = Stage("base", base_archive, record=ALWAYS)
        else:
            base_stage = dataclasses.replace(self._train_stages(scene, base, base_cell)[0], name="base")
        options = dict(method.export)

        def key(results) -> str:
            return config_key([results["base"]["key"], sorted(options.items())])

        def render(results) -> dict:
            base_row = results["base"]
            t0 = time.time()
            source = Path(base_row["views"])
            if not archive_only(method):
                source = cell / ("views_rendered" if "consistent_views" in options else "views")
                export_views(Path(base_row["config"]), source, downscale=self.downscale, with_rgb=False,
                             depth=options.get("depth", self.depth),
                             median_threshold=options.get("median_threshold", 0.5))
            views = source  # export.consistent_views=0: the archive as it is, fused unchecked
            if options.get("consistent_views"):
                views = cell / "views"
                write_view_archive(filter_archive(source, options["consistent_views"],
                                                  options.get("consistency_tol", TSDFParams.consistency_tol)),
                                   views, with_rgb=False)
            return {**base_row, "key": key(results), "method": method.name,
                    "views": str(views), "export": options, "export_s": round(time.time() - t0, 1),
                    "trained_in": base.name}

        return [base_stage,
                Stage("train", render, key=key, record=RowFile(cell / "train.json"),
                      banner=f"\n== {scene.name} / {method.name}: views of {base.name} ({options}) ==")]

    def _truth_stage(self, scene: Scene, method: Method, cell: Path) -> Stage:
        """The `gt-depth` cell: the true mesh ray cast at the training cameras (at --downscale) into
        the cell's view archive; train.json records no training (0 s, no PSNR, no Gaussians)."""
        key = config_key([vars(method), str(scene.path), self.downscale])

        def cast(results) -> dict:
            t0 = time.time()
            cameras = training_cameras(scene.path, self.downscale)
            write_view_archive(truth_views(self._truth(scene), cameras), cell / "views", with_rgb=False)
            return {"key": key, "scene": scene.name, "method": method.name, "iterations": 0, "region_iterations": None,
                    "total_steps": 0, "max_gaussians": None, "train_s": 0.0, "raycast_s": round(time.time() - t0, 1),
                    "gaussians": None, "peak_gpu_gib": None, "device": "cpu", "config": None,
                    "views": str(cell / "views"), "psnr": None, "ssim": None}

        return Stage("train", cast, key=key, record=RowFile(cell / "train.json"),
                     banner=f"\n== {scene.name} / {method.name}: ray casting the true mesh ==")

    def _truth(self, scene: Scene):
        """The ray caster of `scene`'s true mesh, built once per run."""
        cache = self.__dict__.setdefault("_rays", {})
        if scene.name not in cache:
            cache[scene.name] = truth_scene(scene.path)
        return cache[scene.name]

    def _fine(self, scene: Scene) -> dict:
        """`scene`'s fine protocol (voxel, tau; `benchmark.protocol`), computed once per run."""
        cache = self.__dict__.setdefault("_fine_protocols", {})
        if scene.name not in cache:
            cache[scene.name] = fine_protocol(scene.path)
        return cache[scene.name]

    def _train(self, scene: Scene, method: Method, cell: Path, iters: int) -> Tuple[Path, Optional[float]]:
        if method.kind == "single":
            offline_lpips_for_splatfacto()

            return train_for_demo(scene.path, cell / "train", iters, method.model,
                                  overrides=dict(method.overrides), max_gaussians=self.max_gaussians), None
        n = self.grid[0] * self.grid[1]
        refine = self.refine_iterations or max(1, iters // 10)
        run = Train(data=scene.path, output_dir=cell / "run", iterations=iters, model=method.model,
                    partition=PartitionConfig(method=method.partition, grid=self.grid, k_total=n, seed=self.seed),
                    refine=method.refine, refine_config=RefineConfig(refine_iterations=refine), mesh=False, quiet=True,
                    max_parallel=self.region_parallel, force_regions=True,  # force: no small-site rule
                    max_gaussians=self.max_gaussians)
        merged = run.main()
        peaks = [json.loads(p.read_text()).get("peak_gpu_gib") for p in (cell / "run" / "regions").glob("*/done.json")]
        peaks = [p for p in peaks if p is not None]
        return merged, (max(peaks) if peaks else None)

    def _voxel(self, scene: Scene) -> float:
        """The TSDF voxel of every cell of `scene`: from the scene (preset or SfM points), never
        from one method's output, so that all methods are meshed with identical parameters."""
        if self.voxel_size > 0:
            return self.voxel_size
        if scene.preset is not None:
            return DEMO_PRESETS[scene.preset][2]
        return default_voxel(self._sfm_points(scene))

    def _sfm_points(self, scene: Scene):
        """[M, 3] SfM points of `scene`, read once per run (every cell's voxel and picture use them)."""
        cache = self.__dict__.setdefault("_sfm", {})  # not a field: tyro would make it an option
        if scene.name not in cache:
            cache[scene.name] = load_colmap(scene.path)[0].xyz
        return cache[scene.name]

    def _preview_frame(self, scene: Scene, views: Path):
        """Top-down frame of `scene`'s mesh pictures, from its SfM points and cameras."""
        frames = self.__dict__.setdefault("_frames", {})
        if scene.name not in frames:
            frames[scene.name] = PreviewFrame.of_points(self._sfm_points(scene), camera_centres(views))
        return frames[scene.name]

    def mesh_cell(self, scene: Scene, method: Method, cell: Path) -> Optional[dict]:
        """One cell's geometry.json row (see `_mesh_stage`)."""
        return run_stages([self._mesh_stage(scene, method, cell)])["mesh"]

    def _mesh_stage(self, scene: Scene, method: Method, cell: Path) -> Stage:
        """Fuse (when the mesh key -- training key, voxel -- changed; likewise the fine mesh) and
        score (also when only the scoring key -- mesh keys, scoring version, seed -- changed, e.g. a
        cell meshed before the per-class scores: it is re-scored, not re-fused) one cell; writes
        geometry.json. Skipped while the cell has no train.json."""
        keys: dict = {}

        def key(results) -> str:
            train = read_json(cell / "train.json")
            voxel = self._voxel(scene)
            # exact depth has no speckles to drop (checking it only loses the thinly seen borders), and an
            # export variant's own check already filtered its archive
            checked = 0 if method.kind == "truth" or "consistent_views" in (train.get("export") or {}) \
                else self.consistent_views
            consistency = [{"consistent_views": checked}] if checked else []  # unchecked cells keep their keys
            fine = self._fine(scene) if scene.has_gt else None
            keys.update(train=train, voxel=voxel, checked=checked, fine=fine,
                        key=config_key([train["key"], voxel, *consistency]),
                        fine_key=config_key([train["key"], fine["voxel"], "fine", *consistency]) if fine else None)
            keys["score_key"] = _score_key(keys["key"], self.seed, fine)
            return keys["key"]

        def fused_fine(row: dict) -> bool:
            return keys["fine"] is None or (row.get("fine_key") == keys["fine_key"] and (cell / "mesh_fine.ply").exists())

        def complete(row: dict) -> bool:
            """The recorded row (its mesh key matches) has its meshes, scores and picture."""
            return ((cell / "mesh.ply").exists() and fused_fine(row)
                    and (not scene.has_gt or row.get("score_key") == keys["score_key"])
                    and Path(row.get("preview") or "").exists())

        def run(results) -> dict:
            train, voxel, checked, fine = keys["train"], keys["voxel"], keys["checked"], keys["fine"]
            done = read_json(cell / "geometry.json")
            row = done if done and done.get("key") == keys["key"] and (cell / "mesh.ply").exists() else None
            if row is None:
                print(f"\n== {scene.name} / {method.name}: mesh (voxel {voxel}) ==", flush=True)
                info = extract_mesh(None, cell / "mesh.ply", TSDFParams(voxel_size=voxel, consistent_views=checked),
                                    views=[Path(train["views"])],
                                    preview=False)
                row = {"key": keys["key"], "voxel": voxel, "triangles": info["triangles"], "fuse_s": info["seconds"]}
            if not fused_fine(row):
                print(f"\n== {scene.name} / {method.name}: fine mesh (voxel {fine['voxel']}, crop) ==", flush=True)
                info = extract_mesh(None, cell / "mesh_fine.ply",
                                    TSDFParams(voxel_size=fine["voxel"], crop=crop_box(scene.path),
                                               consistent_views=checked),
                                    views=[Path(train["views"])], preview=False)
                row.update(fine_key=keys["fine_key"], voxel_fine=fine["voxel"], triangles_fine=info["triangles"],
                           fuse_s_fine=info["seconds"], score_key=None)
            if scene.has_gt and row.get("score_key") != keys["score_key"]:
                row = {k: v for k, v in row.items() if not _is_score_key(k)}
                row.update(_score_cell(scene, cell, self.seed, fine, self._truth(scene), Path(train["views"]),
                                       f"{scene.name} / {method.name}"), score_key=keys["score_key"])
            # every method of a scene drawn in one frame and colour range, so the pictures compare
            row["preview"] = str(write_mesh_preview(cell / "mesh.ply", cell / "mesh.png",
                                                    title=f"{scene.name} / {method.name}",
                                                    frame=self._preview_frame(scene, Path(train["views"]))))
            return row

        return Stage("mesh", run, key=key, record=RowFile(cell / "geometry.json"), ok=complete, stale_note=None,
                     skip=lambda results: None if (cell / "train.json").exists() else "not trained")


_SCORE_FIELDS = ("precision", "recall", "f1", "tau", "by_planarity", "by_class", "error_map", "class_error_map",
                 "worst_class", "scoring_version", "score_key", "depth_error_map", "fine_protocol", "tau_fine")

INSTRUMENT_VERSION = 1
"""Bumped when the fields scored beside the paper's protocol change (fine protocol, distance
percentiles, per-view depth errors); part of the scoring key, so old cells are re-scored, not re-fused."""


def _is_score_key(k: str) -> bool:
    """Whether a geometry.json field comes from scoring (dropped before a re-score)."""
    return k in _SCORE_FIELDS or k.startswith(("f1_", "precision_", "recall_", "mesh_to_ref_", "ref_to_mesh_", "depth_"))


def _score_key(mesh_key: str, seed: int, fine: Optional[dict] = None) -> str:
    """The scoring key of a cell: its mesh, the scoring protocol's version, the sampling seed and
    the fine protocol with the instrument's version (cells of scenes without one keep their keys)."""
    return config_key([mesh_key, "score", SCORING_VERSION, seed, *([] if fine is None else [fine, INSTRUMENT_VERSION])])


def _protocol_fields(geo, suffix: str = "") -> dict:
    """P / R / F1 / tau, per class (`f1_roof`, ...) and the distance percentiles of one scored
    protocol, each name with `suffix` (the fine protocol's `_fine`)."""
    out = dict(precision=geo.precision, recall=geo.recall, f1=geo.f1, tau=geo.tau, **geo.distance_quantiles())
    for name, c in ((geo.by_class or {}).get("classes") or {}).items():
        out.update({f"f1_{name}": c["f1"], f"precision_{name}": c["precision"], f"recall_{name}": c["recall"]})
    return {f"{k}{suffix}": v for k, v in out.items()}


def _score_cell(scene: Scene, cell: Path, seed: int, fine: Optional[dict] = None, rays=None,
                views: Optional[Path] = None, title: str = "") -> dict:
    """Score `cell/mesh.ply` against the scene's LiDAR: the geometry row's score fields, with flat
    per-class keys (`f1_roof`, `precision_roof`, `recall_roof`, ... for each class the LiDAR has),
    the distance percentiles (`mesh_to_ref_p95`, ...) and the worst class's error picture; with
    `fine`, also `cell/mesh_fine.ply` under the fine protocol (the same names + `_fine`) and the
    per-view depth errors of the `views` archive against the truth `rays` (`depth_*`, and the
    picture `eval/depth_error.png`)."""
    geo = score_mesh(scene.path, cell / "mesh.ply", cell / "eval", seed, split_by_planarity=True, class_report="worst")
    out = dict(_protocol_fields(geo), by_planarity=geo.by_planarity, error_map=str(cell / "eval" / "geometry.png"))
    if geo.by_class:
        out["by_class"] = {"classes": geo.by_class["classes"], "grouping": geo.by_class["grouping"]}
        worst = worst_class(geo.by_class)
        if worst and (cell / "eval" / f"geometry_{worst}.png").exists():
            out.update(worst_class=worst, class_error_map=str(cell / "eval" / f"geometry_{worst}.png"))
    if fine is not None:
        fine_geo = score_mesh(scene.path, cell / "mesh_fine.ply", cell / "eval_fine", seed, tau=fine["tau"])
        out.update(_protocol_fields(fine_geo, "_fine"), fine_protocol=fine)
        meta = json.loads((scene.path / "gt" / "meta.json").read_text())
        picture = cell / "eval" / "depth_error.png"
        out.update(archive_errors(views, rays, meta["crop_polygon"], meta["z_range"],
                                  {"tau": geo.tau, "tau_fine": fine["tau"]}, picture=picture, title=title),
                   depth_error_map=str(picture))
    out["scoring_version"] = SCORING_VERSION
    return out


def _gaussian_count(config: Path) -> int:
    """Gaussians in a run's latest checkpoint (read from the file; no pipeline is built)."""
    ckpt = sorted((Path(config).parent / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    state = load_checkpoint(ckpt, f"delete {Path(config).parent} to retrain that cell")  # weights_only=True
    return int(state["pipeline"][PREFIX + "means"].shape[0])


def collect(out: Path, scenes: List[str], methods: List[str]) -> List[Dict]:
    """One row per existing cell: train.json merged with geometry.json."""
    rows = []
    for s in scenes:
        for m in methods:
            cell = out / "cells" / s / m
            train = read_json(cell / "train.json")
            if not train:
                continue
            geo = read_json(cell / "geometry.json") or {}
            row = {**train, **{k: v for k, v in geo.items() if k != "key"}}
            # cells trained before these fields: no budget; a region cell's iterations were per region
            row.setdefault("max_gaussians", None)
            if "region_iterations" not in row:
                try:
                    regions = get_method(m).kind == "regions"
                except ValueError:
                    regions = False
                row["region_iterations"] = row.get("iterations") if regions else None
            index = Path(train.get("views") or "") / "views.json"
            if train.get("views") and index.exists():
                if "coverage" not in row:
                    row["coverage"] = round(view_coverage(train["views"]), 4)
                if "depth_size" not in row:  # the resolution meshed: it changes the ranking (RESULTS.md)
                    row["depth_size"] = json.loads(index.read_text())["views"][0]["size"]
            rows.append(row)
    return rows


def copy_maps(out: Path, rows: List[Dict]) -> None:
    """Each cell's error map (or mesh picture) as maps/SCENE__METHOD.png, its depth error picture
    as maps/SCENE__METHOD__depth.png."""
    (out / "maps").mkdir(exist_ok=True)
    for r in rows:
        picture = r.get("error_map") or r.get("preview")
        if picture and Path(picture).exists():
            shutil.copy(picture, out / "maps" / f"{r['scene']}__{r['method']}.png")
        depth = r.get("depth_error_map")
        if depth and Path(depth).exists():
            shutil.copy(depth, out / "maps" / f"{r['scene']}__{r['method']}__depth.png")


def write_report(out: Path, scenes: List[str], methods: List[str]) -> Path:
    """The report of the cells under `out`: results.json, results.md, f1.png and maps/."""
    rows = collect(out, scenes, methods)
    atomic_write_text(out / "results.json", json.dumps(rows, indent=1))
    md = markdown(rows, scenes, methods)
    atomic_write_text(out / "results.md", md)
    f1_plot(rows, scenes, methods, out / "f1.png")
    copy_maps(out, rows)
    copy_class_maps(out, rows)
    print("\n" + md)
    print(f"report: {out / 'results.md'}  plots: {out / 'f1.png'}, {out / 'maps'}/")
    return out / "results.md"
