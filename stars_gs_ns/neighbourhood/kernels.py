"""Hand-written Triton kernels for the graph's two edge passes of every training step (issue D, speed).

Each training step with the graph on makes two passes over all E edges (E ~ 7M at 1M Gaussians):
L_nor/L_tan with their gradients, and the modulation's neighbour sum. Written with torch ops (and
fused by Inductor) each pass becomes several edge-sized kernels: gathers, two scatter-adds and
two reductions, each reading the edge list and gathering both ends again. Here each pass is one
kernel that reads every edge once, gathers both ends once, and accumulates with atomics:

- `graph_losses_and_grads`: `losses.graph_losses_and_grads` in one edge pass.
- `neighbour_sums`: the sign-aligned sums of neighbour normals behind
  `modulation.neighbour_mean_normals` (`neighbour_sums_torch` with torch ops), in one edge pass.

Both take edges [E, 2] as int32 or int64 (int32 halves the index traffic). They run the Triton
kernel for CUDA tensors, and for CPU tensors when TRITON_INTERPRET=1 (Triton's interpreter, which
the tests use); otherwise, or if Triton is missing or a kernel fails to build (warned once), they
return the torch reference's result. Atomics sum in any order, so results match the reference to
float rounding, as index_add's do.
"""

from __future__ import annotations

import os
import warnings
from typing import Tuple

import torch
from torch import Tensor

from stars_gs_ns.neighbourhood import losses

try:
    import triton
    import triton.language as tl
except ImportError:  # CPU-only torch builds may lack Triton: the torch references serve
    triton = None

_BLOCK = 512
_failed = False


def interpreting() -> bool:
    """Whether Triton kernels run in Triton's CPU interpreter (TRITON_INTERPRET=1)."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def usable(device: torch.device) -> bool:
    """Whether the kernels run (rather than the torch references) for tensors on `device`."""
    if triton is None or _failed:
        return False
    return device.type == "cuda" or (device.type == "cpu" and interpreting())


def _give_up(err: Exception) -> None:
    global _failed
    _failed = True
    warnings.warn(f"the graph's Triton kernels failed ({err}); using torch ops from now on. "
                  "Set nbr_triton=False to skip them.", RuntimeWarning, stacklevel=3)


if triton is not None:

    @triton.jit
    def _load3(ptr, row, stride, mask):
        base = ptr + row * stride
        return (tl.load(base, mask=mask, other=0.0), tl.load(base + 1, mask=mask, other=0.0),
                tl.load(base + 2, mask=mask, other=0.0))

    @triton.jit
    def _add3(ptr, row, stride, x, y, z, mask):
        # relaxed: only the sums matter, not the order (the default acq_rel fences every add)
        base = ptr + row * stride
        tl.atomic_add(base, x, mask=mask, sem="relaxed")
        tl.atomic_add(base + 1, y, mask=mask, sem="relaxed")
        tl.atomic_add(base + 2, z, mask=mask, sem="relaxed")

    @triton.jit
    def _edge_ends(edge_ptr, n_edges, BLOCK: tl.constexpr):
        offs = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        mask = offs < n_edges
        i = tl.load(edge_ptr + 2 * offs, mask=mask, other=0).to(tl.int64)
        j = tl.load(edge_ptr + 2 * offs + 1, mask=mask, other=0).to(tl.int64)
        return i, j, mask

    @triton.jit
    def _graph_loss_kernel(means_ptr, normals_ptr, edge_ptr, grad_ptr, sums_ptr, scale_ptr, n_edges, inv_e,
                           BLOCK: tl.constexpr):
        # per edge: s = sign(n_i . n_j), a = (n_i + s n_j) / 2, d = mu_j - mu_i, o = d . a;
        # gradient rows [mu (3), n (3)] of both ends, see losses.graph_losses_and_grads
        i, j, mask = _edge_ends(edge_ptr, n_edges, BLOCK)
        mix, miy, miz = _load3(means_ptr, i, 3, mask)
        mjx, mjy, mjz = _load3(means_ptr, j, 3, mask)
        nix, niy, niz = _load3(normals_ptr, i, 3, mask)
        njx, njy, njz = _load3(normals_ptr, j, 3, mask)
        dot = nix * njx + niy * njy + niz * njz
        s = tl.where(dot < 0, -1.0, 1.0)
        ax, ay, az = 0.5 * (nix + s * njx), 0.5 * (niy + s * njy), 0.5 * (niz + s * njz)
        dx, dy, dz = mjx - mix, mjy - miy, mjz - miz
        o = dx * ax + dy * ay + dz * az
        scale = tl.load(scale_ptr)
        inv_l2 = 1.0 / (scale * scale)
        c = 2.0 * inv_e * inv_l2 * o
        hc = 0.5 * c
        se = s * inv_e
        _add3(grad_ptr, i, 6, -c * ax, -c * ay, -c * az, mask)
        _add3(grad_ptr, j, 6, c * ax, c * ay, c * az, mask)
        _add3(grad_ptr + 3, i, 6, hc * dx - se * njx, hc * dy - se * njy, hc * dz - se * njz, mask)
        _add3(grad_ptr + 3, j, 6, s * hc * dx - se * nix, s * hc * dy - se * niy, s * hc * dz - se * niz, mask)
        tl.atomic_add(sums_ptr, tl.sum(tl.where(mask, 1.0 - tl.abs(dot), 0.0), axis=0), sem="relaxed")
        tl.atomic_add(sums_ptr + 1, tl.sum(tl.where(mask, o * o, 0.0), axis=0), sem="relaxed")

    @triton.jit
    def _neighbour_sum_kernel(normals_ptr, edge_ptr, acc_ptr, n_edges, BLOCK: tl.constexpr):
        # one sign per edge serves both directions: sign(n_i . n_j) = sign(n_j . n_i)
        i, j, mask = _edge_ends(edge_ptr, n_edges, BLOCK)
        nix, niy, niz = _load3(normals_ptr, i, 3, mask)
        njx, njy, njz = _load3(normals_ptr, j, 3, mask)
        s = tl.where(nix * njx + niy * njy + niz * njz < 0, -1.0, 1.0)
        _add3(acc_ptr, i, 3, s * njx, s * njy, s * njz, mask)
        _add3(acc_ptr, j, 3, s * nix, s * niy, s * niz, mask)


def _launched(kernel, n_edges: int, *args) -> bool:
    """Run `kernel` over `n_edges` edges, `_BLOCK` per program; False (warned once, and the kernels
    stay off from then on) if it fails to build: an unsupported GPU or a Triton mismatch, where the
    torch references are always valid."""
    try:
        kernel[(triton.cdiv(n_edges, _BLOCK),)](*args, BLOCK=_BLOCK)
    except Exception as err:
        _give_up(err)
        return False
    return True


def _float32_rows(t: Tensor) -> Tensor:
    return t.detach().to(torch.float32).contiguous()


def graph_losses_and_grads(means: Tensor, normals: Tensor, edges: Tensor, length_scale: Tensor
                           ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """`losses.graph_losses_and_grads` (same arguments and results) in one edge pass.

    Args:
        means: [N, 3]; normals: [N, 3] unit normals; edges: [E, 2] int32/int64, E > 0;
        length_scale: scalar tensor.
    Returns:
        l_nor, l_tan: scalars; grad_means [N, 3]; grad_normals [N, 3] (float32).
    """
    if not usable(means.device) or means.dtype != torch.float32:
        return losses.graph_losses_and_grads(means, normals, edges, length_scale)
    n_edges = edges.shape[0]
    inv_e = 1.0 / n_edges
    grads = torch.zeros(means.shape[0], 6, dtype=torch.float32, device=means.device)
    sums = torch.zeros(2, dtype=torch.float32, device=means.device)
    scale = length_scale.detach().to(device=means.device, dtype=torch.float32).reshape(1)
    if not _launched(_graph_loss_kernel, n_edges, _float32_rows(means), _float32_rows(normals), edges.contiguous(),
                     grads, sums, scale, n_edges, inv_e):
        return losses.graph_losses_and_grads(means, normals, edges, length_scale)
    return sums[0] * inv_e, sums[1] * inv_e / (scale[0] * scale[0]), grads[:, :3], grads[:, 3:]


def neighbour_sums_torch(normals: Tensor, edges: Tensor) -> Tensor:
    """Per node, the sum of its neighbours' normals, each flipped to agree with the node's own
    (n and -n are the same plane), with torch ops.

    Args:
        normals: [N, 3] unit normals; edges: [E, 2] int32/int64 node pairs, each used both ways.
    Returns:
        [N, 3] sums (normals' dtype; zero rows for nodes without edges).
    """
    i, j = edges[:, 0].contiguous(), edges[:, 1].contiguous()
    n_i, n_j = normals.index_select(0, i), normals.index_select(0, j)
    # one sign per edge serves both directions: sign(n_i . n_j) = sign(n_j . n_i)
    sign = torch.where((n_i * n_j).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(normals.dtype)
    return torch.zeros_like(normals).index_add(0, i, n_j * sign).index_add(0, j, n_i * sign)


def neighbour_sums(normals: Tensor, edges: Tensor) -> Tensor:
    """`neighbour_sums_torch` (same arguments and result) in one edge pass."""
    if not usable(normals.device) or normals.dtype != torch.float32 or edges.numel() == 0:
        return neighbour_sums_torch(normals, edges)
    acc = torch.zeros(normals.shape[0], 3, dtype=torch.float32, device=normals.device)
    if not _launched(_neighbour_sum_kernel, edges.shape[0], _float32_rows(normals), edges.contiguous(), acc,
                     edges.shape[0]):
        return neighbour_sums_torch(normals, edges)
    return acc
