"""The model's one strategy (`model.densify.StarsStrategy`): parents derived through gsplat's ops,
the graph as an immutable value, and the update modulation as one explicit call in the trainer's step."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from stars_gs_ns.model.densify import PARENT, StarsStrategy
from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig, NeighbourhoodGraph

N = 200


def _random_gaussians(seed=0):
    """Random Gaussians in splatfacto's layout, one Adam each (with moments, which gsplat's ops
    slice), and two structure attributes without an optimizer. Every row's colour is unique."""
    g = torch.Generator().manual_seed(seed)
    tensors = {
        "means": torch.randn(N, 3, generator=g),
        # log scales: about half of the rows below the duplicate/split threshold of 0.01
        "scales": torch.log(torch.rand(N, 3, generator=g) * 0.02),
        "quats": torch.randn(N, 4, generator=g),
        "opacities": torch.logit(torch.rand(N, 1, generator=g) * 0.98 + 0.01),
        "features_dc": torch.randn(N, 3, generator=g),
    }
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(v) for k, v in tensors.items()})
    optimizers = {}
    for name, p in params.items():
        optimizers[name] = torch.optim.Adam([p], lr=1e-3)
        p.grad = torch.randn(p.shape, generator=g)
        optimizers[name].step()
    params["planarity"] = torch.nn.Parameter(torch.rand(N, 1, generator=g), requires_grad=False)
    params["curvature"] = torch.nn.Parameter(torch.rand(N, 1, generator=g) / 3, requires_grad=False)
    return params, optimizers, g


def _info(g):
    """A render's `info` for one camera: every Gaussian seen, half of them with a large 2D gradient."""
    means2d = torch.zeros(1, N, 2, requires_grad=True)
    means2d.grad = torch.randn(1, N, 2, generator=g) * torch.where(torch.rand(N, generator=g) < 0.5, 1.0, 1e-9)[:, None]
    return {"means2d": means2d, "width": 64, "height": 48, "n_cameras": 1, "radii": torch.full((1, N), 3),
            "gaussian_ids": None}


@pytest.mark.parametrize("steady", [True, False])
@pytest.mark.parametrize("budget", [None, 230])
def test_parents_from_gsplats_ops_match_a_brute_force_reference(steady, budget):
    """gsplat duplicates, splits and prunes (and the budget prunes) at a refine step; each row's
    derived parent must be the old row it came from, found by brute force: the old row whose colour
    (copied unchanged by every op) it has, with the same quaternion, the same mean for a duplicate
    or the original, and for a split child the parent's scales / 1.6 and a mean within a few of the
    parent's scales. The structure attributes follow their parents."""
    params, optimizers, g = _random_gaussians()
    old = {k: v.detach().clone() for k, v in params.items()}
    strategy = StarsStrategy(refine_start_iter=0, refine_every=1, reset_every=10**6, refine_stop_iter=10**6,
                             grow_grad2d=2e-4, grow_scale3d=0.01, prune_opa=0.1, steady=steady,
                             max_gaussians=budget, structure=("planarity", "curvature"))
    state = strategy.initialize_state()
    parent = strategy.step_post_backward(params, optimizers, state, step=1, info=_info(g))
    assert PARENT not in state and parent.dtype == torch.int64
    n = params["means"].shape[0]
    assert parent.shape == (n,) and state["grad2d"].shape == (n,)

    colours = params["features_dc"].detach()
    match = (colours[:, None, :] == old["features_dc"][None, :, :]).all(-1)  # [n, N]
    assert torch.equal(match.sum(1), torch.ones(n, dtype=torch.long))  # a unique old row each
    reference = match.float().argmax(1)
    assert torch.equal(parent, reference)

    p = parent
    assert torch.equal(params["quats"].detach(), old["quats"][p])
    same_mean = (params["means"].detach() == old["means"][p]).all(-1)
    split = torch.isclose(params["scales"].detach(), old["scales"][p] - torch.log(torch.tensor(1.6))).all(-1)
    assert (same_mean | split).all() and same_mean.any() and split.any()
    reach = 5 * torch.exp(old["scales"][p]).amax(-1)
    assert ((params["means"].detach() - old["means"][p]).norm(dim=-1) <= reach).all()
    copies = torch.bincount(p, minlength=N)
    assert (copies == 0).any() and (copies == 2).any()  # rows pruned, rows duplicated or split
    if budget is not None:
        assert n == budget
    for name in ("planarity", "curvature"):
        assert torch.equal(params[name].detach(), old[name][p]) and not params[name].requires_grad
    for name, opt in optimizers.items():  # moments sliced with the rows
        assert opt.state[params[name]]["exp_avg"].shape == params[name].shape


def test_a_step_that_does_not_refine_only_accumulates_statistics():
    params, optimizers, g = _random_gaussians()
    before = {k: v for k, v in params.items()}
    strategy = StarsStrategy(refine_start_iter=0, refine_every=2, reset_every=10**6, structure=("planarity",))
    state = strategy.initialize_state()
    assert strategy.step_post_backward(params, optimizers, state, step=1, info=_info(g)) is None
    assert all(params[k] is v for k, v in before.items()) and list(params) == list(before)
    assert state["count"].sum() == N and PARENT not in state


def _graph_strategy(**options):
    return NeighbourhoodConfig(start=0, ramp=0, lambda_max=1.0, rebuild_every=0, r_max=0.5, **options).setup(
        accel="eager")


def _params(n=60, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g)
    means[:, 2] *= 0.1
    return {"means": means, "quats": torch.randn(n, 4, generator=g),
            "scales": torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01),
            "curvature": torch.rand(n, 1, generator=g) * 0.1}


def test_the_graph_is_a_value_replaced_never_changed():
    """A rebuild or a carry-over makes a new graph; the old value keeps its fields and tensors."""
    nbr = _graph_strategy()
    params = _params()
    first = nbr.current_graph(params, 0)
    assert isinstance(first, NeighbourhoodGraph) and first.nodes == 60 and first.built_at == 0
    assert nbr.current_graph(params, 5) is first  # nothing due: the same value
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.edges = first.edges[:1]
    edges, scale = first.edges.clone(), first.length_scale.clone()

    parent = torch.cat([torch.arange(60), torch.arange(0, 60, 3)])
    grown = {k: v[parent] for k, v in params.items()}
    nbr.after_densify(grown, parent, 60)
    carried = nbr.graph
    assert carried is not first and carried.nodes == len(parent)
    assert (carried.radius, carried.built_at) == (first.radius, first.built_at)
    assert torch.equal(first.edges, edges) and torch.equal(first.length_scale, scale) and first.nodes == 60

    rebuilt = nbr.rebuild(grown, 9)
    assert rebuilt is nbr.graph and rebuilt is not carried and rebuilt.built_at == 9
    # a different Gaussian count makes the graph stale: rebuilt at the next use
    assert nbr.current_graph(params, 10).nodes == 60


def test_losses_ahead_belong_to_their_graph():
    """The terms launched at step_begin are used for the graph they were computed over only."""
    nbr = _graph_strategy()
    params = _params()
    nbr.step_begin(params, 0)
    ahead = nbr._ahead.terms
    assert nbr.terms(params, 0) is ahead
    nbr.rebuild(params, 0)  # a new graph value with the same edges
    again = nbr.terms(params, 0)
    assert again is not ahead
    for a, b in zip(again, ahead):
        assert torch.equal(a, b)


def test_the_trainer_takes_one_modulated_step_per_iteration(tiny_scene, tmp_path):
    """Through nerfstudio's loop (the stars-gs trainer, as `ns-train stars-gs` runs it) each
    iteration steps the optimizers once, inside `model.optimizer_step`, which commits the modulation
    once on every step with the graph on; no hook is left on any optimizer."""
    from stars_gs_ns.training.launch import build_config
    from stars_gs_ns.training.trainer import ModelStepOptimizers

    iterations, start = 6, 2
    extra = {"machine.device_type": "cpu", "pipeline.model.schedule": "fixed", "pipeline.model.num_downscales": 0,
             "pipeline.model.neighbourhood.start": start, "pipeline.model.neighbourhood.ramp": 2,
             "pipeline.model.warmup_length": 100}
    config = build_config(tiny_scene, tmp_path, iterations, rasterizer="torch", experiment_name="once", extra=extra)
    config.steps_per_save = 10**6
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    model = trainer.pipeline.model
    assert isinstance(trainer.optimizers, ModelStepOptimizers)
    calls, commits = [], []
    step_around, modulator = model.optimizer_step, model.neighbourhood.modulator
    commit = modulator.commit

    def counting_step(step_fn=None):
        calls.append(model.step)
        return step_around(step_fn)

    def counting_commit(*args):
        commits.append(model.step)
        return commit(*args)

    model.optimizer_step, modulator.commit = counting_step, counting_commit
    trainer.train()
    assert calls == list(range(iterations))
    assert commits == list(range(start, iterations))
    assert modulator.last_weights.shape == (model.num_points,) and (modulator.last_weights < 1).any()
    for opt in trainer.optimizers.optimizers.values():
        assert not opt._optimizer_step_pre_hooks and not opt._optimizer_step_post_hooks
