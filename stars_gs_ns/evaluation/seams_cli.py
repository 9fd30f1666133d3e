"""``eval seams``: P/R/F1 and height-map error of a mesh inside each overlap band vs away from all bands.

A dataclass usable as a tyro subcommand; :meth:`EvalSeams.main` runs
:func:`stars_gs_ns.evaluation.seams.seam_report`, writes ``seams.json`` (atomically) and
``seams.png`` (the height-map error from above, bands outlined) and prints one row per pair.

Where the inputs lie:

* ``stars-gs train --output-dir OUT``: ``--mesh OUT/mesh.ply --partition OUT/partitions``;
* a benchmark region cell (full, no-refine, grid, density):
  ``--mesh cells/SCENE/METHOD/mesh.ply --partition cells/SCENE/METHOD/run/partitions``;
* ``--scene`` is the scene folder holding ``gt/`` (``lidar.ply`` + ``meta.json``, or ``mesh.ply``).

Every input problem is a one-line ``ValueError`` / ``FileNotFoundError`` saying what is wrong and
how to fix it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Literal, Optional

from stars_gs_ns.evaluation.seams import seam_report
from stars_gs_ns.utils.atomic import atomic_write_text


@dataclass
class EvalSeams:
    """P/R/F1 and height-map (DSM) error of a mesh inside each region pair's overlap band vs away from all bands."""

    mesh: Path
    """Predicted mesh (.ply/.obj/...; COLMAP frame): OUT/mesh.ply of `stars-gs train`, or
    cells/SCENE/METHOD/mesh.ply of a benchmark cell."""
    scene: Path
    """Scene folder with gt/ (gt/lidar.ply + gt/meta.json of a generated scene, or gt/mesh.ply)."""
    partition: Path
    """Partition folder with partitions.json: OUT/partitions, or cells/SCENE/METHOD/run/partitions."""
    output_dir: Optional[Path] = None
    """Where seams.json and seams.png go (default: the mesh's folder)."""
    tau: Optional[float] = None
    """Distance threshold (m); default as `eval geometry` on the scene's LiDAR (1.5 x its spacing
    after thinning to the GSD)."""
    radius: Optional[float] = None
    """Band radius in the XY plane (m); default 3 x the median XY spacing of each band's SfM points."""
    dsm_cell: Optional[float] = None
    """Height-map cell (m); default tau."""
    up: Literal["scene", "partition"] = "scene"
    """'Up' axis: scene (COLMAP z, as eval geometry and gt/) or partition (partitions.json site_frame)."""
    reference: Literal["auto", "lidar", "mesh"] = "auto"
    """Ground truth: gt/lidar.ply when present (auto), or gt/mesh.ply."""
    seed: int = 0
    """Seed of the mesh sampling."""

    def main(self) -> Dict[str, Any]:
        """Run it; returns the report dict (as written to seams.json)."""
        if self.tau is not None and not (float(self.tau) > 0 and math.isfinite(float(self.tau))):
            raise ValueError(f"--tau must be a positive distance, got {self.tau}; omit it for the default")
        for flag, value in (("--radius", self.radius), ("--dsm-cell", self.dsm_cell)):
            if value is not None and not (float(value) > 0 and math.isfinite(float(value))):
                raise ValueError(f"{flag} must be a positive length, got {value}; omit it for the default")
        out_dir = Path(self.output_dir) if self.output_dir is not None else Path(self.mesh).expanduser().parent
        report = seam_report(self.mesh, self.scene, self.partition, tau=self.tau, radius=self.radius,
                             dsm_cell=self.dsm_cell, up=self.up, reference=self.reference, seed=self.seed,
                             picture=out_dir / "seams.png")
        json_path = out_dir / "seams.json"
        atomic_write_text(json_path, json.dumps(report, indent=1, allow_nan=False, default=str) + "\n")
        print("\n" + seam_table(report))
        print(f"  json: {json_path}\n  picture: {report['picture']}")
        return report


def seam_table(report: Dict[str, Any]) -> str:
    """The table `eval seams` prints: one row per pair, then all bands and away."""

    def f(v: Optional[float], signed: bool = False) -> str:
        if v is None:
            return "      -"
        return f"{v:+7.3f}" if signed else f"{v:7.3f}"

    lines = [f"seams (tau {report['tau']:.4g} m, reference {report.get('reference', '?')}, "
             f"{len(report['pairs'])} pair(s), DSM cell {report['dsm_cell']:.4g} m)",
             f"  {'pair':<8} {'P':>7} {'R':>7} {'F1':>7} {'|dsm|':>7} {'dsm':>7} {'pred':>9} {'gt':>9}"]
    for p in report["pairs"]:
        name = f"{p['pair'][0]}-{p['pair'][1]}"
        lines.append(f"  {name:<8} {f(p['band_precision'])} {f(p['band_recall'])} {f(p['band_f1'])} "
                     f"{f(p['band_dsm_abs'])} {f(p['band_dsm_signed'], True)} {p['n_pred']:>9,} {p['n_gt']:>9,}")
    for name in ("bands", "away"):
        g = report[name]
        lines.append(f"  {name:<8} {f(g['precision'])} {f(g['recall'])} {f(g['f1'])} {f(g['dsm_abs'])} "
                     f"{f(g['dsm_signed'], True)} {g['n_pred']:>9,} {g['n_gt']:>9,}")
    lines.append("  |dsm|, dsm: mean |error| and mean error (m) of the height map, predicted - GT "
                 "(> 0 raised, < 0 a pit)")
    return "\n".join(lines)
