"""The band merge rules of `merge.ownership` (nearest-point, band-render,
renormalise) on constructed scenes rendered with the real (torch) rasterizer, and `stars-gs train
--merge` redoing only the merge on a tiny two-region aerial scene."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from stars_gs_ns.merge import ownership as M


class ToyModel:
    """What `render_band` / `score_band` use of a region model: gauss_params, device, backend,
    config.rasterize_mode, and the model's own colour evaluation (SH degree 0: sigmoid of the DC)."""

    def __init__(self, params):
        from stars_gs_ns.model.stars_gs import StarsGSModel

        self.gauss_params = params
        self.device = torch.device("cpu")
        self.backend = "torch"
        self.config = SimpleNamespace(rasterize_mode="classic", sh_degree=0)
        self._colors = StarsGSModel._gaussian_colors

    def _gaussian_colors(self, means, features, viewmat, backend):
        return self._colors(self, means, features, viewmat, backend)


def _camera(height=5.0, size=64, focal=70.0):
    """One nadir Cameras [1] at (0, 0, height) looking down -z (nerfstudio/OpenGL axes)."""
    from nerfstudio.cameras.cameras import Cameras, CameraType

    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, height]])[None]
    return Cameras(camera_to_worlds=c2w, fx=focal, fy=focal, cx=size / 2, cy=size / 2, width=size, height=size,
                   camera_type=CameraType.PERSPECTIVE)


def _plane(n=20, extent=1.2, far=()):
    """Gaussians on a grid over [-extent, extent]^2 at z = 0 (flat discs), colours a smooth texture;
    `far`: extra Gaussians at these xy (outside every band)."""
    g = torch.linspace(-extent, extent, n)
    xy = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    if len(far):
        xy = torch.cat([xy, torch.tensor(far, dtype=torch.float32)])
    N = len(xy)
    means = torch.cat([xy, torch.zeros(N, 1)], -1)
    spacing = 2 * extent / (n - 1)
    tex = torch.stack([torch.sin(3 * xy[:, 0]), torch.cos(2 * xy[:, 1]), torch.sin(xy[:, 0] + xy[:, 1])], -1)
    return {"means": means, "scales": torch.log(torch.tensor([[spacing, spacing, spacing * 0.1]])).repeat(N, 1),
            "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1), "features_dc": tex,
            "features_rest": torch.zeros(N, 0, 3), "opacities": torch.full((N, 1), 4.0)}


def _render(params, camera):
    from stars_gs_ns.refine.boundary import BandParams, render_band

    model = ToyModel(params)
    with torch.no_grad():
        return render_band(model, BandParams(params, torch.zeros(0, dtype=torch.long)), camera, "torch")["rgb"]


def _band_points(k=6, extent=1.0):
    g = np.linspace(-extent, extent, k)
    xy = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    return np.concatenate([xy, np.zeros((len(xy), 1))], -1)


def _shifted(params, where):
    """A copy whose colours are wrong (logits + 2.5) on the Gaussians `where` [N] bool."""
    out = {k: v.clone() for k, v in params.items()}
    out["features_dc"][where] += 2.5
    return out


def _labelled_points():
    """Nearest-point rule's labelled points: region 0 left of x = 0, region 1 right (the band
    points and two far points)."""
    band = _band_points()
    pts = np.concatenate([band, [[-3.0, 0, 0], [3.0, 0, 0]]])
    return pts, (pts[:, 0] > 0).astype(np.int64)


def _scorer(models, camera, image, depth_tol=0.5):
    def score(a, b, ia, ib):
        out = M.score_band(models[a], models[b], ia, ib, _band_points(), [camera], [image], depth_tol=depth_tol)
        return {**out, "views": 1}
    return score


def test_band_render_keeps_the_region_that_renders_the_cell_better_and_nearest_point_outside():
    truth = _plane(far=[(-3.0, 0.1), (3.0, -0.1), (-2.9, 0.3), (2.9, 0.0)])
    cam = _camera()
    image = _render(truth, cam)
    x = truth["means"][:, 0]
    band_g = x.abs() <= 1.2  # the plane; the far ones are outside the band radius
    # A is wrong right of x = 0.45, B left of x = -0.45: each should win the cells on its good side
    models = {0: ToyModel(_shifted(truth, band_g & (x > 0.45))), 1: ToyModel(_shifted(truth, band_g & (x < -0.45)))}
    pts, labels = _labelled_points()
    band = _band_points()
    means = {r: m.gauss_params["means"] for r, m in models.items()}
    opac = {r: m.gauss_params["opacities"] for r, m in models.items()}
    keeps, new_op, rec = M.band_rule_masks("band-render", means, opac, {(0, 1): band}, {0: 0.5, 1: 0.5}, pts, labels,
                                           _scorer(models, cam, image))
    assert not new_op
    scores = M.score_band(models[0], models[1], *(torch.nonzero(band_g)[:, 0],) * 2, band, [cam], [image], 0.5)
    assert bool((scores["pixels"] > 0).all())  # every cell is seen
    bx = band[:, 0]
    assert bool((scores["a"][bx < 0] < scores["b"][bx < 0]).all()), (scores["a"], scores["b"])
    assert bool((scores["b"][bx > 0] < scores["a"][bx > 0]).all())
    # per cell: A keeps its Gaussians of the left cells (also right of the nearest-point boundary
    # x = 0, up to where its colours go wrong), B the right ones
    pair, cell = M.band_membership(truth["means"], [band], 0.5)
    inb = pair >= 0
    assert torch.equal(inb, band_g)
    left_cell = torch.from_numpy(bx < 0)[cell.clamp_min(0)] & inb
    assert bool(keeps[0][left_cell].all()) and not bool(keeps[0][inb & ~left_cell].any())
    assert bool(keeps[1][inb & ~left_cell].all()) and not bool(keeps[1][left_cell].any())
    # outside the band: the nearest-point rule
    for r in (0, 1):
        owned = M.owned_mask(means[r], r, pts, labels)
        assert torch.equal(keeps[r][~inb], owned[~inb])
    r01 = rec["0-1"]
    assert r01["band_gaussians"] == [int(band_g.sum())] * 2 and r01["cells_won"] == [18, 18]
    assert r01["kept"] == [int(keeps[0][inb].sum()), int(keeps[1][inb].sum())] and r01["views"] == 1


def test_band_render_takes_each_gaussian_from_one_region_and_leaves_no_band_cell_empty():
    truth = _plane()
    cam = _camera()
    image = _render(truth, cam)
    gen = torch.Generator().manual_seed(0)
    n = len(truth["means"])
    # two different models, each missing Gaussians in patches: some cells have only one region's
    pa = _shifted(truth, torch.rand(n, generator=gen) < 0.4)
    pb = _shifted(truth, torch.rand(n, generator=gen) < 0.4)
    drop_a = truth["means"][:, 0] > 0.7
    drop_b = (truth["means"][:, 0] < -0.7) & (truth["means"][:, 1] > 0)
    pa = {k: v[~drop_a] for k, v in pa.items()}
    pb = {k: v[~drop_b] for k, v in pb.items()}
    pb["means"] = pb["means"] + 0.01  # not coincident: rows are told apart by their centres
    models = {0: ToyModel(pa), 1: ToyModel(pb)}
    pts, labels = _labelled_points()
    band = _band_points()
    means = {r: m.gauss_params["means"] for r, m in models.items()}
    keeps, _, rec = M.band_rule_masks("band-render", means, {r: m.gauss_params["opacities"] for r, m in models.items()},
                                      {(0, 1): band}, {0: 0.5, 1: 0.5}, pts, labels, _scorer(models, cam, image))
    states = {r: {M.PREFIX + k: v for k, v in m.gauss_params.items()} for r, m in models.items()}
    merged, kept = M.merge_region_gaussians(states, pts, labels, keeps=keeps)
    got = merged[M.PREFIX + "means"]
    assert len(got) == sum(kept.values()) == int(keeps[0].sum() + keeps[1].sum())
    # each merged row is exactly one source Gaussian, taken once
    src = torch.cat([means[0][keeps[0]], means[1][keeps[1]]])
    assert torch.equal(got, src) and len(torch.unique(got, dim=0)) == len(got)
    cells = {r: M.band_membership(means[r], [band], 0.5)[1] for r in (0, 1)}
    assert rec["0-1"]["shared_cells"] < len(band)  # the dropped patches left single-region cells
    for c in range(len(band)):
        have = {r: bool((cells[r] == c).any()) for r in (0, 1)}
        took = {r: bool(((cells[r] == c) & keeps[r]).any()) for r in (0, 1)}
        assert not (took[0] and took[1]), c  # one region per cell
        if have[0] or have[1]:
            assert took[0] or took[1], c  # never emptied


def test_decide_cells_ties_and_single_region_cells():
    sa = torch.tensor([0.1, 0.3, 0.2, float("nan"), 0.1, 0.5], dtype=torch.float64)
    sb = torch.tensor([0.2, 0.1, 0.2, float("nan"), 0.9, 0.1], dtype=torch.float64)
    has_a = torch.tensor([True, True, True, True, False, True])
    has_b = torch.tensor([True, True, True, True, True, False])
    win = M.decide_cells(sa, sb, has_a, has_b)
    assert win.tolist() == [0, 1, -1, -1, 1, 0]
    near = torch.tensor([True, False, True, False])
    assert M.band_render_keep(near, torch.tensor([0, 1, 2, 3]), win, 0).tolist() == [True, False, True, False]
    assert M.band_render_keep(~near, torch.tensor([0, 1, 2, 3]), win, 1).tolist() == [False, True, False, True]


@pytest.mark.parametrize("o", [0.05, 0.5, 0.9, 0.99])
def test_renormalised_pair_composites_to_one_gaussians_alpha(o):
    """Two coincident copies of opacity o' = 1 - sqrt(1 - o): at a pixel where the Gaussian's
    falloff is g, alpha 1 - (1 - o' g)^2 against o g: equal at the peak, o'^2 g (1 - g) more
    elsewhere."""
    from stars_gs_ns import render

    logit = torch.logit(torch.tensor([[o]], dtype=torch.float64)).float()
    o2 = float(torch.sigmoid(M.renormalised_logits(logit).double()))
    assert math.isclose(1 - (1 - o2) ** 2, o, rel_tol=1e-5)
    g = torch.linspace(0, 1, 11, dtype=torch.float64)
    gap = (1 - (1 - o2 * g) ** 2) - g * o
    assert torch.allclose(gap, o2 ** 2 * g * (1 - g), atol=1e-6)
    # the rasterizer agrees: one Gaussian of o vs two coincident of o', at the centre pixel and around
    from nerfstudio.models.splatfacto import get_viewmat

    cam = _camera(size=33, focal=40.0)
    viewmat, K = get_viewmat(cam.camera_to_worlds), cam.get_intrinsics_matrices()

    def alpha(opacity, copies):
        means = torch.tensor([[0.0, 0.0, 0.0]]).repeat(copies, 1)  # projects to (16.5, 16.5): a pixel centre
        _, a, _ = render.rasterization("torch", means=means, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(copies, 1),
                                       scales=torch.tensor([[0.3, 0.3, 0.01]]).repeat(copies, 1),
                                       opacities=torch.full((copies,), opacity), colors=torch.ones(copies, 3),
                                       viewmats=viewmat, Ks=K, width=33, height=33)
        return a[0, ..., 0].double()

    one, two = alpha(o, 1), alpha(o2, 2)
    assert math.isclose(float(two[16, 16]), float(one[16, 16]), rel_tol=1e-4, abs_tol=1e-6)
    gg = (one / o).clamp(0, 1)  # the falloff the rasterizer used at each pixel
    # off the peak the pair composites a little more (never less, but where the rasterizer skips
    # the copies, o' g < 1/255, and not the single one: then by less than o g < 2/255)
    diff = two - one
    assert bool((diff <= o2 ** 2 * gg * (1 - gg) + 1e-5).all()) and bool((diff >= -2 / 255 - 1e-5).all())
    assert float(diff.max()) > 0.2 * o2 ** 2 / 4  # the bound is nearly reached (at g = 1/2)


def test_renormalise_keeps_both_and_scales_only_shared_cells():
    truth = _plane(far=[(3.0, 0.0)])
    pa = {k: v.clone() for k, v in truth.items()}
    pb = {k: v[truth["means"][:, 0] < 0.5].clone() for k, v in truth.items()}  # B only left of 0.5
    pts, labels = _labelled_points()
    band = _band_points()
    keeps, ops, rec = M.band_rule_masks("renormalise", {0: pa["means"], 1: pb["means"]},
                                        {0: pa["opacities"], 1: pb["opacities"]}, {(0, 1): band}, {0: 0.5, 1: 0.5},
                                        pts, labels)
    pair, cell = M.band_membership(pa["means"], [band], 0.5)
    inb = pair >= 0
    assert bool(keeps[0][inb].all()) and bool(keeps[1].all())  # everything of B is in the band
    has_b = torch.bincount(M.band_membership(pb["means"], [band], 0.5)[1], minlength=len(band)) > 0
    assert 0 < int(has_b.sum()) < len(band)
    shared = has_b[cell.clamp_min(0)] & inb  # A's band Gaussians in cells where B has some
    o = torch.sigmoid(pa["opacities"][:, 0])
    new = torch.sigmoid(ops[0][:, 0])
    assert torch.allclose(new[shared], 1 - torch.sqrt(1 - o[shared]), atol=1e-5)
    assert torch.equal(ops[0][~shared], pa["opacities"][~shared])  # A's own cells and outside: unchanged
    assert rec["0-1"]["renormalised"][0] == int(shared.sum()) and rec["0-1"]["kept"] == [int(inb.sum()), len(pb["means"])]


# ------------------------------------------------------------------ the orchestrator
@pytest.fixture(scope="module")
def aerial(tmp_path_factory) -> Path:
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    return make_aerial_scene(tmp_path_factory.mktemp("aerial") / "scene", preset="tiny", seed=0)


def test_changing_merge_redoes_the_merge_but_not_the_regions(aerial, tmp_path):
    from stars_gs_ns.site.command import Train
    from stars_gs_ns.partition.compute import PartitionConfig

    out = tmp_path / "out"

    def train(merge):
        # --no-refine: the refinement's setup alone takes ~60 s on CPU; the merge key covers the
        # update files either way (test_region_pipeline resumes a refined run)
        return Train(data=aerial, output_dir=out, partition=PartitionConfig(method="grid", grid=(2, 1)), iterations=10,
                     refine=False, mesh=False, quiet=True, force_regions=True, max_parallel=2, merge=merge).main()

    def manifest():
        return json.loads((out / "run.json").read_text())

    train("nearest-point")
    first = manifest()
    done = {p: p.stat().st_mtime_ns for p in (out / "regions").glob("*/done.json")}
    done.update({p: p.stat().st_mtime_ns for p in (out / "regions").glob("*/train/**/step-*.ckpt")})
    assert len(done) == 4 and first["stages"]["merge"]["result"]["rule"] == "nearest-point"
    for merge in ("band-render", "renormalise", "nearest-point"):
        before = manifest()
        train(merge)
        doc = manifest()
        assert {p: p.stat().st_mtime_ns for p in done} == done  # no region retrained
        assert doc["stages"]["regions"] == before["stages"]["regions"] and doc["regions"] == before["regions"]
        st = doc["stages"]["merge"]
        assert st["result"]["rule"] == merge and st["key"] != before["stages"]["merge"]["key"]
        rec = doc["pairs"]["0-1"]["merge"]
        assert rec["rule"] == merge and len(rec["kept"]) == 2 and rec["band_gaussians"][0] > 0
        if merge == "band-render":
            assert sum(rec["cells_won"]) + rec["cells_tied"] == rec["shared_cells"] and rec["views"] > 0
        if merge == "renormalise":
            assert rec["kept"] == rec["band_gaussians"]
    assert doc["stages"]["merge"]["key"] == first["stages"]["merge"]["key"]  # the default's key as before
    started = doc["stages"]["merge"]["started"]
    train("nearest-point")  # same rule again: nothing is redone
    assert manifest()["stages"]["merge"]["started"] == started


def test_band_lookups_match_a_brute_force_distance_table_at_the_radius():
    """Refinement's band Gaussians and the merge's (pair, cell) come from one lookup: a centre is in a
    band when its nearest band point is strictly closer than the radius (points exactly at the radius
    are out, on integer coordinates so the distances are exact), in the band of its nearest point."""
    from stars_gs_ns.refine.boundary import band_gaussians, band_membership

    gen = torch.Generator().manual_seed(3)
    means = torch.randint(-6, 7, (400, 3), generator=gen).double()
    bands = [torch.randint(-6, 7, (n, 3), generator=gen).double().numpy() for n in (9, 0, 14)]
    radius = 2.0  # integer lattice: many centres at exactly 2 from a band point
    dist = [torch.cdist(means, torch.from_numpy(b)) if len(b) else torch.full((len(means), 0), math.inf)
            for b in bands]
    nearest = torch.stack([d.min(1).values if d.shape[1] else torch.full((len(means),), math.inf) for d in dist], 1)
    assert (nearest == radius).any(), "the case at the radius must occur"
    pair, cell = band_membership(means, bands, radius)
    for n in range(len(means)):
        d_best, p_best = nearest[n].min(0)
        if d_best < radius:
            assert pair[n] == p_best  # the lowest band index wins a tie, like min
            assert dist[p_best][n, cell[n]] == d_best
        else:
            assert pair[n] == -1 and cell[n] == -1
    for p, b in enumerate(bands):
        want = torch.nonzero(nearest[:, p] < radius).flatten()
        assert torch.equal(band_gaussians(means, b, radius), want)
