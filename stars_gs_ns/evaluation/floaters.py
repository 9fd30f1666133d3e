"""Which Gaussians make the surface where there is none: the median's Gaussian against the truth.

The mesh fuses, per pixel, the depth of the Gaussian that brings the transmittance to 0.5. Given a
run and the exact depth at the same cameras (a view archive: the benchmark's `gt-depth` cell, or any
`stars-gs export views` of a reference), every pixel is classed by its depth error (predicted - true,
positive = behind the true surface) and attributed to that Gaussian; the classes are then compared by
the Gaussians' attributes (opacity, largest scale in metres, flatness s_min / s_max, the seed
planarity, the graph degree where the model has a graph). Far-behind pixels whose Gaussians are
opaque and well connected point at thick surfaces; transparent, isolated or large ones at floaters.
This needs no open3d, so it runs beside the training on the GPU machine.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

CLASSES = ("within_tau", "between", "behind", "in_front")
"""Pixel classes: |error| <= tau; tau < |error| <= far; error > far (behind); error < -far (in front)."""
QUANTILES = (0.1, 0.5, 0.9)


def pixel_classes(pred: Tensor, true: Tensor, tau: float, far: float) -> Tensor:
    """Class index into :data:`CLASSES` per pixel, -1 where either depth is missing (<= 0).

    Args:
        pred, true: [...] depths in the same units (0 = none).
    Returns:
        [...] int64.
    """
    err = pred - true
    cls = torch.full(err.shape, 1, dtype=torch.int64, device=err.device)
    cls[err.abs() <= tau] = 0
    cls[err > far] = 2
    cls[err < -far] = 3
    cls[(pred <= 0) | (true <= 0)] = -1
    return cls


def attribution_table(ids: Tensor, classes: Tensor, attributes: Dict[str, Tensor],
                      quantiles: Sequence[float] = QUANTILES) -> Dict[str, dict]:
    """Per pixel class: pixel count and share, distinct Gaussians, and the pixel-weighted quantiles
    of every attribute of the pixels' Gaussians (a Gaussian that is the surface of 40 pixels counts 40
    times, as it does in the mesh).

    Args:
        ids: [P] Gaussian index per pixel (-1: none).
        classes: [P] from :func:`pixel_classes` (-1: not scored).
        attributes: name -> [N] per-Gaussian values.
    Returns:
        {class: {"pixels", "share", "gaussians", attribute: {"p10", "p50", "p90"}}}.
    """
    ids, classes = ids.reshape(-1), classes.reshape(-1)
    scored = (classes >= 0) & (ids >= 0)
    total = int(scored.sum())
    q = torch.tensor(list(quantiles), dtype=torch.float64)
    out: Dict[str, dict] = {}
    for c, name in enumerate(CLASSES):
        sel = ids[scored & (classes == c)]
        row: dict = {"pixels": int(sel.numel()), "share": (sel.numel() / total) if total else None,
                     "gaussians": int(torch.unique(sel).numel())}
        for attr, values in attributes.items():
            v = values.reshape(-1)[sel].double()
            v = v[torch.isfinite(v)]
            row[attr] = ({f"p{round(100 * x)}": float(y) for x, y in zip(quantiles, torch.quantile(v, q))}
                         if v.numel() else None)
        out[name] = row
    return out


def gaussian_attributes(model, scale: float) -> Dict[str, Tensor]:
    """[N] attributes of a splatfacto-family model's Gaussians; lengths in COLMAP units (the
    dataparser `scale` undone). The seed planarity and the graph degree only where the model has them
    (stars-gs: its `planarity` buffer and its neighbourhood graph, rebuilt as training builds it)."""
    s = torch.exp(model.scales.detach())
    attrs = {"opacity": torch.sigmoid(model.opacities.detach()).reshape(-1),
             "scale_max_m": s.amax(-1) / scale,
             "flatness": s.amin(-1) / s.amax(-1).clamp_min(1e-12)}
    planarity = getattr(model, "planarity", None)
    if isinstance(planarity, Tensor) and planarity.shape[0] == s.shape[0]:
        attrs["planarity"] = planarity.detach().reshape(-1).float()
    nbr = getattr(model, "neighbourhood", None)
    if nbr is not None and getattr(getattr(nbr, "config", None), "mode", None) == "graph" and s.shape[0] > 1:
        edges = nbr.rebuild(model.gauss_params, 0).edges
        attrs["degree"] = torch.bincount(edges.reshape(-1), minlength=s.shape[0]).float()
    return attrs


def check_thresholds(tau: float, far: float) -> None:
    """tau (right) and far (far off), metres: 0 < tau < far, else a one-line ValueError."""
    if not (tau > 0 and far > tau):
        raise ValueError(f"--tau {tau}, --far {far}: need 0 < tau < far (metres)")


def _match(centres: np.ndarray, rotations: np.ndarray, w2c: np.ndarray, tol: float) -> Optional[int]:
    """Index of the truth camera (centres [V, 3], world-to-camera rotations [V, 3, 3]) that is `w2c`
    (centre within `tol`, same orientation), else None."""
    from stars_gs_ns.export.view_archive import camera_centre

    dist = np.linalg.norm(centres - camera_centre(w2c), axis=1)
    best = int(np.argmin(dist))
    if dist[best] > tol or np.abs(rotations[best] - w2c[:3, :3]).max() >= 1e-3:
        return None
    return best


@dataclass
class FloaterReport:
    """What :func:`floater_report` returns and writes as floaters.json."""

    tau: float
    far: float
    views: int
    table: Dict[str, dict]

    def lines(self) -> List[str]:
        attrs = [k for k in next(iter(self.table.values())) if k not in ("pixels", "share", "gaussians")]
        head = "| pixels | share | Gaussians | " + " | ".join(f"{a} p10 / p50 / p90" for a in attrs) + " |"
        rows = [f"| class {head}", "|---" * (4 + len(attrs)) + "|"]
        for name, r in self.table.items():
            cells = [f"{r['pixels']:,}", "-" if r["share"] is None else f"{r['share']:.3f}", f"{r['gaussians']:,}"]
            cells += ["-" if r[a] is None else " / ".join(f"{v:.3g}" for v in r[a].values()) for a in attrs]
            rows.append(f"| {name} | " + " | ".join(cells) + " |")
        return rows


@torch.no_grad()
def floater_report(config: Path, truth: Path, output_dir: Path, tau: float, far: float = 1.0,
                   stride: int = 1, trust: bool = False) -> FloaterReport:
    """Attribute every pixel of the run's training views (every `stride`-th) whose camera the truth
    archive has to its median Gaussian; write `output_dir/floaters.json` atomically and return it."""
    from stars_gs_ns.export.mesh import load_run
    from stars_gs_ns.export.tsdf import colmap_camera_from_ns
    from stars_gs_ns.export.view_archive import camera_centre, read_view_archive
    from stars_gs_ns.render import resolve_backend, splat_median_ids
    from stars_gs_ns.utils.atomic import atomic_write_text

    check_thresholds(tau, far)
    truth_views = [(d, np.asarray(w2c)) for d, _, _, w2c in read_view_archive(truth)]
    centres = np.stack([camera_centre(w2c) for _, w2c in truth_views])
    rotations = np.stack([w2c[:3, :3] for _, w2c in truth_views])
    tol = 1e-3 * max(1.0, float(np.abs(centres).max()))
    pipeline, transform, scale = load_run(config, trust)
    model = pipeline.model
    model.eval()
    cameras = pipeline.datamanager.train_dataset.cameras
    backend = resolve_backend("auto", model.device)

    ids_all, cls_all, used = [], [], 0
    for i in range(0, len(cameras), max(1, stride)):
        cam = cameras[i:i + 1]
        j = _match(centres, rotations, colmap_camera_from_ns(cam.camera_to_worlds[0].cpu().numpy(), transform, scale),
                   tol)
        if j is None:
            continue
        true = torch.from_numpy(truth_views[j][0]).float()
        if tuple(true.shape) != (int(cam.height.item()), int(cam.width.item())):
            continue
        depth, ids = splat_median_ids(model, cam, backend)
        ids_all.append(ids.cpu().reshape(-1))
        cls_all.append(pixel_classes(depth[..., 0].cpu() / scale, true, tau, far).reshape(-1))
        used += 1
    if not used:
        raise ValueError(f"{truth}: none of its views has a camera of the run {config}; give the exact depth "
                         "of the run's own training cameras (the benchmark's gt-depth cell views)")
    table = attribution_table(torch.cat(ids_all), torch.cat(cls_all), gaussian_attributes(model, scale))
    report = FloaterReport(tau=tau, far=far, views=used, table=table)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(output_dir / "floaters.json", json.dumps(vars(report), indent=1))
    return report


@dataclass
class EvalFloaters:
    """Which Gaussians the mesh's wrong depths come from: every pixel of a run's training views
    classed by its median depth's error against the exact depth of the same cameras (a view archive,
    e.g. the benchmark's gt-depth cell's views) and attributed to its Gaussian; prints the table,
    writes floaters.json."""

    load_config: Path
    truth: Path
    """View archive of the exact depth at the run's training cameras (COLMAP frame, metres)."""
    output_dir: Path = Path("exports/floaters")
    tau: float = 0.44
    """A pixel within tau (metres) of the truth is right (the paper protocol's tau on city-bench)."""
    far: float = 1.0
    """More than this many metres behind / in front of the truth: a far-off pixel."""
    view_stride: int = 1
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names (see
    `stars-gs export mesh --help`)."""

    def __post_init__(self) -> None:
        from stars_gs_ns.utils.paths import check_output_dir

        check_thresholds(self.tau, self.far)
        if self.view_stride < 1:
            raise ValueError(f"--view-stride {self.view_stride}: must be >= 1 (1 uses every view)")
        if not (Path(self.truth) / "views.json").exists():
            raise ValueError(f"--truth {self.truth} is not a view archive (no views.json); the benchmark's "
                             "gt-depth cell writes one (cells/SCENE/gt-depth/views)")
        check_output_dir(self.output_dir, "--output-dir")

    def main(self) -> None:
        report = floater_report(self.load_config, self.truth, self.output_dir, self.tau, self.far,
                                self.view_stride, self.trust_config)
        print(f"{report.views} views, tau {report.tau} m, far {report.far} m")
        print("\n".join(report.lines()))
        print(f"floaters: {self.output_dir / 'floaters.json'}")
