"""Pictures and point files of a partition: regions.ply and a top-down preview.png."""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
from plyfile import PlyData, PlyElement

from stars_gs_ns.utils.atomic import atomic_file


def region_colors(labels: np.ndarray) -> np.ndarray:
    """Distinct colours [P, 3] uint8 per region id (golden-ratio hues, deterministic)."""
    ids = np.unique(labels)
    table = {}
    for i, r in enumerate(ids):
        h = (i * 0.618033988749895) % 1.0
        table[r] = [int(255 * c) for c in colorsys.hsv_to_rgb(h, 0.75, 0.95)]
    return np.array([table[r] for r in labels], np.uint8).reshape(-1, 3)


def write_regions_ply(path: Path, xyz: np.ndarray, labels: np.ndarray) -> None:
    """Points coloured by region, with the region id as an extra vertex property."""
    rgb = region_colors(labels)
    data = np.empty(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                     ("blue", "u1"), ("region", "i4")])
    data["x"], data["y"], data["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    data["region"] = labels
    with atomic_file(path) as tmp:
        PlyData([PlyElement.describe(data, "vertex")], text=False).write(str(tmp))


def write_preview(path: Path, xyz: np.ndarray, labels: np.ndarray, seeds: Optional[np.ndarray],
                  bands: List[np.ndarray], cameras: Optional[np.ndarray] = None, title: str = "",
                  axis_labels: Tuple[str, str] = ("x", "y")) -> None:
    """Top-down map (looking down the third coordinate: pass site-frame coordinates,
    :mod:`stars_gs_ns.partition.frame`): points coloured by region, region ids at their centroids,
    seeds (stars), overlap-band points (black) and camera centres (grey triangles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9))
    order = np.argsort(xyz[:, 2])  # higher points drawn last, like a map
    ax.scatter(xyz[order, 0], xyz[order, 1], c=region_colors(labels)[order] / 255.0, s=1.5, linewidths=0)
    for b in bands:
        if len(b):
            ax.scatter(b[:, 0], b[:, 1], c="k", s=0.6, alpha=0.35, linewidths=0)
    for r in np.unique(labels):
        c = xyz[labels == r, :2].mean(0)
        ax.text(c[0], c[1], str(int(r)), fontsize=11, weight="bold", ha="center", va="center",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", alpha=0.7, lw=0))
    if seeds is not None and len(seeds):
        ax.scatter(seeds[:, 0], seeds[:, 1], marker="*", s=160, c="yellow", edgecolors="k", linewidths=0.8,
                   label="seeds")
    if cameras is not None and len(cameras):
        ax.scatter(cameras[:, 0], cameras[:, 1], marker="^", s=12, c="0.5", label="cameras")
    n_regions = len(np.unique(labels))
    ax.set_title(f"{title}: {n_regions} regions, {len(xyz):,} points, {len(bands)} overlap bands (black)")
    ax.set_aspect("equal")
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    if (seeds is not None and len(seeds)) or (cameras is not None and len(cameras)):
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
