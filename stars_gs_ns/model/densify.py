"""Densification through gsplat's DefaultStrategy that tracks every Gaussian's parent row and holds
the Gaussian budget.

gsplat grows, splits and prunes `params` through their optimizers; the structure attributes
(planarity, curvature) have none, so they sit out the strategy call and follow their parent rows
afterwards. The parent of each row comes from a temporary column of row indices carried through
the call like any other attribute (float64: exact to 2^53); the budget prune runs while it is still
carried, so survivors keep their parents.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch
from gsplat.strategy import DefaultStrategy
from gsplat.strategy import ops as strategy_ops
from torch.nn import Parameter

from stars_gs_ns.model import budget


class SteadyStrategy(DefaultStrategy):
    """gsplat's DefaultStrategy whose per-step statistics never wait on the GPU.

    gsplat gathers the visible Gaussians with `torch.where(radii > 0)` (a host sync every step, to
    size the result); this update runs over all Gaussians and masks instead. With one camera per
    step (as nerfstudio trains) the statistics are bit-identical: the same norms are added to the
    same rows, the other rows get exact zeros.
    """

    def _update_state(self, params, state, info, packed: bool = False):
        if packed:  # packed renders carry their ids already: gsplat's own update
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


def make_strategy(cfg, num_train_data: int, key_for_gradient: str, steady: bool = False) -> DefaultStrategy:
    """Splatfacto's DefaultStrategy from a model config (its densification and reset schedule);
    `steady`: its sync-free form (:class:`SteadyStrategy`, the same statistics)."""
    return (SteadyStrategy if steady else DefaultStrategy)(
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
    `optimizers`. Returns the number removed (0: under the budget, or none set)."""
    budget.check_max_gaussians(max_gaussians)
    n = params["means"].shape[0]
    if max_gaussians is None or n <= max_gaussians:
        return 0
    remove = budget.budget_prune_mask(params["opacities"], max_gaussians)
    strategy_ops.remove(params, optimizers, state, remove)
    if verbose:
        print(f"Step {step}: {n - max_gaussians} GSs pruned to the budget. Now having {max_gaussians} GSs.")
    return n - max_gaussians


def densify(strategy: DefaultStrategy, state: dict, params: torch.nn.ParameterDict,
            optimizers: Dict[str, torch.optim.Optimizer], step: int, info: dict, structure: Sequence[str],
            max_gaussians: Optional[int] = None) -> Optional[torch.Tensor]:
    """gsplat's step_post_backward, then the budget, with `structure` entries of `params` [N, 1]
    (no optimizer) following their parent rows. Returns each new row's parent row [N_new] at a
    step that refines (`refines_at`), else None (only statistics were accumulated)."""
    kept = {k: params.pop(k) for k in structure}
    parent = None
    try:
        if not refines_at(strategy, step):
            strategy.step_post_backward(params=params, optimizers=optimizers, state=state, step=step, info=info,
                                        packed=False)
            return None
        n_old = params["means"].shape[0]
        ids = Parameter(torch.arange(n_old, device=params["means"].device, dtype=torch.float64)[:, None],
                        requires_grad=False)
        params["parent_id"] = ids
        with_ids = dict(optimizers, parent_id=torch.optim.Adam([ids], lr=0.0))
        try:
            strategy.step_post_backward(params=params, optimizers=with_ids, state=state, step=step, info=info,
                                        packed=False)
            enforce_budget(params, with_ids, state, max_gaussians, step, strategy.verbose)
        finally:
            parent = params.pop("parent_id").detach()[:, 0].round().long()
        return parent
    finally:
        for name, value in kept.items():
            params[name] = value if parent is None else Parameter(value.detach()[parent], requires_grad=False)
