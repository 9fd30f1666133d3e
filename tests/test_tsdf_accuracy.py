"""TSDF fusion (`fuse_views`) on exact depth maps of a known mesh: accuracy, flat memory, lazy views.

The scene is a box on a square ground plane; depth maps are ray-cast with open3d's
`RaycastingScene` from cameras on a ring above it (OpenCV intrinsics, depth = camera z).
The helpers here are also used by `benchmarks/bench_tsdf.py`.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

GROUND_HALF = 1.5
BOX_MIN = np.array([-0.5, -0.4, 0.0])
BOX_MAX = np.array([0.5, 0.4, 0.8])
VOXEL = 0.04


def known_mesh():
    """(vertices [V, 3], faces [F, 3]) of the ground (box footprint cut out) plus the 5 visible faces of the box (outward)."""
    g = GROUND_HALF
    (x0, y0, z0), (x1, y1, z1) = BOX_MIN, BOX_MAX
    # ground with the box footprint cut out (it is never seen), as 4 quads around it
    quads = [
        (np.array([-g, -g, 0.0]), np.array([2 * g, 0, 0]), np.array([0, y0 + g, 0])),  # y < y0
        (np.array([-g, y1, 0.0]), np.array([2 * g, 0, 0]), np.array([0, g - y1, 0])),  # y > y1
        (np.array([-g, y0, 0.0]), np.array([x0 + g, 0, 0]), np.array([0, y1 - y0, 0])),  # x < x0
        (np.array([x1, y0, 0.0]), np.array([g - x1, 0, 0]), np.array([0, y1 - y0, 0])),  # x > x1
    ]
    ex, ey, ez = np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), np.array([0, 0, z1 - z0])
    quads += [
        (np.array([x0, y0, z1]), ex, ey),  # top
        (np.array([x0, y0, z0]), ez, ey),  # -x
        (np.array([x1, y0, z0]), ey, ez),  # +x
        (np.array([x0, y0, z0]), ex, ez),  # -y
        (np.array([x0, y1, z0]), ez, ex),  # +y
    ]
    verts, faces = [], []
    for i, (o, u, v) in enumerate(quads):
        verts.append(np.stack([o, o + u, o + u + v, o + v]))
        faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + 4 * i)
    return np.concatenate(verts), np.concatenate(faces)


def intrinsics(W: int, H: int, hfov_deg: float = 70.0) -> np.ndarray:
    f = 0.5 * W / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])


def look_at_w2c(eye, target=(0.0, 0.0, 0.3), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV world-to-camera (x right, y down, z forward) for a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def ring_cameras(n: int, radius: float = 2.6, height: float = 2.8, jitter: float = 0.0, seed: int = 0):
    """`n` world-to-camera matrices on a ring above the scene; with `jitter`, cameras cycle through
    16 base positions, each perturbed by up to `jitter` metres."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 2 * np.pi * (i % 16) / 16
        h = height + 0.6 * ((i % 16) % 2)
        eye = np.array([radius * np.cos(a), radius * np.sin(a), h])
        if jitter:
            eye = eye + rng.uniform(-jitter, jitter, 3)
        out.append(look_at_w2c(eye))
    return out


class DepthRenderer:
    """Exact depth (camera z, 0 where no hit) and a position-based colour of the known mesh."""

    def __init__(self, vertices=None, faces=None):
        import open3d as o3d

        if vertices is None:
            vertices, faces = known_mesh()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
        )

    def render(self, K: np.ndarray, w2c: np.ndarray, W: int, H: int):
        import open3d as o3d

        rays = self.scene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(w2c), width_px=W, height_px=H
        ).numpy()  # [H, W, 6]
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = np.isfinite(t)
        pts = rays[..., :3] + np.where(hit, t, 0.0)[..., None] * rays[..., 3:]
        z = pts @ w2c[2, :3] + w2c[2, 3]  # camera z (not ray length)
        depth = np.where(hit, z, 0.0).astype(np.float32)
        rgb = (0.5 + 0.5 * np.sin(3.0 * pts)).astype(np.float32) * hit[..., None]
        return depth, rgb


def views(cameras, K, W, H, renderer=None, tracker=None):
    """Lazily rendered fusable views. `tracker` (dict with 'pulled' / 'integrated') makes the
    generator assert that it is never asked for a view while the previous one is not yet fused."""
    renderer = renderer or DepthRenderer()
    for w2c in cameras:
        if tracker is not None:
            assert tracker["pulled"] - tracker["integrated"] <= 0, "fuse_views ran ahead of integration"
            tracker["pulled"] += 1
        depth, rgb = renderer.render(K, w2c, W, H)
        yield depth, rgb, K, w2c


def _counting_vbg(monkeypatch, tracker):
    """Patch open3d's VoxelBlockGrid with a proxy that counts `integrate` calls."""
    import open3d as o3d

    real = o3d.t.geometry.VoxelBlockGrid

    class Proxy:
        def __init__(self, *a, **k):
            self._vbg = real(*a, **k)

        def integrate(self, *a, **k):
            out = self._vbg.integrate(*a, **k)
            tracker["integrated"] += 1
            return out

        def __getattr__(self, name):
            return getattr(self._vbg, name)

    monkeypatch.setattr(o3d.t.geometry, "VoxelBlockGrid", Proxy)


def test_exact_depth_recovers_known_mesh(monkeypatch):
    from stars_gs_ns.evaluation.geometry import evaluate_geometry, sample_mesh
    from stars_gs_ns.export.tsdf import TSDFParams, fuse_views

    W, H = 200, 150
    K = intrinsics(W, H)
    cams = ring_cameras(16)
    tracker = {"pulled": 0, "integrated": 0}
    _counting_vbg(monkeypatch, tracker)
    mesh = fuse_views(views(cams, K, W, H, tracker=tracker), TSDFParams(voxel_size=VOXEL, weight_threshold=2.0))
    assert tracker["pulled"] == tracker["integrated"] == len(cams)

    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert len(F) > 1000
    gv, gf = known_mesh()
    reference = sample_mesh(gv, gf, 200_000, seed=1)
    res = evaluate_geometry((V, F), reference, tau=VOXEL)
    assert res.f1 >= 0.95, (res.precision, res.recall, res.f1)
    assert res.precision >= 0.95 and res.recall >= 0.95, (res.precision, res.recall)


_RSS_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys
    sys.path.insert(0, {tests!r})
    import numpy as np, psutil
    from test_tsdf_accuracy import DepthRenderer, intrinsics, ring_cameras, views, VOXEL
    from stars_gs_ns.export.tsdf import TSDFParams, fuse_views
    n = int(sys.argv[1])
    W, H = 160, 120
    K = intrinsics(W, H)
    r = DepthRenderer()
    r.render(K, ring_cameras(1)[0], W, H)  # warm the ray caster
    before = psutil.Process().memory_info().rss // 1024
    mesh = fuse_views(views(ring_cameras(n, jitter=0.03), K, W, H, renderer=r), TSDFParams(voxel_size=VOXEL))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps(dict(before_kb=before, peak_kb=peak, triangles=len(mesh.triangles))))
    """
)


def _fusion_rss(n: int) -> dict:
    script = _RSS_SCRIPT.format(tests=str(Path(__file__).parent))
    proc = subprocess.run([sys.executable, "-c", script, str(n)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_fusion_memory_is_flat_in_number_of_views():
    """4x more views of the same scene: peak RSS (ru_maxrss, fresh subprocess each) grows < 50 MB."""
    small, large = _fusion_rss(16), _fusion_rss(64)
    # Peaks are compared as growth over each process's RSS just before fusion. (The absolute peak
    # includes the grid's preallocated hash map, about 2 GB for TSDFParams.block_count = 200k.)
    growth_mb = ((large["peak_kb"] - large["before_kb"]) - (small["peak_kb"] - small["before_kb"])) / 1024
    assert small["triangles"] > 1000 and large["triangles"] > 1000
    assert growth_mb < 50, (small, large)
