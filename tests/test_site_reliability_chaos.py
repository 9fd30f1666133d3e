"""Chaos test of `stars-gs train`: SIGKILL the orchestrator at random points of a tiny
two-region run -- its whole process group (as a closed terminal or an OOM killer of the group
would) or the orchestrator alone (its region process must then exit by itself) -- rerun the same
command, and check that the rerun finishes with the same merged model as an uninterrupted run and
that no process of the run is left.

Determinism: on CPU, training is bit-reproducible across processes with one thread per process
(OMP_NUM_THREADS=1, as every run here uses; with 2 threads the gradient sums change order and
checkpoints differ by ~1e-10). So the resumed run's region checkpoints (sha256) and merged
Gaussians (every tensor, torch.equal) must equal the uninterrupted run's exactly: a stage reused
from before the kill and a stage redone after it give the same bits.

Kill points are stratified over the run's stages (one case per stage: region 0's training, region
1's, the refinement), each at a seeded random delay after the stage starts (printed). The runs go
in two lanes side by side (one per CPU core): about 2.5 minutes in all.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List

import pytest
import torch

from test_site_reliability import _cli_args

CASES = [(0, "group", "region 0", 4.0), (1, "orchestrator", "region 1", 4.0), (2, "group", "refine", 2.0)]
"""(seed, what is killed, the stage during which, the most seconds after the stage starts)."""


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _run_to_end(scene: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(_cli_args(scene, out), capture_output=True, text=True, env=_env(), timeout=300)


def _processes_of(out: Path) -> List[int]:
    """PIDs (other than ours) whose command line names the run folder."""
    import psutil

    found = []
    for proc in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if proc.info["status"] == psutil.STATUS_ZOMBIE or proc.info["pid"] == os.getpid():
                continue
            if any(str(out) in arg for arg in proc.info["cmdline"] or []):
                found.append(proc.info["pid"])
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return found


def _no_processes_left(out: Path, timeout: float = 15.0) -> List[int]:
    deadline = time.time() + timeout
    left = _processes_of(out)
    while left and time.time() < deadline:
        time.sleep(0.2)
        left = _processes_of(out)
    return left


def _running(out: Path) -> List[str]:
    """The stages and regions that run.json says are running."""
    try:
        doc = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return []
    names = [f"region {r}" for r, v in doc["regions"].items() if v.get("state") == "running"]
    return names + [n for n, st in doc["stages"].items() if st.get("state") == "running" and n != "regions"]


def _stage_at(out: Path) -> str:
    """Where the run was, from its run.json (which is never half-written)."""
    try:
        doc = json.loads((out / "run.json").read_text())
    except FileNotFoundError:
        return "startup"
    running = [f"region {r}" for r, v in doc["regions"].items() if v.get("state") == "running"]
    running += [name for name, st in doc["stages"].items() if st.get("state") == "running" and name != "regions"]
    return ", ".join(running) or "between stages"


def _merged_state(out: Path) -> dict:
    ckpt = next((out / "merged/stars-gs/final/nerfstudio_models").glob("step-*.ckpt"))
    return torch.load(ckpt, map_location="cpu", weights_only=True)["pipeline"]


def _region_shas(out: Path) -> dict:
    done = (out / "regions").glob("*/done.json")
    return {p.parent.name: json.loads(p.read_text())["checkpoint_sha256"] for p in done}


def _chaos_case(scene: Path, root: Path, seed: int, target: str, stage: str, max_delay: float) -> dict:
    """Start, kill at the seed's time, check nothing is left, rerun; returns what happened."""
    out = root / f"case_{seed}_{target}"
    proc = subprocess.Popen(_cli_args(scene, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=_env())
    t0 = time.time()
    while stage not in _running(out) and proc.poll() is None:
        time.sleep(0.02)
    delay = random.Random(seed).uniform(0.0, max_delay)
    deadline = time.time() + delay
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    at = time.time() - t0
    stage = _stage_at(out) if proc.poll() is None else "after the end"
    if proc.poll() is None:
        if target == "group":
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    report = {"seed": seed, "target": target, "kill_s": round(at, 1), "delay_s": round(delay, 2), "stage": stage,
              "out": out,
              "left_after_kill": _no_processes_left(out)}
    if (out / "run.json").exists():
        json.loads((out / "run.json").read_text())  # never half-written
    rerun = _run_to_end(scene, out)
    report.update(rc=rerun.returncode, stderr=rerun.stderr[-1500:], left_after_rerun=_no_processes_left(out, 5.0))
    return report


@pytest.fixture(scope="module")
def aerial(tmp_path_factory) -> Path:
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0)


def test_killed_runs_resume_to_the_same_merged_model_with_no_process_left(aerial, tmp_path):
    reference = tmp_path / "reference"
    with ThreadPoolExecutor(max_workers=2) as pool:
        ref = pool.submit(_run_to_end, aerial, reference)
        cases = [pool.submit(_chaos_case, aerial, tmp_path, *case) for case in CASES]
        ref = ref.result()
        reports = [c.result() for c in cases]
    assert ref.returncode == 0, ref.stderr[-2000:]
    want, want_shas = _merged_state(reference), _region_shas(reference)
    for rep in reports:
        label = (f"seed {rep['seed']}: {rep['target']} killed at {rep['kill_s']} s ({rep['delay_s']} s into the "
                 f"stage), during {rep['stage']}")
        print(label)
        assert rep["left_after_kill"] == [], f"{label}: processes left after the kill: {rep['left_after_kill']}"
        assert rep["rc"] == 0, f"{label}: rerun failed: {rep['stderr']}"
        assert rep["left_after_rerun"] == [], f"{label}: processes left after the rerun"
        assert _region_shas(rep["out"]) == want_shas, label
        got = _merged_state(rep["out"])
        assert set(got) == set(want), label
        for key in want:
            assert torch.equal(got[key], want[key]), f"{label}: merged {key} differs"
