"""Boundary refinement never opens holes. Two small region models (planes of
Gaussians overlapping in a band, pure-torch rasterizer) are refined with a huge sparsity weight:
without the coverage guard band pixels that were covered (alpha >= 0.5) are uncovered, with it none
is -- checked here with renders of our own, not with the guard's counts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stars_gs_ns import render
from stars_gs_ns.refine import boundary as R

W, H = 32, 24
ALPHA = 0.5


def _model(lo: float, hi: float, seed: int, opacity: float = 0.6, n: int = 100):
    from nerfstudio.data.scene_box import SceneBox

    from stars_gs_ns.model.stars_gs import StarsGSModelConfig

    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g)
    xy[:, 0] = lo + (hi - lo) * xy[:, 0]
    xy[:, 1] = xy[:, 1] * 2 - 1
    xyz = torch.cat([xy, 0.01 * torch.randn(n, 1, generator=g)], 1)
    rgb = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    cfg = StarsGSModelConfig(sh_degree=0, rasterizer="torch", num_downscales=0)
    model = cfg.setup(scene_box=SceneBox(torch.tensor([[-2.0, -2, -2], [2, 2, 2]])), num_train_data=1,
                      seed_points=(xyz, rgb))
    with torch.no_grad():  # barely covering: a few opacity steps down uncover pixels
        model.gauss_params["opacities"].fill_(math.log(opacity / (1 - opacity)))
    model.eval()
    return model


def _camera(x: float):
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.tensor([[[1.0, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 4.0]]])  # looks down at the plane z = 0
    return Cameras(camera_to_worlds=c2w, fx=30.0, fy=30.0, cx=W / 2, cy=H / 2, width=W, height=H)


@pytest.fixture(scope="module")
def pair():
    """Region A on x in [-1, 0.2], B on [-0.2, 1]; the band's SfM points on the line x = 0; two views."""
    ma, mb = _model(-1.0, 0.2, 0), _model(-0.2, 1.0, 1)
    cams = [_camera(-0.2), _camera(0.2)]
    whole = R.BandParams(ma.gauss_params, torch.arange(len(ma.means)))
    with torch.no_grad():
        imgs = [R.render_band(ma, whole, c, render.model_backend(ma))["rgb"] for c in cams]
    band_xyz = np.stack([np.zeros(20), np.linspace(-1, 1, 20), np.zeros(20)], 1)
    return ma, mb, cams, imgs, band_xyz


def _alpha(tensors, camera) -> torch.Tensor:
    """Accumulated alpha [H, W] of raw Gaussian tensors, rendered directly with the rasterizer."""
    from nerfstudio.models.splatfacto import get_viewmat

    with torch.no_grad():
        _, alpha, _ = render.rasterization(
            "torch", means=tensors["means"], quats=tensors["quats"], scales=torch.exp(tensors["scales"]),
            opacities=torch.sigmoid(tensors["opacities"])[:, 0], colors=torch.zeros(len(tensors["means"]), 3),
            viewmats=get_viewmat(camera.camera_to_worlds), Ks=camera.get_intrinsics_matrices(), width=W,
            height=H, packed=False, near_plane=0.01, far_plane=1e10)
    return alpha[0, ..., 0]


def _updated(model, update):
    tensors = {k: model.gauss_params[k].detach().clone() for k in R.GEOMETRIC}
    R.apply_update(tensors, update)
    return tensors


def _lost(model, update, cams) -> int:
    """Pixels of `cams` covered (alpha >= 0.5) by the model before the update and not after it."""
    before = {k: model.gauss_params[k].detach() for k in R.GEOMETRIC}
    after = _updated(model, update)
    return sum(int(((_alpha(before, c) >= ALPHA) & (_alpha(after, c) < ALPHA)).sum()) for c in cams)


def _refine(pair, guard: bool):
    ma, mb, cams, imgs, band_xyz = pair
    cfg = R.RefineConfig(refine_iterations=30, lambda_bd=1.0, lambda_sp=1e4, coverage_guard=guard,
                         coverage_alpha=ALPHA)
    return R.refine_pair(ma, mb, band_xyz, cams, imgs, (0.05, 0.05), cfg)


@pytest.fixture(scope="module")
def unguarded(pair):
    return _refine(pair, guard=False)


@pytest.fixture(scope="module")
def guarded(pair):
    return _refine(pair, guard=True)


def test_large_sparsity_without_the_guard_uncovers_band_pixels(pair, unguarded):
    ma, mb, cams, _, _ = pair
    lost = {"a": _lost(ma, unguarded["a"], cams), "b": _lost(mb, unguarded["b"], cams)}
    assert lost["a"] + lost["b"] > 0, "the construction no longer opens holes: the test would prove nothing"
    cov = unguarded["coverage"]
    assert cov["guard"] is False and cov["restored_gaussians"] == 0
    assert cov["uncovered_before_guard"] == cov["uncovered_after"] == lost["a"] + lost["b"]
    assert cov["per_model"]["a"]["uncovered_before_guard"] == lost["a"]
    assert 0 < cov["uncovered_before_guard"] < cov["covered_before"]


def test_the_guard_keeps_every_covered_pixel_covered(pair, unguarded, guarded):
    ma, mb, cams, _, _ = pair
    assert _lost(ma, guarded["a"], cams) == 0 and _lost(mb, guarded["b"], cams) == 0
    cov = guarded["coverage"]
    assert cov["guard"] is True and cov["uncovered_after"] == 0
    assert cov["uncovered_before_guard"] == unguarded["coverage"]["uncovered_before_guard"]  # same optimization
    assert cov["covered_before"] == unguarded["coverage"]["covered_before"]
    assert cov["restored_gaussians"] > 0
    # it restored only what the holes needed: the rest of the band keeps its refined (lower) opacity
    band = sum(guarded["band"])
    assert cov["restored_gaussians"] < band
    for key, model in (("a", ma), ("b", mb)):
        upd, free = guarded[key], unguarded[key]
        original = model.gauss_params["opacities"].detach()[upd["index"]]
        kept = torch.isclose(upd["opacities"], free["opacities"])[:, 0]
        restored = upd["opacities"][:, 0] >= original[:, 0]
        assert (kept | restored).all() and kept.any() and restored.any()


def test_the_guard_reverts_gaussians_that_moved_away(pair):
    """Opacity alone cannot bring back Gaussians the refinement moved off the pixels: the guard
    then reverts them (all their parameters)."""
    ma, _, cams, _, band_xyz = pair
    params = R.BandParams(ma.gauss_params, R.band_gaussians(ma.means, band_xyz, 0.15))
    with torch.no_grad():
        params.train_params["means"].add_(torch.tensor([0.0, 0.0, 10.0]))  # behind the cameras
        params.train_params["opacities"].add_(2.0)  # higher than before: restoring it changes nothing
    moved = {k: v.detach().clone() for k, v in params.train_params.items()}
    stats = R.guard_coverage(ma, params, cams, render.model_backend(ma), ALPHA)
    assert stats["uncovered_before_guard"] > 0 and stats["uncovered_after"] == 0 and stats["reverted"] > 0
    assert _lost(ma, params.update(), cams) == 0
    still_moved = (params.train_params["means"] == moved["means"]).all(-1)
    assert still_moved.any() or stats["reverted"] == len(params.band)  # only what the holes needed came back
    reverted = ~still_moved
    assert torch.equal(params.train_params["means"][reverted], ma.gauss_params["means"].detach()[params.band][reverted])


def test_contributors_are_the_gaussians_composited_into_the_pixels(pair):
    ma, _, cams, _, _ = pair
    tensors = {k: ma.gauss_params[k].detach() for k in R.GEOMETRIC}
    pixels = torch.zeros(H, W, dtype=torch.bool)
    pixels[H // 2, W // 2] = True
    hit = R.contributors(ma, tensors, cams[0], render.model_backend(ma), pixels)
    assert 0 < int(hit.sum()) < len(hit)
    # hiding every contributor empties the pixel; hiding all the others leaves it unchanged
    def alpha_without(mask):
        t = dict(tensors, opacities=torch.where(mask[:, None], torch.full_like(tensors["opacities"], -30.0),
                                                tensors["opacities"]))
        return float(_alpha(t, cams[0])[H // 2, W // 2])
    assert alpha_without(hit) == 0.0
    assert alpha_without(~hit) == pytest.approx(float(_alpha(tensors, cams[0])[H // 2, W // 2]), abs=1e-6)


def test_coverage_alpha_is_checked():
    with pytest.raises(ValueError, match="--coverage-alpha"):
        R.RefineConfig(coverage_alpha=0.95)
    assert R.RefineConfig().coverage_guard is True and R.RefineConfig().coverage_alpha == 0.5
