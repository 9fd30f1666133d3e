"""Hostile inputs on the data side: nothing lost, nothing silently wrong.

* regenerating a scene (``stars-gs synth`` / ``tiny-scene``) replaces only what the previous
  generator wrote (its manifest): a run or notes in the scene folder survive, the old scene's
  stale files go, unknown files in a folder it writes are refused;
* images whose names share a basename (``cam0/x0.png``, ``cam1/x0.png``) get their own masks, and
  the datamanager gives each view its own; a name registered twice is refused;
* 16-bit PNG images train on their pixels, not on black;
* ``export regions`` / ``eval seams`` refuse another scene's partition.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tyro

from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition
from stars_gs_ns.partition.io import load_colmap, load_partition
from stars_gs_ns.synthetic.aerial import make_aerial_scene
from stars_gs_ns.synthetic.synth_cli import Synth
from stars_gs_ns.synthetic.tiny import make_tiny_scene

pycolmap = pytest.importorskip("pycolmap")

MANIFEST = ".stars_gs_scene.json"  # the generators' list of the files they wrote


def hashes(root: Path, under: str = "") -> dict:
    base = root / under if under else root
    return {f.relative_to(root).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(base.rglob("*")) if f.is_file()}


def one_line(err: BaseException, *words: str) -> str:
    msg = str(err)
    assert "\n" not in msg and all(w in msg for w in words), msg
    return msg


def rename_images(scene: Path, rename) -> None:
    """Rename the registered images of ``scene`` (model and files) by ``rename(old name) -> new name``;
    a new name that is already taken only renames the model entry (a duplicate name)."""
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    for _, im in sorted(rec.images.items()):
        old, new = im.name, rename(im.name)
        im.name = new
        if new != old and not (scene / "images" / new).exists():
            (scene / "images" / new).parent.mkdir(parents=True, exist_ok=True)
            shutil.move(scene / "images" / old, scene / "images" / new)
    rec.write(str(scene / "sparse" / "0"))


def grid_partition(scene: Path, out: Path = None) -> Path:
    cfg = PartitionConfig(method="grid", grid=(2, 1), tau_track=2)
    return write_partition(compute_partition(scene, cfg, progress=False), scene, cfg, out, progress=False)


# ---------------------------------------------------------------- regenerating a scene
def test_synth_regenerated_keeps_a_run_and_notes_in_the_scene_folder(tmp_path, capsys):
    out = tmp_path / "s"
    synth = lambda *extra: tyro.cli(Synth, args=["--preset", "tiny", "--output-dir", str(out),  # noqa: E731
                                                   "--no-progress", *extra]).main()
    synth()
    (out / "stars_gs_run").mkdir()
    (out / "stars_gs_run" / "x").write_text("a trained site")
    (out / "notes.txt").write_text("keep me")
    before = hashes(out, "gt")
    synth("--seed", "1")

    assert (out / "stars_gs_run" / "x").read_text() == "a trained site"
    assert (out / "notes.txt").read_text() == "keep me"
    assert json.loads((out / "gt" / "meta.json").read_text())["seed"] == 1 and hashes(out, "gt") != before
    manifest = json.loads((out / MANIFEST).read_text())
    assert set(manifest["files"]) == {f.relative_to(out).as_posix() for f in out.rglob("*") if f.is_file()} - {
        "stars_gs_run/x", "notes.txt"}
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left


def test_a_foreign_file_in_a_folder_the_generator_writes_is_refused(tiny_scene, tmp_path):
    out = tmp_path / "s"
    shutil.copytree(tiny_scene, out)
    (out / "images" / "my_photo.jpg").write_bytes(b"not generated")
    before = hashes(out)
    with pytest.raises(FileExistsError) as err:
        make_tiny_scene(out, seed=1)
    one_line(err.value, "images/my_photo.jpg", str(out / "images"))
    assert hashes(out) == before


def test_tiny_scene_over_an_aerial_scene_leaves_no_stale_files(tmp_path):
    out = make_aerial_scene(tmp_path / "s", preset="tiny", num_views=6, width=48, height=36, progress=False)
    (out / "notes.txt").write_text("keep me")
    make_tiny_scene(out)
    assert sorted(p.name for p in (out / "gt").iterdir()) == ["mesh.ply", "scene.json"]
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"view_{k:03d}.png" for k in range(10)]
    assert (out / "notes.txt").read_text() == "keep me"
    assert json.loads((out / MANIFEST).read_text())["generator"] == "stars_gs_ns.synthetic.tiny"

    # a scene written before manifests existed counts as generated: its run survives, its files go
    (out / MANIFEST).unlink()
    (out / "stars_gs_run").mkdir()
    make_aerial_scene(out, preset="tiny", num_views=6, width=48, height=36, progress=False)
    assert (out / "stars_gs_run").is_dir() and (out / "notes.txt").is_file()
    assert not (out / "gt" / "scene.json").exists() and (out / "gt" / "lidar.ply").is_file()


# ---------------------------------------------------------------- image names
@pytest.fixture(scope="module")
def subfolder_scene(tmp_path_factory) -> Path:
    """The tiny scene with its 10 images in cam0/ and cam1/, five names shared between the two."""
    scene = make_tiny_scene(tmp_path_factory.mktemp("subfolders") / "scene")
    rename_images(scene, lambda n: f"cam{int(n[5:8]) % 2}/x{int(n[5:8]) // 2}.png")
    return scene


def test_images_sharing_a_basename_get_their_own_masks(subfolder_scene):
    part = grid_partition(subfolder_scene)
    doc = load_partition(part)
    for region in doc["regions"]:
        assert sorted(region["masks"]) == sorted(region["views"])
        files = list(region["masks"].values())
        assert len(set(files)) == len(files), "two views share one mask file"
    n_views = sum(len(r["views"]) for r in doc["regions"])
    assert len(list((part / "masks").iterdir())) == n_views
    assert sorted(doc["images"]) == sorted(f"cam{c}/x{k}.png" for c in (0, 1) for k in range(5))


def test_the_datamanager_gives_each_view_its_own_mask(subfolder_scene, tmp_path):
    from stars_gs_ns.data.datamanager import region_mask
    from stars_gs_ns.training.launch import build_config

    part = grid_partition(subfolder_scene, tmp_path / "partitions")
    doc = load_partition(part)
    region = doc["regions"][0]
    config = build_config(subfolder_scene, tmp_path / "out", 2, rasterizer="torch",
                          extra={"machine.device_type": "cpu"})
    dm_config = config.pipeline.datamanager
    dm_config.data, dm_config.partition_file, dm_config.region_id = subfolder_scene, part, region["id"]
    dm = dm_config.setup(device="cpu", test_mode="val")
    got = {}
    for data, path in zip(dm.cached_train, dm.train_dataset.image_filenames):
        name = Path(path).relative_to(subfolder_scene / "images").as_posix()
        H, W = data["image"].shape[:2]
        assert bool((data["mask"] == region_mask(part / region["masks"][name], W, H)).all()), name
        got[name] = data["mask"]
    pairs = [(f"cam0/x{k}.png", f"cam1/x{k}.png") for k in range(5)]
    pairs = [(p, q) for p, q in pairs if p in got and q in got]
    assert pairs, "no two training views share a basename; the test would be vacuous"
    for p, q in pairs:  # two cameras see the region differently
        assert not bool((got[p] == got[q]).all()), f"{p} and {q} got the same mask"


def test_a_short_name_does_not_match_an_image_registered_under_a_longer_one():
    from stars_gs_ns.data.datamanager import match_views

    files = [Path("d/images/cam1/x.png"), Path("d/images/x.png"), Path("d/images_2/x.png")]
    assert match_views(files, ["x.png"], known_names=["x.png", "cam1/x.png"]) == [1, 2]
    assert match_views(files, ["cam1/x.png"], known_names=["x.png", "cam1/x.png"]) == [0]


def test_an_image_registered_twice_is_refused(tiny_scene, tmp_path):
    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig

    scene = tmp_path / "dup"
    shutil.copytree(tiny_scene, scene)
    rename_images(scene, lambda n: "view_000.png" if n == "view_001.png" else n)
    with pytest.raises(ValueError) as err:
        load_colmap(scene)
    one_line(err.value, "'view_000.png'", "2 times")
    with pytest.raises(ValueError) as err:
        StarsColmapDataParserConfig(data=scene).setup().get_dataparser_outputs("train")
    one_line(err.value, "'view_000.png'", "2 times")


# ---------------------------------------------------------------- 16-bit images
@pytest.mark.parametrize("scale", [1, 16, 257])  # 8-bit values stored as 16 bits, 12-bit data, full range
def test_16_bit_pngs_train_on_their_pixels(tiny_scene, tmp_path, scale):
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig

    scene = tmp_path / "s16"
    shutil.copytree(tiny_scene, scene)
    for f in sorted((scene / "images").glob("*.png")):
        cv2.imwrite(str(f), cv2.imread(str(f)).astype(np.uint16) * scale)

    def first_image(data: Path):
        outputs = StarsColmapDataParserConfig(data=data).setup().get_dataparser_outputs("train")
        return outputs.image_filenames[0], InputDataset(outputs).get_numpy_image(0)

    ref_path, ref = first_image(tiny_scene)
    path, img = first_image(scene)
    assert Path(path).name == Path(ref_path).name
    assert np.abs(img.astype(int) - ref.astype(int)).max() <= 1

    # a changed source is converted again
    src = scene / "images" / Path(path).name
    cv2.imwrite(str(src), np.full_like(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), 255 * scale))
    _, img = first_image(scene)
    assert img.min() >= 254


# ---------------------------------------------------------------- another scene's partition
@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    """Two tiny scenes (seeds 0 and 1), each with its grid partition."""
    root = tmp_path_factory.mktemp("two_scenes")
    scenes = [make_tiny_scene(root / f"s{seed}", seed=seed) for seed in (0, 1)]
    return [(s, grid_partition(s)) for s in scenes]


def test_eval_seams_refuses_another_scenes_partition(two_scenes):
    from stars_gs_ns.evaluation.seams import seam_report

    (a, part_a), (b, part_b) = two_scenes
    with pytest.raises(ValueError) as err:
        seam_report(a / "gt" / "mesh.ply", a, part_b, tau=0.05)
    one_line(err.value, str(part_b), str(b.resolve()), str(a / "sparse" / "0"), f"--data {a}")
    from stars_gs_ns.partition.io import check_partition_scene, scene_model_dir

    check_partition_scene(load_partition(part_a), part_a, scene_model_dir(a))  # its own: accepted


def test_export_regions_refuses_another_scenes_partition(two_scenes, tmp_path):
    from stars_gs_ns.export.regions import export_regions
    from stars_gs_ns.training.launch import build_config

    (a, part_a), (b, part_b) = two_scenes
    config = build_config(a, tmp_path / "run", 2, rasterizer="torch", extra={"machine.device_type": "cpu"})
    config.pipeline.datamanager.data = a
    config.save_config()
    config_path = config.get_base_dir() / "config.yml"
    with pytest.raises(ValueError) as err:  # before the (missing) checkpoint is loaded
        export_regions(config_path, part_b, tmp_path / "exports")
    one_line(err.value, str(part_b), str(b.resolve()), str(a / "sparse" / "0"))
    from stars_gs_ns.export.regions import run_scene
    from stars_gs_ns.partition.io import check_partition_scene

    assert run_scene(config_path) == (a, a / "sparse" / "0")
    check_partition_scene(load_partition(part_a), part_a, run_scene(config_path)[1])
