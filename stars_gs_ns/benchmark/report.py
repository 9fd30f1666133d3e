"""The benchmark report's parts: results.md (the paper's layout), f1.png and the class maps
(`stars_gs_ns.benchmark.run.write_report` collects the cells and writes them with results.json)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Dict, List, Optional

from stars_gs_ns.benchmark.methods import TABLE_ORDER, get_method
from stars_gs_ns.evaluation.geometry import CLASSES
from stars_gs_ns.utils.atomic import atomic_file


def _f(v, fmt="{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def _mean(values) -> Optional[float]:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _sizes(rows: List[Dict]) -> str:
    """'480x360' when all rows meshed one depth size, else each size with its methods."""
    by: Dict[str, List[str]] = {}
    for r in rows:
        size = r.get("depth_size")
        by.setdefault("?" if not size else f"{size[0]}x{size[1]}", []).append(r["method"])
    if len(by) <= 1:
        return next(iter(by), "-")
    return ", ".join(f"{k} ({', '.join(v)})" for k, v in by.items())


def _classes(rows: List[Dict], suffix: str = "") -> List[str]:
    """The LiDAR classes any row has a per-class F1 for (`f1_roof`, ... ; with `suffix` "_fine":
    `f1_roof_fine`, ...), in table order."""
    found = {k[3:len(k) - len(suffix)] for r in rows for k in r
             if k.startswith("f1_") and k.endswith(suffix) and r[k] is not None}
    if not suffix:  # the fine protocol's fields are not classes of the paper's
        found = {c for c in found if c != "fine" and not c.endswith("_fine")}
    found.discard("")
    return [c for c in CLASSES if c in found] + sorted(found - set(CLASSES))


def _protocol_text(rows: List[Dict], suffix: str) -> str:
    """'voxel 0.6 m, tau 0.438 m' of a protocol (each distinct value when the rows differ)."""
    def values(key):
        vals = sorted({round(r[key], 4) for r in rows if r.get(key) is not None})
        return "/".join(f"{v:g}" for v in vals) or "?"

    return f"voxel {values('voxel' + suffix)} m, tau {values('tau' + suffix)} m"


def _mean_table(title: str, cols, cell: Dict, scenes: List[str], order: List[str]) -> List[str]:
    """A table of one row per method: each (key, header, format) column's mean over the scenes."""
    lines = ["", title, "", "| method | " + " | ".join(h for _, h, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    for m in order:
        rs = [cell[(s, m)] for s in scenes if (s, m) in cell]
        if rs:
            lines.append(f"| {m} | " + " | ".join(_f(_mean(r.get(k) for r in rs), fmt) for k, _, fmt in cols) + " |")
    return lines


def _fine_tables(rows: List[Dict], cell: Dict, scenes: List[str], order: List[str]) -> List[str]:
    """The fine protocol's P / R / F1 per scene, its per-class F1, the distance percentiles of both
    protocols and the per-view depth errors (rows of cells scored with them only)."""
    fine_rows = [r for r in rows if r.get("f1_fine") is not None]
    if not fine_rows:
        return []
    fine_scenes = [s for s in scenes if any(r["scene"] == s for r in fine_rows)]
    lines = ["", f"## Fine protocol ({_protocol_text(fine_rows, '_fine')}): P / R / F1 per scene", "",
             "| method | " + " | ".join(f"{s} {n}" for s in fine_scenes for n in ("P", "R", "F1")) + " | mean F1 |",
             "|---|" + "---|" * (3 * len(fine_scenes) + 1)]
    for m in order:
        if not any((s, m) in cell for s in fine_scenes):
            continue
        cols = [_f(cell.get((s, m), {}).get(k + "_fine")) for s in fine_scenes for k in ("precision", "recall", "f1")]
        lines.append(f"| {m} | " + " | ".join(cols) + f" | {_f(_mean(cell.get((s, m), {}).get('f1_fine') for s in fine_scenes))} |")
    lines += ["", "Voxel: half the images' ground sample distance; tau: twice the LiDAR's median point spacing, at "
              "least the voxel; the mesh fused inside the scored site only (docs/benchmarks.md)."]
    classes = _classes(fine_rows, "_fine")
    if classes:
        lines += _mean_table("## F1 per LiDAR class, fine protocol (mean over scenes)",
                             [(f"f1_{c}_fine", f"F1 {c}", "{:.3f}") for c in classes], cell, fine_scenes, order)
    quantiles = [(f"{d}_p{q}{sfx}", f"{name} {d.replace('_to_', '→').replace('ref', 'LiDAR')} p{q}", "{:.3f}")
                 for sfx, name in (("", "paper"), ("_fine", "fine")) for d in ("mesh_to_ref", "ref_to_mesh")
                 for q in (50, 90, 95)]
    lines += _mean_table("## Distances (m) between mesh and LiDAR, both protocols (mean over scenes)", quantiles,
                         cell, fine_scenes, order)
    lines += ["", "mesh→LiDAR: the scored mesh samples' distance to the nearest LiDAR point (a far tail: floaters, "
              "thick surfaces); LiDAR→mesh: the other way (a far tail: holes)."]
    depth = [("depth_abs_median", "median abs err m", "{:.3f}"), ("depth_abs_p95", "p95 m", "{:.2f}"),
             ("depth_within_tau", "within tau", "{:.3f}"), ("depth_within_tau_fine", "within tau fine", "{:.3f}"),
             ("depth_front_1m", "> 1 m in front", "{:.3f}"), ("depth_behind_1m", "> 1 m behind", "{:.3f}"),
             ("depth_normal_deg", "normal angle deg", "{:.1f}"), ("depth_found", "depth found", "{:.3f}")]
    lines += _mean_table("## Per-view depth against the ray-cast truth (training views, mean over scenes)", depth,
                         cell, fine_scenes, order)
    lines += ["", "Over the pixels of the fused (training) views whose true surface point is inside the scored crop: "
              "z-depth error, predicted - true (behind: positive); within tau: |error| <= the paper's / the fine "
              "tau; normal angle: between the two depth maps' gradient normals, off occlusion edges; depth found: "
              "share of those pixels with a predicted depth (the errors are over these). Pictures: "
              "maps/SCENE__METHOD__depth.png."]
    return lines


def _grouping_text(rows: List[Dict]) -> str:
    """'roof: roof_flat, roof_tiles; ...' from the rows' per-class grouping."""
    grouping: Dict[str, List[str]] = {}
    for r in rows:
        for c, names in ((r.get("by_class") or {}).get("grouping") or {}).items():
            grouping.setdefault(c, [])
            grouping[c] += [n for n in names if n not in grouping[c]]
    return "; ".join(f"{c}: {', '.join(v)}" for c, v in grouping.items()) or "-"


def markdown(rows: List[Dict], scenes: List[str], methods: List[str]) -> str:
    """Per-scene P / R / F1 / PSNR per method (PSNR / SSIM for scenes without ground truth), then
    the mean, the planarity split (when any scene has one), the F1 per LiDAR class (when any row
    has one: a column per class), the fine protocol's tables (when any row has them: P / R / F1,
    per class, distance percentiles, per-view depth errors) and the costs."""
    cell = {(r["scene"], r["method"]): r for r in rows}
    order = [m for m in TABLE_ORDER if m in methods] + [m for m in methods if m not in TABLE_ORDER]
    scored = {s for (s, _), r in cell.items() if r.get("f1") is not None}
    cols_of = {s: (("precision", "P"), ("recall", "R"), ("f1", "F1"), ("psnr", "PSNR")) if s in scored or not cell
               else (("psnr", "PSNR"), ("ssim", "SSIM")) for s in scenes}
    title = "## Accuracy (P / R / F1 vs LiDAR) and PSNR per scene"
    if any(r.get("tau") is not None for r in rows):
        title += f", paper protocol ({_protocol_text(rows, '')})"
    lines = [title if scored else "## Image metrics per scene", ""]
    head = "| method | " + " | ".join(f"{s} {name}" for s in scenes for _, name in cols_of[s])
    head += " | mean F1 | mean PSNR |" if scored else " | mean PSNR |"
    lines += [head, "|" + "---|" * (1 + sum(len(c) for c in cols_of.values()) + (2 if scored else 1))]
    for m in order:
        cols, f1s, psnrs = [], [], []
        for s in scenes:
            r = cell.get((s, m), {})
            cols += [_f(r.get(k), "{:.2f}" if k == "psnr" else "{:.3f}") for k, _ in cols_of[s]]
            f1s.append(r.get("f1"))
            psnrs.append(r.get("psnr"))
        mean = (f" | {_f(_mean(f1s))}" if scored else "") + f" | {_f(_mean(psnrs), '{:.2f}')} |"
        lines.append(f"| {m} | " + " | ".join(cols) + mean)
    lines += ["", "Meshed from median depth at: " + "; ".join(
        f"{s} {_sizes([cell[(s, m)] for m in order if (s, m) in cell])}" for s in scenes) + "."]
    if any(r.get("by_planarity") for r in rows):
        lines += ["", "## Planarity split (median split of the LiDAR's planarity): F1 low / high, mean over scenes", "",
                  "| method | F1 low | F1 high |", "|---|---|---|"]
        for m in order:
            bp = [cell[(s, m)].get("by_planarity") for s in scenes if (s, m) in cell and cell[(s, m)].get("by_planarity")]
            lines.append(f"| {m} | {_f(_mean(b['low']['f1'] for b in bp))} | {_f(_mean(b['high']['f1'] for b in bp))} |")
    classes = _classes(rows)
    if classes:
        lines += ["", "## F1 per LiDAR class (mean over scenes)", "",
                  "| method | " + " | ".join(f"F1 {c}" for c in classes) + " |", "|---|" + "---|" * len(classes)]
        for m in order:
            rs = [cell[(s, m)] for s in scenes if (s, m) in cell]
            lines.append(f"| {m} | " + " | ".join(_f(_mean(r.get(f"f1_{c}") for r in rs)) for c in classes) + " |")
        lines += ["", "Classes of the LiDAR's materials: " + _grouping_text(rows) + ". Recall of a class: its "
                  "LiDAR points within tau of the mesh; precision: the mesh samples whose nearest LiDAR point "
                  "is of the class."]
    lines += _fine_tables(rows, cell, scenes, order)
    lines += ["", "## Cost (mean over scenes)", "", "| method | train s | Gaussians | peak GPU GiB | SSIM | surface px | device |",
              "|---|---|---|---|---|---|---|"]
    for m in order:
        rs = [cell[(s, m)] for s in scenes if (s, m) in cell]
        dev = ", ".join(sorted({r.get("device", "?") for r in rs})) or "-"
        lines.append(f"| {m} | {_f(_mean(r.get('train_s') for r in rs), '{:.0f}')} | "
                     f"{_f(_mean(r.get('gaussians') for r in rs), '{:,.0f}')} | "
                     f"{_f(_mean(r.get('peak_gpu_gib') for r in rs), '{:.2f}')} | "
                     f"{_f(_mean(r.get('ssim') for r in rs))} | {_f(_mean(r.get('coverage') for r in rs))} | {dev} |")
    lines += ["", "surface px: mean fraction of rendered pixels with a surface (median depth found) over the views.",
              "", "Methods: " + "; ".join(f"`{m}`: {get_method(m).description}" for m in order)]
    return "\n".join(lines) + "\n"


def f1_plot(rows: List[Dict], scenes: List[str], methods: List[str], path: Path) -> Optional[Path]:
    """Bar chart of the mean F1 per method with each scene's F1 as a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = [m for m in TABLE_ORDER if m in methods] + [m for m in methods if m not in TABLE_ORDER]
    per = {m: [r["f1"] for r in rows if r["method"] == m and r.get("f1") is not None] for m in order}
    order = [m for m in order if per[m]]
    if not order:
        return None
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * len(order), 3.6))
    means = [sum(per[m]) / len(per[m]) for m in order]
    ax.bar(range(len(order)), means, color=["#c44e52" if m == "full" else "#4c72b0" for m in order])
    for i, m in enumerate(order):
        ax.scatter([i] * len(per[m]), per[m], color="k", s=10, zorder=3)
    ax.set_xticks(range(len(order)))
    ax.set_xticklabels(order, rotation=35, ha="right")
    ax.set_ylabel("F1 vs LiDAR")
    ax.set_title(f"F1 per method (bars: mean over {len(scenes)} scene(s); dots: scenes)")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def copy_class_maps(out: Path, rows: List[Dict]) -> None:
    """The worst class's error picture of each scored cell as maps/SCENE__METHOD__CLASS.png."""
    (out / "maps").mkdir(exist_ok=True)
    for r in rows:
        picture, cls = r.get("class_error_map"), r.get("worst_class")
        if picture and cls and Path(picture).exists():
            shutil.copy(picture, out / "maps" / f"{r['scene']}__{r['method']}__{cls}.png")
