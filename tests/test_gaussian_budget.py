"""The per-model Gaussian budget `max_gaussians`, enforced by densification (lowest
opacity pruned first, through gsplat's ops.remove inside the parent-tracking block), the seed cut,
its validation, and the benchmark's --max-gaussians (cell key, result rows, region and variant paths)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_model_parts import _nadir_camera

from stars_gs_ns.model import budget, densify
from stars_gs_ns.model.budget import budget_prune_mask, seed_keep_rows
from stars_gs_ns.model.stars_gs import STRUCTURE_ATTRIBUTES

CAP = 120
"""Budget of the training runs: 80 seeds grow to 160 at step 6 and to 240+ at step 9 unbudgeted."""


# ---------------------------------------------------------------- the pure rule
def test_prune_mask_removes_exactly_the_lowest_opacities_with_deterministic_ties():
    g = torch.Generator().manual_seed(0)
    opac = torch.randn(500, 1, generator=g)
    remove = budget_prune_mask(opac, 300)
    assert remove.shape == (500,) and remove.dtype == torch.bool and int(remove.sum()) == 200
    assert opac[remove].max() < opac[~remove].min()  # distinct values: exactly the 200 lowest
    assert not budget_prune_mask(opac, 500).any() and not budget_prune_mask(opac, 10**6).any()
    # ties: the later row goes first (gsplat appends its children at the end)
    ties = torch.tensor([0.5, 0.1, 0.1, 0.9, 0.1])
    assert budget_prune_mask(ties, 3).tolist() == [False, False, True, False, True]
    assert budget_prune_mask(ties, 3).tolist() == budget_prune_mask(ties.clone(), 3).tolist()
    # an explicit tie order: earlier in it goes first among equals
    assert budget_prune_mask(ties, 3, tie_order=torch.tensor([1, 2, 4, 0, 3])).tolist() == [
        False, True, True, False, False]
    # logits keep an order that float32 sigmoid saturates into ties
    logits = torch.tensor([30.0, 20.0, 40.0])
    assert torch.sigmoid(logits).unique().numel() == 1
    assert budget_prune_mask(logits, 2).tolist() == [False, True, False]


def test_seed_subset_is_fixed_random_and_leaves_the_global_rng_alone():
    assert seed_keep_rows(50, None) is None and seed_keep_rows(50, 50) is None
    torch.manual_seed(1)
    a = seed_keep_rows(1000, 100)
    state = torch.get_rng_state()
    torch.manual_seed(2)
    b = seed_keep_rows(1000, 100)
    assert torch.equal(a, b) and len(a) == 100 and torch.equal(a, a.sort().values) and len(a.unique()) == 100
    torch.manual_seed(1)
    seed_keep_rows(1000, 100)
    assert torch.equal(torch.get_rng_state(), state)
    assert a.float().mean().sub(500).abs() < 100  # spread over the rows, not a prefix or suffix


# ---------------------------------------------------------------- the model
def _model(cls="stars-gs", n=80, **overrides):
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.model.two_dgs import Stars2DGSModelConfig
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    g = torch.Generator().manual_seed(0)
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    xyz = torch.cat([xy, 0.3 * xy[:, :1] + 0.005 * torch.randn(n, 1, generator=g)], 1)
    rgb = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    # every visible Gaussian grows at each refine step (6 and 9: step 3 is in the reset pause)
    kw = dict(warmup_length=1, refine_every=3, densify_grad_thresh=1e-12, num_downscales=0, cull_alpha_thresh=0.0,
              sh_degree=1, rasterizer="torch", stop_split_at=10)
    if cls == "stars-gs":
        mode = overrides.pop("mode", "graph")
        kw.update(neighbourhood=NeighbourhoodConfig(mode=mode, start=0, ramp=4, k=8, lambda_max=1.0, rebuild_every=0))
        config_cls = StarsGSModelConfig
    else:
        kw.update(dist_start_step=0, normal_start_step=0)
        config_cls = Stars2DGSModelConfig
    kw.update(overrides)
    model = config_cls(**kw).setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                                   seed_points=(xyz, rgb))
    return model, Optimizers(stars_gs_optimizers(100), model.get_param_groups())


def _train(model, opts, steps=10, on_prune=None):
    """Train steps 1 .. steps - 1 (step 0 would reset the opacities to 2 x cull_alpha_thresh = 0,
    making them all equal); returns the Gaussian count after each. Before every refine step the
    planarity holds each row's index, so afterwards it names the row's parent (with the graph off,
    nothing re-estimates it); `on_prune(opacities before, model)` runs after each refine step."""
    model.train()
    cam, counts = _nadir_camera(), []
    for step in range(1, steps):
        model.step_cb(opts, step)
        out = model.get_outputs(cam)
        sum(model.get_loss_dict(out, {"image": torch.full((32, 48, 3), 0.5)}).values()).backward()
        model.optimizer_step(opts.optimizer_step_all)
        opts.zero_grad_all()
        refine = densify.refines_at(model.strategy, step)
        if refine:
            before = model.opacities.detach().clone()
            model.gauss_params["planarity"].data = torch.arange(model.num_points, dtype=torch.float32)[:, None]
        model.step_post_backward(step)
        counts.append(model.num_points)
        for name in STRUCTURE_ATTRIBUTES:
            assert model.gauss_params[name].shape[0] == model.num_points, name
        assert model.strategy_state["grad2d"].shape[0] == model.num_points
        e = model.neighbourhood.graph and model.neighbourhood.graph.edges
        assert e is None or e.numel() == 0 or (int(e.min()) >= 0 and int(e.max()) < model.num_points)
        if refine and on_prune is not None:
            on_prune(before, model)
    return counts


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: one thread is faster, and much faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def recorded(monkeypatch):
    """The opacities each budget prune saw."""
    seen = []
    real = budget.budget_prune_mask

    def spy(opacities, max_gaussians, tie_order=None):
        seen.append(opacities.detach().clone()[:, 0])
        return real(opacities, max_gaussians, tie_order)

    monkeypatch.setattr(budget, "budget_prune_mask", spy)
    return seen


def test_budget_caps_every_refine_step_and_keeps_the_most_opaque(recorded):
    torch.manual_seed(0)
    model, opts = _model(max_gaussians=CAP, mode="off", surface_reg="none")
    checks = []

    def check(before, model):
        parent = model.planarity.detach()[:, 0].round().long()  # row -> its row before the step
        # structure attributes followed the surviving rows: each row's opacity is its parent's
        assert torch.equal(model.opacities.detach(), before[parent])
        if recorded and len(checks) < len(recorded):
            at_prune = recorded[-1]
            kept = model.opacities.detach()[:, 0].sort().values
            assert torch.equal(kept, at_prune.sort().values[-CAP:])  # the CAP most opaque survive
        checks.append(model.num_points)

    counts = _train(model, opts, on_prune=check)
    assert max(counts) <= CAP and counts[-1] == CAP
    assert len(recorded) == 2 and all(len(r) > CAP for r in recorded)  # it grew past the cap and was cut twice
    assert len(checks) == 2


def test_budget_with_the_graph_keeps_the_graph_and_attributes_on_the_survivors(recorded):
    torch.manual_seed(0)
    model, opts = _model(max_gaussians=CAP)
    counts = _train(model, opts)  # asserts, each step, edges within the current Gaussians
    assert max(counts) <= CAP and counts[-1] == CAP and len(recorded) == 2
    edges = model.neighbourhood.graph.edges
    assert edges.numel() > 0 and model.neighbourhood.graph.nodes == CAP
    # optimizer moments were sliced with the rows: one more Adam step works
    model.step_cb(opts, 10)
    out = model.get_outputs(_nadir_camera())
    sum(model.get_loss_dict(out, {"image": torch.full((32, 48, 3), 0.5)}).values()).backward()
    model.optimizer_step(opts.optimizer_step_all)
    state = opts.optimizers["means"].state[model.means]
    assert state["exp_avg"].shape == model.means.shape


def test_without_budget_the_same_run_grows_past_it():
    torch.manual_seed(0)
    model, opts = _model(mode="off", surface_reg="none")
    counts = _train(model, opts, steps=7)  # through the first refine step
    assert counts[-1] > CAP


def test_budget_holds_for_stars_2dgs(recorded):
    torch.manual_seed(0)
    model, opts = _model("stars-2dgs", max_gaussians=CAP)
    counts = _train(model, opts)
    assert max(counts) <= CAP and counts[-1] == CAP and len(recorded) == 2


def test_seed_points_over_the_budget_are_cut_to_a_fixed_subset():
    torch.manual_seed(0)
    a, _ = _model(max_gaussians=50)
    torch.manual_seed(1)
    b, _ = _model(max_gaussians=50)
    full, _ = _model()
    assert a.num_points == 50 and all(a.gauss_params[k].shape[0] == 50 for k in a.gauss_params)
    assert torch.equal(a.means, b.means)
    assert torch.equal(a.means.detach(), full.means.detach()[seed_keep_rows(80, 50)])


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "none"])
def test_invalid_budget_says_what_is_wrong_in_one_line(bad):
    from stars_gs_ns.benchmark.run import Benchmark
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    with pytest.raises(ValueError, match=r"max_gaussians .*must be an integer >= 1") as err:
        StarsGSModelConfig(max_gaussians=bad)
    assert "\n" not in str(err.value) and "unset for no budget" in str(err.value)
    if not isinstance(bad, str):
        with pytest.raises(ValueError, match="must be an integer >= 1"):
            Benchmark(max_gaussians=bad)


def test_budget_set_after_construction_is_checked_at_setup():
    """Dotted overrides (train_for_demo, Train.extra) set the field after __post_init__."""
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    cfg = StarsGSModelConfig(rasterizer="torch")
    cfg.max_gaussians = 0
    with pytest.raises(ValueError, match="max_gaussians 0: must be an integer >= 1"):
        cfg.setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                  seed_points=(torch.rand(20, 3), torch.zeros(20, 3, dtype=torch.uint8)))


# ---------------------------------------------------------------- benchmark
def test_budget_variant_and_option_reach_the_model_config(tmp_path, monkeypatch):
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.training import launch

    m = get_method("stars-gs+max_gaussians=4000")
    assert dict(m.overrides) == {"pipeline.model.max_gaussians": 4000}
    with pytest.raises(ValueError, match="stars-gs\\+max_gaussians=0.*>= 1"):
        get_method("stars-gs+max_gaussians=0")
    seen = {}
    monkeypatch.setattr(launch, "run_config", lambda config: seen.update(config=config) or tmp_path / "config.yml")
    launch.train_for_demo(tmp_path, tmp_path / "out", 100, m.model, overrides=dict(m.overrides))
    assert seen["config"].pipeline.model.max_gaussians == 4000
    launch.train_for_demo(tmp_path, tmp_path / "out", 100, "stars-2dgs", max_gaussians=777)
    assert seen["config"].pipeline.model.max_gaussians == 777
    launch.train_for_demo(tmp_path, tmp_path / "out", 100, "stars-gs", max_gaussians=5, overrides=dict(m.overrides))
    assert seen["config"].pipeline.model.max_gaussians == 4000  # the variant's own wins
    with pytest.raises(ValueError, match="splatfacto"):
        launch.train_for_demo(tmp_path, tmp_path / "out", 100, "splatfacto", max_gaussians=5)


def test_benchmark_rows_and_keys_carry_the_budget(tmp_path, monkeypatch):
    from stars_gs_ns.benchmark import run as bench_run
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.benchmark.run import Benchmark, Scene, collect
    from stars_gs_ns.utils.fingerprint import config_key
    from stars_gs_ns.site import command

    trains = []
    monkeypatch.setattr(command.Train, "main", lambda self: trains.append(self) or tmp_path / "config.yml")
    singles = []
    monkeypatch.setattr(bench_run, "train_for_demo",
                        lambda *a, **kw: singles.append((a, kw)) or tmp_path / "config.yml")
    monkeypatch.setattr(bench_run, "evaluate_images", lambda config: {"psnr": 20.0})
    monkeypatch.setattr(bench_run, "export_views", lambda *a, **kw: {"archive": str(tmp_path / "views")})
    monkeypatch.setattr(bench_run, "_gaussian_count", lambda config: 7)
    scene = Scene("s", tmp_path / "scene", None)
    scene.path.mkdir()  # `stars-gs train` checks that --data is a folder when it is built
    out = tmp_path / "bench"
    capped = Benchmark(scenes=(), out=out, iterations=40, region_iterations=30, max_gaussians=900)
    plain = Benchmark(scenes=(), out=out, iterations=40, region_iterations=30)
    stars, grid = get_method("stars-gs"), get_method("grid")

    # keys: a budgeted cell is another cell; unbudgeted cells keep their earlier keys
    assert capped._train_key(scene, stars) != plain._train_key(scene, stars)
    assert capped._train_key(scene, grid) != plain._train_key(scene, grid)
    # an unbudgeted cell keeps the key it had before budgets (and region step modes) existed
    before = {k: v for k, v in vars(stars).items() if k not in ("steps", "export")}
    assert plain._train_key(scene, stars) == config_key([before, str(scene.path), 40, None, (2, 2), 1, 0])
    assert Benchmark(scenes=(), max_gaussians=901, iterations=40)._train_key(scene, stars) != capped._train_key(
        scene, stars)

    row = capped.train_cell(scene, stars, out / "cells" / "s" / "stars-gs")
    assert (row["max_gaussians"], row["iterations"], row["region_iterations"]) == (900, 40, None)
    assert singles[-1][1]["max_gaussians"] == 900
    row = capped.train_cell(scene, grid, out / "cells" / "s" / "grid")
    assert (row["max_gaussians"], row["iterations"], row["region_iterations"]) == (900, 30, 30)
    from stars_gs_ns.training.region_job import region_config

    job = trains[-1]._region_job(out, out / "partitions", 0)  # what every region model's config gets
    assert job.max_gaussians == 900 and region_config(job).pipeline.model.max_gaussians == 900
    variant = get_method("stars-gs+max_gaussians=4000")
    row = plain.train_cell(scene, variant, out / "cells" / "s" / variant.name)
    assert row["max_gaussians"] == 4000
    # an unbudgeted row says None; rows without the fields get them in collect
    row = plain.train_cell(scene, get_method("2dgs"), out / "cells" / "s" / "2dgs")
    assert row["max_gaussians"] is None and row["region_iterations"] is None
    old = out / "cells" / "s" / "no-refine"
    old.mkdir(parents=True)
    (old / "train.json").write_text(json.dumps({"key": "k", "scene": "s", "method": "no-refine", "iterations": 25}))
    rows = {r["method"]: r for r in collect(out, ["s"], ["stars-gs", "grid", "2dgs", "no-refine"])}
    assert rows["no-refine"]["max_gaussians"] is None and rows["no-refine"]["region_iterations"] == 25
    assert rows["grid"]["max_gaussians"] == 900 and rows["2dgs"]["region_iterations"] is None
    for r in rows.values():
        assert {"max_gaussians", "iterations", "region_iterations"} <= set(r)
    # splatfacto is nerfstudio's own model: a budget there is refused before anything trains
    with pytest.raises(ValueError, match="splatfacto.*no Gaussian budget"):
        Benchmark(scenes=(), out=out, methods="splatfacto,stars-gs", max_gaussians=900, stage="gpu").main()
    assert Path(out).exists()
