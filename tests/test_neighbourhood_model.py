"""StarsGSModel with the neighbourhood strategy on: init alignment, graph through densification, losses,
modulation, the accel paths."""

from __future__ import annotations

import torch
from test_model_parts import _nadir_camera

from stars_gs_ns.geometry.gaussians import gaussian_normals, quats_from_normals
from stars_gs_ns.regularization.weights import ramp_weight


def _model(n=80, seed=0, **overrides):
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    g = torch.Generator().manual_seed(seed)
    # a gently tilted, slightly noisy plane: seed normals are well defined
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    z = 0.3 * xy[:, :1] + 0.005 * torch.randn(n, 1, generator=g)
    xyz = torch.cat([xy, z], 1)
    rgb = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    kw = dict(warmup_length=1, refine_every=3, densify_grad_thresh=1e-12, num_downscales=0, cull_alpha_thresh=0.0,
              sh_degree=1, rasterizer="torch", stop_split_at=10)
    nbr = dict(start=0, ramp=4, k=8, lambda_max=1.0, rebuild_every=0)
    for key, value in overrides.items():  # the neighbourhood's own options by their field names
        (nbr if key in NeighbourhoodConfig.__dataclass_fields__ else kw)[key] = value
    model = StarsGSModelConfig(**kw, neighbourhood=NeighbourhoodConfig(**nbr)).setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1, seed_points=(xyz, rgb))
    opts = Optimizers(stars_gs_optimizers(100), model.get_param_groups())
    return model, opts


def test_quats_from_normals_put_the_local_z_axis_on_the_normal():
    n = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    n[0] = torch.tensor([0.0, 0.0, -1.0])  # the degenerate direction of the half-angle formula
    q = quats_from_normals(n)
    scales = torch.tensor([[1.0, 1.0, 0.1]]).expand(200, 3)
    got = gaussian_normals(q, scales)
    assert torch.allclose((got * n).sum(-1).abs(), torch.ones(200), atol=1e-5)


def test_initial_shortest_axes_follow_the_seed_normals():
    model, _ = _model()
    normals = model.gaussian_normals().detach()
    plane_normal = torch.nn.functional.normalize(torch.tensor([-0.3, 0.0, 1.0]), dim=0)
    assert (normals @ plane_normal).abs().median() > 0.97
    s = torch.exp(model.scales.detach())
    assert torch.allclose(s[:, 2], 0.2 * s[:, 0]) and torch.equal(s.argmin(-1), torch.full((80,), 2))
    off, _ = _model(align_init_to_normals=False)
    assert (off.gaussian_normals().detach() @ plane_normal).abs().median() < 0.9  # random rotations


def test_schedule_ramps_from_half_to_full():
    assert ramp_weight(6999, 7000, 15000, 0.01) == 0.0
    assert ramp_weight(7000, 7000, 15000, 0.01) == 0.005
    assert abs(ramp_weight(14500, 7000, 15000, 0.01) - 0.0075) < 1e-12
    assert ramp_weight(40000, 7000, 15000, 0.01) == 0.01


def _train(model, opts, steps, cam):
    model.train()
    losses = []
    for step in range(steps):
        model.step_cb(opts, step)
        out = model.get_outputs(cam)
        batch = {"image": torch.full((32, 48, 3), 0.5)}
        metrics = model.get_metrics_dict(out, batch)  # as nerfstudio's pipeline: metrics, then losses
        loss_dict = model.get_loss_dict(out, batch, metrics)
        sum(loss_dict.values()).backward()
        model.optimizer_step(opts.optimizer_step_all)
        opts.zero_grad_all()
        model.step_post_backward(step)
        # L_nor and L_tan are logged unweighted as metrics; the loss is lambda (L_nor + L_tan)
        losses.append({k: float(v) for k, v in {**loss_dict, **metrics}.items() if k != "gaussian_count"})
        e = model.neighbourhood.graph.edges
        assert e is not None and (e.numel() == 0 or (int(e.min()) >= 0 and int(e.max()) < model.num_points))
    return losses


def test_graph_follows_densification_and_losses_decrease():
    torch.manual_seed(0)
    model, opts = _model()
    # scramble the rotations so the constraints have something to do
    model.gauss_params["quats"].data = torch.randn(80, 4, generator=torch.Generator().manual_seed(3))
    cam = _nadir_camera()
    n0 = model.num_points
    losses = _train(model, opts, 24, cam)
    assert model.num_points > n0  # densification happened with the graph alive
    assert "nbr_normal" in losses[0] and "nbr_tangent" in losses[0]
    lam = [ramp_weight(s, 0, 4, 1.0) for s in range(24)]
    for d, w in zip(losses, lam):
        assert abs(d["nbr_graph"] - w * (d["nbr_normal"] + d["nbr_tangent"])) <= 1e-5 * max(1.0, d["nbr_graph"])
    nor = [d["nbr_normal"] for d in losses]
    assert sum(nor[-4:]) / 4 < 0.8 * sum(nor[:4]) / 4, nor
    # after every Gaussian doubled twice, the incremental graph is still local (edges within the
    # radius) and about as connected as a rebuild; its candidate restriction is tested in
    # test_neighbourhood_graph against the documented rule
    inc = model.neighbourhood.graph.edges
    r = model.neighbourhood.graph.radius
    # within the radius when made; the Gaussians have moved a little since the last update
    assert (model.means[inc[:, 0]] - model.means[inc[:, 1]]).norm(dim=-1).max() < 1.5 * r
    rebuilt = model.neighbourhood.rebuild(model.gauss_params, model.step).edges
    assert 0.3 * len(rebuilt) < len(inc) < 3 * len(rebuilt), (len(inc), len(rebuilt))


def test_modulation_off_or_constraints_off_train_like_the_skeleton():
    """mode='off' and align off: identical parameters to a model with only the flag values
    that do not touch the update (the skeleton path)."""
    cam = _nadir_camera()
    torch.manual_seed(0)
    a, oa = _model(mode="off", align_init_to_normals=False)
    torch.manual_seed(0)
    b, ob = _model(mode="graph", lambda_max=0.0, modulation=False, align_init_to_normals=False)
    for m, o in ((a, oa), (b, ob)):
        torch.manual_seed(1)
        _train_plain(m, o, 6, cam)
    for name in ("means", "scales", "quats", "opacities"):
        assert torch.equal(a.gauss_params[name], b.gauss_params[name]), name


def _train_plain(model, opts, steps, cam):
    model.train()
    for step in range(steps):
        model.step_cb(opts, step)
        out = model.get_outputs(cam)
        sum(model.get_loss_dict(out, {"image": torch.full((32, 48, 3), 0.5)}).values()).backward()
        model.optimizer_step(opts.optimizer_step_all)
        opts.zero_grad_all()
        model.step_post_backward(step)


def test_modulation_damps_updates_of_disagreeing_gaussians():
    model, opts = _model(lambda_max=1e-9)  # losses negligible: isolate the modulation
    cam = _nadir_camera()
    _train_plain(model, opts, 2, cam)
    w = model.neighbourhood.modulator.last_weights
    assert w is not None and w.shape == (model.num_points,)
    assert (w <= 1).all() and (w > 0.2).all() and (w < 0.999).any()


def test_partition_normals_initialise_the_seed_gaussians(tiny_scene, tmp_path):
    """With a partition, seed Gaussians take its robust normals (COLMAP frame rotated into the
    training frame) and its planarity/curvature, matched by COLMAP point id."""
    import numpy as np
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
    from stars_gs_ns.partition.io import load_partition_points
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition, write_partition

    parts = tmp_path / "partitions"
    write_partition(compute_partition(tiny_scene, PartitionConfig(k_total=2)), tiny_scene, PartitionConfig(k_total=2),
                    parts)
    out = StarsColmapDataParserConfig(data=tiny_scene, tau_track=2, partition=parts).setup().get_dataparser_outputs("train")
    meta = out.metadata
    seeds = (meta["points3D_xyz"], meta["points3D_rgb"])
    model = StarsGSModelConfig(rasterizer="torch").setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1, seed_points=seeds,
        metadata=meta)
    part = load_partition_points(parts)
    by_id = {int(i): k for k, i in enumerate(part["point_ids"])}
    rows = [(s, by_id[int(i)]) for s, i in enumerate(meta["points3D_ids"].tolist()) if int(i) in by_id]
    assert len(rows) > 0.5 * len(meta["points3D_ids"])
    s_idx, p_idx = map(np.array, zip(*rows))
    R = meta["colmap_to_ns_rotation"].double().numpy()
    want = torch.from_numpy(part["normal"][p_idx] @ R.T).float()
    got = model.gaussian_normals().detach()[s_idx]
    assert torch.allclose((got * torch.nn.functional.normalize(want, dim=-1)).sum(-1).abs(), torch.ones(len(s_idx)),
                          atol=1e-4)
    assert np.allclose(model.planarity.detach().numpy()[s_idx, 0], part["planarity"][p_idx], atol=1e-6)
    assert np.allclose(model.curvature.detach().numpy()[s_idx, 0], part["curvature"][p_idx], atol=1e-6)


def _compiled_parts(strategy):
    """Every CompiledOnCuda inside the strategy's fast paths (losses and modulation commit)."""
    return strategy.compiled_parts


def test_accel_auto_trains_like_eager_through_densification():
    """accel auto (on CUDA: kernels for both edge passes, torch.compile for the node-sized parts)
    against accel eager (plain torch), with compilation enabled on CPU here and the kernels' entry
    points counted: through densification the two train alike, to rounding, and both edge passes
    really went through the kernels' entry points (off CUDA, their torch references)."""
    from stars_gs_ns.neighbourhood import kernels

    calls = {"losses": 0, "sums": 0}
    real_losses, real_sums = kernels.graph_losses_and_grads, kernels.neighbour_sums

    def counted(name, fn):
        def wrapper(*args):
            calls[name] += 1
            assert args[-1 if name == "sums" else 2].dim() == 2  # off CUDA the kernels' adjacency is not made
            return fn(*args)
        return wrapper

    cam = _nadir_camera()
    runs = []
    for accel in ("eager", "auto"):
        torch.manual_seed(0)
        model, opts = _model(accel=accel)
        parts = _compiled_parts(model.neighbourhood)
        assert (len(parts) == 4) == (accel == "auto")
        for part in parts:
            part.devices = ("cpu",)
        model.gauss_params["quats"].data = torch.randn(80, 4, generator=torch.Generator().manual_seed(3))
        torch.manual_seed(1)
        if accel == "auto":
            kernels.graph_losses_and_grads = counted("losses", real_losses)
            kernels.neighbour_sums = counted("sums", real_sums)
        try:
            runs.append((model, _train(model, opts, 8, cam)))
        finally:
            kernels.graph_losses_and_grads, kernels.neighbour_sums = real_losses, real_sums
    (a, la), (b, lb) = runs
    assert all(not p.failed and p.compiled for p in _compiled_parts(b.neighbourhood))
    assert b.neighbourhood.fast_path["mode"] == "fused" and b.neighbourhood.fast_path["compiled"]
    assert b.neighbourhood.fast_path["fell_back"] == [] and a.neighbourhood.fast_path == {"mode": "eager"}
    assert a.num_points == b.num_points > 80 and calls["losses"] >= 6 and calls["sums"] >= 6
    assert sum("nbr_normal" in x for x in lb) >= 6
    for x, y in zip(la, lb):
        for k in ("nbr_normal", "nbr_tangent"):
            if k in x:
                assert abs(x[k] - y[k]) <= 1e-4 * max(1.0, abs(x[k])), k
    for name in ("means", "scales", "quats", "opacities"):
        assert torch.allclose(a.gauss_params[name], b.gauss_params[name], atol=1e-4, rtol=1e-4), name


def test_accel_auto_gives_the_passes_the_adjacency_of_each_graph(monkeypatch):
    """Where the kernels run (pretended here), each graph value carries `kernels.adjacency` of its
    edges, made with it, and the per-step passes read it; a new graph (the carry-over after
    densification) has its own; eager, or where the kernels do not run: the edge list."""
    from stars_gs_ns.neighbourhood import kernels

    model, _ = _model()
    nbr = model.neighbourhood
    graph = nbr.rebuild(model.gauss_params, model.step)
    assert graph.adjacency is None and graph.passes is graph.edges  # CPU: the edge list
    monkeypatch.setattr(kernels, "usable", lambda device: True)
    graph = nbr.rebuild(model.gauss_params, model.step)
    assert torch.equal(graph.adjacency, kernels.adjacency(graph.edges, model.num_points))
    assert graph.passes is graph.adjacency and nbr.current_graph(model.gauss_params, model.step) is graph
    n = model.num_points
    parent = torch.cat([torch.arange(n), torch.arange(n // 2)])  # a clone of every other row
    for name in ("means", "quats", "scales", "curvature"):
        model.gauss_params[name] = torch.nn.Parameter(model.gauss_params[name].detach()[parent])
    nbr.after_densify(model.gauss_params, parent, n)
    carried = nbr.graph
    assert carried is not graph and carried.nodes == len(parent) and carried.radius == graph.radius
    assert torch.equal(carried.adjacency, kernels.adjacency(carried.edges, len(parent)))
    eager, _ = _model(accel="eager")
    graph = eager.neighbourhood.rebuild(eager.gauss_params, eager.step)
    assert graph.adjacency is None and graph.passes is graph.edges


def test_graph_loss_gradient_is_the_autograd_gradient_of_the_edge_losses():
    """nbr_graph = lambda (L_nor + L_tan) carries gradients computed ahead (at step_cb, without
    autograd); they must equal autograd's through the Gaussians' normals."""
    from stars_gs_ns.neighbourhood.losses import graph_losses

    model, opts = _model(lambda_max=0.3)
    model.gauss_params["quats"].data = torch.randn(80, 4, generator=torch.Generator().manual_seed(3))
    model.train()
    model.step_cb(opts, 2)
    out = model.get_outputs(_nadir_camera())
    loss = model.get_loss_dict(out, {"image": torch.full((32, 48, 3), 0.5)})["nbr_graph"]
    got = torch.autograd.grad(loss, (model.means, model.quats))
    lam = model.neighbourhood.weight(model.step)
    graph = model.neighbourhood.graph
    l_nor, l_tan = graph_losses(model.means, model.gaussian_normals(), graph.edges, graph.length_scale)
    want = torch.autograd.grad(lam * (l_nor + l_tan), (model.means, model.quats))
    assert 0 < lam < 0.3 and torch.allclose(loss, lam * (l_nor + l_tan))
    for a, b in zip(got, want):
        assert torch.allclose(a, b, atol=1e-7, rtol=1e-4) and b.abs().sum() > 0


def test_graph_terms_computed_ahead_are_dropped_when_the_gaussians_changed():
    """The terms launched at step_cb are kept with the graph and the tensors' version counters: an
    in-place write (or a new tensor) in between makes get_loss_dict recompute them."""
    from stars_gs_ns.neighbourhood.accel import edge_losses_and_grads

    model, opts = _model()
    model.train()
    model.step_cb(opts, 2)
    ahead = model.neighbourhood._ahead.terms
    assert model.neighbourhood.terms(model.gauss_params, model.step) is ahead  # unchanged inputs: the launched result is used
    with torch.no_grad():
        model.means.mul_(1.5)
    now = model.neighbourhood.terms(model.gauss_params, model.step)
    want = edge_losses_and_grads(model.means.detach(), model.quats.detach(), model.scales.detach(), model.neighbourhood.graph.edges,
                                 model.neighbourhood.graph.length_scale)
    assert now is not ahead and not torch.equal(now[1], ahead[1])
    for a, b in zip(now, want):
        assert torch.equal(a, b)


def test_side_stream_runs_inline_off_cuda_and_precomputed_loss_scales_its_gradients():
    from stars_gs_ns.neighbourhood.overlap import PrecomputedLoss, SideStream

    side = SideStream()
    x = torch.arange(3.0)
    assert torch.equal(side.run(torch.mul, x, 2.0), 2 * x) and not side.pending
    side.join()  # nothing queued: no-op
    means = torch.zeros(4, 3, requires_grad=True)
    quats = torch.zeros(4, 4, requires_grad=True)
    gm, gq = torch.randn(4, 3), torch.randn(4, 4)
    value = PrecomputedLoss.apply(torch.tensor(2.5), means, quats, gm, gq)
    assert float(value) == 2.5
    (3.0 * value).backward()
    assert torch.equal(means.grad, 3.0 * gm) and torch.equal(quats.grad, 3.0 * gq)


def _benchmark_module(name: str):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_overhead_benchmark_takes_ratios_within_rounds():
    """bench_neighbourhood --rounds: a round in which the host is slow for every mode must not move
    the ratio; the ratio is the median over rounds of mode / off in the same round."""
    bench = _benchmark_module("bench_neighbourhood")
    rows = bench.summarize([dict(times=[10.0, 20.0, 10.0]), dict(times=[11.0, 22.0, 13.0])])
    assert rows[0]["ratio"] == 1.0 and rows[1]["ms"] == 13.0
    assert abs(rows[1]["ratio"] - 1.1) < 1e-12 and abs(rows[1]["hi"] - 1.3) < 1e-12 and abs(rows[1]["lo"] - 1.1) < 1e-12


def test_trace_summary_busy_and_overlap_against_a_time_grid():
    """trace_summary's per-stream busy and overlapped times equal a brute-force count on a 1 us grid
    of random integer intervals on two streams; non-device events are ignored."""
    ts = _benchmark_module("trace_summary")
    g = torch.Generator().manual_seed(3)
    events, grid = [], torch.zeros(2, 400, dtype=torch.bool)
    for k in range(30):
        stream = k % 2
        start = int(torch.randint(0, 350, (1,), generator=g))
        dur = int(torch.randint(1, 40, (1,), generator=g))
        events.append(dict(ph="X", cat="kernel", name=f"k{k % 3}", ts=start, dur=dur, args=dict(stream=7 + stream)))
        grid[stream, start:start + dur] = True
    events.append(dict(ph="X", cat="cpu_op", name="aten::add", ts=0, dur=1000, args={}))
    res = ts.summarize(ts.device_events(dict(traceEvents=events)), steps=2)
    for stream in (0, 1):
        st = res["streams"][7 + stream]
        assert abs(st["busy_ms"] - grid[stream].sum().item() / 1000 / 2) < 1e-12
        assert abs(st["overlap_ms"] - (grid[0] & grid[1]).sum().item() / 1000 / 2) < 1e-12
        assert st["count"] == 7.5
    assert res["span_ms"] == (max(e["ts"] + e["dur"] for e in events[:-1]) - min(e["ts"] for e in events[:-1])) / 2000


def test_graph_scores_edges_by_curvature_not_planarity():
    """The paper's sigma in s_ij is the curvature: the model's graph is build_graph on the curvature,
    and differs from the graph the planarity would give."""
    from stars_gs_ns.neighbourhood.graph import build_graph

    model, _ = _model(n=150)
    g = torch.Generator().manual_seed(5)
    model.gauss_params["planarity"].data = torch.rand(150, 1, generator=g)
    model.gauss_params["curvature"].data = torch.rand(150, 1, generator=g) / 3
    edges = model.neighbourhood.rebuild(model.gauss_params, model.step).edges
    args = (model.means.detach(), model.gaussian_normals().detach())
    nbr = model.config.neighbourhood
    kw = dict(k=nbr.k, r_max=model.neighbourhood.graph.radius, keep_fraction=nbr.keep_fraction)
    assert torch.equal(edges, build_graph(*args, model.curvature[:, 0], **kw))
    assert not torch.equal(edges, build_graph(*args, model.planarity[:, 0], **kw))


def test_stars_gs_densifies_every_250_steps_with_splatfacto_reset_period():
    """The paper densifies every 250 steps; the opacity reset keeps splatfacto's period in steps,
    at the full schedule (config defaults) and in the scaled one the benchmark and regions use."""
    from nerfstudio.models.splatfacto import SplatfactoModelConfig

    from stars_gs_ns.model.schedule import neighbourhood_schedule, short_schedule
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    cfg, splat = StarsGSModelConfig(), SplatfactoModelConfig()
    assert cfg.refine_every == 250
    assert cfg.refine_every * cfg.reset_alpha_every == splat.refine_every * splat.reset_alpha_every == 3000
    for iters, every in ((10000, 250), (20000, 250), (2000, 100), (400, 20)):
        stars = neighbourhood_schedule(short_schedule(cfg, iters), iters)
        base = short_schedule(cfg, iters)
        assert stars.refine_every == every, iters
        period = stars.refine_every * stars.reset_alpha_every
        assert abs(period - 30 * base.refine_every) <= every / 2, (iters, period)
    assert neighbourhood_schedule(cfg, 30000) is cfg
    # the model reads it: gsplat's strategy is built with the interval and the reset period
    model, _ = _model(refine_every=250, reset_alpha_every=12)
    assert model.strategy.refine_every == 250 and model.strategy.reset_every == 3000


def test_paper_forms_of_the_graph_loss_and_radius():
    """loss_reduction=sum gives the paper's sums over i and j in N(i), each edge twice (L_tan
    unscaled), and radius_from=diagonal the paper's r_max = 0.005 x the scene diagonal (here the
    seeds' box, which the Gaussians have not left)."""
    from stars_gs_ns.neighbourhood.losses import graph_losses

    cam = _nadir_camera()
    for reduction in ("mean", "sum"):
        torch.manual_seed(0)
        model, opts = _model(loss_reduction=reduction, refine_every=10**6)
        model.step_cb(opts, 5)
        out = model.get_outputs(cam)
        loss = model.get_loss_dict(out, {"image": out["rgb"].detach()})
        edges, means, normals = model.neighbourhood.graph.edges, model.means.detach(), model.gaussian_normals().detach()
        scale = 1.0 if reduction == "sum" else float(model.neighbourhood.graph.length_scale)
        l_nor, l_tan = graph_losses(means, normals, edges, scale)
        n_e = 2 * len(edges) if reduction == "sum" else 1
        want = model.neighbourhood.weight(model.step) * n_e * (l_nor + l_tan)
        assert torch.allclose(loss["nbr_graph"].detach(), want, rtol=1e-3), (reduction, loss["nbr_graph"], want)
        if reduction == "sum":
            assert float(model.neighbourhood.graph.length_scale) == 1.0 and len(edges) > 10
    model.config.neighbourhood.radius_from = "diagonal"
    means = model.means.detach()
    assert abs(model.neighbourhood.radius(model.gauss_params) - 0.005 * float((means.amax(0) - means.amin(0)).norm())) < 1e-9


def test_fast_path_reports_what_fell_back():
    """`NeighbourhoodStrategy.fast_path`: eager says only so; fused lists each part that went eager
    (a replay whose capture failed, a compile that failed) and whether the compiled parts compiled."""
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    assert NeighbourhoodConfig().setup(accel="eager").fast_path == {"mode": "eager"}
    fused = NeighbourhoodConfig().setup(accel="auto")
    report = fused.fast_path
    assert report["mode"] == "fused" and report["fell_back"] == [] and not report["compiled"]  # nothing ran yet
    assert set(report["captures"]) == {"losses", "commit"} and len(fused.compiled_parts) == 4
    fused.compiled_parts[2].failed = True  # the commit's first compiled part
    fused.modulator.replay.failed = True
    assert fused.fast_path["fell_back"] == ["commit", "torch.compile"]
