"""Boundary refinement of two adjacent regions (paper section 3.5; docs/method.md).

Both region models are loaded; every Gaussian outside the pair's overlap band is frozen (it is not
even a leaf of the optimizer, so it stays bit-identical), and the band Gaussians of A and of B are
refined together on the band's co-visible views:

    L = L_render(A) + L_render(B)                               both still fit the images
      + lambda_bd (L_ov + lambda_sp L_sparse)                      and agree, shedding floaters
    L_ov = (|I_A - I_B|_1 + |D_A - D_B|_1)_band,  L_sparse = 1/2 (mean band opacity of A + of B)

(the paper's composition; L_render is the regions' training loss, (1 - l) L1 + l (1 - SSIM), over
the band pixels). `boundary_loss="legacy"` is an older form kept for comparison: L1 only and
lambda_sp on the sum of the two means outside lambda_bd (about 200x the paper's sparsity weight).

"band pixels" are those a band Gaussian dominates in either model: the band indicator, rendered
as an extra channel of the same pass, composites to more than half of the pixel's opacity. D is
the alpha-normalized expected depth. A Gaussian is in the band when an SfM point of the band lies
within `radius` of its centre (default: 3 x the median nearest-neighbour spacing of the region's
SfM points). The result is a small update (band indices + refined values per model) that is
applied on top of the region checkpoint, so a pair can be redone without touching the others.

No holes (:func:`guard_coverage`, on by default; `--no-coverage-guard` turns it off). The sparsity
term pushes band opacities down and could uncover pixels. Rule: a pixel of a band view that a
model covers before refinement (its accumulated alpha >= `coverage_alpha`, 0.5) is covered after
it, in that model, on every pixel of every co-visible view the refinement used (so every band
pixel). After the optimization, each model's renders before and after are compared; for the pixels
that lost coverage the guard finds the band Gaussians that contribute to them (the gradient of the
pixels' rendered value with respect to per-Gaussian colours is alpha_i T_i, non-zero exactly for
the Gaussians the rasterizer composites there) and

1. restores the pre-refinement opacity (the larger of refined and original) of the contributors
   before and after refinement: accumulated alpha only grows with any opacity;
2. then, while pixels are still uncovered, reverts every parameter of the band Gaussians that
   contributed to them *before* refinement. A pixel whose pre-refinement contributors are all
   back composites at least the factors it had: 1 - prod(1 - a_i) can only grow with Gaussians
   added in front or behind, and the early stop (transmittance <= 1e-4) only happens once alpha
   >= 0.9 -- so `coverage_alpha` is at most 0.9. Each round reverts at least one more Gaussian;
3. after 8 rounds, reverts the whole band of that model (its render is then the original one).

So on the views used no covered pixel is lost; the counts (pixels covered before, uncovered before
the guard, after it; Gaussians whose opacity was restored or that were reverted) go into the pair's
results and run.json.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch
from nerfstudio.models.splatfacto import get_viewmat
from scipy.spatial import cKDTree

from stars_gs_ns import render
from stars_gs_ns.regularization.photometric import masked_photometric_loss
from stars_gs_ns.regularization.ssim import SSIM

GEOMETRIC = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
LEARNING_RATES = {"means": 1.6e-5, "scales": 0.005, "quats": 0.001, "features_dc": 0.0025,
                  "features_rest": 0.0025 / 20, "opacities": 0.05}
"""splatfacto's rates (means at its decayed mid-training value: the band only needs small moves)."""


@dataclass
class RefineConfig:
    refine_iterations: int = 3000
    """Boundary-refinement steps per adjacent region pair."""
    lambda_bd: float = 0.01
    """Weight of L_ov (the two models' band renders agree)."""
    lambda_sp: float = 0.01
    """Weight of L_sparse (mean opacity of the band Gaussians), inside lambda_bd (paper)."""
    boundary_loss: Literal["paper", "legacy"] = "paper"
    """paper: L_render + lambda_bd (L_ov + lambda_sp L_sparse), L_render = L1 + SSIM as in training,
    L_sparse the mean of the two models' mean band opacities. legacy: L1 + lambda_bd L_ov +
    lambda_sp (sum of the two mean band opacities)."""
    ssim_lambda: float = 0.2
    """SSIM share of L_render (splatfacto's ssim_lambda)."""
    band_radius_factor: float = 3.0
    """Band radius = this x the median nearest-neighbour spacing of the region's SfM points."""
    coverage_guard: bool = True
    """No holes: every pixel of the band's views that a model covers before refinement (accumulated
    alpha >= --coverage-alpha) is covered after it (refine/boundary.py says how); --no-coverage-guard
    turns it off (ablation; the pixels it would have kept are still counted)."""
    coverage_alpha: float = 0.5
    """Accumulated alpha from which a pixel counts as covered (in (0, 0.9])."""

    def __post_init__(self):
        checks = [("--refine-iterations", self.refine_iterations, self.refine_iterations >= 1,
                   ">= 1 (or --no-refine to skip the refinement)"),
                  ("--lambda-bd", self.lambda_bd, self.lambda_bd >= 0, ">= 0"),
                  ("--lambda-sp", self.lambda_sp, self.lambda_sp >= 0, ">= 0"),
                  ("--ssim-lambda", self.ssim_lambda, 0 <= self.ssim_lambda <= 1, "in [0, 1]"),
                  ("--band-radius-factor", self.band_radius_factor, self.band_radius_factor > 0, "> 0"),
                  ("--coverage-alpha", self.coverage_alpha, 0 < self.coverage_alpha <= 0.9,
                   "in (0, 0.9] (the rasterizer's early stop only guarantees alpha >= 0.9)")]
        for flag, value, ok, need in checks:
            if not ok:
                raise ValueError(f"{flag} {value}: must be {need}")


def band_membership(means: torch.Tensor, bands_xyz: Sequence[np.ndarray], radius: float
                    ) -> Tuple[torch.Tensor, torch.Tensor]:
    """(pair [N] long, cell [N] long) of each Gaussian: the index into `bands_xyz` of the band whose
    nearest point is closest (-1: within `radius` of no band point, strictly, i.e. not a band
    Gaussian of any pair), and the row of that nearest point in its band (-1 likewise).

    Args:
        means: [N, 3] Gaussian centres; bands_xyz: one [B_p, 3] array of band SfM points per pair
            of this region, same frame; radius: the region's band radius.
    """
    x = means.detach().cpu().numpy().astype(np.float64)
    best = np.full(len(x), np.inf)
    pair = np.full(len(x), -1, np.int64)
    cell = np.full(len(x), -1, np.int64)
    for p, xyz in enumerate(bands_xyz):
        if len(xyz) == 0:
            continue
        d, i = cKDTree(np.asarray(xyz, np.float64)).query(x, distance_upper_bound=radius)
        better = np.isfinite(d) & (d < best)
        best[better], pair[better], cell[better] = d[better], p, i[better]
    return torch.from_numpy(pair), torch.from_numpy(cell)


def band_gaussians(means: torch.Tensor, band_xyz: np.ndarray, radius: float) -> torch.Tensor:
    """Indices [M] (long) of the Gaussians whose centre lies within `radius` (strictly) of a band point.

    Args:
        means: [N, 3] Gaussian centres.
        band_xyz: [B, 3] band SfM points in the same frame.
    """
    pair, _ = band_membership(means, [band_xyz], radius)
    return torch.nonzero(pair >= 0).flatten()


def median_spacing(xyz: np.ndarray) -> float:
    """Median distance [scalar] from each point of xyz [P, 3] to its nearest other point."""
    if len(xyz) < 2:
        return 1.0
    d, _ = cKDTree(xyz).query(xyz, k=2)
    return float(np.median(d[:, 1]))


class BandParams(torch.nn.Module):
    """A model's Gaussians with only the band rows trainable; `full(name)` assembles the tensor."""

    def __init__(self, gauss_params: Dict[str, torch.Tensor], band: torch.Tensor):
        super().__init__()
        self.band = band.to(gauss_params["means"].device)
        self.frozen = {k: gauss_params[k].detach() for k in GEOMETRIC}
        self.train_params = torch.nn.ParameterDict(
            {k: torch.nn.Parameter(self.frozen[k][self.band].clone()) for k in GEOMETRIC})

    def full(self, name: str) -> torch.Tensor:
        return self.frozen[name].index_put((self.band,), self.train_params[name])

    def indicator(self) -> torch.Tensor:
        ind = torch.zeros(len(self.frozen["means"]), 1, device=self.band.device)
        ind[self.band] = 1.0
        return ind

    def update(self) -> Dict[str, object]:
        """{"index": [M], name: [M, ...], "gaussians": N} on the CPU: what refinement changed, and
        the size of the model it applies to."""
        out: Dict[str, object] = {"index": self.band.cpu(), "gaussians": int(len(self.frozen["means"]))}
        out.update({k: v.detach().cpu().clone() for k, v in self.train_params.items()})
        return out


class UpdateMismatch(ValueError):
    """A refinement update computed for another model than the one it is applied to."""


def check_update(tensors, update: Dict[str, object], model: Optional[str] = None, source: str = "the update") -> None:
    """Refuse (one-line UpdateMismatch) an update that was not computed for this model: its
    recorded model fingerprint ("model", when both are known) or Gaussian count ("gaussians")
    differs, or its indices or row shapes do not fit `tensors`."""
    n = int(tensors["means"].shape[0])
    fix = f"delete {source} and rerun the same command to recompute it"
    want = update.get("model")
    if model is not None and want is not None and want != model:
        raise UpdateMismatch(f"{source} was computed for another model (checkpoint sha256 {str(want)[:12]}, "
                             f"this one {model[:12]}); {fix}")
    count = update.get("gaussians")
    idx = update["index"]
    fits = len(idx) == 0 or (int(idx.min()) >= 0 and int(idx.max()) < n)
    shapes = all(tuple(update[k].shape[1:]) == tuple(tensors[k].shape[1:]) and len(update[k]) == len(idx)
                 for k in GEOMETRIC)
    if (count is not None and int(count) != n) or not fits or not shapes:
        raise UpdateMismatch(f"{source} was computed for another model ({count if count is not None else '?'} "
                             f"Gaussians, this one {n}); {fix}")


def apply_update(tensors, update: Dict[str, torch.Tensor], model: Optional[str] = None,
                 source: str = "the update") -> None:
    """Write a refinement update (from :meth:`BandParams.update`) in place into `tensors`
    (name -> [N, ...]: a model's gauss_params, or the Gaussian tensors of a checkpoint), after
    :func:`check_update` (`model`: the fingerprint of the checkpoint `tensors` come from;
    `source`: the update's file, for the message)."""
    check_update(tensors, update, model, source)
    idx = update["index"].to(tensors["means"].device)
    with torch.no_grad():
        for k in GEOMETRIC:
            tensors[k].data[idx] = update[k].to(tensors[k].device, tensors[k].dtype)


def _rasterize(model, tensors: Dict[str, torch.Tensor], colors: torch.Tensor, camera, backend: render.Backend):
    """(image [H, W, C], alpha [H, W, 1]) of Gaussians `tensors` (name -> [N, ...], raw: log scales,
    logit opacities) with per-Gaussian `colors` [N, C], as the refinement renders them."""
    viewmat = get_viewmat(camera.camera_to_worlds)
    K = camera.get_intrinsics_matrices().to(model.device)
    W, H = int(camera.width.item()), int(camera.height.item())
    img, alpha, _ = render.rasterization(
        backend, means=tensors["means"], quats=tensors["quats"], scales=torch.exp(tensors["scales"]),
        opacities=torch.sigmoid(tensors["opacities"])[:, 0], colors=colors, viewmats=viewmat, Ks=K, width=W,
        height=H, packed=False, near_plane=0.01, far_plane=1e10, render_mode="RGB",
        rasterize_mode=model.config.rasterize_mode)
    return img[0], alpha[0]


def render_band(model, params: BandParams, camera, backend: render.Backend) -> Dict[str, torch.Tensor]:
    """RGB [H, W, 3], alpha-normalized depth [H, W, 1], alpha [H, W, 1] and band share [H, W, 1]
    of one camera, in one rasterizer pass (RGB, z and the band indicator as channels)."""
    viewmat = get_viewmat(camera.camera_to_worlds)
    full = {k: params.full(k) for k in GEOMETRIC}
    features = torch.cat((full["features_dc"][:, None, :], full["features_rest"]), dim=1)
    rgb = model._gaussian_colors(full["means"], features, viewmat, backend)
    z = (full["means"] @ viewmat[0, 2, :3] + viewmat[0, 2, 3])[:, None]
    colors = torch.cat([rgb, z, params.indicator()], dim=-1)
    img, alpha = _rasterize(model, full, colors, camera, backend)
    safe = alpha.clamp_min(1e-6)
    return {"rgb": img[..., :3], "depth": img[..., 3:4] / safe, "alpha": alpha, "band": img[..., 4:5] / safe}


def overlap_loss(a: Dict[str, torch.Tensor], b: Dict[str, torch.Tensor], pixels: torch.Tensor) -> torch.Tensor:
    """L_ov = mean over band pixels of |I_A - I_B|_1 (summed over RGB) + |D_A - D_B|.

    Args:
        a, b: outputs of :func:`render_band` for the same camera.
        pixels: [H, W] bool band pixels.
    """
    if not pixels.any():
        return a["rgb"].sum() * 0.0
    return (a["rgb"] - b["rgb"]).abs().sum(-1)[pixels].mean() + (a["depth"] - b["depth"]).abs()[..., 0][pixels].mean()


def boundary_loss(l_render: torch.Tensor, l_ov: torch.Tensor, opacity_means: Sequence[torch.Tensor],
                  lambda_bd: float, lambda_sp: float, form: str = "paper") -> torch.Tensor:
    """The refinement objective (scalars in, scalar out).

    Args:
        l_render: the two models' summed image loss on the band pixels.
        l_ov: L_ov (:func:`overlap_loss`).
        opacity_means: mean band opacity of each model that has band Gaussians (0, 1 or 2 scalars).
    paper: l_render + lambda_bd (l_ov + lambda_sp mean(opacity_means)); legacy: l_render +
    lambda_bd l_ov + lambda_sp sum(opacity_means).
    """
    sparse = sum(opacity_means) if len(opacity_means) else l_ov * 0.0
    if form == "legacy":
        return l_render + lambda_bd * l_ov + lambda_sp * sparse
    if form != "paper":
        raise ValueError(f"boundary_loss {form!r}: choose paper or legacy")
    return l_render + lambda_bd * (l_ov + lambda_sp * sparse / max(1, len(opacity_means)))


def band_render_loss(rendered: torch.Tensor, gt: torch.Tensor, pixels: torch.Tensor, ssim, config: RefineConfig
                     ) -> torch.Tensor:
    """One model's image loss over the band pixels [H, W] bool: the regions' training loss (L1 +
    SSIM) for the paper's form, the L1 summed over RGB for the legacy form. rendered, gt: [H, W, 3]."""
    if config.boundary_loss == "legacy":
        return (rendered - gt).abs().sum(-1)[pixels].mean()
    return masked_photometric_loss(rendered, gt, pixels[..., None], ssim, config.ssim_lambda)


def _pair_params(model_a, model_b, band_xyz, spacing, config: RefineConfig) -> Tuple[BandParams, BandParams]:
    """The two models' Gaussians with their band rows (within band_radius_factor x spacing) trainable."""
    return tuple(BandParams(m.gauss_params, band_gaussians(m.means, band_xyz, config.band_radius_factor * sp))
                 for m, sp in ((model_a, spacing[0]), (model_b, spacing[1])))


def band_pixels(a: Dict[str, torch.Tensor], b: Dict[str, torch.Tensor]) -> torch.Tensor:
    """[H, W] bool: pixels where band Gaussians make up more than half of an opaque-enough pixel
    in either model's render (outputs of :func:`render_band`)."""
    with torch.no_grad():
        return ((a["band"] > 0.5) & (a["alpha"] > 0.1) | (b["band"] > 0.5) & (b["alpha"] > 0.1))[..., 0]


def refine_pair(model_a, model_b, band_xyz: np.ndarray, cameras: Sequence, images: Sequence[torch.Tensor],
                spacing: Tuple[float, float], config: RefineConfig, progress=None) -> Dict[str, object]:
    """Refine the band of two region models on co-visible views (see the module docstring).

    Args:
        model_a, model_b: StarsGSModel (or any splatfacto-family model) in the same frame.
        band_xyz: [B, 3] the band's SfM points in that frame.
        cameras: one Cameras (shape [1]) per co-visible view; images: [H, W, 3] float in [0, 1].
        spacing: (median SfM spacing of A's region, of B's) for the band radius.
        progress: optional callable(step, l_ov) called every ~1 % of the steps.
    Returns:
        {"a": update, "b": update, "l_ov": [per-step L_ov], "band": (M_a, M_b), "coverage": the
        no-holes counts (:func:`coverage_summary`)}; the models' own parameters are left as they
        were (apply the updates with :func:`apply_update`).
    """
    if len(cameras) == 0:
        raise ValueError("the band has no co-visible view; re-run `stars-gs partition` with a larger --band-grow")
    backend = render.model_backend(model_a)
    pa, pb = _pair_params(model_a, model_b, band_xyz, spacing, config)
    groups = [{"params": [p[k] for p in (pa.train_params, pb.train_params)], "lr": LEARNING_RATES[k]}
              for k in GEOMETRIC]
    opt = torch.optim.Adam(groups, eps=1e-15)
    gen = torch.Generator().manual_seed(0)
    ssim = SSIM(data_range=1.0).to(model_a.device)  # training's SSIM: pytorch_msssim's values, two convolutions
    history: List[float] = []
    every = max(1, config.refine_iterations // 100)
    for step in range(config.refine_iterations):
        v = int(torch.randint(len(cameras), (1,), generator=gen))
        cam, gt = cameras[v], images[v]
        ra, rb = render_band(model_a, pa, cam, backend), render_band(model_b, pb, cam, backend)
        pixels = band_pixels(ra, rb)
        l_ov = overlap_loss(ra, rb, pixels)
        if pixels.any():
            l_img = band_render_loss(ra["rgb"], gt, pixels, ssim, config) + band_render_loss(rb["rgb"], gt, pixels,
                                                                                             ssim, config)
        else:
            l_img = l_ov * 0.0
        opacity = [torch.sigmoid(p.train_params["opacities"]).mean() for p in (pa, pb) if len(p.band)]
        loss = boundary_loss(l_img, l_ov, opacity, config.lambda_bd, config.lambda_sp, config.boundary_loss)
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:
            loss.backward()
            opt.step()
        history.append(float(l_ov.detach()))
        if progress is not None and (step % every == 0 or step == config.refine_iterations - 1):
            progress(step + 1, history[-1])
    coverage = {name: guard_coverage(m, p, cameras, backend, config.coverage_alpha, restore=config.coverage_guard)
                for name, m, p in (("a", model_a, pa), ("b", model_b, pb))}
    return {"a": pa.update(), "b": pb.update(), "l_ov": history, "band": (len(pa.band), len(pb.band)),
            "coverage": coverage_summary(coverage, config)}


GUARD_ROUNDS = 8
"""Rounds of restoring/reverting before the guard reverts a model's whole band."""


def _alphas(model, tensors: Dict[str, torch.Tensor], cameras: Sequence, backend) -> List[torch.Tensor]:
    """Accumulated alpha [H, W] of each camera (no gradient)."""
    ones = torch.ones(len(tensors["means"]), 1, device=tensors["means"].device)
    with torch.no_grad():
        return [_rasterize(model, tensors, ones, cam, backend)[1][..., 0] for cam in cameras]


def contributors(model, tensors: Dict[str, torch.Tensor], camera, backend, pixels: torch.Tensor) -> torch.Tensor:
    """[N] bool: the Gaussians the rasterizer composites into any of `pixels` ([H, W] bool) of
    `camera` -- those whose colour has a non-zero gradient there (d C / d c_i = alpha_i T_i)."""
    detached = {k: v.detach() for k, v in tensors.items()}
    colors = torch.ones(len(detached["means"]), 1, device=detached["means"].device, requires_grad=True)
    with torch.enable_grad():
        img, _ = _rasterize(model, detached, colors, camera, backend)
        img[..., 0][pixels].sum().backward()
    return colors.grad[:, 0] > 0


def guard_coverage(model, params: BandParams, cameras: Sequence, backend, alpha_min: float = 0.5,
                   restore: bool = True, rounds: int = GUARD_ROUNDS) -> Dict[str, int]:
    """The no-holes rule for one model (module docstring): after refinement, put back what it takes
    for every pixel of `cameras` covered before (alpha >= alpha_min) to be covered again, writing
    into `params.train_params` (the band's refined values; `params.frozen` holds the originals).
    With `restore=False` only counts. Returns {"covered_before", "uncovered_before_guard",
    "uncovered_after", "restored_opacity", "reverted", "rounds"} (pixels summed over the views;
    Gaussians)."""
    band, tp = params.band, params.train_params
    before = {k: params.frozen[k] for k in GEOMETRIC}
    covered = [a >= alpha_min for a in _alphas(model, before, cameras, backend)]
    stats = {"covered_before": int(sum(int(c.sum()) for c in covered)), "uncovered_before_guard": 0,
             "uncovered_after": 0, "restored_opacity": 0, "reverted": 0, "rounds": 0}
    if len(band) == 0:
        return stats

    def current() -> Dict[str, torch.Tensor]:
        return {k: params.full(k).detach() for k in GEOMETRIC}

    def lost() -> List[torch.Tensor]:
        return [c & (a < alpha_min) for c, a in zip(covered, _alphas(model, current(), cameras, backend))]

    missing = lost()
    stats["uncovered_before_guard"] = int(sum(int(m.sum()) for m in missing))
    if not restore:
        stats["uncovered_after"] = stats["uncovered_before_guard"]
        return stats
    n = len(before["means"])
    row = torch.full((n,), -1, dtype=torch.long, device=band.device)
    row[band] = torch.arange(len(band), device=band.device)
    original = {k: before[k][band] for k in GEOMETRIC}
    opacity_restored = torch.zeros(len(band), dtype=torch.bool, device=band.device)
    reverted = torch.zeros(len(band), dtype=torch.bool, device=band.device)
    step = 0
    while any(bool(m.any()) for m in missing) and step < rounds:
        step += 1
        hit = torch.zeros(n, dtype=torch.bool, device=band.device)
        for cam, m in zip(cameras, missing):
            if m.any():
                hit |= contributors(model, before, cam, backend, m)
                if step == 1:  # opacities: the contributors of now as well
                    hit |= contributors(model, current(), cam, backend, m)
        rows = row[hit]
        rows = rows[rows >= 0]
        with torch.no_grad():
            if step == 1:
                tp["opacities"].data[rows] = torch.maximum(tp["opacities"].data[rows], original["opacities"][rows])
                opacity_restored[rows] = True
            else:
                rows = rows[~reverted[rows]]
                if len(rows) == 0:
                    break
                for k in GEOMETRIC:
                    tp[k].data[rows] = original[k][rows]
                reverted[rows] = True
        missing = lost()
    if any(bool(m.any()) for m in missing):  # the last resort: this model's band as it was
        with torch.no_grad():
            for k in GEOMETRIC:
                tp[k].data.copy_(original[k])
        reverted[:] = True
        missing = lost()
    stats.update(uncovered_after=int(sum(int(m.sum()) for m in missing)),
                 restored_opacity=int((opacity_restored & ~reverted).sum()), reverted=int(reverted.sum()),
                 rounds=step)
    return stats


def coverage_summary(per_model: Dict[str, Dict[str, int]], config: RefineConfig) -> Dict[str, object]:
    """The pair's coverage record: the two models' counts summed, and each model's."""
    keys = ("covered_before", "uncovered_before_guard", "uncovered_after", "restored_opacity", "reverted")
    out: Dict[str, object] = {k: int(sum(m[k] for m in per_model.values())) for k in keys}
    out["restored_gaussians"] = int(out["restored_opacity"] + out["reverted"])
    out.update(guard=bool(config.coverage_guard), alpha=float(config.coverage_alpha),
               per_model={k: dict(v) for k, v in per_model.items()})
    return out


def mean_l_ov(model_a, model_b, band_xyz, cameras, spacing, config: RefineConfig) -> float:
    """L_ov averaged over all co-visible views (no gradient): the before/after figure."""
    backend = render.model_backend(model_a)
    pa, pb = _pair_params(model_a, model_b, band_xyz, spacing, config)
    vals = []
    with torch.no_grad():
        for cam in cameras:
            ra, rb = render_band(model_a, pa, cam, backend), render_band(model_b, pb, cam, backend)
            pixels = band_pixels(ra, rb)
            if pixels.any():
                vals.append(float(overlap_loss(ra, rb, pixels)))
    return float(np.mean(vals)) if vals else math.nan
