"""Real spherical harmonics (degrees 0-4) in the 3DGS / gsplat convention.

The basis order and signs follow the one used by the original 3D Gaussian Splatting
code and by gsplat 1.4.0 (odd-``m`` bases carry a negative sign, e.g. degree 1 is
``(-y, z, -x)``), so SH coefficients trained with splatfacto / gsplat evaluate to the
same colours here.  Only the first ``(degree + 1) ** 2`` coefficients are used.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["eval_sh", "num_sh_bases", "sh_bases", "MAX_SH_DEGREE"]

MAX_SH_DEGREE = 4

# Normalisation constants of the real SH bases, written in closed form so their origin is
# visible (all are sqrt((2l+1)/(4 pi) * (l-|m|)!/(l+|m|)!) times the usual polynomial factors).
_PI = math.pi
_C0 = 0.5 * math.sqrt(1.0 / _PI)  # 0.28209479...
_C1 = math.sqrt(3.0 / (4.0 * _PI))  # 0.48860251...
_C2_XY = 0.5 * math.sqrt(15.0 / _PI)  # 1.09254843..., for xy, yz, xz
_C2_Z = 0.25 * math.sqrt(5.0 / _PI)  # 0.31539157..., for (3z^2 - 1)
_C2_X2Y2 = 0.25 * math.sqrt(15.0 / _PI)  # 0.54627422..., for (x^2 - y^2)
_C3_0 = 0.25 * math.sqrt(35.0 / (2.0 * _PI))  # 0.59004359..., y(3x^2-y^2) and x(x^2-3y^2)
_C3_1 = 0.5 * math.sqrt(105.0 / _PI)  # 2.89061144..., xyz
_C3_2 = 0.25 * math.sqrt(21.0 / (2.0 * _PI))  # 0.45704580..., y(5z^2-1) and x(5z^2-1)
_C3_3 = 0.25 * math.sqrt(7.0 / _PI)  # 0.37317633..., z(5z^2-3)
_C3_4 = 0.25 * math.sqrt(105.0 / _PI)  # 1.44530572..., z(x^2-y^2)
_C4_0 = 0.75 * math.sqrt(35.0 / _PI)  # 2.50334294..., xy(x^2-y^2)
_C4_1 = 0.75 * math.sqrt(35.0 / (2.0 * _PI))  # 1.77013077..., yz(3x^2-y^2) and xz(x^2-3y^2)
_C4_2 = 0.75 * math.sqrt(5.0 / _PI)  # 0.94617470..., xy(7z^2-1)
_C4_3 = 0.75 * math.sqrt(5.0 / (2.0 * _PI))  # 0.66904654..., yz(7z^2-3) and xz(7z^2-3)
_C4_4 = (3.0 / 16.0) * math.sqrt(1.0 / _PI)  # 0.10578555..., (35z^4 - 30z^2 + 3)
_C4_5 = (3.0 / 8.0) * math.sqrt(5.0 / _PI)  # 0.47308735..., (x^2-y^2)(7z^2-1)
_C4_6 = (3.0 / 16.0) * math.sqrt(35.0 / _PI)  # 0.62583574..., (x^4 - 6x^2y^2 + y^4)


def num_sh_bases(degree: int) -> int:
    """Number of SH basis functions (coefficients per colour channel) up to ``degree``."""
    if degree < 0 or degree > MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be in [0, {MAX_SH_DEGREE}], got {degree}")
    return (degree + 1) ** 2


def sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """SH basis values for unit directions.

    Args:
        degree: highest SH degree (0-4).
        dirs: unit directions [..., 3].

    Returns:
        Basis values [..., (degree + 1) ** 2].
    """
    x, y, z = dirs.unbind(-1)
    bases = [torch.full_like(x, _C0)]
    if degree >= 1:
        bases += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        x2, y2, z2 = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        bases += [
            _C2_XY * xy,
            -_C2_XY * yz,
            _C2_Z * (3.0 * z2 - 1.0),
            -_C2_XY * xz,
            _C2_X2Y2 * (x2 - y2),
        ]
    if degree >= 3:
        bases += [
            -_C3_0 * y * (3.0 * x2 - y2),
            _C3_1 * xy * z,
            -_C3_2 * y * (5.0 * z2 - 1.0),
            _C3_3 * z * (5.0 * z2 - 3.0),
            -_C3_2 * x * (5.0 * z2 - 1.0),
            _C3_4 * z * (x2 - y2),
            -_C3_0 * x * (x2 - 3.0 * y2),
        ]
    if degree >= 4:
        bases += [
            _C4_0 * xy * (x2 - y2),
            -_C4_1 * yz * (3.0 * x2 - y2),
            _C4_2 * xy * (7.0 * z2 - 1.0),
            -_C4_3 * yz * (7.0 * z2 - 3.0),
            _C4_4 * (35.0 * z2 * z2 - 30.0 * z2 + 3.0),
            -_C4_3 * xz * (7.0 * z2 - 3.0),
            _C4_5 * (x2 - y2) * (7.0 * z2 - 1.0),
            -_C4_1 * xz * (x2 - 3.0 * y2),
            _C4_6 * (x2 * x2 - 6.0 * x2 * y2 + y2 * y2),
        ]
    return torch.stack(bases, dim=-1)


def eval_sh(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Evaluate real spherical harmonics (no +0.5 offset, no clamping).

    Args:
        degree: SH degree to evaluate (0-4); the first ``(degree + 1) ** 2`` coefficients
            are used, the remaining ones (if any) are ignored.
        dirs: viewing directions [..., 3]; need not be normalised (normalised here).
        coeffs: SH coefficients [..., K, 3] with ``K >= (degree + 1) ** 2``.

    Returns:
        Colours [..., 3] = sum_k basis_k(dir) * coeffs[..., k, :].
    """
    n_bases = num_sh_bases(degree)
    if coeffs.shape[-1] != 3 or coeffs.shape[-2] < n_bases:
        raise ValueError(
            f"coeffs must be [..., K>={n_bases}, 3] for degree {degree}, got {tuple(coeffs.shape)}"
        )
    if dirs.shape[-1] != 3:
        raise ValueError(f"dirs must be [..., 3], got {tuple(dirs.shape)}")
    # Clamp the norm so a zero direction gives finite values (and finite gradients)
    # instead of NaN; such directions only occur for degenerate inputs.
    norm = torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
    unit = dirs / norm.clamp_min(torch.finfo(dirs.dtype).tiny ** 0.5)
    bases = sh_bases(degree, unit)  # [..., n_bases]
    return torch.einsum("...k,...kc->...c", bases, coeffs[..., :n_bases, :])
