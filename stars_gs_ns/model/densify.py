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


def make_strategy(cfg, num_train_data: int, key_for_gradient: str) -> DefaultStrategy:
    """Splatfacto's DefaultStrategy from a model config (its densification and reset schedule)."""
    return DefaultStrategy(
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
