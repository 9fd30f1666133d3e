"""Reliability of `stars-gs train` on the tiny two-region aerial scene (CPU).

Content keys (a deleted or replaced checkpoint redoes what follows; deleted outputs are rebuilt),
the output-folder lock, safe loading (no pickle runs code), Ctrl-C / SIGTERM / SIGKILL of the
orchestrator, orphans, corrupt inputs and the small-site rule.

The tests of the `site` fixture change its run and rerun it; each leaves it finished again.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from stars_gs_ns.site.command import Train
from stars_gs_ns.partition.compute import PartitionConfig
from stars_gs_ns.refine.boundary import RefineConfig

ITERS, REFINE_ITERS = 30, 10
PAIR = Path("refine") / "pair_000_001.pt"


def _train(scene: Path, out: Path, **kw) -> Train:
    options = dict(partition=PartitionConfig(method="grid", grid=(2, 1)), iterations=ITERS,
                   refine_config=RefineConfig(refine_iterations=REFINE_ITERS), mesh=False, quiet=True,
                   force_regions=True)
    return Train(data=scene, output_dir=out, **{**options, **kw})


def _cli_args(scene: Path, out: Path, *extra: str):
    return [sys.executable, "-m", "stars_gs_ns.cli", "train", "--data", str(scene), "--output-dir", str(out),
            "--method", "grid", "--grid", "2", "1", "--iterations", str(ITERS), "--refine-iterations",
            str(REFINE_ITERS), "--no-mesh", "--quiet", "--force-regions", *extra]


def _manifest(out: Path) -> dict:
    return json.loads((out / "run.json").read_text())


def _done(out: Path, rid: int) -> dict:
    return json.loads((out / "regions" / f"region_{rid:03d}" / "done.json").read_text())


def _pair(out: Path) -> dict:
    return torch.load(out / PAIR, map_location="cpu", weights_only=True)


def _stamp(path: Path) -> int:
    return path.stat().st_mtime_ns


@pytest.fixture(scope="module")
def aerial(tmp_path_factory) -> Path:
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0)


@pytest.fixture(scope="module")
def site(aerial, tmp_path_factory) -> Path:
    """A finished run with the mesh (the tests below change it and rerun it)."""
    out = tmp_path_factory.mktemp("site") / "out"
    _train(aerial, out, mesh=True).main()
    return out


# ---------------------------------------------------------------- 1. no stale or wrong merges
def test_deleted_mesh_is_rebuilt(site, aerial):
    """Before: a missing mesh.ply stayed missing (the mesh stage was 'done', exit 0)."""
    (site / "mesh.ply").unlink()
    _train(aerial, site, mesh=True).main()
    assert (site / "mesh.ply").stat().st_size > 0 and _manifest(site)["stages"]["mesh"]["state"] == "done"


def test_deleted_merged_run_is_rebuilt(site, aerial):
    """Before: a missing merged/ stopped the rerun with a raw [Errno 2] ... config.yml."""
    gaussians = _manifest(site)["stages"]["merge"]["result"]["gaussians"]
    shutil.rmtree(site / "merged")
    merged = _train(aerial, site, mesh=True).main()
    assert merged.exists() and _manifest(site)["stages"]["merge"]["result"]["gaussians"] == gaussians
    ckpts = list((merged.parent / "nerfstudio_models").glob("step-*.ckpt"))
    assert len(ckpts) == 1


def test_replaced_checkpoint_redoes_refinement_merge_and_mesh(site, aerial, tmp_path, capsys):
    """A different checkpoint at the same path: the pair, merge and mesh are recomputed from it.
    Before: the old model's band updates were applied to it and the old merge/mesh kept (exit 0)."""
    from stars_gs_ns.merge.stage import merge_all
    from stars_gs_ns.training.region_job import RegionJob
    from stars_gs_ns.utils.fingerprint import file_sha256

    stale_pair = tmp_path / PAIR.name
    shutil.copy2(site / PAIR, stale_pair)
    before = _manifest(site)
    ckpt = Path(_done(site, 1)["checkpoint"])
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    state["pipeline"]["_model.gauss_params.features_dc"] += 0.25  # another model, same size
    torch.save(state, ckpt)
    capsys.readouterr()
    _train(aerial, site, mesh=True).main()
    assert "changed since training" in capsys.readouterr().err
    after = _manifest(site)
    sha = file_sha256(ckpt)
    assert _done(site, 1)["checkpoint_sha256"] == sha and _pair(site)["b"]["model"] == sha
    assert _pair(site)["key"] != torch.load(stale_pair, weights_only=True)["key"]
    for stage in ("merge", "mesh"):
        assert after["stages"][stage]["started"] != before["stages"][stage]["started"], stage
    # the old pair's updates are refused by the new model, with a one-line fix
    jobs = [RegionJob.read(p) for p in sorted((site / "regions").glob("region_*/job.json"))]
    with pytest.raises(ValueError) as err:
        merge_all(tmp_path / "m", site / "partitions", jobs, [stale_pair])
    msg = str(err.value)
    assert str(stale_pair) in msg and "another model" in msg and "delete" in msg and "\n" not in msg


def test_deleted_checkpoint_retrains_region_and_what_follows_tracks_its_content(site, aerial):
    """The pair and merge keys hash the retrained checkpoint's content. Before: the path, so the
    old refinement, merge and mesh were reused for the new model. (Training on 2 CPU threads is
    not bit-reproducible, so the retrained checkpoint usually differs; the assertion is that the
    pair is redone exactly when its content differs, and that it records the new fingerprint.)"""
    done_path = site / "regions" / "region_000" / "done.json"
    old = _done(site, 0)
    pair_stamp, before = _stamp(site / PAIR), _manifest(site)
    Path(old["checkpoint"]).unlink()
    _train(aerial, site, mesh=True).main()
    new = _done(site, 0)
    assert _stamp(done_path) and new["checkpoint_sha256"] and Path(new["checkpoint"]).exists()
    changed = new["checkpoint_sha256"] != old["checkpoint_sha256"]
    assert (_stamp(site / PAIR) != pair_stamp) == changed
    assert _pair(site)["a"]["model"] == new["checkpoint_sha256"]
    after = _manifest(site)
    assert (after["stages"]["merge"]["started"] != before["stages"]["merge"]["started"]) == changed


def test_apply_update_refuses_an_update_for_another_model():
    from stars_gs_ns.refine.boundary import GEOMETRIC, UpdateMismatch, apply_update

    def model(n):
        shapes = {"means": (3,), "scales": (3,), "quats": (4,), "features_dc": (3,), "features_rest": (15, 3),
                  "opacities": (1,)}
        return {k: torch.zeros(n, *shapes[k]) for k in GEOMETRIC}

    upd = {"index": torch.tensor([0, 2]), "gaussians": 5, "model": "a" * 64,
           **{k: v[:2] + 1 for k, v in model(5).items()}}
    apply_update(model(5), upd, model="a" * 64, source="pair.pt")  # its own model: fine
    with pytest.raises(UpdateMismatch, match="pair.pt was computed for another model .*delete pair.pt"):
        apply_update(model(5), upd, model="b" * 64, source="pair.pt")
    with pytest.raises(UpdateMismatch, match="5 Gaussians, this one 4"):
        apply_update(model(4), upd, source="pair.pt")


# ---------------------------------------------------------------- 3. safe loading
class _Payload:
    """Unpickling this creates the marker file (what a crafted pair file could do)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_crafted_pair_file_is_refused_and_runs_no_code(site, aerial, tmp_path):
    """Before: the rerun unpickled it (weights_only=False) and ran the payload."""
    marker = tmp_path / "pwned"
    torch.save({"key": "x", "regions": (0, 1), "a": _Payload(marker), "b": {}}, site / PAIR)
    with pytest.raises(ValueError) as err:
        _train(aerial, site, mesh=True).main()
    assert not marker.exists()
    msg = str(err.value)
    assert str(site / PAIR) in msg and "cannot be loaded safely" in msg and "delete" in msg and "\n" not in msg
    (site / PAIR).unlink()  # as the message says: the pair is recomputed
    _train(aerial, site, mesh=True).main()
    assert _pair(site)["a"]["model"] == _done(site, 0)["checkpoint_sha256"]


def test_crafted_checkpoint_and_config_run_no_code(tmp_path):
    from stars_gs_ns.utils.checkpoints import load_checkpoint
    from stars_gs_ns.utils.safe_config import load_config

    marker = tmp_path / "pwned"
    torch.save({"step": 1, "pipeline": {"x": _Payload(marker)}}, tmp_path / "step-1.ckpt")
    with pytest.raises(ValueError, match="cannot be loaded safely.*delete it"):
        load_checkpoint(tmp_path / "step-1.ckpt", "delete it")
    (tmp_path / "config.yml").write_text(f"!!python/object/apply:builtins.open ['{marker}', 'w']\n")
    with pytest.raises(ValueError, match="is not a config stars-gs wrote"):
        load_config(tmp_path / "config.yml")
    assert not marker.exists()


def test_region_configs_load_with_the_safe_loader_as_nerfstudio_loads_them(site):
    import yaml

    from stars_gs_ns.utils.safe_config import load_config

    for path in [Path(_done(site, r)["config"]) for r in (0, 1)] + [site / "merged/stars-gs/final/config.yml"]:
        assert load_config(path) == yaml.load(path.read_text(), Loader=yaml.Loader)


# ---------------------------------------------------------------- 6. corrupt inputs
def test_corrupt_done_json_and_checkpoint_name_the_file(site, aerial):
    """Before: a raw JSONDecodeError / UnpicklingError traceback."""
    done_path = site / "regions" / "region_001" / "done.json"
    good = done_path.read_bytes()
    done_path.write_text("{ not json")
    with pytest.raises(ValueError) as err:
        _train(aerial, site, mesh=True).main()
    msg = str(err.value)
    assert f"{done_path} is unreadable" in msg and f"delete {done_path} to retrain region 1" in msg and "\n" not in msg
    done_path.write_bytes(good)
    ckpt = Path(json.loads(good)["checkpoint"])
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError) as err:
        _train(aerial, site, mesh=True).main()
    msg = str(err.value)
    assert f"delete {ckpt} to retrain region 1" in msg and "\n" not in msg
    ckpt.write_bytes(data)  # the same content again: nothing is redone
    stamp = _stamp(site / PAIR)
    _train(aerial, site, mesh=True).main()
    assert _stamp(site / PAIR) == stamp


def test_orphan_region_process_is_reported_and_stopped(site, aerial, capsys):
    """A region process an earlier run left behind (its PID in run.json, still running its job)
    is stopped by the next run, with a warning (documented: we stop it rather than refuse)."""
    from stars_gs_ns.utils.processes import hostname, pid_alive

    job = str(site / "regions" / "region_000" / "job.json")
    fake = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "stars_gs_ns.training.region_job", job])
    try:
        doc = _manifest(site)
        doc["regions"]["0"].update(state="running", pid=fake.pid, host=hostname(), job=job)
        (site / "run.json").write_text(json.dumps(doc))
        capsys.readouterr()
        _train(aerial, site, mesh=True).main()
        assert f"stopping training process {fake.pid}" in capsys.readouterr().err
        fake.wait(timeout=10)
        assert not pid_alive(fake.pid) and _manifest(site)["regions"]["0"]["state"] == "done"
    finally:
        fake.kill()
        fake.wait()


def test_iterations_must_be_positive_before_any_work(tmp_path):
    """Before: every region crashed in nerfstudio's scheduler."""
    for n in (0, -5):
        with pytest.raises(ValueError, match=f"--iterations {n}: must be >= 1"):
            Train(data=tmp_path, output_dir=tmp_path / "out", iterations=n)
    proc = subprocess.run([sys.executable, "-m", "stars_gs_ns.cli", "train", "--data", str(tmp_path / "none"),
                           "--output-dir", str(tmp_path / "out"), "--iterations", "-5"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--iterations -5: must be >= 1" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_small_site_fits_one_model_and_viewer_command_is_quoted(aerial, tmp_path):
    """Before: the tiny site (16 views, 757 points) was cut into ~7 regions by --k-total 12, and
    the viewer line broke on paths with spaces."""
    scene = tmp_path / "my site"
    shutil.copytree(aerial, scene)
    out = tmp_path / "out dir"
    proc = subprocess.run([sys.executable, "-m", "stars_gs_ns.cli", "train", "--data", str(scene), "--output-dir",
                           str(out), "--iterations", str(ITERS), "--no-mesh", "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "this site fits one model, training it as a single region" in proc.stdout
    assert ">= 20,000 points and >= 30 views" in proc.stdout and "--force-regions" in proc.stdout
    doc = _manifest(out)
    assert list(doc["regions"]) == ["0"] and doc["stages"]["merge"]["state"] == "done"
    line = next(ln for ln in proc.stdout.splitlines() if "viewer:" in ln)
    assert shlex.split(line.split("viewer:", 1)[1]) == ["ns-viewer", "--load-config",
                                                      str(out / "merged/stars-gs/final/config.yml")]


def test_small_site_rule_lowers_the_region_count():
    from stars_gs_ns.site.size import fit_partition

    same, note = fit_partition(PartitionConfig(k_total=12), 10**6, 1000, 20000, 30)
    assert same.k_total == 12 and note is None
    fewer, note = fit_partition(PartitionConfig(k_total=12), 100_000, 200, 20000, 30)
    assert fewer.k_total == 5 and "at most 5 regions" in note
    grid, _ = fit_partition(PartitionConfig(method="grid", grid=(4, 3)), 100_000, 200, 20000, 30)
    assert grid.grid[0] * grid.grid[1] <= 5
    one, note = fit_partition(PartitionConfig(), 757, 16, 20000, 30)
    assert (one.method, one.grid) == ("grid", (1, 1)) and "fits one model" in note


# ---------------------------------------------------------------- 2. lock, 4. interrupts
def _as_from_a_terminal() -> None:
    """SIGINT at its default, as in a terminal: a test run started in the background (`nohup ... &`,
    a CI runner) ignores it, the child inherits that, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(scene: Path, out: Path) -> subprocess.Popen:
    """A `stars-gs train` in its own session (a terminal's process group), output captured."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(_cli_args(scene, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=env, preexec_fn=_as_from_a_terminal)


def _wait_region_running(proc: subprocess.Popen, out: Path, timeout: float = 120) -> int:
    """PID of region 0's process once run.json records it running."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            rec = _manifest(out)["regions"].get("0", {})
        except (OSError, ValueError):
            rec = {}
        if rec.get("state") == "running" and rec.get("pid"):
            return int(rec["pid"])
        time.sleep(0.1)
    raise AssertionError(f"region 0 never started (rc {proc.poll()})")


def _gone(pid: int, timeout: float = 10) -> bool:
    from stars_gs_ns.utils.processes import pid_alive

    deadline = time.time() + timeout
    while time.time() < deadline:
        if not pid_alive(pid):
            return True
        time.sleep(0.1)
    return False


def test_ctrl_c_stops_cleanly_then_a_second_run_on_the_same_folder_is_refused(aerial, tmp_path):
    """Before: Ctrl-C printed a traceback and no hint, and run.json said "running" for queued
    regions and after the interrupt; two runs on one folder both trained every region and broke
    each other. The interrupt comes as soon as region 0 runs (a 30-step region must not finish
    first); the second run is started while the resumed first one still has both regions, the
    refinement and the merge ahead of it."""
    out = tmp_path / "out"
    first = _start(aerial, out)
    try:
        region_pid = _wait_region_running(first, out)
        assert _manifest(out)["regions"]["1"]["state"] == "queued"
        os.killpg(first.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
        _, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    assert first.returncode == 130, err[-2000:]
    assert err.strip().splitlines()[-1] == "interrupted; rerun the same command to resume"
    assert "Traceback" not in err
    doc = _manifest(out)
    assert doc["regions"]["0"]["state"] == "interrupted" and doc["regions"]["1"]["state"] == "queued"
    assert doc["stages"]["regions"]["state"] == "interrupted"
    assert _gone(region_pid)

    resumed = _start(aerial, out)
    try:
        _wait_region_running(resumed, out)
        t0 = time.time()
        second = subprocess.run(_cli_args(aerial, out), capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and time.time() - t0 < 60, second.stderr[-2000:]
        lines = [ln for ln in second.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "in use by another stars-gs train" in lines[0] and f"pid {resumed.pid}" in lines[0]
    finally:
        if resumed.poll() is None:
            os.killpg(resumed.pid, signal.SIGKILL)
        resumed.communicate(timeout=60)


def test_sigterm_of_the_orchestrator_stops_its_regions(aerial, tmp_path):
    """Before: the region process trained on with no parent."""
    out = tmp_path / "out"
    proc = _start(aerial, out)
    try:
        region_pid = _wait_region_running(proc, out)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "terminated; rerun the same command to resume"
    assert _gone(region_pid) and _manifest(out)["regions"]["0"]["state"] == "interrupted"


_PARENT = """
import os, subprocess, sys, time
env = {**os.environ, sys.argv[1]: str(os.getpid())}
child = subprocess.Popen(sys.argv[2:], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(child.pid, flush=True)
time.sleep(120)
"""


def test_region_process_ends_with_its_parent_while_it_still_imports(tmp_path):
    """Was: the parent watch was armed after torch and nerfstudio were imported (~10 s here, 20 s
    under load), so a region process outlived a killed orchestrator by that long; the 10-s wait of
    the test below then failed on a loaded machine. A parent of a few lines (it imports nothing of
    ours, so the kill falls inside the child's imports) runs the executors' job command with
    $STARS_GS_PARENT_PID set to itself, and is SIGKILLed half a second later."""
    from stars_gs_ns.site.executors import job_command
    from stars_gs_ns.training.region_job import RegionJob
    from stars_gs_ns.utils.processes import PARENT_ENV

    job = RegionJob(data=str(tmp_path), partition_dir=str(tmp_path), region_id=0, out_dir=str(tmp_path),
                    iterations=1)
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, PARENT_ENV, *job_command(job)],
                              stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        time.sleep(0.5)
        parent.kill()
        parent.wait()
        t0 = time.time()
        assert _gone(child, timeout=3.0), "the region process lived on through its imports"
        print(f"region process gone {time.time() - t0:.2f} s after its parent")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_sigkill_of_the_orchestrator_alone_ends_its_regions_and_the_stale_lock_is_taken_over(
        aerial, tmp_path, capsys):
    """Before: the region process trained on with no parent (and wrote into the folder while the
    next run started)."""
    from stars_gs_ns.utils.lock import RunLock

    out = tmp_path / "out"
    proc = _start(aerial, out)
    try:
        region_pid = _wait_region_running(proc, out)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
        assert _gone(region_pid, timeout=10), "the region process outlived its orchestrator"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert json.loads((out / "train.lock").read_text())["pid"] == proc.pid  # left by the killed run
    capsys.readouterr()
    with RunLock(out):
        pass
    err = capsys.readouterr().err
    assert "taking over the stale lock" in err and f"pid {proc.pid}" in err and "no longer running" in err
    assert (out / "train.lock").read_text() == ""  # a clean release leaves no record
