"""COLMAP-frame Gaussians: every attribute maps back so that the model renders the same."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stars_gs_ns.export.gaussians import (
    gaussians_to_colmap,
    keep_renderable,
    ply_fields,
    quat_multiply,
    rotmat_to_quat,
    sh_band_rotations,
)
from stars_gs_ns.geometry.gaussians import quat_to_rotmat
from stars_gs_ns.render.sh import eval_sh


def random_rotation(seed: int) -> torch.Tensor:
    q = torch.nn.functional.normalize(torch.randn(4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64), dim=0)
    return quat_to_rotmat(q[None].float())[0].double()


@pytest.mark.parametrize("R", [random_rotation(s) for s in range(4)]
                         + [torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)),  # 180 degrees
                            torch.eye(3, dtype=torch.float64)])
def test_rotmat_to_quat_inverts_quat_to_rotmat(R):
    q = rotmat_to_quat(R)
    assert q[0] >= 0 and torch.isclose(q.norm(), torch.tensor(1.0, dtype=torch.float64))
    assert torch.allclose(quat_to_rotmat(q[None].float())[0].double(), R, atol=1e-6)


def test_quat_multiply_composes_rotations():
    a, b = torch.randn(5, 4), torch.randn(5, 4)
    lhs = quat_to_rotmat(quat_multiply(a, b))
    rhs = quat_to_rotmat(a) @ quat_to_rotmat(b)
    assert torch.allclose(lhs, rhs, atol=1e-5)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_sh_band_rotation_is_exact(degree):
    R = random_rotation(7)
    dirs = torch.nn.functional.normalize(torch.randn(500, 3, dtype=torch.float64), dim=-1)
    coeffs = torch.randn(500, (degree + 1) ** 2, 3)
    rotated = coeffs.clone()
    for l, M in enumerate(sh_band_rotations(degree, R), start=1):
        band = slice(l * l, (l + 1) ** 2)
        rotated[:, band] = torch.einsum("ji,njc->nic", M.float(), coeffs[:, band])
        assert torch.allclose(M @ M.T, torch.eye(2 * l + 1, dtype=M.dtype), atol=1e-6)  # orthogonal
    want = eval_sh(degree, (dirs @ R.T).float(), coeffs)  # colour seen along R d in the old frame
    got = eval_sh(degree, dirs.float(), rotated)  # ... equals the new coefficients along d
    assert torch.allclose(got, want, atol=1e-4)


def _random_params(n=64, degree=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(
        means=torch.randn(n, 3, generator=g),
        scales=torch.randn(n, 3, generator=g) * 0.3 - 2,
        quats=torch.randn(n, 4, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, (degree + 1) ** 2 - 1, 3, generator=g),
        opacities=torch.randn(n, 1, generator=g),
    )


def test_gaussians_to_colmap_maps_means_covariances_and_view_colours():
    R = random_rotation(3)
    t = torch.tensor([0.4, -1.2, 2.0], dtype=torch.float64)
    s = 0.37
    transform = torch.cat([R, t[:, None]], 1).numpy()
    ns = _random_params()
    c = gaussians_to_colmap(ns, transform, s)
    # means: p_ns = s (R p + t)
    back = s * (c["means"].double() @ R.T + t)
    assert torch.allclose(back.float(), ns["means"], atol=1e-5)
    # covariances: Sigma_colmap = R^T Sigma_ns R / s^2
    def cov(p):
        Rg = quat_to_rotmat(p["quats"]).double()
        S = torch.diag_embed(torch.exp(p["scales"]).double() ** 2)
        return Rg @ S @ Rg.transpose(1, 2)
    assert torch.allclose(cov(c), R.T @ cov(ns) @ R / s**2, rtol=1e-4, atol=1e-6)
    # view-dependent colour: the same camera sees the same colour in both frames
    cam_c = torch.tensor([3.0, -2.0, 5.0], dtype=torch.float64)
    cam_ns = s * (R @ cam_c + t)
    feats = lambda p: torch.cat([p["features_dc"][:, None], p["features_rest"]], 1)  # noqa: E731
    col_ns = eval_sh(3, (ns["means"].double() - cam_ns).float(), feats(ns))
    col_c = eval_sh(3, (c["means"].double() - cam_c).float(), feats(c))
    assert torch.allclose(col_c, col_ns, atol=1e-4)
    assert torch.equal(c["opacities"], ns["opacities"]) and torch.equal(c["features_dc"], ns["features_dc"])


def test_ply_fields_follow_ns_export_order_and_filter():
    p = _random_params(n=10, degree=1)
    p["opacities"][0] = -10.0  # below 1/255: gsplat skips it, the export drops it
    p["means"][1, 0] = float("nan")
    cols = ply_fields(p)
    assert list(cols)[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert list(cols)[9:18] == [f"f_rest_{i}" for i in range(9)]
    assert list(cols)[18:] == ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    # Inria order: all coefficients of red, then green, then blue
    assert cols["f_rest_3"][2, 0] == pytest.approx(float(p["features_rest"][2, 0, 1]))
    keep = keep_renderable(cols)
    assert keep.tolist() == [False, False] + [True] * 8
    assert math.isclose(float(np.log((1 / 255) / (1 - 1 / 255))), -5.5373, abs_tol=1e-3)
