"""The median depth's `ray` surface: where each pixel's ray meets its Gaussian, checked against
brute force (the density sampled densely along the ray, and the plane of a flat Gaussian)."""

import math

import numpy as np
import torch

from stars_gs_ns import render
from stars_gs_ns.geometry.gaussians import quat_to_rotmat
from stars_gs_ns.render.surface_depth import ray_peak_depth


def _look_down(height: float):
    """World-to-camera of a camera at (0, 0, height) looking down -z (camera y = world -y)."""
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[:3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=torch.float64)
    viewmat[:3, 3] = viewmat[:3, :3] @ torch.tensor([0.0, 0.0, -height], dtype=torch.float64)
    return viewmat


def _gaussians(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 - 2,
                       torch.rand(n, 1, generator=g, dtype=torch.float64) * 2], 1)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.8 + 0.05
    return means, quats, scales


def _brute_force_peak(o, d, mean, quat, scale, t_max=40.0, samples=400001):
    """argmax over t of the Gaussian's density at o + t d, sampled on a fine grid."""
    R = quat_to_rotmat(quat[None])[0].numpy()
    cov_inv = R @ np.diag(1.0 / scale.numpy() ** 2) @ R.T
    t = np.linspace(0.0, t_max, samples)
    x = o[None] + t[:, None] * d[None] - mean.numpy()[None]
    maha = np.einsum("ti,ij,tj->t", x, cov_inv, x)
    return t[np.argmin(maha)]


def test_ray_peak_depth_matches_a_brute_force_search_along_each_ray():
    means, quats, scales = _gaussians(6)
    viewmat = _look_down(10.0)
    K = torch.tensor([[20.0, 0, 8.0], [0, 20.0, 6.0], [0, 0, 1]], dtype=torch.float64)
    H, W = 12, 16
    ids = torch.randint(-1, 6, (1, H, W), generator=torch.Generator().manual_seed(1))
    depth = ray_peak_depth(ids, means, quats, scales, viewmat[None], K[None])[0, ..., 0]
    R, t = viewmat[:3, :3].numpy(), viewmat[:3, 3].numpy()
    o = -R.T @ t
    checked = 0
    for y in range(0, H, 3):
        for x in range(0, W, 3):
            g = int(ids[0, y, x])
            if g < 0:
                assert depth[y, x] == 0
                continue
            ray_cam = np.array([(x + 0.5 - 8.0) / 20.0, (y + 0.5 - 6.0) / 20.0, 1.0])  # camera z = 1
            t_ref = _brute_force_peak(o, R.T @ ray_cam, means[g], quats[g], scales[g])
            assert abs(float(depth[y, x]) - t_ref) < 2e-4 * max(1.0, t_ref), (x, y, g)
            checked += 1
    assert checked >= 10


def test_ray_peak_depth_of_a_flat_gaussian_is_its_plane():
    # a tilted disk: every pixel it covers gets the depth of the ray-plane intersection
    normal = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    normal = normal / normal.norm()
    # the quaternion that turns z onto the normal: the disk's shortest axis (z) along it
    axis = torch.linalg.cross(torch.tensor([0.0, 0, 1], dtype=torch.float64), normal)
    angle = math.acos(float(normal[2]))
    axis = axis / axis.norm()
    quat = torch.cat([torch.tensor([math.cos(angle / 2)], dtype=torch.float64), math.sin(angle / 2) * axis])[None]
    assert torch.allclose(quat_to_rotmat(quat)[0][:, 2], normal)
    mean = torch.tensor([[0.4, -0.3, 1.5]], dtype=torch.float64)
    scales = torch.tensor([[2.0, 1.5, 1e-7]], dtype=torch.float64)
    viewmat = _look_down(10.0)
    K = torch.tensor([[20.0, 0, 8.0], [0, 20.0, 6.0], [0, 0, 1]], dtype=torch.float64)
    ids = torch.zeros(1, 12, 16, dtype=torch.long)
    depth = ray_peak_depth(ids, mean, quat, scales, viewmat[None], K[None])[0, ..., 0]
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    o = -R.T @ t
    ys, xs = torch.meshgrid(torch.arange(12, dtype=torch.float64), torch.arange(16, dtype=torch.float64), indexing="ij")
    rays = torch.stack([(xs + 0.5 - 8.0) / 20.0, (ys + 0.5 - 6.0) / 20.0, torch.ones_like(xs)], -1) @ R  # world, R^T r
    t_plane = ((mean[0] - o) @ normal) / (rays @ normal)
    assert torch.allclose(depth, t_plane, rtol=1e-6)
    # the centre depth would be one value for the whole disk, metres off at its edges
    assert float((t_plane - (R @ (mean[0] - o))[2]).abs().max()) > 0.3


def test_ray_surface_picks_the_same_gaussian_as_the_centre_median():
    means, quats, scales = _gaussians(40, seed=3)
    means, quats, scales = means.float(), quats.float(), scales.float() * 0.5
    opacities = torch.full((40,), 0.9)
    viewmats = _look_down(8.0).float()[None]
    K = torch.tensor([[[24.0, 0, 12.0], [0, 24.0, 9.0], [0, 0, 1]]])
    kw = dict(means=means, quats=quats, scales=scales, opacities=opacities, viewmats=viewmats, Ks=K, width=24, height=18)
    centre = render.median_depth("torch", **kw)
    from stars_gs_ns.render.torch_rasterizer import median_depth as torch_median_depth

    same, ids = torch_median_depth(**kw, return_ids=True)
    assert torch.equal(same, centre)
    hit = ids[0] >= 0
    assert hit.sum() > 50 and torch.equal(hit, centre[0, ..., 0] > 0)
    # the centre depth is the camera z of the chosen Gaussian's centre
    z = (means @ viewmats[0, :3, :3].T + viewmats[0, :3, 3])[:, 2]
    assert torch.allclose(centre[0, ..., 0][hit], z[ids[0][hit]])
    ray = render.median_depth("torch", "ray", **kw)
    assert torch.equal(ray[0, ..., 0] > 0, hit)
    assert torch.allclose(ray[0, ..., 0][hit], ray_peak_depth(ids, means, quats, scales, viewmats, K)[0, ..., 0][hit])
    assert not torch.allclose(ray, centre)
