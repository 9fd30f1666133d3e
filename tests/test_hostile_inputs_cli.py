"""Hostile command-line input gets one line, before the expensive work.

Paths that are files or read-only folders, negative or zero iteration counts, a bogus TSDF
device or crop, bad --extra overrides, --model names, a truncated image, Ctrl-C and OS errors at
the entrypoint. Most cases construct the commands directly (their checks run in __post_init__);
the read-only folder goes through the real `stars-gs` entrypoint.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from stars_gs_ns import cli
from stars_gs_ns.benchmark.run import Benchmark
from stars_gs_ns.export.mesh import ExportMesh
from stars_gs_ns.export.tsdf import TSDFParams
from stars_gs_ns.partition import io
from stars_gs_ns.partition.colmap_check import ColmapModelError, check_images
from stars_gs_ns.site.command import Train

STARS_GS = str(Path(sys.executable).parent / "stars-gs")


def one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


@pytest.fixture
def a_file(tmp_path) -> Path:
    path = tmp_path / "FILE"
    path.write_text("not a folder")
    return path


def run_entrypoint(monkeypatch, capsys, *argv: str):
    """(exit code, stderr) of `stars-gs ARGV` run in this process."""
    monkeypatch.setattr(sys, "argv", ["stars-gs", *argv])
    try:
        with pytest.raises(SystemExit) as exc:
            cli.entrypoint()
    except KeyboardInterrupt:  # escaped the entrypoint: the user would see a traceback
        pytest.fail("KeyboardInterrupt escaped the entrypoint")
    return exc.value.code, capsys.readouterr().err


# ---------------------------------------------------------------- output paths that are files

def test_output_dir_that_is_a_file_is_refused_before_any_work(a_file, tiny_scene, tmp_path):
    """Before: NotADirectoryError tracebacks (tiny-scene, train --data FILE) after the imports, or
    FileExistsError (Errno 17) after the whole TSDF fusion of export mesh."""
    with pytest.raises(ValueError) as exc:
        cli.TinyScene(output_dir=a_file)
    assert f"--output-dir {a_file} is a file" in one_line(exc)
    with pytest.raises(ValueError) as exc:
        cli.TinyScene(output_dir=a_file / "scene")
    assert f"{a_file} is a file" in one_line(exc)
    with pytest.raises(ValueError) as exc:
        Train(data=a_file)
    assert f"--data {a_file} is a file, not a folder" in one_line(exc)
    with pytest.raises(ValueError) as exc:
        Train(data=tiny_scene, output_dir=a_file)
    assert f"--output-dir {a_file} is a file" in one_line(exc)
    config = tmp_path / "config.yml"
    config.write_text("{}")
    with pytest.raises(ValueError) as exc:
        ExportMesh(load_config=(config,), output_dir=a_file)
    assert f"--output-dir {a_file} is a file" in one_line(exc)
    (tmp_path / "out" / "mesh.ply").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"mesh\.ply is a folder"):
        ExportMesh(load_config=(config,), output_dir=tmp_path / "out")


def test_os_errors_reach_the_user_as_one_line(monkeypatch, capsys, tmp_path):
    """Before: PermissionError / NotADirectoryError / IsADirectoryError tracebacks from every command."""
    cases = [(PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "x")), "permission denied"),
             (NotADirectoryError(errno.ENOTDIR, "Not a directory", str(tmp_path / "f" / "x")), "not a directory"),
             (OSError(errno.EROFS, "Read-only file system", str(tmp_path / "x")), "read-only file system")]
    for err, what in cases:
        def fail(self, err=err):
            raise err

        monkeypatch.setattr(cli.TinyScene, "main", fail)
        code, stderr = run_entrypoint(monkeypatch, capsys, "tiny-scene", "--output-dir", str(tmp_path / "s"))
        assert code == 2 and "Traceback" not in stderr
        line, = stderr.strip().splitlines()
        assert line.startswith(f"error: {what} ({err.filename}): ")


def _read_only(folder: Path):
    """(command prefix, cleanup) making `folder` read-only for a subprocess: chmod for a normal user;
    root writes through permissions, so a read-only bind mount in a user namespace instead."""
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return [], lambda: folder.chmod(0o755)
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("running as root without user namespaces: no way to make a folder read-only")
    mount = f"mount --bind '{folder}' '{folder}' && mount -o remount,bind,ro '{folder}' && exec \"$@\""
    return ["unshare", "-rm", "sh", "-c", mount, "sh"], lambda: None


def test_read_only_data_folder_is_one_line_before_any_work(tiny_scene, tmp_path):
    """Before: a PermissionError traceback (partition writes DATA/partitions by default)."""
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("partitions"))
    prefix, cleanup = _read_only(scene)
    try:
        proc = subprocess.run([*prefix, STARS_GS, "partition", "--data", str(scene)], capture_output=True,
                              text=True, timeout=300)
    finally:
        cleanup()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"error: --data (default output) {scene / 'partitions'}: {scene} is not writable" in proc.stderr
    assert not (scene / "partitions").exists()


def test_unwritable_output_dir_is_refused_in_post_init(tiny_scene, tmp_path, monkeypatch):
    """Before: the first write failed, after the imports (and, for train, after taking the lock)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr("stars_gs_ns.utils.paths.os.access",
                        lambda p, mode: False if Path(p) == ro else real_access(p, mode))
    with pytest.raises(ValueError) as exc:
        cli.TinyScene(output_dir=ro / "scene")
    assert f"{ro} is not writable" in one_line(exc)
    with pytest.raises(ValueError, match=f"{ro} is not writable"):
        Train(data=tiny_scene, output_dir=ro / "run")


# ---------------------------------------------------------------- iterations

@pytest.mark.parametrize("n", [0, -5])
def test_demo_and_benchmark_iterations_must_be_positive(n, tmp_path):
    """Before: -5 ended in KeyError 'step' after the scene was generated; 0 silently meant the default."""
    with pytest.raises(ValueError) as exc:
        cli.Demo(preset="tiny", iterations=n, output_dir=tmp_path / "d")
    assert f"--iterations {n}: must be >= 1" in one_line(exc)
    for flag in ("iterations", "region_iterations", "refine_iterations"):
        with pytest.raises(ValueError) as exc:
            Benchmark(out=tmp_path / "b", **{flag: n})
        assert f"--{flag.replace('_', '-')} {n}: must be >= 1" in one_line(exc)
    assert not (tmp_path / "d").exists()


# ---------------------------------------------------------------- checked too late

def test_bogus_tsdf_device_is_refused_at_parse_time(tiny_scene, tmp_path):
    """Before: --device bogus failed in open3d after the training (train, demo) or the model load."""
    for bad in ("bogus", "CPU:1", "gpu"):
        with pytest.raises(ValueError, match=f"--device '{bad}': must be auto, CPU:0 or CUDA:N"):
            TSDFParams(device=bad)
    TSDFParams(device="CPU:0")
    TSDFParams(device="cpu")
    import open3d as o3d

    if not o3d.core.cuda.is_available():
        with pytest.raises(ValueError, match="sees 0 CUDA device"):
            TSDFParams(device="CUDA:0")


def test_train_crop_is_checked_before_the_regions_train(tiny_scene, tmp_path):
    """Before: --crop bogus failed at the mesh, after every region had trained."""
    with pytest.raises(ValueError) as exc:
        Train(data=tiny_scene, output_dir=tmp_path / "run", tsdf=TSDFParams(voxel_size=0.0, crop="bogus"))
    assert "--crop 'bogus' is neither" in one_line(exc)
    with pytest.raises(ValueError, match="need xmin<xmax"):
        Train(data=tiny_scene, output_dir=tmp_path / "run", tsdf=TSDFParams(voxel_size=0.0, crop="1,0,0,0,1,1"))
    # the run's own partition does not exist yet: accepted; without a mesh the crop is unused
    Train(data=tiny_scene, output_dir=tmp_path / "run", tsdf=TSDFParams(voxel_size=0.0,
                                                                          crop=f"{tmp_path / 'run' / 'partitions'}:0"))
    Train(data=tiny_scene, output_dir=tmp_path / "run", mesh=False, tsdf=TSDFParams(voxel_size=0.0, crop="bogus"))
    with pytest.raises(ValueError, match="--crop 'bogus' is neither"):
        cli.Demo(preset="tiny", output_dir=tmp_path / "d", tsdf=TSDFParams(voxel_size=0.0, crop="bogus"))
    assert not (tmp_path / "run").exists()


def test_bad_extra_key_or_value_is_one_line_before_partitioning(tiny_scene, tmp_path):
    """Before: a bad key or value showed only inside every region's train.log, after the partition."""
    for extra, want in [((("pipeline.model.bogus=1",),), "StarsGSModelConfig has no option 'bogus'"),
                        ((("pipeline.model.sh_degree=abc",),), "StarsGSModelConfig.sh_degree takes int"),
                        ((("pipeline.model.rasterizer=cuda",),), "rasterizer takes one of: auto, gsplat, torch")]:
        with pytest.raises(ValueError) as exc:
            Train(data=tiny_scene, output_dir=tmp_path / "run", extra=extra)
        assert want in one_line(exc) and one_line(exc).startswith("--extra")
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- documented forms

def test_extra_takes_the_documented_key_value_form(tiny_scene, tmp_path, monkeypatch):
    """Before: `--extra pipeline.model.sh_degree=1` (the help's and docs' form) was refused by tyro
    ("Failed to parse key-value pairs!")."""
    seen = {}
    monkeypatch.setattr(Train, "main", lambda self: seen.setdefault("train", self))
    monkeypatch.setattr(sys, "argv", ["stars-gs", "train", "--data", str(tiny_scene), "--output-dir",
                                      str(tmp_path / "run"), "--extra", "pipeline.model.sh_degree=1",
                                      "pipeline.model.cull_alpha_thresh=0.2", "--extra",
                                      "pipeline.model.rasterizer=torch"])
    cli.entrypoint()
    from stars_gs_ns.training.region_job import region_config

    train = seen["train"]
    model = region_config(train._region_job(train._out, train._out / "partitions", 0)).pipeline.model
    assert model.sh_degree == 1 and model.cull_alpha_thresh == 0.2 and model.rasterizer == "torch"
    # the form that parsed before (KEY VALUE pairs) and a dict (programmatic) still work
    from stars_gs_ns.training.launch import parse_overrides

    assert parse_overrides(["pipeline.model.sh_degree", "2"]) == {"pipeline.model.sh_degree": 2}
    assert parse_overrides({"pipeline.model.sh_degree": "2"}) == {"pipeline.model.sh_degree": 2}
    with pytest.raises(ValueError, match="no value; write KEY=VALUE"):
        parse_overrides(["pipeline.model.sh_degree"])


def test_train_model_accepts_every_name_it_lists(tiny_scene, tmp_path):
    """Before: `--model splatfacto` said "unknown method 'splatfacto'; choose from splatfacto, ..."
    (after partitioning): the list was of the demo's methods, not the region models'."""
    with pytest.raises(ValueError) as exc:
        Train(data=tiny_scene, output_dir=tmp_path / "run", model="splatfacto")
    msg = one_line(exc)
    listed = msg.split("choose from ")[1].split(" (")[0].split(", ")
    assert "splatfacto" not in listed and "stars-gs-skeleton" in msg
    for name in listed:
        Train(data=tiny_scene, output_dir=tmp_path / "run", model=name)
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- truncated image, Ctrl-C

@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_image_body_is_named_up_front(tmp_path, suffix):
    """Before: only the header was read, so a cut-off JPEG passed the checks and the region failed
    ("region 0 failed; log: ...") with the cause at the end of its log."""
    pixels = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    good, cut, trailer = tmp_path / f"good{suffix}", tmp_path / f"cut{suffix}", tmp_path / f"trailer{suffix}"
    Image.fromarray(pixels).save(good)
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    trailer.write_bytes(data + b"\0\0vendor trailer")
    check_images([good, trailer], [(64, 48), (64, 48)])
    with pytest.raises(ColmapModelError) as exc:
        check_images([good, cut], [(64, 48), (64, 48)])
    assert f"cannot decode image {cut} (image file is truncated" in one_line(exc)


def test_truncated_image_fails_the_partition_of_train(tiny_scene, tmp_path):
    """The check runs where the partition reads the scene, before any region trains."""
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("partitions"))
    _, views = io.load_colmap(scene)
    victim = scene / "images" / views.names[3]
    victim.write_bytes(victim.read_bytes()[:2000])
    with pytest.raises(ValueError, match=f"cannot decode image {victim} \\(image file is truncated"):
        io.check_view_images(scene / "images", views)


def test_ctrl_c_during_partition_is_one_line_and_writes_nothing(tiny_scene, tmp_path, monkeypatch, capsys):
    """Before: a KeyboardInterrupt traceback."""
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("partitions"))

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "compute_partition", interrupted)
    code, stderr = run_entrypoint(monkeypatch, capsys, "partition", "--data", str(scene))
    assert code == 130
    assert stderr.strip() == "interrupted; nothing written (the partition is replaced only when complete)"
    assert not (scene / "partitions").exists()
