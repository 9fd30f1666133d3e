"""`stars-gs export gaussians`: the trained Gaussians as a 3DGS PLY in the COLMAP frame.

nerfstudio's dataparser maps COLMAP points as p_ns = s (R p + t), and `ns-export gaussian-splat`
writes that internal frame, which no photogrammetry or GIS tool knows. Here every attribute is
mapped back: means, log-scales (- log s), rotations (R^T q), and the view-dependent SH
coefficients, which are functions of the view direction and so rotate with it, band by band.
The PLY has exactly the fields and order of `ns-export gaussian-splat`.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch
from torch import Tensor

from stars_gs_ns.data.transforms import to_colmap_frame
from stars_gs_ns.export.mesh import load_run
from stars_gs_ns.render.sh import num_sh_bases, sh_bases
from stars_gs_ns.utils.atomic import atomic_file


def rotmat_to_quat(R: Tensor) -> Tensor:
    """(w, x, y, z) unit quaternion [4] of a rotation matrix [3, 3]."""
    R = R.double()
    m = torch.stack([
        torch.stack([R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]]),
        torch.stack([R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]]),
        torch.stack([R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]]),
        torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]]),
    ]) / 3.0
    # the eigenvector of the largest eigenvalue is (x, y, z, w) (Bar-Itzhack); stable for any rotation
    _, vecs = torch.linalg.eigh(m)
    x, y, z, w = vecs[:, -1]
    q = torch.stack([w, x, y, z])
    return q if q[0] >= 0 else -q


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of (w, x, y, z) quaternions, broadcasting [..., 4] x [..., 4] -> [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def _fibonacci_sphere(n: int) -> Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1)


def sh_band_rotations(degree: int, R: Tensor) -> List[Tensor]:
    """Per band l = 1..degree, M_l [2l+1, 2l+1] with Y_l(R d) = M_l Y_l(d) for all unit d.

    Real SH bands are closed under rotation, so M_l is exact; it is solved by least squares on
    well-spread directions (no Wigner-D formulas to get wrong), in float64.
    """
    dirs = _fibonacci_sphere(256)
    Y = sh_bases(degree, dirs.float()).double()
    Y_rot = sh_bases(degree, (dirs @ R.double().T).float()).double()
    out = []
    for l in range(1, degree + 1):
        band = slice(l * l, (l + 1) * (l + 1))
        # Y_rot[:, band] = Y[:, band] @ M_l^T
        M_t = torch.linalg.lstsq(Y[:, band], Y_rot[:, band]).solution
        out.append(M_t.T)
    return out


def gaussians_to_colmap(params: Dict[str, Tensor], transform: np.ndarray, scale: float) -> Dict[str, Tensor]:
    """Map splatfacto Gaussian parameters from the dataparser frame to the COLMAP frame.

    Args:
        params: means [N, 3], scales [N, 3] (log), quats [N, 4] (w, x, y, z), features_dc [N, 3],
            features_rest [N, K - 1, 3] (SH coefficients of degrees >= 1), opacities [N, 1].
        transform: [3, 4] dataparser transform (p_ns = scale * (R p + t)).
        scale: dataparser scale factor.
    Returns:
        The same keys in the COLMAP frame (opacities and features_dc are frame-independent).
    """
    T = torch.as_tensor(np.asarray(transform), dtype=torch.float64)
    R = T[:, :3]
    means = torch.as_tensor(to_colmap_frame(params["means"].detach().cpu().numpy(), transform, scale),
                            dtype=params["means"].dtype)
    scales = params["scales"] - math.log(scale)
    q_inv = rotmat_to_quat(R.T).to(params["quats"].dtype)
    quats = quat_multiply(q_inv.expand_as(params["quats"]), torch.nn.functional.normalize(params["quats"], dim=-1))
    rest = params["features_rest"]
    k = rest.shape[1] + 1
    degree = int(round(math.sqrt(k))) - 1
    if num_sh_bases(degree) != k:
        raise ValueError(f"features_rest has {k - 1} coefficients per channel, not a full SH degree")
    new_rest = rest.clone()
    # colour(d_ns) with d_ns = R d_colmap:  sum_l c_l^T Y_l(R d) = sum_l (M_l^T c_l)^T Y_l(d)
    for l, M in enumerate(sh_band_rotations(degree, R), start=1):
        band = slice(l * l - 1, (l + 1) * (l + 1) - 1)  # features_rest skips the degree-0 term
        new_rest[:, band, :] = torch.einsum("ji,njc->nic", M.to(rest.dtype), rest[:, band, :])
    return dict(means=means, scales=scales, quats=quats, features_dc=params["features_dc"],
                features_rest=new_rest, opacities=params["opacities"])


def ply_fields(p: Dict[str, Tensor]) -> "OrderedDict[str, np.ndarray]":
    """The property columns of `ns-export gaussian-splat` (sh_coeffs mode), same names and order."""
    n = p["means"].shape[0]
    cols: "OrderedDict[str, np.ndarray]" = OrderedDict()
    pos = p["means"].detach().cpu().float().numpy()
    for i, c in enumerate("xyz"):
        cols[c] = pos[:, i]
    for c in ("nx", "ny", "nz"):
        cols[c] = np.zeros(n, dtype=np.float32)
    dc = p["features_dc"].detach().cpu().float().numpy()
    for i in range(dc.shape[1]):
        cols[f"f_dc_{i}"] = dc[:, i, None]
    if p["features_rest"].shape[1] > 0:
        rest = p["features_rest"].detach().transpose(1, 2).reshape(n, -1).cpu().float().numpy()  # Inria order
        for i in range(rest.shape[1]):
            cols[f"f_rest_{i}"] = rest[:, i, None]
    cols["opacity"] = p["opacities"].detach().cpu().float().numpy()
    for name, key, width in (("scale", "scales", 3), ("rot", "quats", 4)):
        arr = p[key].detach().cpu().float().numpy()
        for i in range(width):
            cols[f"{name}_{i}"] = arr[:, i, None]
    return cols


def keep_renderable(cols: "OrderedDict[str, np.ndarray]") -> np.ndarray:
    """Mask of Gaussians with finite attributes and opacity above gsplat's 1/255 skip threshold."""
    keep = np.ones(len(cols["x"]), dtype=bool)
    for arr in cols.values():
        keep &= np.isfinite(arr.reshape(len(keep), -1)).all(axis=1)
    return keep & (cols["opacity"].reshape(-1) >= math.log((1 / 255) / (1 - 1 / 255)))


def export_gaussians(config_path: Path, output_path: Path, trust: bool = False) -> dict:
    """Write the run's Gaussians to `output_path` in the COLMAP frame; returns counts. `trust`: as
    :func:`stars_gs_ns.export.mesh.load_run`."""
    from nerfstudio.scripts.exporter import ExportGaussianSplat  # optional: imports open3d (a GPU machine lacks it)

    pipeline, transform, scale = load_run(config_path, trust)
    model = pipeline.model
    names = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
    with torch.no_grad():
        p = gaussians_to_colmap({k: model.gauss_params[k].detach().cpu() for k in names}, transform, scale)
    cols = ply_fields(p)
    keep = keep_renderable(cols)
    cols = OrderedDict((k, v[keep]) for k, v in cols.items())
    output_path = Path(output_path)
    with atomic_file(output_path) as tmp:
        ExportGaussianSplat.write_ply(str(tmp), int(keep.sum()), cols)
    return {"ply": str(output_path), "gaussians": int(keep.sum()), "dropped": int((~keep).sum()), "frame": "colmap"}


@dataclass
class ExportGaussians:
    """The Gaussians as a 3DGS PLY (the fields of `ns-export gaussian-splat`), in the COLMAP frame."""

    load_config: Path
    output_dir: Path = Path("exports")
    output_filename: str = "splat.ply"
    trust_config: bool = False
    """Load --load-config with nerfstudio's own YAML loader, which runs any code the file names (see
    `stars-gs export mesh --help`)."""

    def main(self) -> None:
        info = export_gaussians(self.load_config, self.output_dir / self.output_filename, self.trust_config)
        print(f"gaussians: {info['ply']}  ({info['gaussians']} written, {info['dropped']} dropped as "
              f"non-finite or below opacity 1/255; COLMAP frame)")
