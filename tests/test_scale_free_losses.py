"""Every training loss of stars-gs is scale-free: the same scene in units 100 times smaller (as
`auto_scale_poses` shrinks a city) gives the same loss values. (Not the same trajectory: splatfacto's
learning rate of the means is in scene units, which `auto_scale_poses` exists to fix.)"""

import pytest
import torch


def _scene_model(scale: float, **overrides):
    from nerfstudio.cameras.cameras import Cameras
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.optimizers import Optimizers

    from method_configs.stars_gs import stars_gs_optimizers
    from stars_gs_ns.model.stars_gs import StarsGSModelConfig
    from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig

    g = torch.Generator().manual_seed(0)
    n = 150
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    z = 0.3 * xy[:, :1] + 0.02 * torch.randn(n, 1, generator=g)  # a tilted, noisy plane: depth spread
    xyz = torch.cat([xy, z], 1) * scale
    rgb = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    kw = dict(warmup_length=1, refine_every=10**6, num_downscales=0, cull_alpha_thresh=0.0, sh_degree=1,
              rasterizer="torch", surf_start_step=0, surf_ramp_steps=1, surf_lambda_max=0.1, flat_lambda=0.1,
              surf_var_weight=1.0)  # L_var is off by default; the scale test runs it
    kw.update(overrides)
    nbr = NeighbourhoodConfig(start=0, ramp=1, k=8, lambda_max=1.0, rebuild_every=0)
    torch.manual_seed(0)
    model = StarsGSModelConfig(**kw, neighbourhood=nbr).setup(
        scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]]) * scale), num_train_data=1,
        seed_points=(xyz, rgb))
    opts = Optimizers(stars_gs_optimizers(100), model.get_param_groups())
    c2w = torch.tensor([[[1.0, 0, 0, 0.1], [0, 0.96, -0.28, -0.8], [0, 0.28, 0.96, 3.5]]])  # oblique, OpenGL
    c2w[..., 3] *= scale
    cam = Cameras(camera_to_worlds=c2w, fx=50.0, fy=50.0, cx=24.0, cy=16.0, width=48, height=32)
    return model, opts, cam


def _losses(scale: float, steps: int = 1, **overrides):
    model, opts, cam = _scene_model(scale, **overrides)
    model.train()
    g = torch.Generator().manual_seed(5)
    image = torch.rand(32, 48, 3, generator=g)
    history = []
    for step in range(1, steps + 1):
        model.step_cb(opts, step)
        out = model.get_outputs(cam)
        loss = model.get_loss_dict(out, {"image": image})
        history.append({k: float(v) for k, v in loss.items()})
        sum(loss.values()).backward()
        model.optimizer_step(opts.optimizer_step_all)
        opts.zero_grad_all()
        model.step_post_backward(step)
    return history


@pytest.mark.parametrize("surface_reg", ["adaptive", "uniform"])
def test_every_loss_is_the_same_for_a_scene_scaled_by_100(surface_reg):
    base = _losses(1.0, surface_reg=surface_reg)
    small = _losses(0.01, surface_reg=surface_reg)
    assert {"surf_bin", "surf_var", "flat"} <= set(base[0]), base[0]
    assert any(k.startswith("nbr") or "nor" in k or "tan" in k for k in base[0]), base[0]
    a, b = base[0], small[0]
    assert a.keys() == b.keys()
    for key in a:
        assert b[key] == pytest.approx(a[key], rel=1e-3, abs=1e-7), (key, a[key], b[key])
    assert a["surf_var"] > 1e-3  # a live term, not a zero that would match trivially


def test_depth_variance_loss_counts_the_spread_in_pixel_footprints():
    from stars_gs_ns.regularization.surface import depth_variance_loss

    depth = torch.full((1, 1, 1), 50.0)
    depth_sq = depth * depth + 4.0  # a 2 m standard deviation at 50 m
    ones = torch.ones(1, 1, 1)
    # focal 500 px: the footprint at 50 m is 0.1 m, so the spread is 20 footprints: Var 400
    got = depth_variance_loss(depth, depth_sq, ones, ones, "uniform", pixel_angle=1 / 500.0)
    assert float(got) == pytest.approx(400.0, rel=1e-5)
    assert float(depth_variance_loss(depth, depth_sq, ones, ones, "uniform")) == pytest.approx(4.0, rel=1e-5)
