"""Executors run region jobs (`stars_gs_ns.training.region_job.RegionJob`) and report per-region errors.

Every job runs as `python -m stars_gs_ns.training.region_job JOB.json` with its output in the job's log,
so a crash (even a segfault or an out-of-memory kill) fails that region only. A region process
exits when the process that launched it dies ($STARS_GS_PARENT_PID, `utils.processes`), and an
interrupted executor kills the region processes it started. The local executor
keeps one job per visible GPU (`CUDA_VISIBLE_DEVICES` pinned) or `max_parallel` on CPU; the Ray
executor submits one task per region with `num_gpus=1`, so a Ray cluster whose nodes share the
output folder trains regions on all its machines.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch

from stars_gs_ns.training.region_job import RegionJob
from stars_gs_ns.utils.processes import PARENT_ENV

Poll = Callable[[], None]
OnStart = Optional[Callable[[RegionJob, Optional[int]], None]]
"""Called when a job starts, with its process id (None where unknown, e.g. a Ray task)."""
OnFinish = Optional[Callable[[RegionJob, Optional[str]], None]]
"""Called when a job ends, with its error (None: finished)."""


def job_command(job: RegionJob) -> List[str]:
    return [sys.executable, "-m", "stars_gs_ns.training.region_job", str(job.write())]


def job_error(job: RegionJob, rc: int) -> Optional[str]:
    """None when the job finished (done.json + checkpoint), else a one-line reason with the log path."""
    if rc == 0 and job.result() is not None:
        return None
    reason = f"exit code {rc}" if rc != 0 else "no done.json/checkpoint"
    return f"region {job.region_id} failed ({reason}); log: {job.log_path}"


def _launch(job: RegionJob, env: Dict[str, str]) -> subprocess.Popen:
    """Start the job's process (in this process group, so a signal to the group reaches it too),
    watching this process: it exits when we die."""
    job.folder.mkdir(parents=True, exist_ok=True)
    env = {**env, PARENT_ENV: str(os.getpid())}
    log = open(job.log_path, "ab")
    try:
        return subprocess.Popen(job_command(job), stdout=log, stderr=subprocess.STDOUT, env=env)
    finally:
        log.close()  # the child holds its own descriptor


def visible_gpus() -> List[str]:
    """CUDA device ids this process may hand out (respects CUDA_VISIBLE_DEVICES)."""
    try:
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:  # torch without CUDA support
        n = 0
    given = os.environ.get("CUDA_VISIBLE_DEVICES")
    ids = [g for g in given.split(",") if g.strip()] if given else [str(i) for i in range(n)]
    return ids[:n]


class LocalExecutor:
    """Regions as subprocesses on this machine: `max_parallel` at once (default one per GPU, 1 on
    CPU). More than the GPUs share them round-robin: small regions are launch-bound, so two or
    more per GPU raise throughput."""

    def __init__(self, max_parallel: Optional[int] = None, poll_s: float = 1.0):
        self.gpus = visible_gpus()
        self.slots = max_parallel or max(1, len(self.gpus))
        self.poll_s = poll_s

    def run(self, jobs: List[RegionJob], on_poll: Poll = lambda: None, on_start: OnStart = None,
            on_finish: OnFinish = None) -> Dict[int, Optional[str]]:
        pending, running, errors = list(jobs), {}, {}
        free = [self.gpus[i % len(self.gpus)] for i in range(self.slots)] if self.gpus else [None] * self.slots
        try:
            while pending or running:
                while pending and free:
                    job, gpu = pending.pop(0), free.pop(0)
                    env = dict(os.environ)
                    if gpu is not None:
                        env["CUDA_VISIBLE_DEVICES"] = gpu
                    else:  # CPU jobs side by side: share the cores instead of oversubscribing them
                        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // self.slots)))
                    running[job.region_id] = (job, _launch(job, env), gpu)
                    if on_start is not None:
                        on_start(job, getattr(running[job.region_id][1], "pid", None))
                for rid, (job, proc, gpu) in list(running.items()):
                    rc = proc.poll()
                    if rc is not None:
                        errors[rid] = job_error(job, rc)
                        free.append(gpu)
                        del running[rid]
                        if on_finish is not None:
                            on_finish(job, errors[rid])
                on_poll()
                if running:
                    time.sleep(self.poll_s)
        finally:
            for _, proc, _ in running.values():  # interrupted: leave no orphan training behind
                proc.kill()
            for _, proc, _ in running.values():
                if hasattr(proc, "wait"):
                    proc.wait()
        return errors


def _ray_job(job_json: str) -> int:
    """Ray task body: the same subprocess as the local executor, log on the shared storage."""
    job = RegionJob(**json.loads(job_json))
    env = dict(os.environ)
    proc = _launch(job, env)
    return proc.wait()


class RayExecutor:
    """One Ray task per region (`num_gpus` each; 0 on CPU-only clusters). `address=None` starts a
    local Ray instance (with `num_cpus` CPUs when given); "auto" joins the running cluster."""

    def __init__(self, address: Optional[str] = None, num_gpus: Optional[float] = None,
                 num_cpus: Optional[int] = None, poll_s: float = 1.0):
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--executor ray needs Ray: pip install 'stars-gs-ns[distributed]' (or pip install ray)") \
                from None
        self.address, self.num_cpus, self.poll_s = address, num_cpus, poll_s
        self.num_gpus = num_gpus if num_gpus is not None else (1.0 if visible_gpus() else 0.0)

    def run(self, jobs: List[RegionJob], on_poll: Poll = lambda: None, on_start: OnStart = None,
            on_finish: OnFinish = None) -> Dict[int, Optional[str]]:
        import ray

        started = not ray.is_initialized()
        if started:
            kwargs = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
            if self.address is None:
                kwargs["num_cpus"] = self.num_cpus
                # the package must import in the workers: ship this checkout's parent on PYTHONPATH
                root = str(Path(__file__).resolve().parents[2])
                kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": os.pathsep.join(
                    p for p in (root, os.environ.get("PYTHONPATH")) if p)}}
            ray.init(address=self.address, **kwargs)
        task = ray.remote(num_gpus=self.num_gpus, num_cpus=1, max_retries=0)(_ray_job)
        errors: Dict[int, Optional[str]] = {}
        try:
            for job in jobs:
                job.folder.mkdir(parents=True, exist_ok=True)
                job.write()
            refs = {task.remote(json.dumps(asdict(job))): job for job in jobs}
            for job in jobs if on_start is not None else []:
                on_start(job, None)
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=self.poll_s)
                for ref in ready:
                    job = refs.pop(ref)
                    try:
                        rc = ray.get(ref)
                    except Exception as err:  # the task itself died (node lost, worker crash)
                        last = (str(err).strip().splitlines() or [""])[-1][:200]
                        errors[job.region_id] = f"region {job.region_id} failed (Ray: {type(err).__name__}: {last}); " \
                                                f"log: {job.log_path}"
                    else:
                        errors[job.region_id] = job_error(job, rc)
                    if on_finish is not None:
                        on_finish(job, errors[job.region_id])
                on_poll()
        finally:
            if started:
                ray.shutdown()
        return errors


def make_executor(kind: str, ray_address: Optional[str] = None, max_parallel: Optional[int] = None):
    if kind == "local":
        return LocalExecutor(max_parallel=max_parallel)
    if kind == "ray":
        return RayExecutor(address=ray_address, num_cpus=max_parallel)
    raise ValueError(f"unknown executor {kind!r}; choose local or ray")
