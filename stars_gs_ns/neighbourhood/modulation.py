"""Update modulation with a provisional update (docs/method.md, "Update modulation").

Each Gaussian i takes a provisional step; the normal n_hat_i that step would give is compared with
the sign-aligned mean normal nbar_i of its graph neighbours, and the *update* of its geometric
parameters (means, scales, quats) is scaled by w_i = exp(-||n_hat_i - nbar_i||):

    p_i <- p_i_old + w_i (p_i_provisional - p_i_old)

Why the update and not the gradient: Adam divides the first moment by the root of the second, so
a per-Gaussian gradient scale that is constant over time cancels exactly (g -> w g gives
m -> w m, sqrt(v) -> w sqrt(v)); scaling the gradient would change nothing. Scaling the committed
displacement cannot be normalized away.

How it meets the optimizers: splatfacto keeps one Adam per parameter group (nerfstudio's
`Optimizers.optimizers`: name -> optimizer holding one [N, ...] tensor). The real optimizer step
*is* the provisional update: `ModulatedStep.step` snapshots the geometric tensors, lets every
optimizer step (its state advances exactly once, as without modulation), reads the provisional
normals from the stepped quats/scales, and pulls the geometric tensors back towards the snapshot
by (1 - w_i). So Adam's exp_avg / exp_avg_sq / step are those of the unmodulated run for the same
gradients. The training step calls it explicitly around the optimizers' step
(`NeighbourhoodStrategy.optimizer_step`, which the trainer reaches through the model).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, Mapping, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.optim import Optimizer

from stars_gs_ns.geometry.gaussians import gaussian_normals
from stars_gs_ns.neighbourhood import kernels
from stars_gs_ns.neighbourhood.accel import CompiledOnCuda, GraphReplay
from stars_gs_ns.neighbourhood.losses import align_signs
from stars_gs_ns.neighbourhood.overlap import SideStream

# Below this length a neighbour sum is treated as "no consensus" (cancelling or absent neighbours).
_EPS = 1e-12


def provisional_normals(quats: Tensor, scales: Tensor, quat_update: Tensor, scale_update: Tensor) -> Tensor:
    """Normal each Gaussian would have after applying the given parameter updates.

    Args:
        quats: [N, 4] current (w, x, y, z) quaternions, unnormalized as splatfacto stores them.
        scales: [N, 3] current (log) scales.
        quat_update: [N, 4]; scale_update: [N, 3] additive updates (e.g. an optimizer's step).
    Returns:
        [N, 3] unit normals (shortest principal axis, arbitrary sign).
    """
    return gaussian_normals(quats + quat_update, scales + scale_update)


def neighbour_mean_normals(normals: Tensor, edges: Tensor) -> Tensor:
    """Mean normal of each node's graph neighbours, sign-aligned to the node's own normal.

    Each neighbour normal is flipped to agree with n_i before summing (n and -n are the same
    plane), then the sum is normalized. Nodes without edges, or whose aligned neighbour normals
    cancel, get their own normal (no evidence against it, so no damping).

    Args:
        normals: [N, 3] normals (any length, any sign).
        edges: [E, 2] int64 node pairs, each edge used in both directions.
    Returns:
        [N, 3] unit vectors.
    """
    n = F.normalize(normals, dim=-1)
    if edges.numel() == 0:
        return n.clone()
    return mean_from_sums(n, kernels.neighbour_sums_torch(n, edges))


def mean_from_sums(normals: Tensor, sums: Tensor) -> Tensor:
    """The normalized neighbour sums [N, 3] (`kernels.neighbour_sums` of the unit `normals` [N, 3]);
    a node whose sum vanishes keeps its own normal. Returns [N, 3] unit vectors."""
    length = sums.norm(dim=-1, keepdim=True)
    return torch.where(length > _EPS, sums / length.clamp_min(_EPS), normals)


def modulation_weights(n_hat: Tensor, n_bar: Tensor) -> Tensor:
    """w_i = exp(-||n_hat_i - s_i nbar_i||_2), s_i = sign(n_hat_i . nbar_i).

    Both inputs are normalized; after the sign alignment the Euclidean norm is the chord length
    2 sin(theta_i / 2) of the angle theta_i in [0, 90 deg] between the two planes, so
    w lies in [exp(-sqrt 2), 1] ~ [0.243, 1] and is exactly 1 when the normals agree.

    Args:
        n_hat: [N, 3] provisional normals; n_bar: [N, 3] neighbourhood mean normals.
    Returns:
        [N] weights.
    """
    a = F.normalize(n_hat, dim=-1)
    b = align_signs(a, F.normalize(n_bar, dim=-1))
    return torch.exp(-(a - b).norm(dim=-1))


def _param(optimizer: Optimizer) -> Tensor:
    """The single parameter tensor of a splatfacto-style optimizer (read fresh: densification
    swaps the tensor inside param_groups)."""
    return optimizer.param_groups[0]["params"][0]


def _lerp_rows(old: Tensor, new: Tensor, w: Tensor) -> Tensor:
    """old + w_i (new - old) row-wise. torch.lerp returns `new` exactly where w == 1 (it evaluates
    new - (1 - w)(new - old) for w >= 0.5), which keeps w = 1 bit-identical to the plain step."""
    return torch.lerp(old, new, w.to(new.dtype).view(-1, *([1] * (new.dim() - 1))))


@dataclass
class ModulatedStep:
    """Provisional-update modulation around splatfacto's per-group Adam optimizers: `step(optimizers,
    edges, step_fn)` in place of the optimizers' step."""

    means: str = "means"
    scales: str = "scales"
    quats: str = "quats"
    enabled: bool = True
    """False: optimizers step as usual, nothing is touched (bit-identical to no modulation)."""
    fused: bool = False
    """The commit's one fast path (the strategy sets it with accel auto): the neighbour sum as a Triton
    kernel over `kernels.adjacency` (`kernels.neighbour_sums`), the node-sized parts around it through
    torch.compile, the whole replayed from a CUDA graph (its snapshots in persistent buffers, so the
    addresses stay fixed between densifications). Off CUDA every part runs its torch reference: the
    eager path's results to float rounding. False: plain torch ops over the edge list."""
    side: Optional[SideStream] = field(default=None, repr=False)
    """Queue the commit on this side stream; its owner joins it before the geometric tensors are
    read again, and before calling `step` while earlier side-stream work still reads them."""
    last_weights: Optional[Tensor] = field(default=None, repr=False)
    """[N] weights of the last commit, for logging (after the side stream's join)."""

    def __post_init__(self) -> None:
        if self.fused:
            self.parts: Tuple[CompiledOnCuda, ...] = (CompiledOnCuda(self._provisional),
                                                      CompiledOnCuda(self._finish_rows))
            self.replay: Optional[GraphReplay] = GraphReplay(self._commit_rows_kernel)
            self._run = self.replay
        else:
            self.parts, self.replay = (), None
            self._run = self._commit_rows
        self._buffers: Dict[str, Tensor] = {}

    @property
    def names(self) -> Tuple[str, str, str]:
        return (self.means, self.scales, self.quats)

    def rows(self, optimizers: Mapping[str, Optimizer]) -> int:
        """The Gaussian count of the tensors `optimizers` hold."""
        return _param(optimizers[self.means]).shape[0]

    def snapshot(self, optimizers: Mapping[str, Optimizer]) -> Dict[str, Tensor]:
        """Copies of the geometric tensors before the step: name -> [N, ...]."""
        return {name: self._copy(name, _param(optimizers[name])) for name in self.names}

    def _copy(self, name: str, param: Tensor) -> Tensor:
        """A copy of `param`; when fused, in a buffer kept while the shape stays."""
        if not self.fused:
            return param.detach().clone()
        buf = self._buffers.get(name)
        if buf is None or buf.shape != param.shape or buf.device != param.device:
            buf = self._buffers[name] = torch.empty_like(param.detach())
        return buf.copy_(param.detach())

    @torch.no_grad()
    def commit(
        self, optimizers: Mapping[str, Optimizer], snapshot: Mapping[str, Tensor], edges: Optional[Tensor]
    ) -> Optional[Tensor]:
        """Replace each stepped geometric tensor by old + w (stepped - old), in place.

        Args:
            optimizers: name -> optimizer, already stepped.
            snapshot: from `snapshot()` before the step.
            edges: [E, 2] graph over the current N Gaussians; None or empty -> nothing changes.
        Returns:
            [N] weights, or None when nothing was modulated.
        """
        if not self.enabled or edges is None or edges.numel() == 0:
            return None
        if any(_param(optimizers[n]).shape != snapshot[n].shape for n in self.names):
            return None  # Gaussians were added or removed in between: the snapshot is stale.
        # detached views (same memory): plain tensors, so a CUDA graph's warm-up on copies sees the
        # same argument types as the capture (a Parameter would make torch.compile recompile in it)
        tensors = [snapshot[n] for n in self.names] + [_param(optimizers[n]).detach() for n in self.names] + [edges]
        w = self._run(*tensors) if self.side is None else self.side.run(self._run, *tensors)
        self.last_weights = w
        return w

    @torch.no_grad()
    def _commit_rows(self, old_m: Tensor, old_s: Tensor, old_q: Tensor, new_m: Tensor, new_s: Tensor, new_q: Tensor,
                     edges: Tensor) -> Tensor:
        """Weights [N] from the pre-step (old_*) and stepped (new_*) tensors; each new_* becomes
        old + w (new - old) in place. Tensors only, no host sync: compilable."""
        n_hat, source = self._provisional(old_s, old_q, new_s, new_q)
        return self._finish_rows(n_hat, source, kernels.neighbour_sums_torch(source, edges), old_m, old_s, old_q, new_m,
                                 new_s, new_q)

    def _provisional(self, old_s: Tensor, old_q: Tensor, new_s: Tensor, new_q: Tensor) -> Tuple[Tensor, Tensor]:
        """(n_hat [N, 3], the unit normals that form nbar [N, 3]) from the pre-step and stepped tensors."""
        n_hat = provisional_normals(old_q, old_s, new_q - old_q, new_s - old_s)
        return n_hat, F.normalize(n_hat, dim=-1)  # nbar from the neighbours' provisional normals too

    def _finish_rows(self, n_hat: Tensor, source: Tensor, sums: Tensor, old_m: Tensor, old_s: Tensor, old_q: Tensor,
                     new_m: Tensor, new_s: Tensor, new_q: Tensor) -> Tensor:
        """`_commit_rows` after its edge pass: weights from the neighbour sums [N, 3] of `source`."""
        w = modulation_weights(n_hat, mean_from_sums(source, sums))
        for old, new in ((old_m, new_m), (old_s, new_s), (old_q, new_q)):
            new.copy_(_lerp_rows(old, new, w))
        return w

    @torch.no_grad()
    def _commit_rows_kernel(self, old_m: Tensor, old_s: Tensor, old_q: Tensor, new_m: Tensor, new_s: Tensor,
                            new_q: Tensor, edges: Tensor) -> Tensor:
        """`_commit_rows` with the edge pass in `kernels.neighbour_sums`, the node-sized parts around it
        compiled: same results to float rounding."""
        provisional, finish = self.parts
        n_hat, source = provisional(old_s, old_q, new_s, new_q)
        return finish(n_hat, source, kernels.neighbour_sums(source, edges), old_m, old_s, old_q, new_m, new_s, new_q)

    def step(
        self,
        optimizers: Mapping[str, Optimizer],
        edges: Optional[Tensor],
        step_fn: Optional[Callable[[], None]] = None,
    ) -> Optional[Tensor]:
        """Snapshot, step every optimizer (the provisional update), commit the modulated update.

        Args:
            optimizers: name -> optimizer (all of them are stepped, only geometric ones modulated).
            edges: [E, 2] graph (or its `kernels.adjacency` when fused), or None.
            step_fn: performs the real step instead of `opt.step()` for each optimizer (e.g.
                nerfstudio's `Optimizers.optimizer_scaler_step_some(grad_scaler, groups)`).
        Returns:
            [N] weights, or None when disabled / no graph / a geometric tensor had no gradient
            (its optimizer skips it, so there is no provisional update to scale).
        """
        geometric = [_param(optimizers[n]) for n in self.names]
        modulate = (self.enabled and edges is not None and edges.numel() > 0
                    and all(p.grad is not None for p in geometric))
        snap = self.snapshot(optimizers) if modulate else None
        if step_fn is None:
            for opt in optimizers.values():
                opt.step()
        else:
            step_fn()
        return None if snap is None else self.commit(optimizers, snap, edges)
