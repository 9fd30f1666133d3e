"""The model's one strategy: gsplat's DefaultStrategy, with the neighbourhood graph, the structure
attributes and the Gaussian budget kept in step with its densification.

`StarsStrategy` is what the model calls at each stage of a training step (docs/layout.md, "One
training step"): gsplat's `step_pre_backward` / `step_post_backward` as they are, and the
neighbourhood's `step_begin`, `loss`, `metrics` and `optimizer_step` around them
(`neighbourhood.strategy.NeighbourhoodStrategy`, which holds the graph).

Parents. gsplat's ops (`duplicate`, `split`, `remove`) apply their masks to every tensor of the
strategy state as they do to the parameters' rows. On a refine step the state carries one more
tensor, the row indices before the step (`PARENT`), so afterwards it holds each row's parent row:
the graph and the structure attributes (planarity, curvature: no optimizer, so they sit out the
ops) follow it. The budget prune runs while it is still carried.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, Mapping, Optional, Sequence, Tuple

import torch
from gsplat.strategy import DefaultStrategy
from gsplat.strategy import ops as strategy_ops
from torch.nn import Parameter

from stars_gs_ns.model import budget
from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig, NeighbourhoodStrategy

PARENT = "parent"
"""The strategy state's entry that holds each row's row before the step, during a refine step."""


@dataclass
class SteadyStrategy(DefaultStrategy):
    """gsplat's DefaultStrategy whose per-step statistics never wait on the GPU (with `steady`).

    gsplat gathers the visible Gaussians with `torch.where(radii > 0)` (a host sync every step, to
    size the result); this update runs over all Gaussians and masks instead. With one camera per
    step (as nerfstudio trains) the statistics are bit-identical: the same norms are added to the
    same rows, the other rows get exact zeros.
    """

    steady: bool = True
    """False: gsplat's own statistics update (the reference)."""

    def _update_state(self, params, state, info, packed: bool = False):
        if packed or not self.steady:  # packed renders carry their ids already: gsplat's own update
            return super()._update_state(params, state, info, packed=packed)
        raw = info[self.key_for_gradient]
        grads = (raw.absgrad if self.absgrad else raw.grad).clone()  # [C, N, 2]
        grads[..., 0] *= info["width"] / 2.0 * info["n_cameras"]
        grads[..., 1] *= info["height"] / 2.0 * info["n_cameras"]
        n = len(list(params.values())[0])
        for key in ("grad2d", "count") + (("radii",) if self.refine_scale2d_stop_iter > 0 else ()):
            if state[key] is None:
                state[key] = torch.zeros(n, device=grads.device)
        radii = info["radii"]
        radii = radii.reshape(radii.shape[0], radii.shape[1], -1).amax(-1)  # [C, N]
        seen = radii > 0.0
        zero = grads.new_zeros(())
        state["grad2d"] += torch.where(seen, grads.norm(dim=-1), zero).sum(0)
        state["count"] += seen.sum(0, dtype=torch.float32)
        if self.refine_scale2d_stop_iter > 0:
            size = radii / float(max(info["width"], info["height"]))
            state["radii"] = torch.where(seen, torch.maximum(state["radii"], size), state["radii"]).amax(0)


def _no_neighbourhood() -> NeighbourhoodStrategy:
    return NeighbourhoodConfig(mode="off").setup(accel="eager")


@dataclass
class StarsStrategy(SteadyStrategy):
    """gsplat's densification (its decisions unchanged) with the neighbourhood's step around it, the
    structure attributes following their parents and the budget after each refine step."""

    max_gaussians: Optional[int] = None
    """The Gaussian budget (`enforce_budget`); None: none."""
    structure: Tuple[str, ...] = ()
    """Entries of `params` [N, 1] without an optimizer that follow their parent rows."""
    neighbourhood: NeighbourhoodStrategy = field(default_factory=_no_neighbourhood, repr=False, compare=False)

    # ---------------------------------------------------------------- the neighbourhood's stages
    def step_begin(self, params: Mapping[str, torch.Tensor], step: int, training: bool = True) -> None:
        """Before the render (`NeighbourhoodStrategy.step_begin`)."""
        self.neighbourhood.step_begin(params, step, training)

    def needs_geometry(self, step: int) -> bool:
        return self.neighbourhood.needs_geometry(step)

    def loss(self, params, step: int, outputs, K=None) -> Dict[str, torch.Tensor]:
        return self.neighbourhood.loss(params, step, outputs, K)

    def metrics(self, params, step: int) -> Dict[str, torch.Tensor]:
        return self.neighbourhood.metrics(params, step)

    def optimizer_step(self, optimizers: Mapping[str, torch.optim.Optimizer], step: int,
                       step_fn: Optional[Callable[[], None]] = None) -> Optional[torch.Tensor]:
        """The optimizers' step (`step_fn`) with the update modulation around it."""
        return self.neighbourhood.optimizer_step(optimizers, step, step_fn)

    # ---------------------------------------------------------------- densification
    def step_post_backward(self, params, optimizers, state, step, info, packed: bool = False
                           ) -> Optional[torch.Tensor]:
        """gsplat's step_post_backward, then the budget, the structure attributes and the graph
        following the parent rows. Returns each new row's parent row [N_new] at a step that refines
        (`refines_at`), else None (only statistics were accumulated)."""
        if not refines_at(self, step):
            super().step_post_backward(params, optimizers, state, step, info, packed=packed)
            self.neighbourhood.step_end()
            return None
        self.neighbourhood.step_end()  # densification resizes what side-stream work reads
        n_old = params["means"].shape[0]
        kept = {name: params.pop(name) for name in self.structure}
        state[PARENT] = torch.arange(n_old, device=params["means"].device)
        try:
            super().step_post_backward(params, optimizers, state, step, info, packed=packed)
            enforce_budget(params, optimizers, state, self.max_gaussians, step, self.verbose)
        finally:
            parent = state.pop(PARENT)
            for name, value in kept.items():
                params[name] = Parameter(value.detach()[parent], requires_grad=False)
        self.neighbourhood.after_densify(params, parent, n_old, self.structure)
        return parent


def make_strategy(cfg, num_train_data: int, key_for_gradient: str, steady: bool = False,
                  neighbourhood: Optional[NeighbourhoodStrategy] = None,
                  structure: Sequence[str] = ()) -> StarsStrategy:
    """The model's strategy from its config: splatfacto's DefaultStrategy options (its densification
    and reset schedule), the budget, and the model's `neighbourhood` and `structure` attributes;
    `steady`: the sync-free statistics (:class:`SteadyStrategy`, the same values)."""
    return StarsStrategy(
        prune_opa=cfg.cull_alpha_thresh,
        grow_grad2d=cfg.densify_grad_thresh,
        grow_scale3d=cfg.densify_size_thresh,
        grow_scale2d=cfg.split_screen_size,
        prune_scale3d=cfg.cull_scale_thresh,
        prune_scale2d=cfg.cull_screen_size,
        refine_scale2d_stop_iter=cfg.stop_screen_size_at,
        refine_start_iter=cfg.warmup_length,
        refine_stop_iter=cfg.stop_split_at,
        reset_every=cfg.reset_alpha_every * cfg.refine_every,
        refine_every=cfg.refine_every,
        pause_refine_after_reset=num_train_data + cfg.refine_every,
        absgrad=cfg.use_absgrad,
        revised_opacity=False,
        verbose=True,
        key_for_gradient=key_for_gradient,
        steady=steady,
        max_gaussians=cfg.max_gaussians,
        structure=tuple(structure),
        neighbourhood=_no_neighbourhood() if neighbourhood is None else neighbourhood,
    )


def refines_at(strategy: DefaultStrategy, step: int) -> bool:
    """Whether DefaultStrategy.step_post_backward may add, remove or reorder Gaussians at `step`
    (its own condition in gsplat 1.4.0); at other steps it only accumulates statistics."""
    s = strategy
    return (s.refine_start_iter < step < s.refine_stop_iter and step % s.refine_every == 0
            and step % s.reset_every >= s.pause_refine_after_reset)


@torch.no_grad()
def enforce_budget(params: torch.nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer], state: dict,
                   max_gaussians: Optional[int], step: int = 0, verbose: bool = False) -> int:
    """Prune the lowest-opacity Gaussians down to `max_gaussians` (`budget.budget_prune_mask`)
    through gsplat's `ops.remove`, which slices the parameters, their Adam moments and the
    strategy's running statistics `state` alike. Every entry of `params` needs an optimizer in
    `optimizers`. Returns the number removed (0: under the budget, or none set). `max_gaussians`
    is the model config's, checked there."""
    n = params["means"].shape[0]
    if max_gaussians is None or n <= max_gaussians:
        return 0
    remove = budget.budget_prune_mask(params["opacities"], max_gaussians)
    strategy_ops.remove(params, optimizers, state, remove)
    if verbose:
        print(f"Step {step}: {n - max_gaussians} GSs pruned to the budget. Now having {max_gaussians} GSs.")
    return n - max_gaussians
