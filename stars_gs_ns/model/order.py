"""Storage order of the Gaussians (issue D, speed).

The neighbourhood graph gathers both ends of millions of edges every step. In the order SfM points
and densification leave them, the two ends of an edge lie anywhere in memory, so each gather reads
its own cache line. Stored along a Z-order curve (`neighbourhood.graph.morton_order`), neighbours
sit near each other and the gathers share lines. Re-ordering is a pure permutation: every
per-Gaussian tensor (parameters, structure attributes, Adam moments, densification statistics) is
permuted the same way, so training is unchanged up to float rounding.
"""

from __future__ import annotations

from typing import Mapping, MutableMapping

import torch
from torch import Tensor


@torch.no_grad()
def permute_gaussians(perm: Tensor, params: Mapping[str, torch.nn.Parameter],
                      optimizers: Mapping[str, torch.optim.Optimizer], state: MutableMapping[str, object]) -> None:
    """Store row perm[r] of every per-Gaussian tensor at row r, in place.

    Parameters keep their identity (their `.data` is replaced), so optimizers, hooks and the
    parameter dict stay valid.

    Args:
        perm: [N] permutation of range(N) on the parameters' device.
        params: name -> [N, ...] parameter (e.g. splatfacto's `gauss_params`).
        optimizers: name -> optimizer of that parameter (names without one are skipped); every
            tensor in the parameter's optimizer state with N rows is permuted (Adam's moments).
        state: densification statistics (gsplat strategy state); tensors with N rows are permuted.
    """
    n = len(perm)
    for name, p in params.items():
        p.data = p.data[perm]
        opt = optimizers.get(name)
        if opt is None:
            continue
        for key, value in opt.state.get(p, {}).items():
            if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == n:
                opt.state[p][key] = value[perm]
    for key, value in state.items():
        if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == n:
            state[key] = value[perm]
