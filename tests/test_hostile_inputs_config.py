"""Hostile `--load-config` inputs and eval-geometry sizes: nothing in a config runs, a copied run
exports its own model, every refusal is one line before the expensive work.

The trained run is built without training: the stars-gs config of the tiny scene and a checkpoint
of its freshly set-up pipeline (seconds).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro
import yaml

from stars_gs_ns.cli import Commands, EvalImages
from stars_gs_ns.evaluation.geometry_cli import EvalGeometry
from stars_gs_ns.export.gaussians import ExportGaussians
from stars_gs_ns.export.mesh import ExportMesh, ExportViews
from stars_gs_ns.export.regions import ExportRegions
from stars_gs_ns.utils.errors import StarsDataError

STARS_GS = str(Path(sys.executable).parent / "stars-gs")
RUN = Path("tiny") / "stars-gs" / "latest"


def make_run(scene: Path, root: Path) -> Path:
    """A stars-gs run folder under `root` (config.yml + nerfstudio_models/step-000000001.ckpt) of an
    untrained model; returns its config.yml."""
    from stars_gs_ns.training.launch import build_config

    cfg = build_config(scene, root, 1, rasterizer="torch", experiment_name="tiny")
    cfg.machine.device_type = "cpu"
    base = cfg.get_base_dir()
    base.mkdir(parents=True)
    (base / "config.yml").write_text(yaml.dump(cfg))
    pipeline = cfg.pipeline.setup(device="cpu", test_mode="inference")
    cfg.get_checkpoint_dir().mkdir()
    torch.save({"step": 1, "pipeline": pipeline.state_dict()}, cfg.get_checkpoint_dir() / "step-000000001.ckpt")
    return base / "config.yml"


@pytest.fixture(scope="module")
def run(tiny_scene, tmp_path_factory) -> Path:
    return make_run(tiny_scene, tmp_path_factory.mktemp("runs") / "a")


@pytest.fixture(scope="module")
def partition(tiny_scene, tmp_path_factory) -> Path:
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition

    config = PartitionConfig(k_total=2)
    out = tmp_path_factory.mktemp("partitions") / "partitions"
    return write_partition(compute_partition(tiny_scene, config, progress=False), tiny_scene, config, out,
                           progress=False)


def one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    return msg


def commands(config: Path, out: Path, partition: Path):
    """Every user-facing command that takes --load-config, on `config`."""
    return {
        "export mesh": lambda: ExportMesh(load_config=(config,), output_dir=out),
        "export views": lambda: ExportViews(load_config=config, output_dir=out),
        "export gaussians": lambda: ExportGaussians(load_config=config, output_dir=out),
        "export regions": lambda: ExportRegions(load_config=config, partition=partition, output_dir=out),
        "eval images": lambda: EvalImages(load_config=config),
    }


def evil_config(folder: Path) -> tuple:
    """(config.yml whose YAML runs `touch MARKER`, MARKER)."""
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / "ran"
    (folder / "config.yml").write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    return folder / "config.yml", marker


# ---------------------------------------------------------------- code execution
def test_python_tags_in_a_config_run_nothing_in_any_command(tmp_path, partition):
    """Before: os.system ran, then an AssertionError traceback."""
    config, marker = evil_config(tmp_path / "evil")
    for name, make in commands(config, tmp_path / "out", partition).items():
        with pytest.raises(ValueError) as err:
            make().main()
        msg = one_line(err)
        assert str(config) in msg and "is not a config stars-gs wrote" in msg and "--trust-config" in msg, (name, msg)
        assert not marker.exists(), f"{name} ran code from the config"


def test_trust_config_is_the_explicit_opt_in(tmp_path):
    """With --trust-config nerfstudio's loader runs the file (as ns-export does); what it builds is
    still checked: a config that is no TrainerConfig is one line."""
    config, marker = evil_config(tmp_path / "evil")
    with pytest.raises(ValueError) as err:
        ExportGaussians(load_config=config, output_dir=tmp_path, trust_config=True).main()
    assert marker.exists() and "not a nerfstudio config.yml (it holds a int" in one_line(err)


def test_cli_refuses_a_python_tag_in_one_line_and_has_the_flag(tmp_path):
    config, marker = evil_config(tmp_path / "evil")
    proc = subprocess.run([STARS_GS, "export", "gaussians", "--load-config", str(config), "--output-dir",
                           str(tmp_path)], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert proc.returncode == 2 and not marker.exists(), proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "--trust-config" in lines[0] and "Traceback" not in proc.stderr
    for words in (["export", "mesh"], ["export", "views"], ["export", "gaussians"],
                  ["export", "regions", "--partition", "p"], ["eval", "images"]):
        cmd = tyro.cli(Commands, args=[*words, "--load-config", str(config), "--trust-config"],
                       config=(tyro.conf.OmitSubcommandPrefixes, tyro.conf.OmitArgPrefixes))
        assert cmd.cmd.trust_config is True, words


def test_a_mesh_or_a_plain_yaml_passed_as_config_is_named(tmp_path, run):
    """Before: UnicodeDecodeError (binary PLY), AssertionError (a YAML that is not a TrainerConfig)."""
    ply = tmp_path / "mesh.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nend_header\n" + bytes(range(128, 256)))
    plain = tmp_path / "plain.yml"
    plain.write_text("a: 1\nb: [2, 3]\n")
    for path, needle in ((ply, "is not a YAML config.yml (binary"), (plain, "is not a nerfstudio config.yml")):
        for make in (lambda: ExportGaussians(load_config=path, output_dir=tmp_path),
                     lambda: EvalImages(load_config=path)):
            with pytest.raises(ValueError) as err:
                make().main()
            msg = one_line(err)
            assert str(path) in msg and needle in msg and "stars-gs, stars-2dgs, stars-surfels or splatfacto" in msg, msg


def test_a_config_of_another_nerfstudio_model_is_refused_before_building_it(tmp_path, run):
    """A nerfacto model in a config, with or without --trust-config: refused as not a Gaussian-splat
    run before its model is built (before: URLError from its LPIPS download, or a late error)."""
    from nerfstudio.models.nerfacto import NerfactoModelConfig

    from stars_gs_ns.utils.safe_config import load_config

    cfg = load_config(run)
    cfg.pipeline.model = NerfactoModelConfig()
    cfg.method_name = "nerfacto"
    path = tmp_path / "nerfacto" / "config.yml"
    path.parent.mkdir()
    path.write_text(yaml.dump(cfg))
    for trusted in ({}, {"trust_config": True}):
        with pytest.raises(ValueError) as err:
            EvalImages(load_config=path, **trusted).main()
        msg = one_line(err)
        assert "is a nerfacto run (model NerfactoModel), not a stars-gs, stars-2dgs, stars-surfels or splatfacto run" in msg, msg


# ---------------------------------------------------------------- a copied run
def _exported_xyz(config: Path, out: Path) -> np.ndarray:
    from plyfile import PlyData

    ExportGaussians(load_config=config, output_dir=out).main()
    ply = PlyData.read(str(out / "splat.ply"))["vertex"]
    return np.stack([ply[c] for c in "xyz"], -1)


def test_a_copied_run_exports_its_own_checkpoint_and_says_where_it_was_trained(run, tmp_path, capsys):
    """Before: the copy's config loaded the original run's checkpoint (recorded output_dir)."""
    root = run.parents[len(RUN.parts)]
    copy = tmp_path / "b"
    shutil.copytree(root, copy)
    ckpt = copy / RUN / "nerfstudio_models" / "step-000000001.ckpt"
    state = torch.load(ckpt, weights_only=True)
    state["pipeline"]["_model.gauss_params.means"] += 100.0  # the copy's model is not the original's
    torch.save(state, ckpt)
    capsys.readouterr()
    moved = _exported_xyz(copy / RUN / "config.yml", tmp_path / "out_b")
    out = capsys.readouterr().out
    assert f"records the run folder {root / RUN}" in out and str(ckpt) in out
    original = _exported_xyz(run, tmp_path / "out_a")
    assert len(moved) == len(original) and np.linalg.norm(moved - original, axis=1).min() > 1.0


def test_a_copied_run_without_checkpoints_is_refused_not_served_the_originals(run, tmp_path):
    """Before: exit 0, "Done loading checkpoint from runs/a/..."."""
    root = run.parents[len(RUN.parts)]
    copy = tmp_path / "b"
    shutil.copytree(root, copy)
    shutil.rmtree(copy / RUN / "nerfstudio_models")
    for make in (lambda: ExportGaussians(load_config=copy / RUN / "config.yml", output_dir=tmp_path / "out"),
                 lambda: EvalImages(load_config=copy / RUN / "config.yml")):
        with pytest.raises(ValueError) as err:
            make().main()
        msg = one_line(err)
        assert f"no checkpoint (step-*.ckpt) in {copy / RUN / 'nerfstudio_models'}" in msg, msg
    assert not (tmp_path / "out" / "splat.ply").exists()


# ---------------------------------------------------------------- a truncated checkpoint
def test_a_truncated_checkpoint_is_one_line_naming_it(tiny_scene, tmp_path):
    """Before: a raw OSError/RuntimeError traceback from torch.load."""
    config = make_run(tiny_scene, tmp_path / "c")
    ckpt = config.parent / "nerfstudio_models" / "step-000000001.ckpt"
    with open(ckpt, "r+b") as fh:
        fh.truncate(ckpt.stat().st_size // 3)
    with pytest.raises(ValueError) as err:
        ExportGaussians(load_config=config, output_dir=tmp_path / "out").main()
    msg = one_line(err)
    assert str(ckpt) in msg and "damaged" in msg and "retrain" in msg, msg


# ---------------------------------------------------------------- eval geometry sizes
def _square(path: Path, size: float) -> Path:
    import open3d as o3d

    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) * size
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector([[0, 1, 2],
                                                                                                    [0, 2, 3]]))
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def _grid_reference(path: Path, offset=(0.0, 0.0, 0.0)) -> Path:
    g = np.stack(np.meshgrid(np.arange(0, 100.0, 2), np.arange(0, 100.0, 2)), -1).reshape(-1, 2)
    np.save(path, np.c_[g, np.zeros(len(g))] + np.asarray(offset))
    return path


def test_eval_geometry_refuses_a_mesh_in_millimetres_before_sampling(tmp_path):
    """Before: after sampling (the default: 200 M samples, 74 s, 8 GB on a site) a late error."""
    ref = _grid_reference(tmp_path / "lidar.npy")
    with pytest.raises(StarsDataError) as err:
        EvalGeometry(mesh=_square(tmp_path / "mm.ply", 100_000.0), reference=ref, output_dir=tmp_path,
                     samples=1000).main()
    msg = one_line(err)
    assert "more than 10x apart" in msg and "millimetres" in msg and "scale the mesh by 0.001" in msg, msg
    far = _grid_reference(tmp_path / "far.npy", offset=(5e5, 4e6, 0.0))  # UTM against a local frame
    with pytest.raises(StarsDataError) as err:
        EvalGeometry(mesh=_square(tmp_path / "m.ply", 100.0), reference=far, output_dir=tmp_path,
                     samples=1000).main()
    assert "do not overlap" in one_line(err)
    res = EvalGeometry(mesh=_square(tmp_path / "m.ply", 100.0), reference=ref, output_dir=tmp_path,
                       samples=20_000).main()
    assert res.f1 > 0.9


def test_eval_geometry_caps_samples_before_reading_anything(tmp_path):
    """Before: --samples 5000000000 was taken (hours of sampling)."""
    with pytest.raises(StarsDataError) as err:
        EvalGeometry(mesh=tmp_path / "missing.ply", reference=tmp_path / "missing.npy",
                     samples=5_000_000_000).main()
    msg = one_line(err)
    assert "--samples 5,000,000,000 is over the cap of 200,000,000" in msg, msg
