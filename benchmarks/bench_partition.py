"""Partition benchmark (CPU): time per partition stage for 100k and 1M points.

    python benchmarks/bench_partition.py --sizes 100000 1000000

Points are sampled on the `small` synthetic scene's true mesh (walls down-weighted like real SfM),
with tracks from projection into the scene's cameras (in frame and facing the camera; no occlusion
test), so every stage sees realistic geometry and track lengths. The COLMAP load stage is timed
separately on the scene's own model. Prints a table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_points(scene: Path, n: int, seed: int = 0):
    import open3d as o3d

    from stars_gs_ns.partition import io
    from stars_gs_ns.partition.types import PointSet

    _, views = io.load_colmap(scene)
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt" / "mesh.ply"))
    mesh.compute_triangle_normals()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    N = np.asarray(mesh.triangle_normals)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    weight = area * np.where(np.abs(N[:, 2]) < 0.3, 0.1, 1.0)  # SfM sees few facade points
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=weight / weight.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    xyz = V[F[tri, 0]] + u[:, None] * (V[F[tri, 1]] - V[F[tri, 0]]) + v[:, None] * (V[F[tri, 2]] - V[F[tri, 0]])
    obs_v, obs_p, obs_xy = [], [], []
    for k in range(len(views)):
        uv, z = views.project(k, xyz)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < views.width[k]) & (uv[:, 1] >= 0) & (uv[:, 1] < views.height[k])
        to_cam = views.centers[k] - xyz
        ok &= (np.abs((to_cam * N[tri]).sum(1)) / np.linalg.norm(to_cam, axis=1)) > 0.2
        idx = np.flatnonzero(ok)
        obs_p.append(idx)
        obs_v.append(np.full(len(idx), k))
        obs_xy.append(uv[idx])
    p, vv, xy = np.concatenate(obs_p), np.concatenate(obs_v), np.concatenate(obs_xy)
    order = np.lexsort((vv, p))
    p, vv, xy = p[order], vv[order], xy[order]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(p, minlength=n))]).astype(np.int64)
    rgb = rng.integers(0, 255, (n, 3), dtype=np.uint8)
    return PointSet(xyz, rgb, np.arange(n, dtype=np.int64), offsets, vv.astype(np.int64), xy), views


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    args = ap.parse_args()

    from stars_gs_ns.partition import io
    from stars_gs_ns.partition.compute import PartitionConfig, compute_partition
    from stars_gs_ns.synthetic.aerial import make_aerial_scene

    scene = make_aerial_scene(Path(tempfile.mkdtemp()) / "small", preset="small", progress=False)
    t0 = time.perf_counter()
    io.load_colmap(scene)
    load_real = time.perf_counter() - t0
    rows = []
    for n in args.sizes:
        points, views = synthetic_points(scene, n)
        t0 = time.perf_counter()
        # tau_track 1: these tracks come from projection only, the filter is not what is timed
        res = compute_partition(scene, PartitionConfig(tau_track=1), progress=False, loaded=(points, views))
        total = time.perf_counter() - t0
        rows.append((n, len(res.points), int(np.diff(points.track_offsets).mean()), len(np.unique(res.labels)),
                     len(res.bands), res.timings, total))
    print(f"\n== partition stages (structure, K_total 12), seconds; COLMAP load of the small model: {load_real:.2f} s ==")
    stages = list(rows[0][5])
    print(f"  {'points':>9} {'kept':>9} {'track':>5} {'regions':>7} {'bands':>5} " + " ".join(f"{s:>8}" for s in stages)
          + f" {'total':>7}")
    for n, kept, tl, nr, nb, t, total in rows:
        print(f"  {n:>9} {kept:>9} {tl:>5} {nr:>7} {nb:>5} " + " ".join(f"{t[s]:8.2f}" for s in stages)
              + f" {total:7.2f}")


if __name__ == "__main__":
    main()
