"""TSDF fusion benchmark (CPU): open3d legacy `ScalableTSDFVolume` vs our `fuse_views` (tensor VoxelBlockGrid).

    python benchmarks/bench_tsdf.py --views 10 40 160 --width 320 --height 240

Exact depth maps of a known mesh (box on a ground plane, `tests/test_tsdf_accuracy.py`) are
ray-cast once from cameras on a ring above it (cycling 16 positions with small jitter) and saved
to a temp folder; each (method, number of views) then runs in a fresh subprocess that loads the
views lazily from disk, so peak RSS (ru_maxrss) and time cover fusion + mesh extraction only.
Prints a table: seconds, peak RSS sampled every 5 ms during fusion, its growth over the RSS just
before fusion, the process's ru_maxrss (MB), triangles, and F1 vs the known mesh (tau = voxel).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_tsdf_accuracy import VOXEL, DepthRenderer, intrinsics, known_mesh, ring_cameras  # noqa: E402


def render_views(folder: Path, n: int, W: int, H: int) -> None:
    K = intrinsics(W, H)
    r = DepthRenderer()
    for i, w2c in enumerate(ring_cameras(n, jitter=0.03)):
        depth, rgb = r.render(K, w2c, W, H)
        np.savez(folder / f"{i:05d}.npz", depth=depth, rgb=(rgb * 255).astype(np.uint8), K=K, w2c=w2c)


def _load(folder: Path, n: int):
    for i in range(n):
        z = np.load(folder / f"{i:05d}.npz")
        yield z["depth"], z["rgb"].astype(np.float32) / 255.0, z["K"], z["w2c"]


def run_one(method: str, folder: Path, n: int, block_count: int) -> dict:
    """Runs inside the subprocess."""
    import resource
    import threading
    import time

    import open3d as o3d
    import psutil

    from stars_gs_ns.evaluation.geometry import evaluate_geometry, sample_mesh

    proc = psutil.Process()
    before = proc.memory_info().rss
    peak_sampled = [before]
    done = threading.Event()

    def sample():  # ru_maxrss may hold an import-time peak, so also sample RSS during fusion
        while not done.is_set():
            peak_sampled[0] = max(peak_sampled[0], proc.memory_info().rss)
            done.wait(0.005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.perf_counter()
    if method == "legacy":
        vol = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=VOXEL, sdf_trunc=4 * VOXEL, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8
        )
        for depth, rgb, K, w2c in _load(folder, n):
            H, W = depth.shape
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image((rgb * 255).astype(np.uint8)), o3d.geometry.Image(depth),
                depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False,
            )
            intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            vol.integrate(rgbd, intr, w2c)
        mesh = vol.extract_triangle_mesh()
    else:
        from stars_gs_ns.export.tsdf import TSDFParams, backproject, fuse_views, plan_grid

        params = TSDFParams(voxel_size=VOXEL, block_count=block_count)
        plan = None
        if block_count == 0:  # what `stars-gs export mesh --views` does: a pre-pass sizes the grid
            plan = plan_grid(np.concatenate([backproject(d, K, T, 4) for d, _, K, T in _load(folder, n)]), params)
        mesh = fuse_views(_load(folder, n), params, "CPU:0", plan=plan)
    seconds = time.perf_counter() - t0
    done.set()
    sampler.join()
    peak = max(peak_sampled[0], proc.memory_info().rss)
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    tris = len(mesh.triangles)
    f1 = None
    if tris:
        gv, gf = known_mesh()
        f1 = evaluate_geometry((np.asarray(mesh.vertices), np.asarray(mesh.triangles)),
                               sample_mesh(gv, gf, 200_000, seed=1), tau=VOXEL).f1
    return dict(seconds=seconds, peak_mb=peak / 2**20, growth_mb=(peak - before) / 2**20, maxrss_mb=maxrss / 2**20,
                triangles=tris, f1=f1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[10, 40, 160])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--fixed-block-count", type=int, default=200_000,
                    help="also run fuse_views with this fixed TSDFParams.block_count (0: skip)")
    ap.add_argument("--_child", nargs=4, metavar=("METHOD", "FOLDER", "N", "BLOCKS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        m, folder, n, blocks = args._child
        print(json.dumps(run_one(m, Path(folder), int(n), int(blocks))))
        return

    import open3d as o3d

    methods = [("legacy", 0, "legacy ScalableTSDFVolume"), ("tensor", 0, "fuse_views (planned grid)")]
    if args.fixed_block_count:
        methods.append(("tensor", args.fixed_block_count, f"fuse_views blocks={args.fixed_block_count}"))
    print(f"open3d {o3d.__version__}, {args.width}x{args.height}, voxel {VOXEL} m, CPU")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        render_views(Path(tmp), max(args.views), args.width, args.height)
        for n in args.views:
            for m, blocks, label in methods:
                proc = subprocess.run([sys.executable, __file__, "--_child", m, tmp, str(n), str(blocks)],
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    rows.append((label, n, None, proc.stderr.strip().splitlines()[-1:]))
                    continue
                rows.append((label, n, json.loads(proc.stdout.strip().splitlines()[-1]), None))
    hdr = f"{'method':<28} {'views':>5} {'seconds':>8} {'peak MB':>8} {'+RSS MB':>8} {'maxrss':>7} {'triangles':>10} {'F1':>6}"
    print(hdr)
    print("-" * len(hdr))
    for label, n, r, err in rows:
        if r is None:
            print(f"{label:<28} {n:>5}  FAILED: {err}")
            continue
        tris = f"{r['triangles']:>10}" if r["triangles"] else f"{'0 (EMPTY)':>10}"
        f1 = f"{r['f1']:.3f}" if r["f1"] is not None else "-"
        print(f"{label:<28} {n:>5} {r['seconds']:>8.2f} {r['peak_mb']:>8.0f} {r['growth_mb']:>8.0f} {r['maxrss_mb']:>7.0f} {tris} {f1:>6}")


if __name__ == "__main__":
    main()
