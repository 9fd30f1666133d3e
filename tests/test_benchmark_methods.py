"""Benchmark method names: the table's methods and study variants METHOD+OPTION=VALUE."""

from __future__ import annotations

from pathlib import Path

import pytest

from stars_gs_ns.benchmark.methods import METHODS, get_method, parse_methods


def test_study_variant_carries_typed_overrides_and_its_own_name():
    m = get_method("stars-gs+nbr_lambda_max=0.1+refine_every=100+nbr_modulation=false+pipeline.model.rasterizer=torch")
    assert m.kind == "single" and m.model == "stars-gs" and m.name.startswith("stars-gs+")
    assert dict(m.overrides) == {"pipeline.model.nbr_lambda_max": 0.1, "pipeline.model.refine_every": 100,
                                 "pipeline.model.nbr_modulation": False, "pipeline.model.rasterizer": "torch"}
    assert get_method("stars-gs") is METHODS["stars-gs"] and METHODS["stars-gs"].overrides == ()
    # a variant is a different cell: its key material (vars) differs from the base method's
    assert vars(m) != vars(METHODS["stars-gs"])
    assert [x.name for x in parse_methods("splatfacto, 2dgs,stars-gs+flat_lambda=0.1")] == [
        "splatfacto", "2dgs", "stars-gs+flat_lambda=0.1"]


@pytest.mark.parametrize("name, message", [("nosuch+a=1", "unknown benchmark method"),
                                           ("full+refine_every=100", "steps=total"),
                                           ("full+steps=all", "steps=total"),
                                           ("stars-gs+nbr_lambda_max", "OPTION=VALUE")])
def test_bad_method_names_say_what_to_write(name, message):
    with pytest.raises(ValueError, match=message):
        get_method(name)


def test_variant_overrides_reach_the_trainer_config(tmp_path, monkeypatch):
    """train_for_demo applies a variant's overrides on top of the method's schedule."""
    from stars_gs_ns.model.schedule import run_schedule
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.training import launch

    seen = {}
    monkeypatch.setattr(launch, "run_config", lambda config: seen.update(config=config) or tmp_path / "config.yml")
    m = get_method("stars-gs+refine_every=77+flat_lambda=0.5")
    launch.train_for_demo(tmp_path, tmp_path / "out", 10000, m.model, overrides=dict(m.overrides))
    model = seen["config"].pipeline.model
    assert model.refine_every == 77 and model.flat_lambda == 0.5
    scheduled = run_schedule(StarsGSModelConfig(), 10000)
    assert model.neighbourhood.start == scheduled.neighbourhood.start == 2333
    assert model.surf_start_step == scheduled.surf_start_step == 5000
    with pytest.raises(ValueError, match="stars-gs\\+refine_every=ten.*takes int"):
        get_method("stars-gs+refine_every=ten")  # checked on the model's config before anything trains


def test_region_steps_equal_per_region_or_equal_total(tmp_path):
    """`full` trains each region the single model's steps; `full+steps=total` shares them out."""
    from stars_gs_ns.benchmark.run import Benchmark, Scene

    bench = Benchmark(scenes=["tiny:0"], out=tmp_path, iterations=8000, grid=(2, 2))
    scene = Scene("tiny_0", tmp_path / "scenes" / "tiny_0", "tiny")
    full, total, single = get_method("full"), get_method("full+steps=total"), get_method("stars-gs")
    assert full.steps == "per-region" and total.steps == "total" and total.partition == full.partition
    assert bench._iterations(scene, single) == 8000
    assert bench._iterations(scene, full) == 8000 and bench._iterations(scene, total) == 2000
    # --region-iterations sets the per-region schedule only
    bench = Benchmark(scenes=["tiny:0"], out=tmp_path, iterations=8000, region_iterations=3000, grid=(3, 2))
    assert bench._iterations(scene, full) == 3000 and bench._iterations(scene, total) == 8000 // 6
    assert bench._train_key(scene, full) != bench._train_key(scene, total)


def test_export_variants_name_their_base_and_train_nothing_of_their_own():
    m = get_method("stars-gs+neighbourhood.lambda_max=0.1+export.median_threshold=0.7+export.depth=ray")
    assert m.base == "stars-gs+neighbourhood.lambda_max=0.1"
    assert dict(m.export) == {"median_threshold": 0.7, "depth": "ray"}
    assert m.overrides == get_method(m.base).overrides  # the training is the base's
    assert get_method("splatfacto+export.median_threshold=0.6").base == "splatfacto"
    assert METHODS["stars-gs"].export == () and METHODS["stars-gs"].base == "stars-gs"


@pytest.mark.parametrize("name, message", [
    ("stars-gs+export.median_threshold=1.2", "between 0 and 1"),
    ("stars-gs+export.median_threshold=x", "not a number"),
    ("stars-gs+export.depth=mean", "median, ray or expected"),
    ("stars-gs+export.alpha=0.1", "unknown export option"),
    ("2dgs+export.median_threshold=0.7", "2DGS models"),
    ("gt-depth+export.depth=ray", "takes no options"),
    ("full+export.depth=ray", "steps=total")])
def test_bad_export_options_are_refused_before_training(name, message):
    with pytest.raises(ValueError, match=message):
        get_method(name)


def test_export_cell_renders_its_base_model_once(tmp_path, monkeypatch):
    """An export variant trains its base cell when it is missing, never twice, and re-keys only its views."""
    import json

    from stars_gs_ns.benchmark import run as bench_run
    from stars_gs_ns.benchmark.run import Benchmark, Scene, collect

    trained, exported = [], []
    monkeypatch.setattr(bench_run, "train_for_demo", lambda *a, **kw: trained.append(a) or tmp_path / "config.yml")
    monkeypatch.setattr(bench_run, "evaluate_images", lambda config: {"psnr": 21.0})
    monkeypatch.setattr(bench_run, "_gaussian_count", lambda config: 5)

    def fake_export(config, out_dir, **kw):
        exported.append((config, Path(out_dir), kw))
        return {"archive": str(out_dir), "seconds": 0.5}

    monkeypatch.setattr(bench_run, "export_views", fake_export)
    scene = Scene("s", tmp_path / "scene", None)
    out = tmp_path / "bench"
    bench = Benchmark(scenes=(), out=out, iterations=40)
    variant = get_method("stars-gs+export.median_threshold=0.7")
    row = bench.train_cell(scene, variant, out / "cells" / "s" / variant.name)
    assert len(trained) == 1 and row["trained_in"] == "stars-gs" and row["method"] == variant.name
    assert exported[-1][1] == out / "cells" / "s" / variant.name / "views"
    assert exported[-1][2]["median_threshold"] == 0.7 and exported[-1][2]["depth"] == "median"
    base = json.loads((out / "cells" / "s" / "stars-gs" / "train.json").read_text())
    assert row["key"] != base["key"] and row["config"] == base["config"] and row["psnr"] == 21.0
    # done cells are not redone; another threshold is another cell of the same training
    assert bench.train_cell(scene, variant, out / "cells" / "s" / variant.name) == row
    other = get_method("stars-gs+export.median_threshold=0.6")
    assert bench.train_cell(scene, other, out / "cells" / "s" / other.name)["key"] != row["key"]
    assert len(trained) == 1 and len(exported) == 3  # base views, 0.7, 0.6
    rows = {r["method"]: r for r in collect(out, ["s"], ["stars-gs", variant.name, other.name])}
    assert rows[variant.name]["export"] == {"median_threshold": 0.7}
