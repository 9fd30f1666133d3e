"""`stars-gs train --data DIR`: partition -> regions -> boundary refinement -> merge -> mesh.

One output folder holds everything and a manifest, `run.json` (stages, region and pair states,
timings, config hashes), rewritten atomically after every state change. The stages run through
`pipeline.stages.run_stages` with run.json's stage table as their record; the regions and the pair
refinements are one stage each there, keeping their own states. Rerunning the same command
continues: a stage or region is redone only if its inputs' hashes changed, it never finished (a
region is finished when its `done.json` exists, which is written after its checkpoint) or its
output is gone. Keys hash content: each region checkpoint's sha256 (in its done.json), the pair
files' sha256, the merged checkpoint's sha256. A failed region is reported with its log; the other
regions still train, and the run stops before the refinement with a non-zero exit.

Reliability: one run per folder (`train.lock`, `utils.lock`); Ctrl-C and SIGTERM stop the region
processes, mark what was running "interrupted" in run.json and exit 130/143 with one line; region
processes exit when the orchestrator dies (even on SIGKILL), and a new run stops any region
process an earlier run left behind (recorded PID still alive, running that region's job).

Before any region trains, the plan (`site.plan`: views, SfM points, estimated Gaussians and
GPU memory per region, total steps, a rough ETA) is printed and written to plan.json; a plan whose
regions do not fit the GPU is refused with the flag that fixes it (--max-gaussians N or more
regions), before anything trains (the refused plan goes to plan-refused.json; plan.json keeps the
plan the folder was trained with).

Layout of OUTPUT_DIR:
    run.json                 manifest
    plan.json                the plan of the last call that trained (plan-refused.json: one refused)
    train.lock               held by the running `stars-gs train` (pid, host, start time)
    partitions/              `stars-gs partition` output (recomputed when the model or options change)
    regions/region_NNN/      job.json, progress.json, train.log, train/ (nerfstudio run), done.json
    refine/pair_A_B.pt       band updates of the pair (A's and B's refined band Gaussians)
    merged/stars-gs/final/   the merged run (--merge rule): config.yml + nerfstudio_models/
    mesh.ply                 the surface (when open3d is installed)
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import shlex
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import tyro
from PIL import Image
from typing_extensions import Annotated

from stars_gs_ns.data.gsd import ground_sample_distance
from stars_gs_ns.export.mesh import VOXEL_GSD, extract_mesh, gsd_voxel
from stars_gs_ns.export.tsdf import TSDFParams, crop_error
from stars_gs_ns.merge.stage import merge_all
from stars_gs_ns.partition import io
from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, fingerprint, write_partition
from stars_gs_ns.partition.io import load_partition
from stars_gs_ns.pipeline.stages import ALWAYS, OnDisk, Stage, StageTable, run_stages
from stars_gs_ns.refine.boundary import RefineConfig
from stars_gs_ns.refine.stage import refine_all, region_results
from stars_gs_ns.site import plan as planning
from stars_gs_ns.site.executors import make_executor, visible_gpus
from stars_gs_ns.site.progress import RegionTable
from stars_gs_ns.site.size import fit_partition, region_cap
from stars_gs_ns.training.launch import parse_overrides
from stars_gs_ns.training.region_job import RegionJob, region_config
from stars_gs_ns.training.schedule import refine_steps
from stars_gs_ns.utils.fingerprint import config_key, file_sha256, file_stamp
from stars_gs_ns.utils.lock import RunLock
from stars_gs_ns.utils.paths import check_input_dir, check_output_dir
from stars_gs_ns.utils.processes import cmdline, hostname, pid_alive, stop

try:  # pycolmap's glog installs its SIGTERM failure handler at import: before `_sigterm_as_interrupt` replaces it
    import pycolmap  # noqa: F401
except ImportError:  # e.g. a GPU machine without it
    pass

SCHEMA = "stars-gs-run"


class Manifest(StageTable):
    """run.json: the stage table of `pipeline.stages` with the site's regions and pair states."""

    def __init__(self, path: Path, data: Path):
        try:
            doc = json.loads(path.read_text()) if path.exists() else {}
        except (OSError, ValueError) as err:
            raise ValueError(f"{path} is unreadable ({type(err).__name__}); delete it and rerun (finished regions "
                             "are kept: their done.json files are read again)") from None
        if not isinstance(doc, dict) or doc and doc.get("schema") != SCHEMA:
            raise ValueError(f"{path} is not a stars-gs run manifest; choose another --output-dir")
        doc.setdefault("schema", SCHEMA)
        doc.setdefault("version", 1)
        doc["data"] = str(data)
        for key in ("stages", "regions", "pairs"):
            doc.setdefault(key, {})
        super().__init__(path, doc)


@dataclass
class Train:
    """Train a whole site: partition it, train every region, refine the region borders, merge and mesh."""

    data: Path
    """Scene folder: images/ and a COLMAP model (sparse/0, colmap/sparse/0 or sparse)."""
    output_dir: Optional[Path] = None
    """Everything goes here (default DATA/stars_gs_run); rerun the same command to resume."""
    partition: Annotated[PartitionConfig, tyro.conf.arg(name="")] = field(default_factory=PartitionConfig)
    """Partition options (as `stars-gs partition`): --method structure|grid|density, --grid M N, ..."""
    iterations: int = 30000
    """Training iterations per region (the neighbourhood and surface schedules are scaled to it)."""
    model: str = "stars-gs"
    """Region model: stars-gs or a named ablation (stars-gs-no-neighbourhood, -random-init, -depth-normal,
    -no-surface, -uniform-surface, -skeleton: stars-gs with its features off); splatfacto is not a region model."""
    refine: bool = True
    """Boundary refinement of each adjacent region pair (--no-refine: merge straight away)."""
    refine_config: Annotated[RefineConfig, tyro.conf.arg(name="")] = field(default_factory=RefineConfig)
    merge: Literal["nearest-point", "band-render", "renormalise"] = "nearest-point"
    """Which region keeps a Gaussian of an overlap band (merge/ownership.py): nearest-point (the SfM
    point nearest to it is the region's, as everywhere else), band-render (per band cell, the region
    whose model renders the band's views with the lower L1 error), renormalise (both keep their
    band Gaussians, opacity 1 - sqrt(1 - o) where both have some). Changing it redoes only the
    merge and the mesh."""
    mesh: bool = True
    """Extract mesh.ply from the merged model (needs open3d)."""
    tsdf: Annotated[TSDFParams, tyro.conf.arg(name="")] = field(default_factory=lambda: TSDFParams(voxel_size=0.0))
    """voxel-size 0: 4 x the images' ground sample distance (median SfM depth / focal length in pixels)."""
    executor: Literal["local", "ray"] = "local"
    ray_address: Optional[str] = None
    """Ray cluster to join ("auto": the running one); default starts a local Ray instance."""
    max_parallel: Optional[int] = None
    """Regions at once (local: default one per visible GPU, more share the GPUs round-robin, 1 on CPU;
    ray: CPUs of a local instance)."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    extra: Annotated[Tuple[Tuple[str, ...], ...], tyro.conf.UseAppendAction,
                     tyro.conf.arg(metavar="KEY=VALUE [KEY=VALUE ...]")] = ()
    """Further dotted overrides of the region TrainerConfig (as ns-train's flags, without --), e.g.
    --extra pipeline.model.sh_degree=1 pipeline.model.cull_alpha_thresh=0.1; checked before any work."""
    quiet: bool = False
    """No live table (logs only)."""
    min_region_points: int = 20000
    """Small-site rule: at most (SfM points after the track filter) / this regions ..."""
    min_region_views: int = 30
    """... and at most (views) / this; a site that fits one region is trained as one model."""
    force_regions: bool = False
    """Keep the requested region count (--k-total, --grid) even below the small-site rule's minimums."""
    max_gaussians: Optional[int] = None
    """Per-model Gaussian budget, enforced by densification (the lowest-opacity Gaussians are pruned
    down to it): given to every region's model, and to the one model of a site trained as a single
    region (pipeline.model.max_gaussians); the plan's estimate uses it. None: no budget."""
    gpu_memory_gib: Optional[float] = None
    """GPU memory the plan checks each region against (default: the free memory of the visible GPU
    with the least, from torch.cuda.mem_get_info; without CUDA the check is skipped unless this is set)."""

    def __post_init__(self):
        checks = [("--iterations", self.iterations, self.iterations >= 1, ">= 1"),
                  ("--max-gaussians", self.max_gaussians, self.max_gaussians is None or self.max_gaussians >= 1,
                   ">= 1"),
                  ("--gpu-memory-gib", self.gpu_memory_gib, self.gpu_memory_gib is None or self.gpu_memory_gib > 0,
                   "> 0"),
                  ("--max-parallel", self.max_parallel, self.max_parallel is None or self.max_parallel >= 1, ">= 1"),
                  ("--min-region-points", self.min_region_points, self.min_region_points >= 1, ">= 1"),
                  ("--min-region-views", self.min_region_views, self.min_region_views >= 1, ">= 1")]
        for flag, value, ok, need in checks:
            if not ok:
                raise ValueError(f"{flag} {value}: must be {need}")
        if self.refine_config.refine_iterations == RefineConfig().refine_iterations:
            # at its default the refinement follows the run length, as the regions' schedule does
            self.refine_config = dataclasses.replace(self.refine_config,
                                                     refine_iterations=refine_steps(self.iterations))
        check_input_dir(self.data, "--data", "images/ and a COLMAP model (sparse/0 or colmap/sparse/0)")
        check_output_dir(self._out, "--output-dir" if self.output_dir is not None else "--data (default output)")
        self._check_region_config()
        if self.mesh:
            for msg in filter(None, [crop_error(self.tsdf.crop, written_later=[self._out / "partitions"])]):
                raise ValueError(msg)

    @property
    def _out(self) -> Path:
        return Path(self.output_dir or Path(self.data) / "stars_gs_run")

    def _check_region_config(self) -> None:
        """--model and every --extra option, applied once to a region's TrainerConfig (as each
        region job will), so that a bad key or value is one line before anything runs."""
        job = self._region_job(self._out, self._out / "partitions", 0)
        try:
            region_config(job)
        except (AttributeError, ValueError, TypeError) as err:
            raise ValueError(f"--extra: {err}; see `ns-train stars-gs --help` for the options (drop the "
                             "leading --)") from None

    # ------------------------------------------------------------------ entry
    def main(self) -> Path:
        """Run (or resume) the whole chain; returns the merged run's config.yml."""
        out = Path(self.output_dir or Path(self.data) / "stars_gs_run")
        out.mkdir(parents=True, exist_ok=True)
        with RunLock(out), _sigterm_as_interrupt():
            manifest = Manifest(out / "run.json", self.data)
            try:
                return self._run(out, manifest)
            except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM: the executors stopped the regions
                _mark_running(manifest, "interrupted")
                word, code = ("terminated", 143) if isinstance(err, Terminated) else ("interrupted", 130)
                print(f"{word}; rerun the same command to resume", file=sys.stderr)
                raise SystemExit(code) from None
            except Exception:
                _mark_running(manifest, "failed")
                raise

    def _run(self, out: Path, manifest: "Manifest") -> Path:
        t_all = time.time()
        manifest.doc["orchestrator"] = {"pid": os.getpid(), "host": hostname(),
                                        "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        _stop_orphans(manifest)
        manifest.save()
        stages = [
            self._partition_stage(out, manifest),
            # the region jobs and their plan: refused (SystemExit) before anything trains when they do not fit
            Stage("plan", lambda r: self._plan_jobs(out, Path(r["partition"]), manifest), record=ALWAYS),
            Stage("regions", lambda r: self._train_regions(r["plan"], manifest), record=ALWAYS),
            *([Stage("refine", lambda r: self._refine(out, Path(r["partition"]), r["plan"], manifest),
                     record=ALWAYS)] if self.refine else []),
            self._merge_stage(out, manifest),
            Stage("merged", lambda r: self._record_merge(r["merge"], manifest), record=ALWAYS),
            *([self._mesh_stage(out, lambda r: r["merged"], manifest)] if self.mesh else []),
        ]
        merged = run_stages(stages, manifest, before=lambda stage: _sigterm_as_interrupt.rearm())["merged"]
        manifest.doc["seconds_total_this_call"] = round(time.time() - t_all, 1)
        manifest.save()
        print(f"\nmerged run: {merged}\n  viewer: ns-viewer --load-config {shlex.quote(str(merged))}")
        return merged

    # ------------------------------------------------------------------ stages
    def _fitted_partition(self, manifest: Manifest) -> PartitionConfig:
        """The partition options after the small-site rule (`site_size`), printed when they change."""
        if self.force_regions:
            return self.partition
        points, views = self._site_size(manifest)
        fitted, note = fit_partition(self.partition, points, views, self.min_region_points, self.min_region_views)
        if note:
            print(f"stars-gs train: {note}")
        manifest.doc["site"].update(rule=note)
        return fitted

    def _site_size(self, manifest: Manifest):
        """(SfM points after the track filter, registered views), cached in run.json by model hash."""
        model_sha = fingerprint(io.find_model_dir(self.data), self.partition)["model_sha256"]
        site = manifest.doc.get("site") or {}
        if site.get("model_sha256") != model_sha or site.get("tau_track") != self.partition.tau_track:
            points, views = io.load_colmap(Path(self.data))
            points = io.filter_by_track(points, self.partition.tau_track)
            site = {"model_sha256": model_sha, "tau_track": self.partition.tau_track, "points": len(points.xyz),
                    "views": len(views.names)}
        manifest.doc["site"] = site
        return site["points"], site["views"]

    def _partition_stage(self, out: Path, manifest: Manifest) -> Stage:
        """The partition stage, for the options the small-site rule leaves (decided here, printed)."""
        config = self._fitted_partition(manifest)
        self._used_partition = config  # the plan's refusal names the flag that changes it
        part_dir = out / "partitions"
        fp = fingerprint(io.find_model_dir(self.data), config)

        def run(results):
            result = compute_partition(self.data, config, progress=not self.quiet)
            write_partition(result, self.data, config, part_dir, progress=not self.quiet)
            return str(part_dir)

        # a partition on disk for these inputs is kept whatever run.json says (e.g. one `stars-gs partition` wrote)
        on_disk = lambda: ((part_dir / "partitions.json").exists()  # noqa: E731
                           and _partition_ok(load_partition(part_dir), part_dir, fp))
        return Stage("partition", run, key=config_key(fp), record=OnDisk(manifest, on_disk, str(part_dir)))

    def _region_job(self, out: Path, part_dir: Path, region_id: int, tag: str = "") -> RegionJob:
        return RegionJob(data=str(self.data), partition_dir=str(part_dir), region_id=int(region_id),
                         out_dir=str(out / "regions" / f"region_{int(region_id):03d}"), iterations=self.iterations,
                         extra=parse_overrides(self.extra), rasterizer=self.rasterizer, tag=tag, model=self.model,
                         tau_track=self.partition.tau_track,
                         max_gaussians=None if self.max_gaussians is None else int(self.max_gaussians))

    def _region_jobs(self, out: Path, part_dir: Path) -> List[RegionJob]:
        doc = load_partition(part_dir)
        tag = config_key(doc["fingerprint"])  # a changed partition retrains every region
        return [self._region_job(out, part_dir, int(r["id"]), tag) for r in doc["regions"]]

    def _plan_jobs(self, out: Path, part_dir: Path, manifest: Manifest) -> List[RegionJob]:
        """The region jobs of the partition, after their plan is printed, written and found to fit."""
        jobs = self._region_jobs(out, part_dir)
        self._plan(out, part_dir, jobs, manifest)
        return jobs

    def _plan(self, out: Path, part_dir: Path, jobs: List[RegionJob], manifest: Manifest) -> dict:
        """Print (unless quiet) and write plan.json; refuse (SystemExit, one line) a plan whose regions
        still to train do not fit the GPU. Regions already trained (resumed) count as done."""
        doc = load_partition(part_dir)
        config = region_config(jobs[0] if jobs else self._region_job(out, part_dir, 0))
        model, datamanager = config.pipeline.model, config.pipeline.datamanager
        rounds = planning.densify_rounds(model.warmup_length, model.refine_every, model.stop_split_at)
        sizes = _view_sizes(part_dir, doc, Path(self.data))
        factor = _downscale(Path(self.data), datamanager.dataparser, max((max(wh) for wh in sizes.values()), default=0))
        scale = float(datamanager.camera_res_scale_factor)
        pixels = {n: planning.train_pixels(w, h, factor, scale) for n, (w, h) in sizes.items()}
        done = {}
        for job in jobs:
            try:
                res = job.result() if _same_job(job) else None
            except ValueError:  # unreadable done.json: the region stage reports it
                res = None
            if res is not None:
                done[job.region_id] = int(res.get("gaussians", 0))
        pairs = sorted((min(b["regions"]), max(b["regions"])) for b in doc["bands"])
        pairs_done = [(a, b) for a, b in pairs if a in done and b in done
                      and manifest.doc["pairs"].get(f"{a}-{b}", {}).get("state") == "done"
                      and (out / "refine" / f"pair_{a:03d}_{b:03d}.pt").exists()]
        gpus = visible_gpus()
        local_gpus = self.executor == "local" or self.ray_address is None
        parallel = self.max_parallel or max(1, len(gpus))
        per_gpu = math.ceil(parallel / len(gpus)) if gpus and self.executor == "local" else 1
        used = getattr(self, "_used_partition", self.partition)
        site = manifest.doc.get("site") or {}
        cap = (None if self.force_regions or "points" not in site else
               region_cap(site["points"], site["views"], self.min_region_points, self.min_region_views))
        if self.partition.method == "grid":
            part = {"method": "grid", "grid": list(used.grid)}
        else:
            part = {"method": self.partition.method, "k_total": used.k_total if used.method == self.partition.method
                    else len(doc["regions"])}
        part.update(cap=cap, force_regions=self.force_regions)
        plan = planning.build_plan(
            doc["regions"], pixels, iterations=self.iterations, rounds=rounds, pairs=pairs,
            refine_iterations=self.refine_config.refine_iterations, refine=self.refine,
            max_gaussians=model.max_gaussians, done=done, pairs_done=pairs_done,
            device="cuda" if gpus else "cpu", parallel=parallel, regions_per_gpu=per_gpu,
            cache_images=str(datamanager.cache_images), partition=part)
        gpu, source = self._gpu_memory(bool(gpus), local_gpus)
        refusal = None
        if gpu is None:
            plan["check"] = f"skipped: {source} (set --gpu-memory-gib to check)"
        else:
            plan["gpu"] = {"bytes": int(gpu), "gib": round(gpu / 2**30, 2), "source": source}
            try:
                planning.check_fits(plan, gpu)
                todo = [r["gpu_gib"] for r in plan["regions"] if r["state"] == "todo"]
                plan["check"] = (f"fits: largest region to train ~{max(todo):.2f} GiB of {gpu / 2**30:.1f} GiB "
                                 f"({source})" if todo else f"every region is trained ({gpu / 2**30:.1f} GiB GPU)")
            except planning.PlanDoesNotFit as err:
                plan["check"] = f"refused: {err}"
                refusal = str(err)
        if not self.quiet:
            print(planning.plan_table(plan))
        manifest.doc["plan"] = {k: plan[k] for k in ("steps_total", "steps_remaining", "eta_s", "check")}
        if refusal is not None:
            planning.write_plan(out / "plan-refused.json", plan)
            manifest.save()
            raise SystemExit(f"stars-gs train: {refusal}")
        planning.write_plan(out / "plan.json", plan)
        (out / "plan-refused.json").unlink(missing_ok=True)
        manifest.save()
        return plan

    def _ground_sample_distance(self) -> float:
        """The site images' ground sample distance (COLMAP units per pixel), from the cameras and the
        track-filtered SfM points."""
        points, views = io.load_colmap(Path(self.data))
        return ground_sample_distance(io.filter_by_track(points, self.partition.tau_track), views)

    def _gpu_memory(self, cuda: bool, local: bool):
        """(bytes the plan checks a region against, where they come from) -- or (None, why not)."""
        if self.gpu_memory_gib is not None:
            return float(self.gpu_memory_gib) * 2**30, "--gpu-memory-gib"
        if not cuda:
            return None, "no CUDA GPU here"
        if not local:
            return None, "the Ray cluster's GPUs are not visible here"
        info = planning.query_gpu_memory()
        return (float(info[0]), "torch.cuda.mem_get_info, free") if info else (None, "the GPU's memory could not be read")

    def _train_regions(self, jobs: List[RegionJob], manifest: Manifest) -> None:
        todo = []
        for job in jobs:
            rec = manifest.doc["regions"].setdefault(str(job.region_id), {})
            done = job.verified_result() if _same_job(job) else None
            if done is not None:
                _record_done(rec, done)
            else:
                rec.clear()
                rec.update(state="queued", log=str(job.log_path))
                todo.append(job)
        st = manifest.stage("regions")
        st["state"] = "running" if todo else "done"
        manifest.save()
        if not todo:
            return
        executor = make_executor(self.executor, self.ray_address, self.max_parallel)
        for job in todo:
            job.folder.mkdir(parents=True, exist_ok=True)
            job.progress_path.unlink(missing_ok=True)

        def started(job: RegionJob, pid: Optional[int]) -> None:
            manifest.doc["regions"][str(job.region_id)].update(
                state="running" if pid else "submitted", pid=pid, host=hostname(), job=str(job.job_path),
                started=time.strftime("%Y-%m-%dT%H:%M:%S"))
            manifest.save()

        def finished(job: RegionJob, err: Optional[str]) -> None:
            rec = manifest.doc["regions"][str(job.region_id)]
            if err is None:
                _record_done(rec, job.verified_result())
            else:
                rec.update(state="failed", error=err)
                rec.pop("pid", None)
            manifest.save()

        table = RegionTable(jobs, enabled=not self.quiet)
        t0 = time.time()
        with table:
            errors = executor.run(todo, on_poll=table.refresh, on_start=started, on_finish=finished)
            table.refresh()
        failed = []
        for job in todo:
            rec = manifest.doc["regions"][str(job.region_id)]
            err = errors.get(job.region_id, f"region {job.region_id} was not run; log: {job.log_path}")
            if err is None:
                _record_done(rec, job.verified_result())
            else:
                rec.update(state="failed", error=err)
                rec.pop("pid", None)
                failed.append(err)
        st.update(state="failed" if failed else "done", seconds=round(time.time() - t0, 2))
        manifest.save()
        if failed:
            raise SystemExit("stars-gs train: " + "; ".join(failed) +
                             " -- fix the cause and rerun the same command (finished regions are kept)")

    def _refine(self, out: Path, part_dir: Path, jobs: List[RegionJob], manifest: Manifest) -> List[Path]:
        return refine_all(out, part_dir, jobs, self.refine_config, manifest, quiet=self.quiet)

    def _merge_stage(self, out: Path, manifest: Manifest) -> Stage:
        """Merge the regions (with the refinement's band updates): keyed by the region checkpoints'
        and the pair files' contents."""

        def key(results) -> str:
            updates = results.get("refine") or []
            region = region_results(results["plan"])
            parts = ["merge-v2", [region[r]["checkpoint_sha256"] for r in sorted(region)],
                     [[u.name, file_sha256(u)] for u in updates]]
            if self.merge != "nearest-point":  # the default's key is unchanged: earlier runs resume as they were
                parts.append({"rule": self.merge, "band_radius_factor": self.refine_config.band_radius_factor})
            return config_key(parts)

        return Stage("merge", lambda r: merge_all(out, out / "partitions", r["plan"], r.get("refine") or [],
                                                  rule=self.merge,
                                                  band_radius_factor=self.refine_config.band_radius_factor),
                     key=key, ok=_merged_ok)

    @staticmethod
    def _record_merge(merged: dict, manifest: Manifest) -> Path:
        """Per pair, the band Gaussians each region kept, into run.json; the merged run's config.yml."""
        for name, rec in (merged.get("pairs") or {}).items():
            manifest.doc["pairs"].setdefault(name, {})["merge"] = rec
        manifest.save()
        return Path(merged["config"])

    def _mesh_stage(self, out: Path, merged, manifest: Manifest) -> Stage:
        """Mesh the merged run (`merged(results)`: its config.yml) at the --tsdf options, the voxel
        from the images' ground sample distance unless given; keyed by the merged checkpoint."""

        def no_open3d(results) -> Optional[str]:
            if importlib.util.find_spec("open3d") is not None:
                return None
            print("mesh skipped: open3d is not installed (pip install open3d, then rerun to add mesh.ply)")
            return "open3d is not installed"

        def run(results):
            params = TSDFParams(**vars(self.tsdf))
            if params.voxel_size <= 0:
                gsd = self._ground_sample_distance()
                params.voxel_size = gsd_voxel(gsd)
                print(f"mesh: voxel {params.voxel_size:.3g} = {VOXEL_GSD:g} x the images' ground sample distance "
                      f"({gsd:.3g} per pixel); --voxel-size overrides it")
            info = extract_mesh(merged(results), out / "mesh.ply", params)
            print(f"mesh: {out / 'mesh.ply'}  ({info['triangles']:,} triangles)  picture: {info['preview']}")
            return {"path": str(out / "mesh.ply"), "triangles": info["triangles"], "voxel": params.voxel_size,
                    "picture": info["preview"]}

        def key(results) -> str:
            merge = manifest.stage("merge").get("result") or {}
            return config_key(["mesh-v3", merge.get("checkpoint_sha256"), asdict(self.tsdf)])

        return Stage("mesh", run, key=key, skip=no_open3d, ok=lambda res: bool(res) and Path(res["path"]).exists())

    def _mesh(self, out: Path, merged: Path, manifest: Manifest) -> None:
        """The mesh stage alone, of the merged run `merged`."""
        run_stages([self._mesh_stage(out, lambda results: merged, manifest)], manifest)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as an interrupt (the region processes are stopped, run.json marked)."""


class _sigterm_as_interrupt:
    """Context manager: SIGTERM raises Terminated in the main thread (elsewhere: no change).

    Native libraries may install their own SIGTERM handler when imported (pycolmap's glog prints a
    stack trace and dies): pycolmap is imported first, and `rearm()` (called before each stage)
    puts ours back."""

    active = False

    def __enter__(self):
        self.previous = None
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGTERM, self._raise)
            type(self).active = True
        return self

    @staticmethod
    def _raise(signum, frame):
        raise Terminated()

    @classmethod
    def rearm(cls) -> None:
        if cls.active and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, cls._raise)

    def __exit__(self, *exc):
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
            type(self).active = False
        return False


def _mark_running(manifest: Manifest, state: str) -> None:
    """After an interrupt or an error: what was running gets `state` (queued regions stay "queued")."""
    groups = [manifest.doc["stages"].values(), manifest.doc["regions"].values(), manifest.doc["pairs"].values()]
    for group in groups:
        for rec in group:
            if rec.get("state") in ("running", "submitted"):
                rec["state"] = state
                rec.pop("pid", None)
    manifest.save()


def _stop_orphans(manifest: Manifest) -> None:
    """Stop region processes an earlier run left behind (a region's recorded PID, on this host, is
    alive and still running that region's job): a warning per process, then SIGTERM/SIGKILL."""
    for rid, rec in manifest.doc["regions"].items():
        pid, job = rec.get("pid"), rec.get("job")
        if not pid or rec.get("host") != hostname() or not job:
            continue
        if pid_alive(int(pid)) and job in cmdline(int(pid)):
            print(f"warning: region {rid}: stopping training process {pid} left running by an earlier run "
                  f"({job})", file=sys.stderr)
            stop(int(pid))
        rec.pop("pid", None)
        if rec.get("state") in ("running", "submitted"):
            rec["state"] = "interrupted"


def _same_job(job: RegionJob) -> bool:
    """Whether the job's folder holds this very job (job.json equal; unreadable: no)."""
    try:
        return job.job_path.exists() and json.loads(job.job_path.read_text()) == asdict(job)
    except (OSError, ValueError):
        return False


def _partition_ok(doc: dict, part_dir: Path, fp) -> bool:
    """Whether a partition on disk is for these inputs and has every mask it lists."""
    if doc.get("fingerprint") != fp:
        return False
    return all((part_dir / m).exists() for r in doc["regions"] for m in r.get("masks", {}).values())


def _merged_ok(result) -> bool:
    """Whether the merged run a merge result names is still there, checkpoint unchanged."""
    if not result or "checkpoint" not in result or not Path(result["config"]).exists():
        return False
    ckpt = Path(result["checkpoint"])
    return ckpt.exists() and file_stamp(ckpt) == result.get("checkpoint_stamp")


def _record_done(rec: dict, done: dict) -> None:
    """A finished region's manifest entry, from its done.json."""
    for k in ("pid", "error"):
        rec.pop(k, None)
    rec.update(state="done", checkpoint_sha256=done.get("checkpoint_sha256"),
               **{k: done[k] for k in ("seconds", "psnr", "gaussians", "config")})


def _view_sizes(part_dir: Path, doc: dict, data: Path) -> Dict[str, tuple]:
    """View name -> (width, height) at full resolution for every region view: read from the header of
    its hull mask (written at the camera's size), else from the COLMAP model."""
    sizes: Dict[str, tuple] = {}
    missing = False
    for region in doc["regions"]:
        masks = region.get("masks", {})
        for name in region.get("views", []):
            if name in sizes:
                continue
            path = part_dir / masks[name] if name in masks else None
            if path is None or not path.exists():
                missing = True
                continue
            with Image.open(path) as im:
                sizes[name] = tuple(int(v) for v in im.size)
    if missing:
        _, views = io.load_colmap(data)
        for name, w, h in zip(views.names, views.width.tolist(), views.height.tolist()):
            sizes.setdefault(name, (int(w), int(h)))
    return sizes


def _downscale(data: Path, dataparser, max_side: int) -> int:
    """The training images' downscale factor, as the dataparser (its config) picks it: the configured
    downscale_factor, else the finest images_N copy when the images folder is missing, else
    nerfstudio's automatic power of 2 (longest side <= 1600)."""
    configured = dataparser.downscale_factor
    if configured is None:
        img_dir = data / str(dataparser.images_path)
        if not img_dir.is_dir():
            suffixes = (p.name[len(img_dir.name) + 1:] for p in img_dir.parent.glob(f"{img_dir.name}_*") if p.is_dir())
            factors = sorted(int(v) for v in suffixes if v.isdigit() and int(v) > 1)
            configured = factors[0] if factors else None
    return planning.downscale_factor(max_side, None if configured is None else int(configured))
