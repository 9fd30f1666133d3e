"""Tests for the pure-torch Gaussian rasterizer (stars_gs_ns.render.torch_rasterizer).

The reference below is written independently of the implementation: it projects every
Gaussian with its own formulas (quaternion -> matrix via the vector form, torch.linalg.inv
for the conic) and composites every pixel by walking *all* visible Gaussians front to
back, with no tile batching.  The only tile-related rule it reproduces is gsplat's
footprint rule (a Gaussian only reaches the pixels of the tiles in its tile rectangle).
"""

from __future__ import annotations

import math

import pytest
import torch

from stars_gs_ns.render import torch_rasterizer as tr
from stars_gs_ns.render.sh import eval_sh, num_sh_bases
from stars_gs_ns.render.torch_rasterizer import median_depth, rasterization

W, H = 32, 24
FAR = 8.0
NEAR = 0.01


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """These tensors are small: one intra-op thread is as fast when the machine is idle and
    far faster when other processes compete for the cores (OpenMP oversubscription)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------
def _look_at(eye, target, up=(0.0, -1.0, 0.0)):
    """World-to-camera matrix (OpenCV convention: +z forward, +y down)."""
    eye, target, up = (torch.tensor(v, dtype=torch.float64) for v in (eye, target, up))
    fwd = target - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, up)
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    rot = torch.stack([right, down, fwd])  # rows: camera axes in world
    vm = torch.eye(4, dtype=torch.float64)
    vm[:3, :3] = rot
    vm[:3, 3] = -rot @ eye
    return vm


def _cameras():
    viewmats = torch.stack([torch.eye(4, dtype=torch.float64), _look_at((0.6, -0.3, -0.5), (0.0, 0.1, 4.0))])
    Ks = torch.tensor(
        [[[30.0, 0.0, 15.3], [0.0, 28.0, 12.7], [0.0, 0.0, 1.0]], [[26.0, 0.0, 16.4], [0.0, 27.0, 11.2], [0.0, 0.0, 1.0]]],
        dtype=torch.float64,
    )
    return viewmats, Ks


def _make_scene(seed, n=120, n_feat=3):
    """Random Gaussians seen by camera 0, with deliberate culling / edge cases."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    fx, fy, cx, cy = 30.0, 28.0, 15.3, 12.7
    z = 1.5 + 4.5 * u(n)
    px = -6 + 0.8 * W * u(n)  # leave the right side sparse so some pixels stay empty
    py = -6 + (H + 12) * u(n)
    kind = torch.arange(n) % 20
    # kind 7 sits exactly on a pixel centre (camera 0) so that alpha reaches the clamp
    px = torch.where(kind == 7, torch.floor(px) + 0.5, px)
    py = torch.where(kind == 7, torch.floor(py) + 0.5, py)
    z = torch.where(kind == 0, -0.2 - 2 * u(n), z)  # behind the camera
    z = torch.where(kind == 1, FAR + 1 + 3 * u(n), z)  # beyond the far plane
    px = torch.where(kind == 2, W + 60 + 40 * u(n), px)  # far off screen
    z = torch.where(kind == 3, NEAR * u(n), z)  # between camera and near plane
    means = torch.stack([(px - cx) / fx * z, (py - cy) / fy * z, z], dim=-1)
    scales = torch.exp(math.log(0.02) + (math.log(0.4) - math.log(0.02)) * u(n, 3))
    scales = torch.where((kind == 4)[:, None], 1.5 + u(n, 3), scales)  # huge (and faint, see below)
    scales = torch.where((kind == 5)[:, None], 1e-3 * (1 + u(n, 3)), scales)  # tiny
    # partly outside the 1.3x FOV but large enough to reach the image (Jacobian clamp)
    edge = kind == 6
    means[edge, 0] = 1.6 * means[edge, 2] * (1 + 0.3 * u(int(edge.sum())))
    scales = torch.where(edge[:, None], 0.8 + u(n, 3), scales)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opacities = 0.05 + 0.94 * u(n)
    opacities = torch.where(kind == 4, 0.02 + 0.1 * u(n), opacities)
    opacities = torch.where(edge, 0.1 + 0.3 * u(n), opacities)
    big_opaque = kind == 7  # wide and fully opaque: the 0.999 alpha clamp is reached
    scales = torch.where(big_opaque[:, None], 0.3 + 0.3 * u(n, 3), scales)
    opacities = torch.where(big_opaque, torch.ones_like(opacities), opacities)
    colors = u(n, n_feat)
    return means, quats, scales, opacities, colors


# --------------------------------------------------------------------------------------
# brute-force reference
# --------------------------------------------------------------------------------------
def _ref_rotmat(q):
    q = q / q.norm(dim=-1, keepdim=True)
    w, v = q[:, 0], q[:, 1:]
    vx = torch.zeros(q.shape[0], 3, 3, dtype=q.dtype)
    vx[:, 0, 1], vx[:, 0, 2] = -v[:, 2], v[:, 1]
    vx[:, 1, 0], vx[:, 1, 2] = v[:, 2], -v[:, 0]
    vx[:, 2, 0], vx[:, 2, 1] = -v[:, 1], v[:, 0]
    eye = torch.eye(3, dtype=q.dtype).expand(q.shape[0], 3, 3)
    return (w * w - (v * v).sum(-1))[:, None, None] * eye + 2 * v[:, :, None] * v[:, None, :] + 2 * w[:, None, None] * vx


def _ref_project(means, quats, scales, viewmat, K, eps2d=0.3, near=NEAR, far=FAR, covars=None, W=W, H=H):
    """Per-Gaussian EWA projection for one camera. Returns dict of [N] / [N, k] tensors."""
    means, viewmat, K = means.detach(), viewmat.detach(), K.detach()
    if covars is None:
        R = _ref_rotmat(quats.detach())
        cov = R @ torch.diag_embed(scales.detach() ** 2) @ R.transpose(1, 2)
    else:
        cov = covars.detach()
    rot, t = viewmat[:3, :3], viewmat[:3, 3]
    p = means @ rot.T + t
    cov_c = rot @ cov @ rot.T
    fx, fy, cx, cy = K[0, 0].item(), K[1, 1].item(), K[0, 2].item(), K[1, 2].item()
    lim_xp = (W - cx) / fx + 0.3 * 0.5 * W / fx
    lim_xn = cx / fx + 0.3 * 0.5 * W / fx
    lim_yp = (H - cy) / fy + 0.3 * 0.5 * H / fy
    lim_yn = cy / fy + 0.3 * 0.5 * H / fy
    n = means.shape[0]
    out = {k: torch.zeros(n, d, dtype=means.dtype) for k, d in (("means2d", 2), ("conics", 3))}
    out.update(radii=torch.zeros(n, dtype=torch.int64), depths=torch.zeros(n, dtype=means.dtype))
    out["comp"] = torch.zeros(n, dtype=means.dtype)
    out["fov_clamped"] = torch.zeros(n, dtype=torch.bool)
    for i in range(n):
        x, y, z = p[i].tolist()
        if z < near or z > far:
            continue
        ux = min(lim_xp, max(-lim_xn, x / z))
        uy = min(lim_yp, max(-lim_yn, y / z))
        J = torch.tensor([[fx / z, 0.0, -fx * ux / z], [0.0, fy / z, -fy * uy / z]], dtype=means.dtype)
        cov2 = J @ cov_c[i] @ J.T
        det0 = torch.linalg.det(cov2).item()
        cov2 = cov2 + eps2d * torch.eye(2, dtype=means.dtype)
        det = torch.linalg.det(cov2).item()
        if det <= 0:
            continue
        lam = torch.linalg.eigvalsh(cov2).max().item()
        # gsplat's formula b + sqrt(max(0.01, b^2 - det)) equals lam_max unless the
        # eigenvalues are within 0.1 of each other; mirror the 0.01 floor here.
        b = 0.5 * (cov2[0, 0] + cov2[1, 1]).item()
        lam = b + math.sqrt(max(0.01, (lam - b) ** 2))
        r = math.ceil(3 * math.sqrt(lam))
        mx, my = fx * x / z + cx, fy * y / z + cy
        if mx + r <= 0 or mx - r >= W or my + r <= 0 or my - r >= H:
            continue
        inv = torch.linalg.inv(cov2)
        out["radii"][i] = r
        out["means2d"][i] = torch.tensor([mx, my], dtype=means.dtype)
        out["depths"][i] = z
        out["conics"][i] = torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]])
        out["comp"][i] = math.sqrt(max(0.0, det0 / det))
        out["fov_clamped"][i] = (ux != x / z) or (uy != y / z)
    return out


def _ref_tile_mask(means2d, radii, tile_size, W=W, H=H):
    """[H*W, N] bool: pixel's tile inside each Gaussian's tile rectangle."""
    tw, th = math.ceil(W / tile_size), math.ceil(H / tile_size)
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    tx, ty = (xs.reshape(-1) // tile_size)[:, None], (ys.reshape(-1) // tile_size)[:, None]
    r = radii.to(means2d.dtype)
    x0 = torch.clamp(torch.floor((means2d[:, 0] - r) / tile_size), 0, tw)
    x1 = torch.clamp(torch.ceil((means2d[:, 0] + r) / tile_size), 0, tw)
    y0 = torch.clamp(torch.floor((means2d[:, 1] - r) / tile_size), 0, th)
    y1 = torch.clamp(torch.ceil((means2d[:, 1] + r) / tile_size), 0, th)
    return (tx >= x0) & (tx < x1) & (ty >= y0) & (ty < y1) & (radii > 0)


def _ref_composite(m2d_pix, conics, opac, feats, depths, tile_mask, bg=None, W=W, H=H):
    """Walk the given Gaussians (already sorted front to back) for every pixel.

    m2d_pix: [HW, M, 2] (one copy per pixel so per-pixel gradients can be read),
    conics [M, 3], opac [M], feats [M, D], depths [M], tile_mask [HW, M].
    """
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(conics.dtype) + 0.5
    HW, D = pix.shape[0], feats.shape[1]
    T = torch.ones(HW, dtype=conics.dtype)
    done = torch.zeros(HW, dtype=torch.bool)
    out = torch.zeros(HW, D, dtype=conics.dtype)
    med = torch.zeros(HW, dtype=conics.dtype)
    med_set = torch.zeros(HW, dtype=torch.bool)
    stats = dict(stopped=0, skipped=0, clamped=0, tile_cut=0)
    for k in range(m2d_pix.shape[1]):
        d = m2d_pix[:, k] - pix
        A, B, Cc = conics[k]
        sigma = 0.5 * (A * d[:, 0] ** 2 + Cc * d[:, 1] ** 2) + B * d[:, 0] * d[:, 1]
        raw = opac[k] * torch.exp(-sigma)
        a = torch.clamp(raw, max=0.999)
        ok = (sigma >= 0) & (a >= 1.0 / 255.0)
        stats["tile_cut"] += int((ok & ~tile_mask[:, k] & ~done).sum())
        stats["skipped"] += int((~ok & tile_mask[:, k] & ~done).sum())
        active = ~done & tile_mask[:, k] & ok
        next_T = T * (1 - a)
        stop = active & (next_T <= 1e-4)
        stats["stopped"] += int(stop.sum())
        done = done | stop
        use = active & ~stop
        stats["clamped"] += int((use & (raw > 0.999)).sum())
        w = torch.where(use, a * T, torch.zeros_like(T))
        out = out + w[:, None] * feats[k]
        cross = use & ~med_set & (next_T <= 0.5)
        med = torch.where(cross, depths[k].detach(), med)
        med_set = med_set | cross
        T = torch.where(use, next_T, T)
    if bg is not None:
        out = out + T[:, None] * bg
    return out.reshape(H, W, D), (1 - T).reshape(H, W, 1), med.reshape(H, W, 1), stats


def _sorted_visible(proj):
    vis = torch.nonzero(proj["radii"] > 0).squeeze(-1)
    order = torch.sort(proj["depths"][vis], stable=True).indices
    return vis[order]


def _reference_render(means, quats, scales, opacities, colors, viewmats, Ks, tile_size=16, render_mode="RGB",
                      backgrounds=None, antialiased=False, covars=None, W=W, H=H):
    """Reference for rasterization(); colors are [N, D] or [C, N, D] features."""
    outs, alphas, meds, stats = [], [], [], []
    for c in range(viewmats.shape[0]):
        proj = _ref_project(means, quats, scales, viewmats[c], Ks[c], covars=covars, W=W, H=H)
        ids = _sorted_visible(proj)
        feats = (colors[c] if colors.dim() == 3 else colors).detach()
        opac = opacities.detach() * (proj["comp"] if antialiased else 1.0)
        bg = None if backgrounds is None else backgrounds[c]
        z = proj["depths"][:, None]
        if render_mode in ("D", "ED"):
            feats, bg = z, (None if bg is None else torch.zeros(1, dtype=z.dtype))
        elif render_mode in ("RGB+D", "RGB+ED"):
            feats = torch.cat([feats, z], -1)
            bg = None if bg is None else torch.cat([bg, torch.zeros(1, dtype=z.dtype)])
        mask = _ref_tile_mask(proj["means2d"], proj["radii"], tile_size, W, H)[:, ids]
        m2d = proj["means2d"][ids][None].expand(H * W, -1, -1)
        out, alpha, med, st = _ref_composite(
            m2d, proj["conics"][ids], opac[ids], feats[ids], proj["depths"][ids], mask, bg, W, H
        )
        if render_mode in ("ED", "RGB+ED"):
            out = torch.cat([out[..., :-1], out[..., -1:] / alpha.clamp(min=1e-10)], -1)
        st["fov_clamped"] = int(proj["fov_clamped"].sum())
        outs.append(out), alphas.append(alpha), meds.append(med), stats.append(st)
    return torch.stack(outs), torch.stack(alphas), torch.stack(meds), stats


# --------------------------------------------------------------------------------------
# spherical harmonics
# --------------------------------------------------------------------------------------
def test_eval_sh_matches_gsplat_convention():
    from gsplat.cuda._torch_impl import _spherical_harmonics  # pure torch reference

    g = torch.Generator().manual_seed(0)
    dirs = torch.randn(200, 3, generator=g, dtype=torch.float64) * 3.0  # not normalised
    coeffs = torch.randn(200, 25, 3, generator=g, dtype=torch.float64)
    for degree in range(5):
        assert num_sh_bases(degree) == (degree + 1) ** 2
        ours = eval_sh(degree, dirs, coeffs)
        assert ours.shape == (200, 3)
        torch.testing.assert_close(ours, _spherical_harmonics(degree, dirs, coeffs), rtol=1e-12, atol=1e-12)
    # only the first (degree+1)^2 coefficients matter; degree 0 is the constant C0
    torch.testing.assert_close(eval_sh(0, dirs, coeffs), 0.28209479177387814 * coeffs[:, 0])
    c2 = coeffs.clone()
    c2[:, 9:] = 100.0
    torch.testing.assert_close(eval_sh(2, dirs, c2), eval_sh(2, dirs, coeffs))
    # zero direction stays finite (value and gradient)
    d0 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    eval_sh(3, d0, coeffs[:1]).sum().backward()
    assert torch.isfinite(d0.grad).all()


# --------------------------------------------------------------------------------------
# projection / forward rendering against the reference
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("antialiased", [False, True])
def test_projection_matches_reference(seed, antialiased):
    means, quats, scales, opacities, colors = _make_scene(seed)
    viewmats, Ks = _cameras()
    _, _, meta = rasterization(means, quats, scales, opacities, colors, viewmats, Ks, W, H, far_plane=FAR,
                               rasterize_mode="antialiased" if antialiased else "classic")
    assert meta["radii"].dtype == torch.int32 and meta["radii"].shape == (2, len(means))
    for c in range(2):
        ref = _ref_project(means, quats, scales, viewmats[c], Ks[c])
        assert torch.equal(meta["radii"][c].long(), ref["radii"])
        v = ref["radii"] > 0
        assert v.sum() > 30
        torch.testing.assert_close(meta["means2d"][c][v], ref["means2d"][v], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(meta["depths"][c][v], ref["depths"][v], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(meta["conics"][c][v], ref["conics"][v], rtol=1e-9, atol=1e-12)
        exp_opac = opacities * (ref["comp"] if antialiased else 1.0)
        torch.testing.assert_close(meta["opacities"][c][v], exp_opac[v], rtol=1e-10, atol=1e-12)
    for key in ("camera_ids", "gaussian_ids"):
        assert meta[key] is None
    assert (meta["width"], meta["height"], meta["n_cameras"], meta["tile_size"]) == (W, H, 2, 16)
    assert (meta["tile_width"], meta["tile_height"]) == (2, 2)


@pytest.mark.parametrize(
    "seed,tile_size,render_mode,use_bg,antialiased,n_feat,per_cam",
    [
        (0, 16, "RGB", False, False, 3, False),
        (1, 8, "RGB+D", True, False, 3, False),
        (2, 16, "RGB+ED", True, True, 3, True),
        (3, 5, "D", True, False, 3, False),
        (4, 16, "ED", False, True, 3, False),
        (5, 8, "RGB", True, False, 5, True),
        (6, 16, "RGB", True, False, 40, False),  # more channels than channel_chunk
    ],
)
def test_render_matches_reference(seed, tile_size, render_mode, use_bg, antialiased, n_feat, per_cam):
    n = 200 if seed % 2 else 60
    means, quats, scales, opacities, colors = _make_scene(seed, n=n, n_feat=n_feat)
    viewmats, Ks = _cameras()
    if per_cam:
        colors = torch.stack([colors, 1.0 - colors])
    bg = torch.rand(2, n_feat, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) if use_bg else None
    mode = "antialiased" if antialiased else "classic"
    img, alpha, meta = rasterization(means, quats, scales, opacities, colors, viewmats, Ks, W, H, far_plane=FAR,
                                     tile_size=tile_size, render_mode=render_mode, backgrounds=bg, rasterize_mode=mode)
    ref_img, ref_alpha, _, stats = _reference_render(means, quats, scales, opacities, colors, viewmats, Ks,
                                                      tile_size, render_mode, bg, antialiased)
    expected_d = {"RGB": n_feat, "D": 1, "ED": 1}.get(render_mode, n_feat + 1)
    assert img.shape == (2, H, W, expected_d) and alpha.shape == (2, H, W, 1)
    assert ref_alpha.max() > 0.9 and (ref_alpha < 0.5).any()  # non-trivial images
    torch.testing.assert_close(alpha, ref_alpha, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(img, ref_img, rtol=1e-9, atol=1e-9)


def test_reference_scenes_exercise_edge_rules():
    """The scenes used above really hit every rule (so the comparisons are meaningful)."""
    viewmats, Ks = _cameras()
    total = dict(stopped=0, skipped=0, clamped=0, tile_cut=0, fov_clamped=0)
    for seed in (1, 3):
        means, quats, scales, opacities, colors = _make_scene(seed, n=200)
        for tile_size in (5, 16):
            *_, stats = _reference_render(means, quats, scales, opacities, colors, viewmats, Ks, tile_size)
            for st in stats:
                for k in total:
                    total[k] += st[k]
    assert all(v > 0 for v in total.values()), total


def test_float32_matches_float64():
    means, quats, scales, opacities, colors = _make_scene(7, n=150)
    viewmats, Ks = _cameras()
    args = (means, quats, scales, opacities, colors)
    img64, a64, _ = rasterization(*args, viewmats, Ks, W, H, far_plane=FAR, render_mode="RGB+ED")
    img32, a32, meta32 = rasterization(*(t.float() for t in args), viewmats.float(), Ks.float(), W, H,
                                       far_plane=FAR, render_mode="RGB+ED")
    assert img32.dtype == torch.float32 and meta32["means2d"].dtype == torch.float32
    # float32 may flip a few threshold decisions (1/255 skip), so compare robustly
    assert (img32.double() - img64).abs().mean() < 1e-4
    assert (a32.double() - a64).abs().max() < 1e-2


def test_block_splitting_is_invisible(monkeypatch):
    """Tiny block budgets force pixel sub-blocks and many tile groups: same result."""
    means, quats, scales, opacities, colors = _make_scene(8, n=200)
    viewmats, Ks = _cameras()
    args = (means, quats, scales, opacities, colors, viewmats, Ks, W, H)
    img, alpha, _ = rasterization(*args, far_plane=FAR, render_mode="RGB+D")
    for budget in (1, 37, 1000):
        monkeypatch.setattr(tr, "_BLOCK_BUDGET", budget)
        img2, alpha2, _ = rasterization(*args, far_plane=FAR, render_mode="RGB+D")
        torch.testing.assert_close(img2, img, rtol=0, atol=1e-12)
        torch.testing.assert_close(alpha2, alpha, rtol=0, atol=1e-12)


def test_covars_input_equals_quats_scales():
    means, quats, scales, opacities, colors = _make_scene(9, n=80)
    viewmats, Ks = _cameras()
    R = _ref_rotmat(quats)
    covars = R @ torch.diag_embed(scales**2) @ R.transpose(1, 2)
    a = rasterization(means, quats, scales, opacities, colors, viewmats, Ks, W, H, far_plane=FAR)
    b = rasterization(means, None, None, opacities, colors, viewmats, Ks, W, H, far_plane=FAR, covars=covars)
    torch.testing.assert_close(b[0], a[0], rtol=1e-9, atol=1e-10)
    assert torch.equal(a[2]["radii"], b[2]["radii"])


def test_empty_and_fully_culled_scene():
    viewmats, Ks = _cameras()
    means = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], dtype=torch.float64)
    img, alpha, meta = rasterization(means, torch.tensor([[1.0, 0, 0, 0]]).double(), torch.ones(1, 3).double() * 0.1,
                                     torch.ones(1).double(), torch.ones(1, 3).double(), viewmats[:1], Ks[:1], W, H,
                                     backgrounds=bg[:1])
    assert (meta["radii"] == 0).all() and (alpha == 0).all()
    torch.testing.assert_close(img, bg[:1, None, None, :].expand(1, H, W, 3))


# --------------------------------------------------------------------------------------
# culling
# --------------------------------------------------------------------------------------
def test_radii_zero_exactly_for_culled():
    K = torch.tensor([[[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]])
    vm = torch.eye(4)[None]
    means = torch.tensor(
        [
            [0.0, 0.0, 3.0],  # visible
            [0.0, 0.0, -2.0],  # behind the camera
            [0.0, 0.0, 0.005],  # in front of the near plane
            [0.0, 0.0, 50.0],  # beyond far plane (far=20)
            [40.0, 0.0, 3.0],  # off screen to the right
            [0.0, -30.0, 3.0],  # off screen above
            [-2.0, 0.0, 3.0],  # footprint still overlaps the left border -> visible
            [0.0, 0.0, 19.0],  # visible, close to far plane
        ]
    )
    n = len(means)
    scales = torch.full((n, 3), 0.05)
    scales[6] = 0.8
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1)
    _, _, meta = rasterization(means, quats, scales, torch.full((n,), 0.9), torch.rand(n, 3), vm, K, W, H,
                               far_plane=20.0)
    radii = meta["radii"][0]
    assert radii.dtype == torch.int32
    assert (radii[[1, 2, 3, 4, 5]] == 0).all()
    assert (radii[[0, 6, 7]] > 0).all()
    # culled entries carry no geometry and get no gradient later
    assert (meta["means2d"][0, [1, 2, 3, 4, 5]] == 0).all()
    # radius_clip culls small footprints
    _, _, meta2 = rasterization(means, quats, scales, torch.full((n,), 0.9), torch.rand(n, 3), vm, K, W, H,
                                far_plane=20.0, radius_clip=float(radii[0]))
    assert meta2["radii"][0, 0] == 0 and meta2["radii"][0, 6] > 0


# --------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------
def _tiny_scene():
    """4 large, semi-transparent Gaussians fully inside an 8x6 view (single 16px tile):
    every pixel sees every Gaussian with 1/255 < alpha < 0.999 and T >> 1e-4, so the
    function is smooth around this point."""
    K = torch.tensor([[[8.0, 0.0, 4.1], [0.0, 7.5, 2.9], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    vm = _look_at((0.1, 0.05, -0.2), (0.0, 0.0, 3.0))[None]
    means = torch.tensor([[0.1, 0.05, 3.0], [-0.3, 0.2, 3.5], [0.4, -0.25, 4.0], [0.0, 0.1, 2.6]], dtype=torch.float64)
    quats = torch.tensor([[0.9, 0.1, -0.2, 0.3], [0.5, 0.5, 0.1, -0.4], [1.0, 0.0, 0.3, 0.1], [0.2, 0.7, 0.1, 0.6]],
                         dtype=torch.float64)
    scales = torch.tensor([[0.9, 0.6, 0.4], [0.7, 1.1, 0.5], [1.2, 0.8, 0.9], [0.6, 0.7, 0.8]], dtype=torch.float64)
    opacities = torch.tensor([0.5, 0.6, 0.7, 0.35], dtype=torch.float64)
    colors = torch.tensor([[0.9, 0.1, 0.2], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9], [0.6, 0.6, 0.1]], dtype=torch.float64)
    return means, quats, scales, opacities, colors, vm, K


def test_tiny_scene_is_smooth():
    means, quats, scales, opacities, colors, vm, K = _tiny_scene()
    *_, stats = _reference_render(means, quats, scales, opacities, colors, vm, K, W=8, H=6)
    assert stats[0]["skipped"] == 0 and stats[0]["stopped"] == 0 and stats[0]["clamped"] == 0
    assert stats[0]["fov_clamped"] == 0


def _project_outputs(*outs, seed=0):
    """Two random linear functionals of the outputs: gradcheck then needs 2 backward
    passes instead of one per output pixel, while every pixel still matters."""
    g = torch.Generator().manual_seed(seed)
    vals = []
    for _ in range(2):
        vals.append(sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in outs))
    return torch.stack(vals)


@pytest.mark.parametrize("render_mode,antialiased", [("RGB", False), ("RGB+ED", True), ("RGB+D", False)])
def test_gradcheck_all_inputs(render_mode, antialiased):
    means, quats, scales, opacities, colors, vm, K = _tiny_scene()
    bg = torch.tensor([[0.3, 0.2, 0.1]], dtype=torch.float64, requires_grad=True)
    mode = "antialiased" if antialiased else "classic"

    def f(means, quats, scales, opacities, colors, vm, bg):
        img, alpha, _ = rasterization(means, quats, scales, opacities, colors, vm, K, 8, 6, render_mode=render_mode,
                                      backgrounds=bg, rasterize_mode=mode)
        return _project_outputs(img, alpha)

    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors, vm)] + [bg]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_sh_and_covars():
    means, quats, scales, opacities, _, vm, K = _tiny_scene()
    sh = torch.randn(4, 9, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 0.3
    sh[:, 0] += 1.0  # keep colours > -0.5 so the clamp_min(0) kink is not hit

    def f_sh(means, sh):
        return _project_outputs(rasterization(means, quats, scales, opacities, sh, vm, K, 8, 6, sh_degree=2)[0])

    assert torch.autograd.gradcheck(f_sh, [means.clone().requires_grad_(), sh.requires_grad_()], atol=1e-6, rtol=1e-4)

    R = _ref_rotmat(quats)
    covars = (R @ torch.diag_embed(scales**2) @ R.transpose(1, 2)).requires_grad_()

    def f_cov(covars):
        img, alpha, _ = rasterization(means, None, None, opacities, torch.ones(4, 1, dtype=torch.float64), vm, K, 8, 6,
                                      covars=covars)
        return _project_outputs(img, alpha)

    assert torch.autograd.gradcheck(f_cov, [covars], atol=1e-6, rtol=1e-4)
    # like gsplat, only the upper triangle of `covars` is read (and receives gradient)
    f_cov(covars).sum().backward()
    assert (torch.tril(covars.grad, diagonal=-1) == 0).all() and (torch.triu(covars.grad, diagonal=1) != 0).any()


def test_means2d_grad_and_absgrad_match_reference():
    means, quats, scales, opacities, colors = _make_scene(11, n=60)
    viewmats, Ks = _cameras()
    g = torch.Generator().manual_seed(1)
    w_img = torch.randn(2, H, W, 3, generator=g, dtype=torch.float64)
    w_alpha = torch.randn(2, H, W, 1, generator=g, dtype=torch.float64)
    means_p = means.clone().requires_grad_()
    img, alpha, meta = rasterization(means_p, quats, scales, opacities, colors, viewmats, Ks, W, H, far_plane=FAR,
                                     absgrad=True)
    meta["means2d"].retain_grad()
    ((img * w_img).sum() + (alpha * w_alpha).sum()).backward()
    grad, absgrad = meta["means2d"].grad, meta["means2d"].absgrad
    assert grad.shape == absgrad.shape == (2, len(means), 2)
    assert (absgrad >= grad.abs() - 1e-12).all()
    assert (grad[meta["radii"] == 0] == 0).all() and (absgrad[meta["radii"] == 0] == 0).all()

    for c in range(2):
        proj = _ref_project(means, quats, scales, viewmats[c], Ks[c])
        ids = _sorted_visible(proj)
        m2d = proj["means2d"][ids][None].repeat(H * W, 1, 1).requires_grad_()
        mask = _ref_tile_mask(proj["means2d"], proj["radii"], 16)[:, ids]
        out, a, _, _ = _ref_composite(m2d, proj["conics"][ids], opacities[ids], colors[ids], proj["depths"][ids], mask)
        ((out * w_img[c]).sum() + (a * w_alpha[c]).sum()).backward()
        torch.testing.assert_close(grad[c, ids], m2d.grad.sum(0), rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(absgrad[c, ids], m2d.grad.abs().sum(0), rtol=1e-8, atol=1e-10)
    assert (absgrad.sum() > grad.abs().sum() * 1.05)  # really different from |grad| here

    # absgrad is recomputed (not accumulated) on every backward pass, like gsplat
    img, alpha, meta = rasterization(means.clone().requires_grad_(), quats, scales, opacities, colors, viewmats, Ks,
                                     W, H, far_plane=FAR, absgrad=True)
    meta["means2d"].retain_grad()
    loss = (img * w_img).sum()
    loss.backward(retain_graph=True)
    first = meta["means2d"].absgrad.clone()
    loss.backward()
    torch.testing.assert_close(meta["means2d"].absgrad, first)


def test_absgrad_equals_abs_grad_for_single_pixel():
    means, quats, scales, opacities, colors, _, _ = _tiny_scene()
    K = torch.tensor([[[8.0, 0.0, 0.3], [0.0, 8.0, 0.6], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)[None]
    means = means - means.mean(0) + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    img, alpha, meta = rasterization(means.requires_grad_(), quats, scales, opacities, colors, vm, K, 1, 1, absgrad=True)
    meta["means2d"].retain_grad()
    (img.sum() + 0.3 * alpha.sum()).backward()
    v = meta["radii"] > 0
    assert v.sum() == 4 and (meta["means2d"].grad[v] != 0).all()
    torch.testing.assert_close(meta["means2d"].absgrad, meta["means2d"].grad.abs(), rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------------------
# SH colours
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("per_cam", [False, True])
def test_sh_path_equals_manual_features(per_cam):
    means, quats, scales, opacities, _ = _make_scene(12, n=100)
    viewmats, Ks = _cameras()
    g = torch.Generator().manual_seed(5)
    shape = (2, len(means), 16, 3) if per_cam else (len(means), 16, 3)
    sh = torch.randn(*shape, generator=g, dtype=torch.float64) * 0.4
    img, alpha, meta = rasterization(means, quats, scales, opacities, sh, viewmats, Ks, W, H, far_plane=FAR,
                                     sh_degree=2)
    campos = torch.linalg.inv(viewmats)[:, :3, 3]
    dirs = means[None] - campos[:, None]
    shs = sh if per_cam else sh[None].expand(2, -1, -1, -1)
    feats = torch.clamp_min(eval_sh(2, dirs, shs) + 0.5, 0.0)
    assert (eval_sh(2, dirs, shs) + 0.5 < 0).any()  # the clamp is exercised
    img2, alpha2, _ = rasterization(means, quats, scales, opacities, feats, viewmats, Ks, W, H, far_plane=FAR)
    torch.testing.assert_close(img, img2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(alpha, alpha2)


# --------------------------------------------------------------------------------------
# median depth
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed,tile_size", [(13, 16), (14, 8)])
def test_median_depth_matches_reference(seed, tile_size):
    means, quats, scales, opacities, colors = _make_scene(seed, n=200)
    viewmats, Ks = _cameras()
    med = median_depth(means, quats, scales, opacities, viewmats, Ks, W, H, far_plane=FAR, tile_size=tile_size)
    _, alpha_ref, med_ref, _ = _reference_render(means, quats, scales, opacities, colors, viewmats, Ks, tile_size)
    assert med.shape == (2, H, W, 1)
    assert (med_ref > 0).any() and (med_ref == 0).any()
    torch.testing.assert_close(med, med_ref, rtol=0, atol=1e-12)
    assert ((med > 0) == (alpha_ref >= 0.5)).all()


def test_median_depth_two_layers():
    """Front plane (z=2) on the left half, back plane (z=4) on the top 2/3 of the image."""
    K = torch.tensor([[[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)[None]

    def layer(z, u_range, v_range, opacity, step=1.0):
        us = torch.arange(u_range[0], u_range[1], step, dtype=torch.float64) + 0.5
        vs = torch.arange(v_range[0], v_range[1], step, dtype=torch.float64) + 0.5
        uu, vv = torch.meshgrid(us, vs, indexing="ij")
        m = torch.stack([(uu.reshape(-1) - 16) / 30 * z, (vv.reshape(-1) - 12) / 30 * z, torch.full_like(uu.reshape(-1), z)], -1)
        n = len(m)
        s = torch.tensor([[0.6 * z / 30, 0.6 * z / 30, 1e-4]], dtype=torch.float64).expand(n, 3)
        q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(n, 4)
        return m, q, s, torch.as_tensor(opacity, dtype=torch.float64).expand(n)

    front_solid = layer(2.0, (0, 12), (0, 24), 0.8)  # left part, opaque
    front_thin = layer(2.0, (12, 16), (0, 24), 0.03, step=2.0)  # middle strip, very thin
    back = layer(4.0, (0, 32), (0, 16), 0.8)
    parts = [front_solid, front_thin, back]
    means, quats, scales, opac = (torch.cat([p[i] for p in parts]) for i in range(4))
    med = median_depth(means, quats, scales, opac, vm, K, W, H)[0, ..., 0]

    front = [torch.cat([p[i] for p in parts[:2]]) for i in range(4)]
    _, a_front, _ = rasterization(front[0], front[1], front[2], front[3], torch.zeros(len(front[0]), 1).double(),
                                  vm, K, W, H)
    _, a_all, _ = rasterization(means, quats, scales, opac, torch.zeros(len(means), 1).double(), vm, K, W, H)
    a_front, a_all = a_front[0, ..., 0], a_all[0, ..., 0]
    is_front = a_front > 0.5
    is_back = (a_front < 0.5) & (a_all > 0.5)
    is_none = a_all < 0.5
    assert is_front.sum() > 150 and is_back.sum() > 100 and is_none.sum() > 100
    assert (is_front | is_back | is_none).all()
    torch.testing.assert_close(med[is_front], torch.full_like(med[is_front], 2.0), rtol=0, atol=1e-12)
    torch.testing.assert_close(med[is_back], torch.full_like(med[is_back], 4.0), rtol=0, atol=1e-12)
    assert (med[is_none] == 0).all()
    # the thin strip in front of the back plane is transparent for the median
    assert is_back[:16, 13:16].all() and (med[:16, 13:16] == 4.0).all()


# --------------------------------------------------------------------------------------
# strategy integration
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("absgrad", [False, True])
def test_default_strategy_densifies_with_our_meta(absgrad):
    from gsplat.strategy import DefaultStrategy

    torch.manual_seed(0)
    n = 60
    means, quats, scales, opacities, colors = (t.float() for t in _make_scene(15, n=n))
    scales = torch.where(torch.arange(n)[:, None] % 2 == 0, torch.full_like(scales, 0.005), torch.full_like(scales, 0.1))
    params = torch.nn.ParameterDict(
        {
            "means": torch.nn.Parameter(means),
            "scales": torch.nn.Parameter(torch.log(scales)),
            "quats": torch.nn.Parameter(quats),
            "opacities": torch.nn.Parameter(torch.logit(opacities.clamp(0.2, 0.9))),
            "colors": torch.nn.Parameter(colors),
        }
    )
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    strategy = DefaultStrategy(refine_start_iter=0, refine_every=2, reset_every=1000, grow_grad2d=1e-7,
                               grow_scale3d=0.01, absgrad=absgrad)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    viewmats, Ks = (t.float() for t in _cameras())
    target = torch.rand(2, H, W, 3)
    n_start = len(params["means"])
    for step in range(1, 6):  # step 0 would trigger an opacity reset
        img, _, info = rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                     torch.sigmoid(params["opacities"]), params["colors"], viewmats, Ks, W, H,
                                     far_plane=FAR, absgrad=absgrad)
        strategy.step_pre_backward(params, optimizers, state, step, info)
        (img - target).abs().mean().backward()
        assert info["means2d"].grad is not None and info["means2d"].grad.shape == (2, len(params["means"]), 2)
        strategy.step_post_backward(params, optimizers, state, step, info)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
    n_end = len(params["means"])
    assert n_end > n_start
    assert all(len(p) == n_end for p in params.values())
    assert state["grad2d"].shape == (n_end,)


def test_unsupported_options_raise():
    means, quats, scales, opacities, colors, vm, K = _tiny_scene()
    args = (means, quats, scales, opacities, colors, vm, K, 8, 6)
    with pytest.raises(NotImplementedError):
        rasterization(*args, packed=True)
    with pytest.raises(NotImplementedError):
        rasterization(*args, distributed=True)
    with pytest.raises(NotImplementedError):
        rasterization(*args, camera_model="fisheye")
    with pytest.raises(ValueError):
        rasterization(*args, render_mode="N")


@pytest.mark.parametrize("backend_api", [False, True])
def test_median_depth_reads_other_transmittance_thresholds(backend_api):
    """Three Gaussians of opacity 0.3 stacked on one pixel's ray at z = 2, 3, 4: the transmittance
    after each is 0.7, 0.49, 0.343, so the depth read at T <= 0.75 / 0.5 / 0.4 is the first / second /
    third Gaussian's, and at T <= 0.3 there is none (0)."""
    from stars_gs_ns import render

    K = torch.tensor([[[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)[None]
    z = torch.tensor([2.0, 3.0, 4.0], dtype=torch.float64)
    means = torch.stack([(16.5 - 16) / 30 * z, (12.5 - 12) / 30 * z, z], -1)  # on pixel (16, 12)'s centre ray
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(3, 4)
    scales = torch.full((3, 3), 0.3, dtype=torch.float64)
    opac = torch.full((3,), 0.3, dtype=torch.float64)
    for threshold, expected in ((0.75, 2.0), (0.5, 3.0), (0.4, 4.0), (0.3, 0.0)):
        if backend_api:
            med = render.median_depth("torch", "centre", threshold, means=means, quats=quats, scales=scales,
                                      opacities=opac, viewmats=vm, Ks=K, width=W, height=H)
        else:
            med = median_depth(means, quats, scales, opac, vm, K, W, H, threshold=threshold)
        assert float(med[0, 12, 16, 0]) == expected, threshold
    if backend_api:
        with pytest.raises(ValueError, match="between 0 and 1"):
            render.median_depth("torch", "centre", 1.0, means=means, quats=quats, scales=scales, opacities=opac,
                                viewmats=vm, Ks=K, width=W, height=H)
