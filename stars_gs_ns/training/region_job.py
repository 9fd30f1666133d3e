"""Train one partition region in its own process: `python -m stars_gs_ns.training.region_job JOB.json`.

A job is a small JSON document (:class:`RegionJob`), so that any executor (a local subprocess, a
Ray task on another machine with the same shared storage) can run it. The job folder receives
`progress.json` (step, PSNR, ETA; rewritten atomically every ~1 % of the steps), the nerfstudio run
under `train/`, and last `done.json`: it is written only after the final checkpoint is on disk, so
its presence is what marks a region finished. done.json also holds the checkpoint's content
fingerprint (sha256, with the size and mtime it had), the key of every later stage that reads the
checkpoint: a checkpoint replaced after training is re-hashed and its refinement and merge redone.

Started by an executor (which sets $STARS_GS_PARENT_PID), the process exits when its parent dies,
so a killed orchestrator leaves no region training on. The watch is armed before torch and
nerfstudio are imported (~10 s on a 2-core machine, more under load): armed after them, a process
whose orchestrator died meanwhile lived on for that long.
"""

from __future__ import annotations

from stars_gs_ns.utils.processes import die_with_parent

if __name__ == "__main__":
    die_with_parent()

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, Optional

import torch

from stars_gs_ns.model.schedule import run_schedule
from stars_gs_ns.training.ablations import ablation
from stars_gs_ns.training.launch import build_config, with_options, with_parts
from stars_gs_ns.utils.atomic import atomic_write_text
from stars_gs_ns.utils.checkpoints import load_checkpoint
from stars_gs_ns.utils.fingerprint import file_sha256, file_stamp


@dataclass
class RegionJob:
    data: str
    """Scene folder (images + COLMAP model)."""
    partition_dir: str
    region_id: int
    out_dir: str
    """This region's folder; everything the job writes goes under it."""
    iterations: int
    extra: Dict[str, Any] = field(default_factory=dict)
    """The user's dotted TrainerConfig options (`stars-gs train --extra`, as `ns-train` flags without
    `--`), applied on top of the model's schedule."""
    rasterizer: str = "auto"
    tag: str = ""
    """Hash of the inputs not named above (the partition's fingerprint): a new tag retrains."""
    model: str = "stars-gs"
    """The region model: stars-gs or stars-gs-<ablation>, at its schedule for `iterations` steps."""
    tau_track: Optional[int] = None
    """The dataparser's track-length threshold of the seed points (None: its default)."""
    max_gaussians: Optional[int] = None
    """The model's Gaussian budget (None: none, or what `extra` sets)."""

    @property
    def folder(self) -> Path:
        return Path(self.out_dir)

    @property
    def progress_path(self) -> Path:
        return self.folder / "progress.json"

    @property
    def done_path(self) -> Path:
        return self.folder / "done.json"

    @property
    def log_path(self) -> Path:
        return self.folder / "train.log"

    @property
    def job_path(self) -> Path:
        return self.folder / "job.json"

    def write(self) -> Path:
        atomic_write_text(self.job_path, json.dumps(asdict(self), indent=1))
        return self.job_path

    @classmethod
    def read(cls, path: Path) -> "RegionJob":
        return cls(**json.loads(Path(path).read_text()))

    def retrain_hint(self, path: Path) -> str:
        return f"delete {path} to retrain region {self.region_id}"

    def result(self) -> Optional[Dict[str, Any]]:
        """done.json of a finished job whose checkpoint and config still exist, else None; an
        unreadable done.json is a one-line ValueError saying to delete it."""
        if not self.done_path.exists():
            return None
        try:
            done = json.loads(self.done_path.read_text())
            paths = [Path(done["checkpoint"]), Path(done["config"])]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"region {self.region_id}: {self.done_path} is unreadable ({type(err).__name__}: "
                             f"{str(err)[:120]}); {self.retrain_hint(self.done_path)}") from None
        return done if all(p.exists() for p in paths) else None

    def verified_result(self) -> Optional[Dict[str, Any]]:
        """`result()` whose "checkpoint_sha256" matches the checkpoint on disk: hashed again (and
        done.json rewritten) only when its size or mtime differ from those recorded; a changed
        checkpoint must still load safely (else a one-line ValueError saying to delete it)."""
        done = self.result()
        if done is None:
            return None
        ckpt = Path(done["checkpoint"])
        stamp = file_stamp(ckpt)
        if done.get("checkpoint_sha256") and done.get("checkpoint_stamp") == stamp:
            return done
        sha = file_sha256(ckpt)
        if done.get("checkpoint_sha256") not in (None, sha):
            state = load_checkpoint(ckpt, self.retrain_hint(ckpt))
            means = state["pipeline"].get("_model.gauss_params.means")
            if means is None:
                raise ValueError(f"region {self.region_id}: {ckpt} holds no Gaussians; {self.retrain_hint(ckpt)}")
            print(f"warning: region {self.region_id}: {ckpt} changed since training (sha256 differs); "
                  "its refinement, merge and mesh are redone", file=sys.stderr)
            done["gaussians"] = int(means.shape[0])
        done.update(checkpoint_sha256=sha, checkpoint_stamp=stamp)
        atomic_write_text(self.done_path, json.dumps(done, indent=1))
        return done


def region_config(job: RegionJob):
    """The TrainerConfig of a region job: the region's model at its schedule, the partition's
    region as the datamanager's, then the user's options (`extra`) and the budget on top."""
    config = build_config(Path(job.data), job.folder / "train", job.iterations, job.rasterizer,
                          experiment_name=f"region_{job.region_id:03d}")
    dm = config.pipeline.datamanager
    dataparser = dm.dataparser if job.tau_track is None else replace(dm.dataparser, tau_track=job.tau_track)
    dm = replace(dm, partition_file=Path(job.partition_dir), region_id=int(job.region_id), dataparser=dataparser)
    model = ablation(job.model)(run_schedule(config.pipeline.model, job.iterations))
    config = with_options(with_parts(config, model=model, datamanager=dm), job.extra)
    if job.max_gaussians is not None:
        config = with_parts(config, model=replace(config.pipeline.model, max_gaussians=int(job.max_gaussians)))
    config.timestamp = "run"
    return config


def train_region(job: RegionJob) -> Dict[str, Any]:
    """Train the region (from scratch: a half-finished earlier attempt is discarded) and write
    done.json; returns its content."""
    job.done_path.unlink(missing_ok=True)
    shutil.rmtree(job.folder / "train", ignore_errors=True)
    config = region_config(job)
    config.save_config()
    # nerfstudio's method registry (loaded by this module) imports every installed method: seconds, so only here
    from nerfstudio.scripts.train import _set_random_seed

    _set_random_seed(config.machine.seed)
    t0 = time.time()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    _report_progress(trainer, job, t0)
    trainer.train()
    trainer.pipeline.eval()
    metrics = trainer.pipeline.get_average_eval_image_metrics(step=job.iterations)
    ckpts = sorted((config.get_checkpoint_dir()).glob("step-*.ckpt"))
    if not ckpts:
        raise RuntimeError(f"training of region {job.region_id} wrote no checkpoint in {config.get_checkpoint_dir()}")
    done = {
        "region_id": job.region_id,
        "config": str(config.get_base_dir() / "config.yml"),
        "checkpoint": str(ckpts[-1]),
        "seconds": round(time.time() - t0, 2),
        "gaussians": int(trainer.pipeline.model.num_points),
        "psnr": float(metrics["psnr"]),
        "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu",
        "peak_gpu_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2) if torch.cuda.is_available() else None,
        "checkpoint_stamp": file_stamp(ckpts[-1]),
        "checkpoint_sha256": file_sha256(ckpts[-1]),
    }
    atomic_write_text(job.done_path, json.dumps(done, indent=1))
    return done


def _report_progress(trainer, job: RegionJob, t0: float) -> None:
    """Wrap Trainer.train_iteration to rewrite progress.json every ~1 % of the steps."""
    inner = trainer.train_iteration
    every = max(1, job.iterations // 100)

    def step(i):
        out = inner(i)
        if i % every == 0 or i == job.iterations - 1:
            psnr = out[2].get("psnr") if len(out) > 2 and isinstance(out[2], dict) else None
            elapsed = time.time() - t0
            done = i + 1
            atomic_write_text(job.progress_path, json.dumps({
                "step": done, "total": job.iterations, "elapsed_s": round(elapsed, 1),
                "eta_s": round(elapsed / done * (job.iterations - done), 1),
                "psnr": None if psnr is None else round(float(psnr), 2),
                "gaussians": int(trainer.pipeline.model.num_points),
            }))
        return out

    trainer.train_iteration = step


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m stars_gs_ns.training.region_job JOB.json", file=sys.stderr)
        return 2
    done = train_region(RegionJob.read(Path(argv[0])))
    print(json.dumps(done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
