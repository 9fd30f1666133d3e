"""Unit tests of the model's pure pieces: geometry, shape features, dispatch, LPIPS, checkpoints."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from stars_gs_ns import render
from stars_gs_ns.geometry.gaussians import gaussian_normals, orient_towards, quat_to_rotmat, shortest_axis
from stars_gs_ns.partition.features import covariance_features


def test_quat_to_rotmat_is_rotation_and_matches_axis_angle():
    q = torch.randn(50, 4, dtype=torch.float64)
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(50, dtype=torch.float64))
    # 90 degrees about z maps x to y
    half = math.pi / 4
    Rz = quat_to_rotmat(torch.tensor([[math.cos(half), 0.0, 0.0, math.sin(half)]], dtype=torch.float64))[0]
    assert torch.allclose(Rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)


def test_gaussian_normal_is_shortest_axis_and_differentiable():
    half = math.pi / 4
    quats = torch.tensor([[1.0, 0, 0, 0], [math.cos(half), math.sin(half), 0, 0]], requires_grad=True)
    scales = torch.tensor([[1.0, 1.0, 0.01], [1.0, 0.01, 1.0]])
    n = gaussian_normals(quats, scales)
    assert torch.allclose(n[0].abs(), torch.tensor([0.0, 0, 1]), atol=1e-6)
    # rotating 90 degrees about x maps the local y axis (shortest for the second) to world z
    assert torch.allclose(n[1].abs(), torch.tensor([0.0, 0, 1]), atol=1e-6)
    n.sum().backward()
    assert quats.grad is not None and torch.isfinite(quats.grad).all() and quats.grad.abs().sum() > 0


def test_gaussian_normal_is_the_rotation_column_of_the_shortest_axis():
    """Same values and gradients as building R(q) and taking the argmin-scale column."""
    g = torch.Generator().manual_seed(0)
    quats = torch.randn(200, 4, generator=g, dtype=torch.float64, requires_grad=True)
    scales = torch.randn(200, 3, generator=g, dtype=torch.float64)
    n = gaussian_normals(quats, scales)
    ref = quat_to_rotmat(quats).gather(2, scales.argmin(-1)[:, None, None].expand(-1, 3, 1)).squeeze(-1)
    assert torch.allclose(n, ref, atol=1e-12)
    probe = torch.randn(200, 3, generator=g, dtype=torch.float64)
    (g1,) = torch.autograd.grad((n * probe).sum(), quats)
    (g2,) = torch.autograd.grad((ref * probe).sum(), quats)
    assert torch.allclose(g1, g2, atol=1e-12)


def test_shortest_axis_matches_argmin_including_ties():
    """Every ordering and tie pattern of three values (drawn from {0, 1, 2}) plus random rows."""
    import itertools

    rows = torch.tensor(list(itertools.product([0.0, 1.0, 2.0], repeat=3)))
    rows = torch.cat([rows, torch.randn(500, 3, generator=torch.Generator().manual_seed(1))])
    got = shortest_axis(rows)
    assert got.dtype == torch.bool and torch.equal(got.sum(-1), torch.ones(len(rows), dtype=torch.long))
    assert torch.equal(got.int().argmax(-1), rows.argmin(-1))


def test_orient_towards_camera():
    n = torch.tensor([[0.0, 0, 1], [0.0, 0, -1]])
    means = torch.zeros(2, 3)
    out = orient_towards(n, means, torch.tensor([0.0, 0, 5]))
    assert torch.equal(out, torch.tensor([[0.0, 0, 1], [0.0, 0, 1]]))


def test_covariance_features_plane_line_and_blob():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]
    f = covariance_features(plane, k=20)
    assert f["planarity"].mean() > 0.5 and f["curvature"].max() < 1e-6
    assert np.allclose(np.abs(f["normal"][:, 2]), 1.0, atol=1e-6)
    line = np.c_[np.linspace(0, 5, 300), np.zeros(300), np.zeros(300)]
    fl = covariance_features(line, k=20)
    assert fl["linearity"].min() > 0.99 and fl["planarity"].max() < 0.01
    blob = rng.normal(size=(2000, 3))
    fb = covariance_features(blob, k=30)
    assert fb["sphericity"].mean() > 0.2 and fb["curvature"].mean() > 0.1
    assert 0 <= fb["curvature"].max() <= 1 / 3 + 1e-9  # l3 / (l1 + l2 + l3) <= 1/3


def test_resolve_backend():
    assert render.resolve_backend("auto", "cpu") == "torch"
    assert render.resolve_backend("torch", "cpu") == "torch"
    with pytest.raises(ValueError, match="needs a CUDA device"):
        render.resolve_backend("gsplat", "cpu")
    with pytest.raises(ValueError, match="unknown rasterizer"):
        render.resolve_backend("vulkan", "cpu")  # type: ignore[arg-type]


def test_lazy_lpips_unavailable_offline(monkeypatch, tmp_path):
    from stars_gs_ns.evaluation import lpips as lp

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))  # an empty hub cache
    metric = lp.LazyLPIPS()
    x = torch.rand(1, 3, 32, 32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert metric(x, x) is None
        assert metric(x, x) is None
    assert sum("LPIPS unavailable" in str(w.message) for w in caught) == 1  # one warning, not one per call


def test_checkpoint_with_numpy_scalars_loads_weights_only(tmp_path):
    from stars_gs_ns.utils.checkpoints import allow_nerfstudio_checkpoints

    allow_nerfstudio_checkpoints()
    path = tmp_path / "x.ckpt"
    torch.save({"schedulers": {"means": {"_last_lr": [np.float64(1e-4)]}}, "w": torch.ones(2)}, path)
    loaded = torch.load(path, map_location="cpu")  # torch >= 2.6 default: weights_only=True
    assert loaded["schedulers"]["means"]["_last_lr"][0] == pytest.approx(1e-4)


def _tiny_model(n=60, seed=0):
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    g = torch.Generator().manual_seed(seed)
    xyz = torch.cat([torch.rand(n, 2, generator=g) * 2 - 1, torch.rand(n, 1, generator=g) * 0.2], dim=1)
    rgb = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    cfg = StarsGSModelConfig(warmup_length=1, refine_every=2, densify_grad_thresh=1e-12, num_downscales=0,
                             cull_alpha_thresh=0.0, sh_degree=1, rasterizer="torch")
    model = cfg.setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                      seed_points=(xyz, rgb))
    opts = Optimizers(stars_gs_optimizers(100), model.get_param_groups())
    return model, opts


def _nadir_camera():
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.tensor([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0]]])  # OpenGL: looks down -z
    return Cameras(camera_to_worlds=c2w, fx=60.0, fy=60.0, cx=24.0, cy=16.0, width=48, height=32)


def test_structure_attributes_follow_densification_and_reload():
    model, opts = _tiny_model()
    model.gauss_params["planarity"].data = torch.arange(60, dtype=torch.float32)[:, None] / 100
    model.gauss_params["curvature"].data = torch.arange(60, dtype=torch.float32)[:, None] / 1000
    before = model.gauss_params["planarity"].data.clone()
    cam = _nadir_camera()
    model.train()
    for step in range(1, 5):
        model.step_cb(opts, step)
        out = model.get_outputs(cam)
        out["rgb"].mean().backward()
        model.optimizer_step(opts.optimizer_step_all)
        opts.zero_grad_all()
        model.step_post_backward(step)
    n = model.num_points
    assert n > 60  # everything visible was duplicated or split
    pl, cu = model.gauss_params["planarity"].data, model.gauss_params["curvature"].data
    assert pl.shape == (n, 1) and cu.shape == (n, 1)
    # every new Gaussian carries its parent's attributes (ids are encoded in the values)
    ids_p = torch.round(pl[:, 0] * 100).long()
    ids_c = torch.round(cu[:, 0] * 1000).long()
    assert torch.equal(ids_p, ids_c)
    assert set(ids_p.tolist()) <= set(range(60))
    assert torch.allclose(pl, before[ids_p])
    # zero learning rate: the attributes themselves never moved
    assert torch.allclose(pl[:, 0] * 100, ids_p.float(), atol=1e-4)

    # a reload into a fresh model of another size restores them
    state = model.state_dict()
    fresh, _ = _tiny_model(n=7, seed=1)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.gauss_params["planarity"].data, pl)
    assert fresh.num_points == n


def test_refines_at_matches_gsplat_default_strategy():
    """Structure attributes follow their parents only at the steps where gsplat may grow or
    prune: the predicate must flag every step at which DefaultStrategy really refines."""
    from gsplat.strategy import DefaultStrategy

    from stars_gs_ns.model.densify import refines_at

    strategy = DefaultStrategy(refine_start_iter=5, refine_stop_iter=60, refine_every=4, reset_every=20,
                               pause_refine_after_reset=6, verbose=False)
    calls = []
    strategy._grow_gs = lambda params, optimizers, state, step: calls.append(step) or (0, 0)
    strategy._prune_gs = lambda params, optimizers, state, step: 0
    strategy._update_state = lambda *a, **k: None
    state = {"grad2d": torch.zeros(1), "count": torch.zeros(1), "radii": torch.zeros(1)}
    params = {"opacities": torch.nn.Parameter(torch.zeros(3, 1))}
    optimizers = {"opacities": torch.optim.Adam([params["opacities"]], lr=0.0)}
    for step in range(80):
        strategy.step_post_backward(params, optimizers, state, step, info={})
    predicted = [s for s in range(80) if refines_at(strategy, s)]
    assert predicted == calls and len(calls) > 5
