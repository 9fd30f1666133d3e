"""Merge region models into one stars-gs run (step 8 of docs/method.md's chain).

Ownership rule: a Gaussian of region K is kept when the SfM point nearest to its centre (over all
points of the partition, in the shared training frame) is labelled K. Inside an overlap band both
regions have Gaussians; each keeps the ones on its own side of the points' labels, so the band is
covered once and nothing outside a region's own area survives from it (a region's model is poorly
constrained outside its mask). The merged run is an ordinary nerfstudio output folder —
`config.yml` + `nerfstudio_models/step-*.ckpt` — so `ns-viewer`, `ns-export gaussian-splat` and
`stars-gs export mesh` open it like any trained model.

Merge rules (`stars-gs train --merge`; :data:`MERGE_RULES`). Outside every overlap band all three
keep the nearest-SfM-point rule above. A region's *band Gaussians* of a pair are those the boundary
refinement trains (:func:`stars_gs_ns.refine.boundary.band_gaussians`: centre within `radius` =
band_radius_factor x the region's median SfM spacing of a band point); a Gaussian in the bands of
several pairs belongs to the pair with the nearest band point. The band is cut into *cells*, one
per band SfM point, and each band Gaussian lies in the cell of its nearest band point
(:func:`stars_gs_ns.refine.boundary.band_membership`).

* ``nearest-point`` (default): the ownership rule everywhere.
* ``band-render``: per cell, the region whose (refined) model explains the band's images better
  keeps its Gaussians of that cell and the other region drops its own. Both models are rendered
  on the band's co-visible views; each model's per-pixel photometric error (L1, mean over RGB) is
  taken on the band pixels (:func:`stars_gs_ns.refine.boundary.band_pixels`, the same pixels for
  both). Each band pixel is attributed to the nearest projected band point that is visible in the
  view (its camera depth at most the two renders' mean depth there + the band radius) and within
  `radius_px` pixels (default 1.5 x the median spacing of the projected points, >= 1 px)
  (:func:`pixel_cells`). A cell's score is the mean error of its pixels over all views
  (:func:`cell_errors`). A cell in which only one region has band Gaussians stays that region's
  (no cell is emptied); a cell with Gaussians of both goes to the lower score; equal scores
  (including cells no pixel was attributed to) fall back to the nearest-point rule
  (:func:`decide_cells`, :func:`band_render_keep`).
* ``renormalise``: both regions keep all their band Gaussians; in cells where both have some, all
  those Gaussians get opacity o' = 1 - (1 - o)^(1/2) (:func:`renormalised_logits`), so two
  coincident copies composite 1 - (1 - o' g)^2 of alpha at a pixel where one alone gives o g:
  equal at the Gaussian's peak (g = 1), above it by o'^2 g (1 - g) <= o'^2 / 4 elsewhere (no exact
  opacity exists: the pair's alpha is quadratic in g).
  Cells with one region's Gaussians only keep them as they are.

Band membership is taken on the centres being merged (after the refinement's updates), so it can
differ by a few Gaussians from the refinement's own band (taken before it moved them). Every rule
records per pair: cells, cells with band Gaussians of both regions, band Gaussians and those kept
per region (also what nearest-point would have kept), and the rule's own counts.

Measured (tiny aerial scene, 2x1 grid, 300 iterations, CPU; benchmarks/RESULTS.md): nearest-point is better than
band-render and renormalise on mesh F1, band F1 and PSNR, so it stays the default. In the shared
cells the region that owns the cell's point renders it better about 2 times in 3; handing the
others to the better-rendering region keeps Gaussians from outside their region's mask, which fit
the training views but sit at the wrong height (band F1 0.61 -> 0.50, DSM raised), and inverting
the decision measures about the same, so photometric error tells little about geometry here.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch
import yaml
from nerfstudio.models.splatfacto import get_viewmat
from scipy.spatial import cKDTree

from stars_gs_ns import render
from stars_gs_ns.refine.boundary import BandParams, band_membership, band_pixels, render_band
from stars_gs_ns.utils.atomic import atomic_output_dir
from stars_gs_ns.utils.safe_config import load_config

PREFIX = "_model.gauss_params."
MergeRule = Literal["nearest-point", "band-render", "renormalise"]
MERGE_RULES = ("nearest-point", "band-render", "renormalise")


def owned_mask(means: torch.Tensor, region_id: int, point_xyz: np.ndarray, point_labels: np.ndarray) -> torch.Tensor:
    """[N] bool: Gaussians whose nearest labelled SfM point belongs to `region_id`.

    Args:
        means: [N, 3] Gaussian centres; point_xyz: [P, 3]; point_labels: [P] region ids.
    """

    _, nearest = cKDTree(np.asarray(point_xyz, np.float64)).query(means.detach().cpu().numpy().astype(np.float64))
    return torch.from_numpy(np.asarray(point_labels)[nearest] == region_id)


def merge_state_dicts(states: Sequence[Dict[str, torch.Tensor]], keeps: Sequence[torch.Tensor]
                      ) -> Dict[str, torch.Tensor]:
    """Pipeline state dict whose Gaussian tensors concatenate `states[i]`'s rows `keeps[i]`.

    Everything that is not a Gaussian tensor (camera optimizer, buffers) comes from the first state.
    """
    merged = dict(states[0])
    keys = [k for k in states[0] if k.startswith(PREFIX)]
    for k in keys:
        merged[k] = torch.cat([s[k].cpu()[m.cpu()] for s, m in zip(states, keeps)], dim=0)
    return merged


def write_merged_run(template_config: Path, state: Dict[str, torch.Tensor], step: int, run_dir: Path) -> Path:
    """Write `run_dir/merged/stars-gs/final/{config.yml, nerfstudio_models/step-N.ckpt}` atomically
    from a region run's config (its partition/region cleared) and the merged state; returns the
    config path."""
    config = load_config(template_config)  # a config we wrote: read without running code
    config = copy.deepcopy(config)
    config.pipeline.datamanager.partition_file = None
    config.pipeline.datamanager.region_id = None
    config.output_dir = Path(run_dir)
    config.experiment_name = "merged"
    config.timestamp = "final"
    config.load_dir = None
    final = config.get_base_dir()
    with atomic_output_dir(final, lambda d: True) as tmp:
        (tmp / "nerfstudio_models").mkdir()
        torch.save({"step": step, "pipeline": state}, tmp / "nerfstudio_models" / f"step-{step:09d}.ckpt")
        (tmp / "config.yml").write_text(yaml.dump(config), "utf8")
    return final / "config.yml"


def partition_labels(partition: dict, ids: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(rows of `ids` that a region of `partition` owns [P'], their region labels [P'])."""
    owner = {}
    for r in partition["regions"]:
        for pid in r["point_ids"]:
            owner[int(pid)] = int(r["id"])
    rows = np.array([i for i, pid in enumerate(np.asarray(ids).tolist()) if pid in owner], dtype=np.int64)
    labels = np.array([owner[int(ids[i])] for i in rows], dtype=np.int64)
    return rows, labels


def merge_region_gaussians(region_states: Dict[int, Dict[str, torch.Tensor]], point_xyz: np.ndarray,
                  point_labels: np.ndarray, keeps: Optional[Dict[int, torch.Tensor]] = None,
                  opacities: Optional[Dict[int, torch.Tensor]] = None
                  ) -> Tuple[Dict[str, torch.Tensor], Dict[int, int]]:
    """(merged pipeline state, kept Gaussian count per region): under the ownership rule, or under
    `keeps` (region id -> [N_r] bool, from a band rule) where given; `opacities` (region id ->
    [N_r, 1] logits) replace a region's opacities before its rows are taken (renormalise)."""
    rids = sorted(region_states)
    masks: List[torch.Tensor] = []
    states = []
    for rid in rids:
        if keeps is not None and rid in keeps:
            masks.append(keeps[rid].cpu().bool())
        else:
            masks.append(owned_mask(region_states[rid][PREFIX + "means"], rid, point_xyz, point_labels))
        state = region_states[rid]
        if opacities is not None and rid in opacities:
            state = {**state, PREFIX + "opacities": opacities[rid].to(state[PREFIX + "opacities"].dtype)}
        states.append(state)
    merged = merge_state_dicts(states, masks)
    return merged, {r: int(k.sum()) for r, k in zip(rids, masks)}


# ---------------------------------------------------------------------------------- band rules
def project_points(xyz: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """(uv [B, 2] pixel coordinates, z [B] camera depth) of points xyz [B, 3] in a camera with
    world-to-camera `viewmat` [4, 4] (OpenCV axes, as gsplat's) and intrinsics K [3, 3]; a pixel
    (x, y) has its centre at (x + 0.5, y + 0.5), as the rasterizers have it."""
    cam = xyz @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    pix = cam @ K.T
    uv = pix[:, :2] / z.clamp_min(1e-9)[:, None]
    return uv, z


def pixel_cells(uv: torch.Tensor, z: torch.Tensor, depth: torch.Tensor, pixels: torch.Tensor, depth_tol: float,
                radius_px: Optional[float] = None) -> torch.Tensor:
    """[H, W] long: for each of `pixels`, the band cell (row of uv) whose projection is nearest to
    the pixel centre within `radius_px`, among the cells visible in this view; -1 elsewhere.

    A cell is visible when it projects in front of the camera, inside the image, and its depth is
    at most the rendered depth at its pixel + `depth_tol` (not hidden behind the rendered surface).

    Args:
        uv: [B, 2], z: [B] (:func:`project_points`); depth: [H, W] rendered depth of the view;
        pixels: [H, W] bool pixels to attribute; radius_px: None -> 1.5 x the median distance
        between the visible projections (at least 1 px).
    """

    H, W = pixels.shape
    out = torch.full((H, W), -1, dtype=torch.long)
    u, v, zz = (t.detach().cpu().double() for t in (uv[:, 0], uv[:, 1], z))
    inside = (zz > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ix, iy = u.clamp(0, W - 1).long(), v.clamp(0, H - 1).long()
    seen = depth.detach().cpu().double()[iy, ix]
    visible = inside & (zz <= seen + depth_tol)
    rows = torch.nonzero(visible)[:, 0].numpy()
    if len(rows) == 0 or not bool(pixels.any()):
        return out
    pts = torch.stack([u, v], -1).numpy()[rows]
    tree = cKDTree(pts)
    if radius_px is None:
        radius_px = 1.5 * float(np.median(tree.query(pts, k=2)[0][:, 1])) if len(rows) > 1 else 1.0
        radius_px = max(1.0, radius_px)
    py, px = torch.nonzero(pixels.cpu(), as_tuple=True)
    centres = np.stack([px.numpy() + 0.5, py.numpy() + 0.5], -1)
    d, i = tree.query(centres, distance_upper_bound=radius_px)
    hit = np.isfinite(d)
    out[py[hit], px[hit]] = torch.from_numpy(rows[i[hit]]).long()
    return out


def cell_errors(error: torch.Tensor, cells: torch.Tensor, n_cells: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """(error sum [B] float64, pixel count [B] long) over the pixels attributed to each cell.

    Args:
        error: [H, W] per-pixel error; cells: [H, W] long cell per pixel (-1: none), from
            :func:`pixel_cells`; n_cells: B.
    """
    c = cells.reshape(-1).cpu()
    m = c >= 0
    e = error.detach().reshape(-1).cpu().double()[m]
    total = torch.zeros(n_cells, dtype=torch.float64).index_add_(0, c[m], e)
    count = torch.zeros(n_cells, dtype=torch.long).index_add_(0, c[m], torch.ones_like(c[m]))
    return total, count


def decide_cells(score_a: torch.Tensor, score_b: torch.Tensor, has_a: torch.Tensor, has_b: torch.Tensor
                 ) -> torch.Tensor:
    """[B] int8 owner of each band cell: 0 = region A, 1 = region B, -1 = the nearest-point rule.

    A cell where only one region has band Gaussians is that region's; where both have some, the
    lower score wins; equal scores (and NaN: no pixel attributed) are ties (-1).

    Args:
        score_a, score_b: [B] mean error of each model per cell (NaN where no pixel);
        has_a, has_b: [B] bool whether the region has band Gaussians in the cell.
    """
    win = torch.full(score_a.shape, -1, dtype=torch.int8)
    both = has_a & has_b
    win[has_a & ~has_b] = 0
    win[has_b & ~has_a] = 1
    win[both & (score_a < score_b)] = 0
    win[both & (score_b < score_a)] = 1
    return win


def band_render_keep(nearest: torch.Tensor, cells: torch.Tensor, winner: torch.Tensor, side: int) -> torch.Tensor:
    """[M] bool: which of a region's M band Gaussians of a pair the band-render rule keeps.

    Args:
        nearest: [M] bool the nearest-point rule's verdict (:func:`owned_mask`) for them;
        cells: [M] long their band cell; winner: [B] (:func:`decide_cells`); side: 0 for the
            pair's region A, 1 for B.
    """
    w = winner[cells.long()]
    return torch.where(w < 0, nearest.bool(), w == side)


def renormalised_logits(logits: torch.Tensor) -> torch.Tensor:
    """Opacity logits [M, 1] -> logits of o' = 1 - (1 - o)^(1/2), o = sigmoid(logit): two coincident
    copies composite to the accumulated alpha 1 - (1 - o')^2 = o of one at the peak."""
    o = torch.sigmoid(logits.double())
    o2 = (1.0 - torch.sqrt(1.0 - o)).clamp(1e-12, 1 - 1e-12)
    return torch.logit(o2).to(logits.dtype)


def score_band(model_a, model_b, band_a: torch.Tensor, band_b: torch.Tensor, band_xyz: np.ndarray, cameras,
               images, depth_tol: float, radius_px: Optional[float] = None) -> Dict[str, torch.Tensor]:
    """Per-cell photometric error of two region models over a pair's band (the band-render rule).

    Args:
        model_a, model_b: the two (refined) region models, same frame and device.
        band_a, band_b: [M_a], [M_b] long indices of their band Gaussians.
        band_xyz: [B, 3] band SfM points (the cells); cameras: Cameras [1] per co-visible view;
        images: [H, W, 3] float ground truth per view; depth_tol, radius_px: :func:`pixel_cells`.
    Returns:
        {"a": [B] float64, "b": [B] mean L1 error per cell (NaN: no pixel), "pixels": [B] long}.
    """
    B = len(band_xyz)
    pa, pb = BandParams(model_a.gauss_params, band_a), BandParams(model_b.gauss_params, band_b)
    backend = render.model_backend(model_a)
    xyz = torch.as_tensor(np.asarray(band_xyz), dtype=torch.float32, device=model_a.device)
    sums = {k: torch.zeros(B, dtype=torch.float64) for k in ("a", "b")}
    count = torch.zeros(B, dtype=torch.long)
    with torch.no_grad():
        for cam, gt in zip(cameras, images):
            ra, rb = render_band(model_a, pa, cam, backend), render_band(model_b, pb, cam, backend)
            pixels = band_pixels(ra, rb)
            if not pixels.any():
                continue
            viewmat = get_viewmat(cam.camera_to_worlds)[0]
            K = cam.get_intrinsics_matrices()[0].to(xyz.device)
            uv, z = project_points(xyz, viewmat, K)
            depth = 0.5 * (ra["depth"] + rb["depth"])[..., 0]
            cells = pixel_cells(uv, z, depth, pixels, depth_tol, radius_px)
            for k, r in (("a", ra), ("b", rb)):
                err = (r["rgb"] - gt.to(r["rgb"].device)).abs().mean(-1)
                s, n = cell_errors(err, cells, B)
                sums[k] += s
            count += n
    mean = {k: torch.where(count > 0, v / count.clamp_min(1), torch.full_like(v, float("nan")))
            for k, v in sums.items()}
    return {"a": mean["a"], "b": mean["b"], "pixels": count}


def band_rule_masks(rule: str, means: Dict[int, torch.Tensor], opacities: Dict[int, torch.Tensor],
                    bands: Dict[Tuple[int, int], np.ndarray], radius: Dict[int, float], point_xyz: np.ndarray,
                    point_labels: np.ndarray, scorer: Optional[Callable] = None
                    ) -> Tuple[Dict[int, torch.Tensor], Dict[int, torch.Tensor], Dict[str, dict]]:
    """The merge rule's keep masks (module docstring): nearest-point outside the bands, `rule` inside.

    Args:
        rule: one of :data:`MERGE_RULES`.
        means: region id -> [N_r, 3] Gaussian centres; opacities: region id -> [N_r, 1] logits.
        bands: (A, B) with A < B -> [B_p, 3] band SfM points of the pair (the cells).
        radius: region id -> band radius; point_xyz [P, 3], point_labels [P]: the labelled points
            of the nearest-point rule (:func:`owned_mask`).
        scorer: band-render only: callable(a, b, index_a [M_a], index_b [M_b]) -> {"a": [B_p],
            "b": [B_p] mean error per cell (NaN: none), "pixels": [B_p]} (:func:`score_band`),
            other keys are copied into the pair's record.
    Returns:
        (keep [N_r] bool per region, opacity logits [N_r, 1] per region whose opacities changed
        (renormalise), "A-B" -> record: cells, shared_cells (cells with band Gaussians of both),
        band_gaussians [M_a, M_b], nearest_point_kept, kept [k_a, k_b] under the rule, and the
        rule's own counts).
    """
    if rule not in MERGE_RULES:
        raise ValueError(f"merge rule {rule!r}: choose one of {', '.join(MERGE_RULES)}")
    if rule == "band-render" and scorer is None:
        raise ValueError("the band-render rule needs a scorer (score_band)")
    pairs = sorted(p for p in bands if p[0] in means and p[1] in means)
    keeps: Dict[int, torch.Tensor] = {}
    member: Dict[int, dict] = {}
    for rid, m in means.items():
        keeps[rid] = owned_mask(m, rid, point_xyz, point_labels)
        mine = [p for p in pairs if rid in p]
        which, cell = band_membership(m, [bands[p] for p in mine], radius[rid])
        member[rid] = {p: (torch.nonzero(which == i)[:, 0], cell[which == i]) for i, p in enumerate(mine)}
    nearest = {rid: k.clone() for rid, k in keeps.items()}
    new_opacity: Dict[int, torch.Tensor] = {}
    records: Dict[str, dict] = {}
    for a, b in pairs:
        (ia, ca), (ib, cb) = member[a][(a, b)], member[b][(a, b)]
        n_cells = len(bands[(a, b)])
        has_a = torch.bincount(ca, minlength=n_cells) > 0
        has_b = torch.bincount(cb, minlength=n_cells) > 0
        both = has_a & has_b
        rec: Dict[str, object] = {"rule": rule, "cells": n_cells, "shared_cells": int(both.sum()),
                                  "band_gaussians": [len(ia), len(ib)],
                                  "nearest_point_kept": [int(nearest[a][ia].sum()), int(nearest[b][ib].sum())]}
        if rule == "band-render":
            t0 = time.time()
            scores = scorer(a, b, ia, ib)
            win = decide_cells(scores["a"], scores["b"], has_a, has_b)
            keeps[a][ia] = band_render_keep(nearest[a][ia], ca, win, 0)
            keeps[b][ib] = band_render_keep(nearest[b][ib], cb, win, 1)
            rec.update({k: v for k, v in scores.items() if k not in ("a", "b", "pixels")})
            rec.update(cells_scored=int((scores["pixels"] > 0).sum()),
                       cells_won=[int((both & (win == 0)).sum()), int((both & (win == 1)).sum())],
                       cells_tied=int((both & (win < 0)).sum()), seconds=round(time.time() - t0, 2))
        elif rule == "renormalise":
            for rid, idx, cells in ((a, ia, ca), (b, ib, cb)):
                keeps[rid][idx] = True
                sel = idx[both[cells]]
                if rid not in new_opacity:
                    new_opacity[rid] = opacities[rid].detach().cpu().clone()
                new_opacity[rid][sel] = renormalised_logits(new_opacity[rid][sel])
            rec["renormalised"] = [int(both[ca].sum()), int(both[cb].sum())]
        rec["kept"] = [int(keeps[a][ia].sum()), int(keeps[b][ib].sum())]
        records[f"{a}-{b}"] = rec
    return keeps, new_opacity, records
