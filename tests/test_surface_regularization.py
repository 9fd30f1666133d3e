"""Opacity binarization and depth variance, against formulas, brute force and gradients."""

from __future__ import annotations

import math

import pytest
import torch

from stars_gs_ns.regularization.surface import (
    adaptive_weights,
    binarization_loss,
    depth_variance,
    depth_variance_loss,
    opacity_entropy,
)


def test_entropy_and_weights_match_hand_computed_values():
    a = torch.tensor([0.5, 0.1, 0.99])
    want = [-(x * math.log(x + 1e-6) + (1 - x) * math.log(1 - x + 1e-6)) for x in a.tolist()]
    assert torch.allclose(opacity_entropy(a), torch.tensor(want), atol=1e-6)
    assert abs(float(opacity_entropy(torch.tensor(0.5))) - math.log(2)) < 1e-5
    c = torch.tensor([0.0, 1.0, 3.0])
    w = adaptive_weights(c, "adaptive")
    assert torch.allclose(w, torch.tensor([1.0, 2.0, 4.0]) / (7 / 3)) and abs(float(w.mean()) - 1) < 1e-6
    assert torch.equal(adaptive_weights(c, "uniform"), torch.ones(3))


def test_binarization_loss_uses_visible_gaussians_and_planarity():
    alpha = torch.tensor([0.5, 0.2, 0.9, 0.5])
    visible = torch.tensor([True, True, True, False])
    plan = torch.tensor([1.0, 0.0, 0.0, 5.0])
    w = torch.tensor([2.0, 1.0, 1.0]) / (4 / 3)
    want = (w * opacity_entropy(alpha[:3])).mean()
    assert torch.allclose(binarization_loss(alpha, visible, plan, "adaptive"), want)
    assert torch.allclose(binarization_loss(alpha, visible, plan, "uniform"), opacity_entropy(alpha[:3]).mean())
    assert float(binarization_loss(alpha, visible, plan, "none")) == 0.0
    assert float(binarization_loss(alpha, torch.zeros(4, dtype=torch.bool), plan)) == 0.0


def test_binarization_gradient_pushes_alpha_away_from_one_half():
    alpha = torch.tensor([0.3, 0.45, 0.55, 0.8], requires_grad=True)
    binarization_loss(alpha, torch.ones(4, dtype=torch.bool), torch.zeros(4), "uniform").backward()
    # descent direction -grad: below 0.5 goes down, above goes up
    assert (alpha.grad[:2] > 0).all() and (alpha.grad[2:] < 0).all()


def _composite(depths, opacities):
    """Front-to-back compositing weights of Gaussians on one ray, sorted by depth."""
    T, w = 1.0, []
    for a in opacities:
        w.append(T * a)
        T = T * (1 - a)
    return torch.stack(w)


def test_depth_variance_equals_brute_force_on_a_two_gaussian_pixel():
    from stars_gs_ns.render.torch_rasterizer import rasterization

    # two tiny-footprint-irrelevant, wide Gaussians on the optical axis at depths 2 and 3
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64)
    scales = torch.tensor([[5.0, 5.0, 1e-3]] * 2, dtype=torch.float64)
    opac = torch.tensor([0.6, 0.7], dtype=torch.float64)
    z = means[:, 2:3]
    colors = torch.cat([z, z * z], -1)
    K = torch.tensor([[[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]], dtype=torch.float64)
    img, alpha, _ = rasterization(means, quats, scales, opac, colors, torch.eye(4, dtype=torch.float64)[None], K,
                                  8, 8)
    e_d, e_d2 = img[0, 4, 4, 0] / alpha[0, 4, 4, 0], img[0, 4, 4, 1] / alpha[0, 4, 4, 0]
    var = depth_variance(e_d[None, None, None], e_d2[None, None, None])[0, 0, 0]
    # brute force: the Gaussians' depths under their compositing weights at that pixel
    from stars_gs_ns.render.torch_rasterizer import rasterization as r

    w = []
    for k in range(2):  # each Gaussian's own alpha at the pixel, then composite
        _, a_k, _ = r(means[k:k + 1], quats[k:k + 1], scales[k:k + 1], opac[k:k + 1], colors[k:k + 1],
                      torch.eye(4, dtype=torch.float64)[None], K, 8, 8)
        w.append(a_k[0, 4, 4, 0])
    wts = _composite(z[:, 0], w)
    wts = wts / wts.sum()
    mean = (wts * z[:, 0]).sum()
    want = (wts * (z[:, 0] - mean) ** 2).sum()
    assert torch.allclose(var, want, rtol=1e-9, atol=1e-12), (var, want)
    assert float(want) > 0.1


def test_depth_variance_loss_pulls_two_layers_together():
    d1 = torch.tensor(2.0, requires_grad=True)
    d2 = torch.tensor(3.0, requires_grad=True)
    w1, w2 = 0.6, 0.28  # compositing weights of the two layers
    acc = w1 + w2
    e_d = (w1 * d1 + w2 * d2) / acc
    e_d2 = (w1 * d1 ** 2 + w2 * d2 ** 2) / acc
    shape = lambda x: x.reshape(1, 1, 1)  # noqa: E731
    loss = depth_variance_loss(shape(e_d), shape(e_d2), torch.zeros(1, 1, 1), torch.full((1, 1, 1), acc), "uniform")
    loss.backward()
    assert d1.grad < 0 and d2.grad > 0  # descent (-grad) moves the front layer back and the back one forward


def test_depth_variance_loss_weights_planar_pixels_and_masks_non_surface():
    depth = torch.tensor([[[2.0], [2.0], [2.0]]])  # [1, 3, 1]
    depth_sq = torch.tensor([[[4.5], [4.1], [9.0]]])  # variances 0.5, 0.1, 5.0
    planarity = torch.tensor([[[1.0], [0.0], [0.0]]])
    acc = torch.tensor([[[0.9], [0.9], [0.1]]])  # the third pixel is not surface
    w = torch.tensor([2.0, 1.0]) / 1.5
    want = (w * torch.tensor([0.5, 0.1])).mean()
    assert torch.allclose(depth_variance_loss(depth, depth_sq, planarity, acc, "adaptive"), want)
    assert torch.allclose(depth_variance_loss(depth, depth_sq, planarity, acc, "uniform"), torch.tensor(0.3))
    assert float(depth_variance_loss(depth, depth_sq, planarity, acc, "none")) == 0.0
    assert float(depth_variance(torch.ones(1), torch.full((1,), 0.9))) == 0.0  # clamped at 0


def test_short_training_lowers_opacity_entropy_and_depth_variance():
    """Same seed and schedule: with adaptive regularization on, the visible opacities are less
    ambiguous and the rendered depth less spread than without."""
    from test_model_parts import _nadir_camera
    from test_neighbourhood_model import _model

    cam = _nadir_camera()
    stats = {}
    for mode in ("none", "adaptive"):
        torch.manual_seed(0)
        model, opts = _model(n=120, mode="off", surface_reg=mode, surf_start_step=0, surf_ramp_steps=1,
                             surf_lambda_max=0.1, refine_every=10**6, warmup_length=10**6)
        # a trained-looking state (the regularizer starts at 15k steps): varied opacities, and the
        # model's own rendering as the target, so the photometric term starts at its optimum
        g = torch.Generator().manual_seed(1)
        model.gauss_params["opacities"].data = torch.logit(0.3 + 0.65 * torch.rand(120, 1, generator=g))
        model.gauss_params["planarity"].data = torch.rand(120, 1, generator=g)
        model.eval()
        with torch.no_grad():
            image = model.get_outputs(cam)["rgb"].clone()
        model.train()
        for step in range(1, 41):  # gsplat resets opacities at step 0
            model.step_cb(opts, step)
            out = model.get_outputs(cam)
            loss = model.get_loss_dict(out, {"image": image})
            assert ("surf_bin" in loss) == (mode != "none")
            sum(loss.values()).backward()
            model.optimizer_step(opts.optimizer_step_all)
            opts.zero_grad_all()
            model.step_post_backward(step)
        model.eval()
        with torch.no_grad():
            out = model.get_outputs(cam)
            radii = model.info["radii"]
            visible = radii.reshape(radii.shape[0], radii.shape[1], -1).amax(-1)[0] > 0
            alpha = torch.sigmoid(model.opacities)[:, 0][visible]
            surface = out["accumulation"][..., 0] > 0.5
            stats[mode] = (float(opacity_entropy(alpha).mean()), float(out["depth_variance"][..., 0][surface].mean()))
    assert stats["adaptive"][0] < stats["none"][0], stats
    assert stats["adaptive"][1] < stats["none"][1], stats


@pytest.mark.parametrize("mode", ["uniform", "adaptive"])
def test_set_means_match_indexing_the_sets(mode):
    """The sync-free masked sums give the formulas' values and gradients (reference: boolean indexing)."""
    g = torch.Generator().manual_seed(3)
    alpha = torch.rand(50, generator=g).requires_grad_()
    plan = torch.rand(50, generator=g)
    visible = torch.rand(50, generator=g) > 0.4
    got = binarization_loss(alpha, visible, plan, mode)
    w = torch.ones(int(visible.sum())) if mode == "uniform" else (1 + plan[visible]) / (1 + plan[visible]).mean()
    a = alpha[visible]
    ref = (w * -(a * torch.log(a + 1e-6) + (1 - a) * torch.log(1 - a + 1e-6))).mean()
    assert torch.allclose(got, ref, rtol=1e-6)
    (g1,) = torch.autograd.grad(got, alpha)
    (g2,) = torch.autograd.grad(ref, alpha)
    assert torch.allclose(g1, g2, rtol=1e-5, atol=1e-8) and (g1[~visible] == 0).all()

    d = torch.rand(6, 7, 1, generator=g).requires_grad_()
    d2 = (d.detach() ** 2 + torch.rand(6, 7, 1, generator=g)).requires_grad_()
    plan, acc = torch.rand(6, 7, 1, generator=g), torch.rand(6, 7, 1, generator=g)
    got = depth_variance_loss(d, d2, plan, acc, mode, 0.5)
    u = acc[..., 0] > 0.5
    var = (d2 - d * d).clamp_min(0)[..., 0][u]
    w = torch.ones_like(var) if mode == "uniform" else (1 + plan[..., 0][u]) / (1 + plan[..., 0][u]).mean()
    assert torch.allclose(got, (w * var).mean(), rtol=1e-6)
    assert float(depth_variance_loss(d, d2, plan, torch.zeros_like(acc), mode)) == 0.0  # empty U


def test_model_weights_l_bin_by_planarity_not_curvature():
    """The paper's M_adapt uses the planarity c_p: with planarity and curvature set to different
    values, the model's L_bin equals the planarity-weighted loss and not the curvature-weighted one."""
    from test_model_parts import _nadir_camera
    from test_neighbourhood_model import _model

    model, opts = _model(n=120, mode="off", surface_reg="adaptive", surf_start_step=0, surf_ramp_steps=1,
                         surf_lambda_max=1.0, refine_every=10**6, warmup_length=10**6)
    g = torch.Generator().manual_seed(4)
    a = 0.05 + 0.9 * torch.rand(120, 1, generator=g)
    model.gauss_params["opacities"].data = torch.logit(a)
    # planar where the opacity is ambiguous, curved where it is nearly binary: the two weightings differ
    model.gauss_params["planarity"].data = 1.0 - (2 * a - 1).abs()
    model.gauss_params["curvature"].data = (2 * a - 1).abs() / 3
    model.step_cb(opts, 1)
    out = model.get_outputs(_nadir_camera())
    loss = model.get_loss_dict(out, {"image": out["rgb"].detach()})
    radii = model.info["radii"]
    visible = radii.reshape(radii.shape[0], radii.shape[1], -1).amax(-1)[0] > 0
    alpha = torch.sigmoid(model.opacities)[:, 0].detach()
    by_plan = binarization_loss(alpha, visible, model.planarity[:, 0], "adaptive")
    by_curv = binarization_loss(alpha, visible, model.curvature[:, 0], "adaptive")
    assert abs(float(by_plan) - float(by_curv)) > 1e-3  # the test can tell the two apart
    assert torch.allclose(loss["surf_bin"].detach(), by_plan, rtol=1e-5)


def test_flatness_loss_is_the_mean_axis_ratio_and_pushes_only_the_shortest_axis():
    from stars_gs_ns.regularization.surface import flatness_loss

    s = torch.tensor([[1.0, 2.0, 0.5], [3.0, 3.0, 3.0]], requires_grad=True)
    loss = flatness_loss(s)
    assert torch.isclose(loss, torch.tensor((0.25 + 1.0) / 2))
    loss.backward()
    assert s.grad[0, 2] > 0 and s.grad[0, 0] == 0 and s.grad[0, 1] == 0  # descent shrinks the shortest
    assert torch.isclose(flatness_loss(s * 10.0), loss)  # scale-free
    assert float(flatness_loss(torch.zeros(0, 3))) == 0.0


def test_model_adds_flatness_only_when_asked():
    from test_model_parts import _nadir_camera
    from test_neighbourhood_model import _model

    from stars_gs_ns.regularization.surface import flatness_loss

    cam = _nadir_camera()
    for lam in (0.0, 0.5):
        model, opts = _model(mode="off", surface_reg="none", flat_lambda=lam, refine_every=10**6)
        model.step_cb(opts, 1)
        out = model.get_outputs(cam)
        loss = model.get_loss_dict(out, {"image": out["rgb"].detach()})
        assert ("flat" in loss) == (lam > 0)
        if lam:
            assert torch.isclose(loss["flat"], lam * flatness_loss(torch.exp(model.scales.detach())))
