"""Hand-written Triton kernels for the graph's two edge passes of every training step (speed).

Each training step with the graph on makes two passes over all E edges (E ~ 6.5M at 1M Gaussians):
L_nor/L_tan with their gradients, and the modulation's neighbour sum. Written with torch ops each
pass gathers both ends of every edge and scatter-adds into both: Inductor fuses that into a few
kernels, but the scatters are float atomics, 12 per edge for the losses, and they bound the pass
(a one-kernel edge-list version with atomics measured no faster than Inductor's on an H100;
benchmarks/RESULTS.md).

Here the graph is read node by node instead, from its adjacency (CSR: each node's neighbours
contiguous, both directions of every edge stored): one program lane per node walks its own
neighbours, accumulates in registers and writes its row once. No atomics; each undirected edge is
visited twice (once from each end), each time gathering only the other end, whose row is mostly
in L2 (the gathered table is 24 MB at 1M Gaussians; an H100's L2 is 50 MB). Measured at 1M
Gaussians, 6.5M edges on an H100 (`benchmarks/bench_edge_kernels.py`): losses with gradients
0.30 ms (Inductor 1.04 ms), neighbour sums 0.165 ms (Inductor 0.30 ms).

- `adjacency(edges, n)`: the packed int32 CSR [N + 1 + 2E] the kernels read (made once per graph);
  `edges_of(adjacency, n)` turns it back into an edge list.
- `graph_losses_and_grads`: `losses.graph_losses_and_grads` over the adjacency.
- `neighbour_sums`: the sign-aligned sums of neighbour normals behind
  `modulation.neighbour_mean_normals` (`neighbour_sums_torch` with torch ops).

Both take either an edge list [E, 2] (then the torch reference runs) or an adjacency (1-D). The
kernels run for CUDA tensors, and for CPU tensors when TRITON_INTERPRET=1 (Triton's interpreter,
which the tests use); otherwise, or if Triton is missing or a kernel fails to build (warned once),
the torch reference runs on `edges_of(adjacency)`. Sums are taken in another order than
index_add's, so results match the reference to float rounding.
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

_BLOCK = 128  # nodes per program, one per thread
_failed = False


def interpreting() -> bool:
    """Whether Triton kernels run in Triton's CPU interpreter (TRITON_INTERPRET=1)."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def failed() -> bool:
    """Whether the kernels failed once and the torch references run from then on."""
    return _failed


def usable(device: torch.device) -> bool:
    """Whether the kernels run (rather than the torch references) for tensors on `device`."""
    if triton is None or _failed:
        return False
    return device.type == "cuda" or (device.type == "cpu" and interpreting())


def _give_up(err: Exception) -> None:
    global _failed
    _failed = True
    warnings.warn(f"the graph's Triton kernels failed ({err}); using torch ops from now on. "
                  "Set --pipeline.model.accel eager to skip them.", RuntimeWarning, stacklevel=3)


if triton is not None:

    @triton.jit
    def _load3(ptr, row, stride, mask):
        base = ptr + row * stride
        return (tl.load(base, mask=mask, other=0.0), tl.load(base + 1, mask=mask, other=0.0),
                tl.load(base + 2, mask=mask, other=0.0))

    @triton.jit
    def _store3(ptr, row, stride, x, y, z, mask):
        base = ptr + row * stride
        tl.store(base, x, mask=mask)
        tl.store(base + 1, y, mask=mask)
        tl.store(base + 2, z, mask=mask)

    @triton.jit
    def _rows(adj_ptr, n_nodes, BLOCK: tl.constexpr):
        """This program's nodes, their first neighbour's offset into the packed adjacency, degrees."""
        rows = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        live = rows < n_nodes
        start = tl.load(adj_ptr + rows, mask=live, other=0)
        degree = tl.load(adj_ptr + rows + 1, mask=live, other=0) - start
        return rows, live, start.to(tl.int64) + n_nodes + 1, degree

    @triton.jit
    def _graph_loss_kernel(table_ptr, adj_ptr, grad_ptr, sums_ptr, scale_ptr, n_nodes, inv_e, BLOCK: tl.constexpr):
        # table rows [mu (3), n (3)]. Per directed edge i -> j: s = sign(n_i . n_j), a = (n_i + s n_j) / 2,
        # d = mu_j - mu_i, o = d . a; node i takes the i-end terms of losses.graph_losses_and_grads
        # (the j-end terms of edge (i, j) are the i-end terms of its reverse, which node j visits)
        rows, live, start, degree = _rows(adj_ptr, n_nodes, BLOCK)
        mix, miy, miz = _load3(table_ptr, rows, 6, live)
        nix, niy, niz = _load3(table_ptr + 3, rows, 6, live)
        scale = tl.load(scale_ptr)
        c_scale = 2.0 * inv_e / (scale * scale)
        gmx = tl.zeros([BLOCK], dtype=tl.float32)
        gmy, gmz, gnx, gny, gnz, l_nor, l_tan = gmx, gmx, gmx, gmx, gmx, gmx, gmx
        for k in range(0, tl.max(degree, axis=0)):
            m = live & (k < degree)
            j = tl.load(adj_ptr + start + k, mask=m, other=0).to(tl.int64)
            mjx, mjy, mjz = _load3(table_ptr, j, 6, m)
            njx, njy, njz = _load3(table_ptr + 3, j, 6, m)
            dot = nix * njx + niy * njy + niz * njz
            s = tl.where(dot < 0, -1.0, 1.0)
            ax, ay, az = 0.5 * (nix + s * njx), 0.5 * (niy + s * njy), 0.5 * (niz + s * njz)
            dx, dy, dz = mjx - mix, mjy - miy, mjz - miz
            o = dx * ax + dy * ay + dz * az
            c = tl.where(m, c_scale * o, 0.0)  # masked lanes add nothing
            hc, se = 0.5 * c, tl.where(m, s * inv_e, 0.0)
            gmx, gmy, gmz = gmx - c * ax, gmy - c * ay, gmz - c * az
            gnx, gny, gnz = gnx + hc * dx - se * njx, gny + hc * dy - se * njy, gnz + hc * dz - se * njz
            l_nor += tl.where(m, 1.0 - tl.abs(dot), 0.0)
            l_tan += tl.where(m, o * o, 0.0)
        _store3(grad_ptr, rows, 6, gmx, gmy, gmz, live)
        _store3(grad_ptr + 3, rows, 6, gnx, gny, gnz, live)
        # every edge was visited from both ends: half of each sum is the edge list's
        tl.atomic_add(sums_ptr, 0.5 * tl.sum(l_nor, axis=0), sem="relaxed")
        tl.atomic_add(sums_ptr + 1, 0.5 * tl.sum(l_tan, axis=0), sem="relaxed")

    @triton.jit
    def _neighbour_sum_kernel(normals_ptr, adj_ptr, out_ptr, n_nodes, BLOCK: tl.constexpr):
        rows, live, start, degree = _rows(adj_ptr, n_nodes, BLOCK)
        nix, niy, niz = _load3(normals_ptr, rows, 3, live)
        sx = tl.zeros([BLOCK], dtype=tl.float32)
        sy, sz = sx, sx
        for k in range(0, tl.max(degree, axis=0)):
            m = live & (k < degree)
            j = tl.load(adj_ptr + start + k, mask=m, other=0).to(tl.int64)
            njx, njy, njz = _load3(normals_ptr, j, 3, m)  # zero where masked: adds nothing
            s = tl.where(nix * njx + niy * njy + niz * njz < 0, -1.0, 1.0)
            sx, sy, sz = sx + s * njx, sy + s * njy, sz + s * njz
        _store3(out_ptr, rows, 3, sx, sy, sz, live)


def adjacency(edges: Tensor, n_nodes: int) -> Tensor:
    """The graph as the kernels read it: CSR packed into one int32 tensor.

    Args:
        edges: [E, 2] node pairs (each edge once, either orientation); n_nodes: N.
    Returns:
        [N + 1 + 2E] int32: N + 1 row offsets (into the part after them), then each node's
        neighbours in ascending order (every edge appears from both ends).
    Raises:
        ValueError: if N + 1 + 2E does not fit int32.
    """
    if n_nodes + 1 + 2 * edges.shape[0] >= 2**31:
        raise ValueError(f"a graph of {n_nodes:,} nodes and {edges.shape[0]:,} edges does not fit the int32 "
                         "adjacency; set --pipeline.model.accel eager")
    src = torch.cat([edges[:, 0], edges[:, 1]]).long()
    dst = torch.cat([edges[:, 1], edges[:, 0]]).long()
    order = torch.argsort(src * n_nodes + dst)
    offsets = torch.zeros(n_nodes + 1, dtype=torch.long, device=edges.device)
    offsets[1:] = torch.bincount(src, minlength=n_nodes).cumsum(0)
    return torch.cat([offsets, dst[order]]).to(torch.int32)


def edges_of(adj: Tensor, n_nodes: int) -> Tensor:
    """The edge list [E, 2] int64 (i < j, sorted) of an `adjacency` over `n_nodes` nodes."""
    offsets, nbrs = adj[: n_nodes + 1].long(), adj[n_nodes + 1:].long()
    src = torch.repeat_interleave(torch.arange(n_nodes, device=adj.device), offsets.diff())
    keep = src < nbrs
    return torch.stack([src[keep], nbrs[keep]], dim=-1)


def _is_adjacency(graph: Tensor) -> bool:
    return graph.dim() == 1


def _launched(kernel, n_nodes: int, *args) -> bool:
    """Run `kernel` over `n_nodes` nodes, `_BLOCK` per program; False (warned once, and the kernels
    stay off from then on) if it fails to build: an unsupported GPU or a Triton mismatch, where the
    torch references are always valid."""
    try:
        kernel[(triton.cdiv(n_nodes, _BLOCK),)](*args, BLOCK=_BLOCK, num_warps=max(1, min(8, _BLOCK // 32)))
    except Exception as err:
        _give_up(err)
        return False
    return True


def _float32_rows(t: Tensor) -> Tensor:
    return t.detach().to(torch.float32).contiguous()


def graph_losses_and_grads(means: Tensor, normals: Tensor, graph: Tensor, length_scale: Tensor
                           ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """`losses.graph_losses_and_grads` (same results) over an edge list or an `adjacency`.

    Args:
        means: [N, 3]; normals: [N, 3] unit normals; graph: edges [E, 2] (torch ops) or
        `adjacency(edges, N)` [N + 1 + 2E] (the kernel), E > 0; length_scale: scalar tensor.
    Returns:
        l_nor, l_tan: scalars; grad_means [N, 3]; grad_normals [N, 3].
    """
    n = means.shape[0]
    if not _is_adjacency(graph):
        return losses.graph_losses_and_grads(means, normals, graph, length_scale)
    if usable(means.device) and means.dtype == torch.float32:
        inv_e = 2.0 / (graph.shape[0] - n - 1)
        grads = torch.empty(n, 6, dtype=torch.float32, device=means.device)
        sums = torch.zeros(2, dtype=torch.float32, device=means.device)
        scale = length_scale.detach().to(device=means.device, dtype=torch.float32).reshape(1)
        table = torch.cat([_float32_rows(means), _float32_rows(normals)], dim=-1)
        if _launched(_graph_loss_kernel, n, table, graph, grads, sums, scale, n, inv_e):
            return sums[0] * inv_e, sums[1] * inv_e / (scale[0] * scale[0]), grads[:, :3], grads[:, 3:]
    return losses.graph_losses_and_grads(means, normals, edges_of(graph, n), length_scale)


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


def neighbour_sums(normals: Tensor, graph: Tensor) -> Tensor:
    """`neighbour_sums_torch` (same result) over an edge list [E, 2] or an `adjacency`."""
    n = normals.shape[0]
    if not _is_adjacency(graph):
        return neighbour_sums_torch(normals, graph)
    if usable(normals.device) and normals.dtype == torch.float32:
        out = torch.empty(n, 3, dtype=torch.float32, device=normals.device)
        if _launched(_neighbour_sum_kernel, n, _float32_rows(normals), graph, out, n):
            return out
    return neighbour_sums_torch(normals, edges_of(graph, n))
