"""`stars-gs train --data DIR`: partition -> regions -> boundary refinement -> merge -> mesh.

One output folder holds everything and a manifest, `run.json` (stages, region and pair states,
timings, config hashes), rewritten atomically after every state change. Rerunning the same command
continues: a stage or region is redone only if its inputs' hashes changed or it never finished (a
region is finished when its `done.json` exists, which is written after its checkpoint). A failed
region is reported with its log; the other regions still train, and the run stops before the
refinement with a non-zero exit.

Layout of OUTPUT_DIR:
    run.json                 manifest
    partitions/              `stars-gs partition` output (recomputed when the model or options change)
    regions/region_NNN/      job.json, progress.json, train.log, train/ (nerfstudio run), done.json
    refine/pair_A_B.pt       band updates of the pair (A's and B's refined band Gaussians)
    merged/stars-gs/final/   the merged run: config.yml + nerfstudio_models/
    mesh.ply                 the surface (when open3d is installed)
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional

import tyro
from typing_extensions import Annotated

from stars_gs_ns.export.tsdf import TSDFParams
from stars_gs_ns.partition.pipeline import PartitionConfig
from stars_gs_ns.regions.refine import RefineConfig
from stars_gs_ns.regions.train import RegionJob
from stars_gs_ns.utils.atomic import atomic_write_text

SCHEMA = "stars-gs-run"


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Manifest:
    """run.json: read once, mutated in memory, written atomically on every save()."""

    def __init__(self, path: Path, data: Path):
        self.path = path
        self.doc = json.loads(path.read_text()) if path.exists() else {}
        if self.doc and self.doc.get("schema") != SCHEMA:
            raise ValueError(f"{path} is not a stars-gs run manifest; choose another --output-dir")
        self.doc.setdefault("schema", SCHEMA)
        self.doc.setdefault("version", 1)
        self.doc["data"] = str(data)
        for key in ("stages", "regions", "pairs"):
            self.doc.setdefault(key, {})

    def stage(self, name: str) -> dict:
        return self.doc["stages"].setdefault(name, {"state": "pending"})

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.doc, indent=1))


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
    """Training iterations per region (schedules of issues D/E are scaled to it)."""
    model: str = "stars-gs"
    """Region model: stars-gs or a named ablation (stars-gs-no-neighbourhood, -depth-normal, -no-surface,
    -uniform-surface, -skeleton)."""
    refine: bool = True
    """Boundary refinement of each adjacent region pair (--no-refine: merge straight away)."""
    refine_config: Annotated[RefineConfig, tyro.conf.arg(name="")] = field(default_factory=RefineConfig)
    mesh: bool = True
    """Extract mesh.ply from the merged model (needs open3d)."""
    tsdf: Annotated[TSDFParams, tyro.conf.arg(name="")] = field(default_factory=lambda: TSDFParams(voxel_size=0.0))
    """voxel-size 0: 1/400 of the SfM points' extent."""
    executor: Literal["local", "ray"] = "local"
    ray_address: Optional[str] = None
    """Ray cluster to join ("auto": the running one); default starts a local Ray instance."""
    max_parallel: Optional[int] = None
    """Regions at once (local: default one per visible GPU, more share the GPUs round-robin, 1 on CPU;
    ray: CPUs of a local instance)."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    extra: Dict[str, str] = field(default_factory=dict)
    """Further dotted overrides of the region TrainerConfig, e.g. pipeline.model.sh_degree=1."""
    quiet: bool = False
    """No live table (logs only)."""

    # ------------------------------------------------------------------ entry
    def main(self) -> Path:
        out = Path(self.output_dir or Path(self.data) / "stars_gs_run")
        out.mkdir(parents=True, exist_ok=True)
        manifest = Manifest(out / "run.json", self.data)
        t_all = time.time()
        part_dir = self._partition(out, manifest)
        jobs = self._region_jobs(out, part_dir)
        self._train_regions(jobs, manifest)
        updates = self._refine(out, part_dir, jobs, manifest) if self.refine else []
        merged = self._merge(out, part_dir, jobs, updates, manifest)
        if self.mesh:
            self._mesh(out, merged, manifest)
        manifest.doc["seconds_total_this_call"] = round(time.time() - t_all, 1)
        manifest.save()
        print(f"\nmerged run: {merged}\n  viewer: ns-viewer --load-config {merged}")
        return merged

    # ------------------------------------------------------------------ stages
    def _run_stage(self, manifest: Manifest, name: str, key: str, fn):
        st = manifest.stage(name)
        if st.get("state") == "done" and st.get("key") == key:
            return st.get("result")
        st.update(state="running", key=key, started=time.strftime("%Y-%m-%dT%H:%M:%S"))
        manifest.save()
        t0 = time.time()
        result = fn()
        st.update(state="done", seconds=round(time.time() - t0, 2), result=result)
        manifest.save()
        return result

    def _partition(self, out: Path, manifest: Manifest) -> Path:
        from stars_gs_ns.partition import io
        from stars_gs_ns.partition.pipeline import compute_partition, fingerprint, load_partition, write_partition

        part_dir = out / "partitions"
        fp = fingerprint(io.find_model_dir(self.data), self.partition)
        current = part_dir / "partitions.json"
        if current.exists() and load_partition(part_dir).get("fingerprint") == fp:
            st = manifest.stage("partition")
            if st.get("state") != "done":
                st.update(state="done", key=_hash(fp), result=str(part_dir))
                manifest.save()
            return part_dir

        def run():
            result = compute_partition(self.data, self.partition, progress=not self.quiet)
            write_partition(result, self.data, self.partition, part_dir, progress=not self.quiet)
            return str(part_dir)

        manifest.stage("partition")["state"] = "pending"  # force: the inputs changed
        self._run_stage(manifest, "partition", _hash(fp), run)
        return part_dir

    def _region_extra(self) -> Dict[str, object]:
        from stars_gs_ns.cli import neighbourhood_schedule, short_schedule
        from stars_gs_ns.training.ablations import method_overrides

        extra: Dict[str, object] = {**short_schedule(self.iterations), **neighbourhood_schedule(self.iterations),
                                    **method_overrides(self.model)}
        extra["pipeline.datamanager.dataparser.tau_track"] = self.partition.tau_track
        extra.update({k: _parse_value(v) for k, v in self.extra.items()})
        return extra

    def _region_jobs(self, out: Path, part_dir: Path) -> List[RegionJob]:
        from stars_gs_ns.partition.pipeline import load_partition

        doc = load_partition(part_dir)
        extra = self._region_extra()
        tag = _hash(doc["fingerprint"])  # a changed partition retrains every region
        return [RegionJob(data=str(self.data), partition_dir=str(part_dir), region_id=int(r["id"]),
                          out_dir=str(out / "regions" / f"region_{int(r['id']):03d}"), iterations=self.iterations,
                          extra=extra, rasterizer=self.rasterizer, tag=tag) for r in doc["regions"]]

    def _train_regions(self, jobs: List[RegionJob], manifest: Manifest) -> None:
        from stars_gs_ns.orchestrate.executors import make_executor
        from stars_gs_ns.orchestrate.progress import RegionTable

        todo = []
        for job in jobs:
            rec = manifest.doc["regions"].setdefault(str(job.region_id), {})
            same = job.job_path.exists() and json.loads(job.job_path.read_text()) == asdict(job)
            done = job.result() if same else None
            if done is not None:
                _record_done(rec, done)
            else:
                rec.update(state="pending", log=str(job.log_path))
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
            manifest.doc["regions"][str(job.region_id)]["state"] = "running"
        manifest.save()
        table = RegionTable(jobs, enabled=not self.quiet)
        t0 = time.time()
        with table:
            errors = executor.run(todo, on_poll=table.refresh)
            table.refresh()
        failed = []
        for job in todo:
            rec = manifest.doc["regions"][str(job.region_id)]
            err = errors.get(job.region_id, f"region {job.region_id} was not run; log: {job.log_path}")
            if err is None:
                _record_done(rec, job.result())
            else:
                rec.update(state="failed", error=err)
                failed.append(err)
        st.update(state="failed" if failed else "done", seconds=round(time.time() - t0, 2))
        manifest.save()
        if failed:
            raise SystemExit("stars-gs train: " + "; ".join(failed) +
                             " -- fix the cause and rerun the same command (finished regions are kept)")

    def _refine(self, out: Path, part_dir: Path, jobs: List[RegionJob], manifest: Manifest) -> List[Path]:
        from stars_gs_ns.orchestrate.refine_stage import refine_all

        return refine_all(out, part_dir, jobs, self.refine_config, manifest, quiet=self.quiet)

    def _merge(self, out: Path, part_dir: Path, jobs: List[RegionJob], updates: List[Path],
               manifest: Manifest) -> Path:
        from stars_gs_ns.orchestrate.refine_stage import merge_all

        key = _hash([[j.result()["checkpoint"] for j in jobs], [str(u) for u in updates],
                     [os.path.getmtime(u) for u in updates]])
        merged = self._run_stage(manifest, "merge", key, lambda: merge_all(out, part_dir, jobs, updates))
        return Path(merged["config"])

    def _mesh(self, out: Path, merged: Path, manifest: Manifest) -> None:
        import importlib.util

        if importlib.util.find_spec("open3d") is None:
            manifest.stage("mesh").update(state="skipped", reason="open3d is not installed")
            manifest.save()
            print("mesh skipped: open3d is not installed (pip install open3d, then rerun to add mesh.ply)")
            return
        from stars_gs_ns.export.mesh import default_voxel, extract_mesh, load_run, sfm_points_colmap

        def run():
            params = TSDFParams(**vars(self.tsdf))
            if params.voxel_size <= 0:
                params.voxel_size = default_voxel(sfm_points_colmap(*load_run(merged)))
            info = extract_mesh(merged, out / "mesh.ply", params)
            print(f"mesh: {out / 'mesh.ply'}  ({info['triangles']:,} triangles)  picture: {info['preview']}")
            return {"path": str(out / "mesh.ply"), "triangles": info["triangles"], "voxel": params.voxel_size,
                    "picture": info["preview"]}

        key = _hash([str(merged), os.path.getmtime(merged), asdict(self.tsdf)])
        self._run_stage(manifest, "mesh", key, run)


def _record_done(rec: dict, done: dict) -> None:
    """A finished region's manifest entry, from its done.json."""
    rec.update(state="done", **{k: done[k] for k in ("seconds", "psnr", "gaussians", "config")})


def _parse_value(text: str):
    """'3' -> 3, '0.5' -> 0.5, 'true' -> True, anything else stays a string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text
