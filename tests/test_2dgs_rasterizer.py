"""Tests for the pure-torch 2DGS rasterizer (stars_gs_ns.render.torch_rasterizer_2dgs).

The references here are written from the geometry, not from the implementation's homography:
rays are intersected with each surfel's plane in world space (camera centre + direction through
the pixel centre), the surfel's local coordinates are dot products with its scaled tangent axes,
and every pixel walks *all* surfels front to back. The only rules taken from gsplat are its
constants (alpha clamp 0.999, 1/255 skip, T <= 1e-4 stop, low-pass weight 2 |d|^2), its tile
footprint and its median/distortion definitions.
"""

from __future__ import annotations

import math

import pytest
import torch

from stars_gs_ns import render
from stars_gs_ns.render.torch_rasterizer_2dgs import depth_to_normal, rasterization_2dgs

D64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Small tensors: one intra-op thread is as fast, and far faster when other processes compete."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def _rotmat(q):
    """Rotation matrix of a (normalized here) wxyz quaternion, by Rodrigues' formula."""
    q = q / q.norm()
    w, v = q[0], q[1:]
    vx = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=q.dtype)
    return torch.eye(3, dtype=q.dtype) + 2 * w * vx + 2 * vx @ vx


def _axis_quat(axis, angle):
    axis = torch.tensor(axis, dtype=D64)
    axis = axis / axis.norm()
    return torch.cat([torch.tensor([math.cos(angle / 2)], dtype=D64), math.sin(angle / 2) * axis])


def _look_at(eye, target, up=(0.0, -1.0, 0.0)):
    """World-to-camera (OpenCV: +z forward, +y down)."""
    eye, target, up = (torch.tensor(v, dtype=D64) for v in (eye, target, up))
    fwd = (target - eye) / (target - eye).norm()
    right = torch.linalg.cross(fwd, up)
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    rot = torch.stack([right, down, fwd])
    vm = torch.eye(4, dtype=D64)
    vm[:3, :3] = rot
    vm[:3, 3] = -rot @ eye
    return vm


def _K(fx, fy, cx, cy):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=D64)


def _ray(viewmat, K, px, py):
    """World ray (origin, direction) through pixel coordinates (px, py) (pixel centres at +0.5)."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    d_cam = torch.tensor([(px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1], 1.0], dtype=D64)
    return -R.T @ t, R.T @ d_cam


def _local_coords(o, d, mean, quat, scale):
    """(u, v) of the ray's intersection with the surfel's plane, in units of its scales; None if parallel."""
    R = _rotmat(quat)
    n = R[:, 2]
    denom = n @ d
    if denom == 0:
        return None
    x = o + (n @ (mean - o)) / denom * d
    return float((x - mean) @ R[:, 0] / scale[0]), float((x - mean) @ R[:, 1] / scale[1])


def _render(means, quats, scales, opac, colors, viewmats, Ks, W, H, **kw):
    kw.setdefault("render_mode", "RGB+ED")
    return rasterization_2dgs(means, quats, scales, opac, colors, viewmats, Ks, W, H, **kw)


def _facing(mean, su, sv, opacity=0.8):
    """One surfel at `mean` in the camera's plane z = const (identity rotation), as batched tensors."""
    return (torch.tensor([mean], dtype=D64), torch.tensor([[1.0, 0, 0, 0]], dtype=D64),
            torch.tensor([[su, sv, 1e-9]], dtype=D64), torch.tensor([opacity], dtype=D64))


# --------------------------------------------------------------------------------------
# one surfel
# --------------------------------------------------------------------------------------
def test_facing_surfel_alpha_is_opacity_times_gaussian_at_the_ray_plane_intersection():
    W, H = 32, 24
    K = _K(40.0, 36.0, 16.2, 11.7)
    means, quats, scales, opac = _facing((0.1, -0.05, 2.0), 0.3, 0.2)
    col = torch.tensor([[1.0, 0.5, 0.25]], dtype=D64)
    out = _render(means, quats, scales, opac, col, torch.eye(4, dtype=D64)[None], K[None], W, H)
    rc, ra, rn, sn, rd, rm = (t.detach() for t in out[:6])
    meta = out[6]
    # gsplat's shapes (surf_normals loses the camera axis for one camera, as gsplat squeezes it)
    assert rc.shape == (1, H, W, 4) and ra.shape == rd.shape == rm.shape == (1, H, W, 1)
    assert rn.shape == (1, H, W, 3) and sn.shape == (H, W, 3)
    # projected centre and the 3-sigma radius: fx * s / z in pixels
    assert torch.allclose(meta["means2d"][0, 0], torch.tensor([40 * 0.05 + 16.2, 36 * -0.025 + 11.7], dtype=D64))
    assert int(meta["radii"][0, 0]) == math.ceil(3 * 40 * 0.3 / 2.0)
    checked = 0
    for y in range(H):
        for x in range(W):
            X = (x + 0.5 - 16.2) / 40.0 * 2.0
            Y = (y + 0.5 - 11.7) / 36.0 * 2.0
            r2 = ((X - 0.1) / 0.3) ** 2 + ((Y + 0.05) / 0.2) ** 2
            d2 = (x + 0.5 - meta["means2d"][0, 0, 0]) ** 2 + (y + 0.5 - meta["means2d"][0, 0, 1]) ** 2
            a = 0.8 * math.exp(-0.5 * min(r2, 2.0 * float(d2)))
            a = a if a >= 1 / 255 else 0.0
            assert float(ra[0, y, x, 0]) == pytest.approx(a, abs=1e-12), (x, y)
            if a > 0:
                assert torch.allclose(rc[0, y, x, :3], a * col[0], atol=1e-12)
                assert float(rc[0, y, x, 3]) == pytest.approx(2.0)  # expected depth
                assert float(rm[0, y, x, 0]) == pytest.approx(2.0)  # median: entered with T = 1
                # world = camera here; the normal points back at the camera, weighted by alpha
                assert torch.allclose(rn[0, y, x], torch.tensor([0.0, 0.0, -a], dtype=D64), atol=1e-12)
                assert float(rd[0, y, x, 0]) == pytest.approx(0.0, abs=1e-12)  # one surfel: no distortion
                checked += 1
            else:
                assert float(rm[0, y, x, 0]) == 0.0
    assert checked > 100
    # the low-pass fallback takes over where the surfel is thinner than a pixel: sv -> tiny
    means, quats, scales, opac = _facing((0.1, -0.05, 2.0), 0.3, 1e-4)
    _, ra2, *_, meta2 = _render(means, quats, scales, opac, col, torch.eye(4, dtype=D64)[None], K[None], W, H)
    mx, my = meta2["means2d"][0, 0].tolist()
    x, y = int(mx), int(my) + 1  # one row below the line: surfel weight huge, fallback 2 |d|^2
    d2 = (x + 0.5 - mx) ** 2 + (y + 0.5 - my) ** 2
    assert float(ra2[0, y, x, 0]) == pytest.approx(0.8 * math.exp(-d2), rel=1e-12)


def test_tilted_surfel_matches_the_world_space_ray_plane_intersection():
    W, H = 40, 30
    K = _K(35.0, 33.0, 19.6, 15.1)
    vm = _look_at((0.7, -0.4, -0.6), (0.05, 0.0, 3.0))
    mean = torch.tensor([0.1, 0.05, 3.0], dtype=D64)
    quat = _axis_quat((1.0, 0.4, 0.1), 0.9)
    scale = torch.tensor([0.5, 0.25, 1e-9], dtype=D64)
    opac = 0.9
    rc, ra, rn, _, _, rm, meta = _render(mean[None], quat[None], scale[None], torch.tensor([opac], dtype=D64),
                                         torch.ones(1, 3, dtype=D64), vm[None], K[None], W, H)
    # projected centre and radius: the bounding box of the image of the unit (1-sigma) circle
    th = torch.linspace(0, 2 * math.pi, 20001, dtype=D64)
    R = _rotmat(quat)
    ring = mean + scale[0] * torch.cos(th)[:, None] * R[:, 0] + scale[1] * torch.sin(th)[:, None] * R[:, 1]
    cam = ring @ vm[:3, :3].T + vm[:3, 3]
    pix = (cam @ K.T)[:, :2] / cam[:, 2:3]
    lo, hi = pix.min(0).values, pix.max(0).values
    assert torch.allclose(meta["means2d"][0, 0], (lo + hi) / 2, atol=1e-5)
    assert int(meta["radii"][0, 0]) == math.ceil(3 * float(((hi - lo) / 2).max()))
    # camera-frame normal towards the camera
    n_cam = meta["normals"][0, 0]
    mean_cam = vm[:3, :3] @ mean + vm[:3, 3]
    assert torch.allclose(n_cam.abs(), (vm[:3, :3] @ R[:, 2]).abs()) and float(n_cam @ mean_cam) < 0
    n_world = vm[:3, :3].T @ n_cam
    m2d = meta["means2d"][0, 0]
    hits = 0
    for y in range(H):
        for x in range(W):
            o, d = _ray(vm, K, x + 0.5, y + 0.5)
            uv = _local_coords(o, d, mean, quat, scale)
            g3 = uv[0] ** 2 + uv[1] ** 2
            g2 = 2.0 * float(((m2d - torch.tensor([x + 0.5, y + 0.5], dtype=D64)) ** 2).sum())
            a = min(0.999, opac * math.exp(-0.5 * min(g3, g2)))
            a = a if a >= 1 / 255 else 0.0
            assert float(ra[0, y, x, 0]) == pytest.approx(a, abs=1e-10), (x, y)
            if a > 0:
                hits += 1
                assert torch.allclose(rn[0, y, x], a * n_world, atol=1e-10)
                assert float(rm[0, y, x, 0]) == pytest.approx(float(mean_cam[2]))
    assert hits > 50


def test_culling_behind_beyond_and_off_screen():
    K = _K(30.0, 30.0, 16.0, 12.0)
    means = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 50.0], [40.0, 0.0, 2.0], [0.0, 0.0, 2.0]], dtype=D64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=D64)
    scales = torch.full((4, 3), 0.1, dtype=D64)
    out = _render(means, quats, scales, torch.full((4,), 0.5, dtype=D64), torch.ones(4, 3, dtype=D64),
                  torch.eye(4, dtype=D64)[None], K[None], 32, 24, far_plane=20.0)
    meta = out[-1]
    assert meta["radii"][0].tolist()[:3] == [0, 0, 0] and int(meta["radii"][0, 3]) > 0
    assert torch.all(meta["means2d"][0, :3] == 0) and torch.all(meta["depths"][0, :3] == 0)
    # radius_clip culls small footprints
    meta = _render(means, quats, scales, torch.full((4,), 0.5, dtype=D64), torch.ones(4, 3, dtype=D64),
                   torch.eye(4, dtype=D64)[None], K[None], 32, 24, radius_clip=100.0)[-1]
    assert int(meta["radii"].max()) == 0


# --------------------------------------------------------------------------------------
# compositing, median, distortion
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("front_opacity, median_of", [(0.6, "front"), (0.3, "back")])
def test_two_surfels_composite_front_to_back_with_median_and_distortion(front_opacity, median_of):
    K = _K(30.0, 30.0, 8.0, 8.0)
    vm = torch.eye(4, dtype=D64)[None]
    # listed back first: the order comes from depth, not from the index
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0]], dtype=D64)
    quats = torch.tensor([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]], dtype=D64)  # the second one faces away
    scales = torch.tensor([[2.0, 2.0, 1e-9], [2.0, 2.0, 1e-9]], dtype=D64)
    opac = torch.tensor([0.7, front_opacity], dtype=D64)
    cols = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype=D64)
    rc, ra, rn, sn, rd, rm, _ = _render(means, quats, scales, opac, cols, vm, K[None], 16, 16)
    y = x = 8  # pixel centre 8.5: a few hundredths of a scale off the axis
    a_front = front_opacity * math.exp(-0.5 * 2 * (0.5 / 30 * 2 / 2.0) ** 2)
    a_back = 0.7 * math.exp(-0.5 * 2 * (0.5 / 30 * 3 / 2.0) ** 2)
    w_front, w_back = a_front, (1 - a_front) * a_back
    assert torch.allclose(rc[0, y, x, :3], w_front * cols[1] + w_back * cols[0], atol=1e-12)
    assert float(ra[0, y, x, 0]) == pytest.approx(1 - (1 - a_front) * (1 - a_back), abs=1e-12)
    assert float(rc[0, y, x, 3]) == pytest.approx((2 * w_front + 3 * w_back) / (w_front + w_back))
    assert float(rm[0, y, x, 0]) == (2.0 if median_of == "front" else 3.0)
    assert float(rd[0, y, x, 0]) == pytest.approx(2 * w_front * w_back * (3.0 - 2.0), abs=1e-12)
    # both normals are flipped towards the camera
    assert torch.allclose(rn[0, y, x], torch.tensor([0, 0, -(w_front + w_back)], dtype=D64), atol=1e-12)
    # swapping the input order changes nothing
    out2 = _render(means.flip(0), quats.flip(0), scales.flip(0), opac.flip(0), cols.flip(0), vm, K[None], 16, 16)
    for a, b in zip((rc, ra, rn, sn, rd, rm), out2[:6]):
        assert torch.allclose(a, b, atol=1e-12)


def _brute_force(means, quats, scales, opac, colors, viewmats, Ks, W, H, tile_size, meta):
    """Per-pixel walk over all surfels (world-space ray-plane intersections), with gsplat's rules.

    Returns colors+depth [C, H, W, 4], alpha, world normals, distortion, median.
    """
    C, N = viewmats.shape[0], means.shape[0]
    out = torch.zeros(C, H, W, 4 + 1 + 3 + 1 + 1, dtype=D64)
    for c in range(C):
        vm, K = viewmats[c], Ks[c]
        z = means @ vm[2, :3] + vm[2, 3]
        order = sorted(range(N), key=lambda i: (float(z[i]), i))
        for y in range(H):
            for x in range(W):
                o, d = _ray(vm, K, x + 0.5, y + 0.5)
                T, dist, acc_wd, median = 1.0, 0.0, 0.0, 0.0
                acc, nrm = torch.zeros(4, dtype=D64), torch.zeros(3, dtype=D64)
                for i in order:
                    r = int(meta["radii"][c, i])
                    if r <= 0:
                        continue
                    mx, my = meta["means2d"][c, i].tolist()
                    tx0, tx1 = math.floor((mx - r) / tile_size), math.ceil((mx + r) / tile_size)
                    ty0, ty1 = math.floor((my - r) / tile_size), math.ceil((my + r) / tile_size)
                    if not (tx0 <= x // tile_size < tx1 and ty0 <= y // tile_size < ty1):
                        continue
                    uv = _local_coords(o, d, means[i], quats[i], scales[i])
                    if uv is None:
                        continue
                    g = min(uv[0] ** 2 + uv[1] ** 2, 2.0 * ((mx - x - 0.5) ** 2 + (my - y - 0.5) ** 2))
                    a = min(0.999, float(opac[i]) * math.exp(-0.5 * g))
                    if a < 1 / 255:
                        continue
                    if T * (1 - a) <= 1e-4:
                        break
                    w = a * T
                    acc += w * torch.cat([colors[i], z[i:i + 1]])
                    nrm += w * meta["normals"][c, i]
                    dist += 2 * (w * float(z[i]) * (1 - T) - w * acc_wd)
                    acc_wd += w * float(z[i])
                    if T > 0.5:
                        median = float(z[i])
                    T *= 1 - a
                acc[3] = acc[3] / max(1 - T, 1e-10)
                out[c, y, x] = torch.cat([acc, torch.tensor([1 - T], dtype=D64), vm[:3, :3].T @ nrm,
                                          torch.tensor([dist, median], dtype=D64)])
    return out


def test_random_surfels_match_a_per_pixel_brute_force_walk_on_two_cameras():
    g = torch.Generator().manual_seed(3)
    N, W, H = 30, 24, 18
    z = 1.5 + 3 * torch.rand(N, generator=g, dtype=D64)
    means = torch.stack([(torch.rand(N, generator=g, dtype=D64) - 0.5) * z, (torch.rand(N, generator=g, dtype=D64)
                                                                          - 0.5) * z * 0.8, z], -1)
    quats = torch.randn(N, 4, generator=g, dtype=D64)
    scales = torch.exp(torch.log(torch.tensor(0.03)) + 2.0 * torch.rand(N, 3, generator=g, dtype=D64))
    opac = 0.2 + 0.79 * torch.rand(N, generator=g, dtype=D64)
    # three opaque surfels stacked on the axis: the 0.999 clamp, then the T <= 1e-4 stop
    means[:3] = torch.tensor([[0.0, 0.0, 2.0], [0.02, 0.01, 2.5], [-0.01, 0.0, 3.0]], dtype=D64)
    quats[:3] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=D64)
    scales[:3, :2] = 0.5
    opac[:3] = 1.0
    colors = torch.rand(N, 3, generator=g, dtype=D64)
    viewmats = torch.stack([torch.eye(4, dtype=D64), _look_at((0.5, -0.3, -0.4), (0.0, 0.1, 3.0))])
    Ks = torch.stack([_K(20.0, 19.0, 12.3, 8.8), _K(18.0, 18.5, 11.4, 9.6)])
    rc, ra, rn, sn, rd, rm, meta = _render(means, quats, scales, opac, colors, viewmats, Ks, W, H, tile_size=8)
    assert sn.shape == (2, H, W, 3)
    ref = _brute_force(means, quats, scales, opac, colors, viewmats, Ks, W, H, 8, meta)
    got = torch.cat([rc, ra, rn, rd, rm], -1)
    assert float(ref[..., 4].max()) > 0.999  # opaque stacks: the walk stops there (T <= 1e-4)
    assert torch.allclose(got, ref, atol=1e-9), (got - ref).abs().amax(dim=(0, 1, 2))


# --------------------------------------------------------------------------------------
# normals from depth
# --------------------------------------------------------------------------------------
def test_depth_to_normal_is_exact_on_a_plane_and_points_at_the_camera():
    W, H = 20, 16
    K = _K(22.0, 21.0, 10.3, 7.9)
    vm = _look_at((0.3, -0.2, -0.5), (0.0, 0.0, 3.0))
    n = _rotmat(_axis_quat((1.0, 0.3, 0.0), 0.6))[:, 2]
    p0 = torch.tensor([0.0, 0.0, 3.0], dtype=D64)
    depth = torch.zeros(1, H, W, 1, dtype=D64)
    for y in range(H):
        for x in range(W):
            o, d = _ray(vm, K, x + 0.5, y + 0.5)
            depth[0, y, x, 0] = (n @ (p0 - o)) / (n @ d)  # d has camera z = 1: t is the z-depth
    sn = depth_to_normal(depth, torch.linalg.inv(vm)[None], K[None])
    campos = -vm[:3, :3].T @ vm[:3, 3]
    n = n if float(n @ (campos - p0)) > 0 else -n
    inner = sn[0, 1:-1, 1:-1].reshape(-1, 3)
    assert torch.allclose(inner, n.expand_as(inner), atol=1e-9)
    assert torch.all(sn[0, 0] == 0) and torch.all(sn[0, :, -1] == 0)  # zero border, as gsplat pads


def test_render_and_surface_normals_of_a_tilted_surfel():
    W, H = 32, 24
    K = _K(30.0, 30.0, 16.0, 12.0)
    vm = _look_at((0.3, -0.2, -0.5), (0.0, 0.0, 3.0))
    quat = _axis_quat((1.0, 0.3, 0.0), 0.6)
    mean = torch.tensor([[0.0, 0.0, 3.0]], dtype=D64)
    args = (mean, quat[None], torch.tensor([[3.0, 3.0, 1e-9]], dtype=D64), torch.tensor([0.99], dtype=D64),
            torch.ones(1, 3, dtype=D64), vm[None], K[None], W, H)
    rc, ra, rn, sn, *_ = _render(*args)
    n = _rotmat(quat)[:, 2]
    campos = -vm[:3, :3].T @ vm[:3, 3]
    n = n if float(n @ (campos - mean[0])) > 0 else -n
    hit = ra[0, ..., 0] > 0.1
    assert hit.float().mean() > 0.9
    assert torch.allclose(torch.nn.functional.normalize(rn[0][hit], dim=-1), n.expand(int(hit.sum()), 3), atol=1e-9)
    # gsplat 1.4.0 composites each surfel's *centre* depth, so one surfel renders a fronto-parallel
    # depth map and its surface normal is the camera's -z axis (many small surfels follow the surface)
    assert torch.allclose(rc[0, hit][:, 3], torch.full((int(hit.sum()),), float(vm[2, :3] @ mean[0] + vm[2, 3]),
                                                        dtype=D64))
    inner = sn[1:-1, 1:-1].reshape(-1, 3)
    assert torch.allclose(inner, -vm[2, :3].expand_as(inner), atol=1e-9)
    assert torch.allclose(sn, depth_to_normal(rc[..., 3:], torch.linalg.inv(vm)[None], K[None])[0])
    sn_med = _render(*args, depth_mode="median")[3]
    assert torch.allclose(sn_med[1:-1, 1:-1], sn[1:-1, 1:-1], atol=1e-9)
    assert _render(*args, render_mode="RGB")[3] is None  # no depth channel: gsplat returns None


def test_surf_normals_follow_a_tilted_surface_of_small_surfels():
    W, H = 32, 24
    K = _K(30.0, 30.0, 16.0, 12.0)
    vm = torch.eye(4, dtype=D64)
    R = _rotmat(_axis_quat((1.0, 0.0, 0.0), 0.5))
    g = torch.arange(-12, 13, dtype=D64) * 0.1
    uu, vv = torch.meshgrid(g, g, indexing="ij")
    means = torch.tensor([0.0, 0.0, 3.0], dtype=D64) + uu.reshape(-1, 1) * R[:, 0] + vv.reshape(-1, 1) * R[:, 1]
    quat = _axis_quat((1.0, 0.0, 0.0), 0.5)
    N = means.shape[0]
    _, ra, rn, sn, *_ = _render(means, quat.expand(N, 4), torch.tensor([[0.08, 0.08, 1e-9]], dtype=D64).expand(N, 3),
                                torch.full((N,), 0.9, dtype=D64), torch.ones(N, 3, dtype=D64), vm[None], K[None], W, H)
    n = -R[:, 2] if float(R[:, 2] @ means.mean(0)) > 0 else R[:, 2]  # towards the camera at the origin
    inner = sn[4:-4, 4:-4].reshape(-1, 3)
    assert float((inner @ n).min()) > 0.97, float((inner @ n).min())
    assert float((torch.nn.functional.normalize(rn[0, 4:-4, 4:-4], dim=-1).reshape(-1, 3) @ n).min()) > 0.999


# --------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------
def _tiny_scene():
    means = torch.tensor([[0.05, 0.02, 2.0], [-0.1, 0.05, 2.6], [0.12, -0.08, 3.1]], dtype=D64)
    quats = torch.stack([_axis_quat((1.0, 0.2, 0.0), 0.4), _axis_quat((0.1, 1.0, 0.3), -0.5),
                         _axis_quat((0.3, -0.2, 1.0), 0.8)])
    scales = torch.tensor([[0.25, 0.15, 1e-9], [0.3, 0.2, 1e-9], [0.2, 0.35, 1e-9]], dtype=D64)
    opac = torch.tensor([0.5, 0.6, 0.7], dtype=D64)
    cols = torch.tensor([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9]], dtype=D64)
    return means, quats, scales, opac, cols


def test_gradcheck_every_output_in_float64():
    W, H = 10, 8
    K = _K(12.0, 12.0, 5.1, 3.9)[None]
    vm = _look_at((0.1, -0.05, -0.2), (0.0, 0.0, 3.0))[None]
    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(s, generator=g, dtype=D64) for s in [(1, H, W, 4), (1, H, W, 1), (1, H, W, 3), (H, W, 3),
                                                                 (1, H, W, 1), (1, H, W, 1)]]

    def f(means, quats, scales, opac, cols):
        outs = rasterization_2dgs(means, quats, scales, opac, cols, vm, K, W, H, render_mode="RGB+ED")[:6]
        return sum((w * o).sum() for w, o in zip(weights, outs))

    inputs = tuple(t.clone().requires_grad_(True) for t in _tiny_scene())
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
    grads = torch.autograd.grad(f(*inputs), inputs)
    assert all(torch.isfinite(gr).all() for gr in grads) and float(grads[3].abs().sum()) > 0
    assert float(grads[2][:, 2].abs().max()) == 0.0  # the third scale is not used


def test_gradient_2dgs_is_the_pixel_shift_gradient_and_absgrad_is_filled():
    W, H = 24, 20
    K = _K(30.0, 30.0, 12.0, 10.0)
    means, quats, scales, opac = _facing((0.05, 0.02, 2.0), 0.4, 0.3, opacity=0.7)
    means = means.clone().requires_grad_(True)
    col = torch.tensor([[0.2, 0.7, 0.4]], dtype=D64)
    g = torch.Generator().manual_seed(1)
    target = torch.rand(1, H, W, 3, generator=g, dtype=D64)
    rc, ra, *_, meta = _render(means, quats, scales, opac, col, torch.eye(4, dtype=D64)[None], K[None], W, H,
                               render_mode="RGB", absgrad=True)
    meta["means2d"].retain_grad()
    ((rc - target) ** 2).sum().backward()
    # shifting the surfel by one pixel in x moves its camera-space centre by z / fx: dL/dshift = dL/dx * z / fx,
    # exactly where the low-pass fallback (the only reader of means2d) does not contribute
    shift = meta["gradient_2dgs"].grad[0, 0]
    assert torch.allclose(shift, means.grad[0, :2] * 2.0 / 30.0, rtol=1e-6, atol=1e-12)
    assert float(shift.abs().sum()) > 0
    assert meta["means2d"].absgrad.shape == (1, 1, 2)
    assert torch.allclose(meta["means2d"].absgrad, torch.zeros(1, 1, 2, dtype=D64))  # no fallback pixel here


def test_dispatch_and_input_errors():
    means, quats, scales, opac, cols = (t[:1] for t in _tiny_scene())
    K = _K(12.0, 12.0, 5.0, 4.0)[None]
    vm = torch.eye(4, dtype=D64)[None]
    a = render.rasterization_2dgs("torch", means=means, quats=quats, scales=scales, opacities=opac, colors=cols,
                                  viewmats=vm, Ks=K, width=10, height=8, render_mode="RGB+D")
    b = rasterization_2dgs(means, quats, scales, opac, cols, vm, K, 10, 8, render_mode="RGB+D")
    assert len(a) == 7 and all(torch.equal(x, y) for x, y in zip(a[:6], b[:6]))
    with pytest.raises(NotImplementedError, match="packed"):
        rasterization_2dgs(means, quats, scales, opac, cols, vm, K, 10, 8, packed=True)
    with pytest.raises(ValueError, match="backgrounds must be"):
        rasterization_2dgs(means, quats, scales, opac, cols, vm, K, 10, 8, render_mode="RGB+D",
                           backgrounds=torch.zeros(1, 3, dtype=D64))
    # SH colours: degree 0 is the DC term + 0.5, as gsplat
    sh = torch.zeros(1, 4, 3, dtype=D64)
    sh[0, 0] = (cols[0] - 0.5) / 0.28209479177387814
    c = rasterization_2dgs(means, quats, scales, opac, sh, vm, K, 10, 8, sh_degree=0)[0]
    assert torch.allclose(c, b[0][..., :3], atol=1e-12)
