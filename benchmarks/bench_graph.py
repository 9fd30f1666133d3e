"""Neighbourhood graph: build time per kNN backend and incremental update time.

    python benchmarks/bench_graph.py --sizes 100000 1000000

Runs on CUDA when available, else CPU. Points lie on a synthetic 2.5D city (ground plane with a
lattice of box buildings: roofs, walls down-weighted like aerial SfM) with exact normals, so the
neighbourhood sizes are those of a surface, not of a volume. r_max defaults to 3 x the median
1-NN distance. The update column densifies 10 % of the Gaussians (half split into two children
moved along the surface, half cloned in place; 1 % pruned) and times
``update_graph_after_densify`` against a full ``build_graph`` on the new set. Prints two tables.
"""

from __future__ import annotations

import argparse
import time
from typing import Callable, Tuple

import torch
from torch import Tensor

from stars_gs_ns.neighbourhood.graph import build_graph, update_graph_after_densify
from stars_gs_ns.neighbourhood.knn import open3d_supports, radius_knn

BRUTE_MAX = 200_000  # brute force is O(N^2): skipped above this


def city_surface(n: int, seed: int = 0, extent: float = 400.0, blocks: int = 8, device="cpu") -> Tuple[Tensor, Tensor, Tensor]:
    """Points on a ground plane with one box building per city block.

    Returns:
        points [n, 3], normals [n, 3] (unit, exact), planarity [n] (uniform in [0.6, 1]).
    """
    g = torch.Generator().manual_seed(seed)
    cell = extent / blocks
    nb = blocks * blocks
    bi, bj = torch.meshgrid(torch.arange(blocks), torch.arange(blocks), indexing="ij")
    size = cell * (0.3 + 0.5 * torch.rand(nb, 2, generator=g))  # footprint x, y
    lo = torch.stack([bi.reshape(-1), bj.reshape(-1)], 1) * cell + (cell - size) * torch.rand(nb, 2, generator=g)
    height = 5 + 55 * torch.rand(nb, generator=g)
    foot = size.prod(1)
    wall = torch.stack([size[:, 1], size[:, 1], size[:, 0], size[:, 0]], 1) * height[:, None]  # -x, +x, -y, +y
    # aerial SfM sees facades poorly: down-weight walls as bench_partition does
    area = torch.stack([torch.tensor(extent**2) - foot.sum(), foot.sum(), 0.3 * wall.sum()])
    counts = torch.bincount(torch.multinomial(area / area.sum(), n, replacement=True, generator=g), minlength=3)
    # ground: rejection of points inside a footprint (each block holds one building)
    ground = torch.empty(0, 2)
    while len(ground) < counts[0]:
        xy = torch.rand(int(counts[0] * 1.5) + 16, 2, generator=g) * extent
        b = (xy[:, 0] // cell).clamp(max=blocks - 1).long() * blocks + (xy[:, 1] // cell).clamp(max=blocks - 1).long()
        inside = ((xy >= lo[b]) & (xy <= lo[b] + size[b])).all(1)
        ground = torch.cat([ground, xy[~inside]])
    ground = torch.cat([ground[: counts[0]], torch.zeros(int(counts[0]), 1)], 1)
    b = torch.multinomial(foot, int(counts[1]), replacement=True, generator=g)
    roof = torch.cat([lo[b] + size[b] * torch.rand(len(b), 2, generator=g), height[b, None]], 1)
    up = torch.tensor([0.0, 0.0, 1.0]).expand(int(counts[0] + counts[1]), 3)
    w = torch.multinomial(wall.reshape(-1), int(counts[2]), replacement=True, generator=g)
    b, side = w // 4, w % 4
    u, v = torch.rand(len(w), generator=g), torch.rand(len(w), generator=g)
    x = torch.where(side == 0, lo[b, 0], torch.where(side == 1, lo[b, 0] + size[b, 0], lo[b, 0] + u * size[b, 0]))
    y = torch.where(side == 2, lo[b, 1], torch.where(side == 3, lo[b, 1] + size[b, 1], lo[b, 1] + u * size[b, 1]))
    walls = torch.stack([x, y, v * height[b]], 1)
    out = torch.tensor([[-1.0, 0, 0], [1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0]])[side]
    points = torch.cat([ground, roof, walls])
    normals = torch.cat([up, out])
    points = points + 0.02 * torch.randn(n, 1, generator=g) * normals  # SfM-like noise off the surface
    planarity = 0.6 + 0.4 * torch.rand(n, generator=g)
    return points.to(device), normals.to(device), planarity.to(device)


def median_nn(points: Tensor, sample: int = 2000, chunk: int = 250_000) -> float:
    """Median 1-NN distance over a random sample of query points (exact against all points)."""
    q = points[torch.randperm(len(points), device=points.device)[:sample]]
    best = torch.full((len(q),), float("inf"), device=points.device)
    for s in range(0, len(points), chunk):
        d = torch.cdist(q, points[s : s + chunk])
        d[d == 0] = float("inf")  # the query itself (and exact duplicates, which noise avoids)
        best = torch.minimum(best, d.min(1).values)
    return float(best.median())


def densify(points, normals, planarity, frac: float, seed: int, step: float):
    """gsplat-like refinement on ``frac`` of the points: half split, half cloned; 1 % pruned."""
    n = len(points)
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g).to(points.device)
    ns = nc = int(frac * n / 2)
    split, clone, prune = perm[:ns], perm[ns : ns + nc], perm[ns + nc : ns + nc + n // 100]
    alive = torch.ones(n, dtype=torch.bool, device=points.device)
    alive[split] = False
    alive[prune] = False
    surv = torch.nonzero(alive).squeeze(1)
    t = torch.randn(ns, 3, generator=g).to(points.device)
    t = torch.nn.functional.normalize(torch.cross(normals[split], t, dim=1), dim=1) * step
    parent = torch.cat([surv, clone, split, split])
    means = torch.cat([points[surv], points[clone], points[split] + t, points[split] - t])
    return parent, means, normals[parent], planarity[parent]


def timed(fn: Callable, device: torch.device):
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    sync()
    t0 = time.perf_counter()
    out = fn()
    sync()
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--keep-fraction", type=float, default=0.5)
    ap.add_argument("--r-mult", type=float, default=3.0, help="r_max = r_mult x median 1-NN distance")
    ap.add_argument("--densify", type=float, default=0.1, help="fraction of points split/cloned")
    args = ap.parse_args()

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    backends = (["open3d"] if open3d_supports(device) else []) + ["grid", "brute"]
    print(f"device {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else
                                f" ({torch.get_num_threads()} threads)") + f"; k {args.k}, keep {args.keep_fraction}")
    if device.type == "cuda":  # warm-up: kernels, allocator
        p, n, s = city_surface(10_000, device=device)
        for b in backends:
            build_graph(p, n, s, k=args.k, r_max=1.0, backend=b)

    build_rows, update_rows = [], []
    for N in args.sizes:
        p, n, s = city_surface(N, device=device)
        r = args.r_mult * median_nn(p)
        edges = None
        for b in backends:
            if b == "brute" and N > BRUTE_MAX:
                continue
            (idx, _), t_knn = timed(lambda: radius_knn(p, args.k, r, backend=b), device)
            e, t_build = timed(lambda: build_graph(p, n, s, k=args.k, r_max=r, keep_fraction=args.keep_fraction, backend=b), device)
            cand = float((idx >= 0).sum(1).float().mean())
            build_rows.append((N, b, r, cand, len(e), 2 * len(e) / N, t_knn, t_build))
            edges = e if edges is None else edges
        fastest = min((row for row in build_rows if row[0] == N), key=lambda row: row[7])[1]
        parent, means, nn, ss = densify(p, n, s, args.densify, seed=1, step=0.1 * r)
        new, t_upd = timed(lambda: update_graph_after_densify(edges, parent, means, nn, ss, k=args.k, r_max=r,
                                                              keep_fraction=args.keep_fraction), device)
        full, t_full = timed(lambda: build_graph(means, nn, ss, k=args.k, r_max=r, keep_fraction=args.keep_fraction,
                                                 backend=fastest), device)
        M = len(parent)
        code = lambda x: x[:, 0] * M + x[:, 1]  # noqa: E731
        inter = torch.isin(code(new), code(full)).sum().item()
        jac = inter / (len(new) + len(full) - inter)
        update_rows.append((N, M, fastest, t_upd, t_full, jac))

    print("\n== graph build (radius kNN + scoring + top fraction + union), seconds ==")
    print(f"  {'N':>9} {'backend':>7} {'r_max':>7} {'cand/node':>9} {'edges':>9} {'degree':>6} {'knn':>8} {'build':>8}")
    for N, b, r, cand, E, deg, tk, tb in build_rows:
        print(f"  {N:>9} {b:>7} {r:7.3f} {cand:9.2f} {E:>9} {deg:6.2f} {tk:8.3f} {tb:8.3f}")
    print(f"\n== incremental update after densifying {args.densify:.0%} (half split, half clone; 1 % pruned), seconds ==")
    print(f"  {'N':>9} {'M':>9} {'update':>8} {'rebuild':>8} {'(backend)':>9} {'speedup':>7} {'Jaccard':>7}")
    for N, M, b, tu, tf, jac in update_rows:
        print(f"  {N:>9} {M:>9} {tu:8.3f} {tf:8.3f} {b:>9} {tf / tu:7.1f} {jac:7.3f}")


if __name__ == "__main__":
    main()
