"""How many regions a site is cut into: never so many that a region falls below a minimum of SfM
points and views (the small-site rule of `stars-gs train`).

Rule: at most floor(points / min_points) and floor(views / min_views) regions (points after the
track filter; defaults 20,000 points and 30 views per region), at least 1. The requested count
(`--k-total` for structure and density, M x N for `--grid`) is lowered to that cap; a site whose
cap is 1 fits one model and is trained as a single region (one grid cell; every view that sees
it). `--force-regions` keeps the requested count.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

from stars_gs_ns.partition.compute import PartitionConfig


def requested_regions(config: PartitionConfig) -> int:
    """Regions the options ask for: M x N for grid, k_total otherwise (structure: seeds, an upper bound)."""
    return int(config.grid[0] * config.grid[1]) if config.method == "grid" else int(config.k_total)


def region_cap(points: int, views: int, min_points: int, min_views: int) -> int:
    """The most regions that keep >= min_points points and >= min_views views each (>= 1)."""
    return max(1, min(points // max(1, min_points), views // max(1, min_views)))


def _shrink_grid(grid: Tuple[int, int], cap: int) -> Tuple[int, int]:
    """The grid with its longer side reduced until it has at most `cap` cells."""
    m, n = int(grid[0]), int(grid[1])
    while m * n > cap:
        if m >= n:
            m -= 1
        else:
            n -= 1
    return max(1, m), max(1, n)


def single_region(config: PartitionConfig) -> PartitionConfig:
    """One region: the whole site as one grid cell, trained on every view that sees it."""
    return dataclasses.replace(config, method="grid", grid=(1, 1), view_threshold=0.0)


def fit_partition(config: PartitionConfig, points: int, views: int, min_points: int, min_views: int
                  ) -> Tuple[PartitionConfig, Optional[str]]:
    """(the partition options to use, the line to print when they differ from `config`)."""
    want, cap = requested_regions(config), region_cap(points, views, min_points, min_views)
    if want <= cap:
        return config, None
    rule = (f"{points:,} SfM points, {views} views; rule: each region keeps >= {min_points:,} points and "
            f">= {min_views} views, set by --min-region-points and --min-region-views; --force-regions keeps "
            f"the requested {want} regions")
    if cap == 1:
        return single_region(config), f"this site fits one model, training it as a single region ({rule})"
    if config.method == "grid":
        fitted = dataclasses.replace(config, grid=_shrink_grid(config.grid, cap))
        m, n = fitted.grid
        return fitted, f"{m * n} regions (--grid {m} {n}) instead of {want} ({rule})"
    fitted = dataclasses.replace(config, k_total=cap)
    return fitted, f"at most {cap} regions (--k-total {cap}) instead of {want} ({rule})"
