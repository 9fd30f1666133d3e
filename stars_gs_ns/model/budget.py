"""Gaussian budget (`max_gaussians`): which rows to drop so that a model holds at most N Gaussians.

Pure functions; the model (`StarsBaseModel.step_post_backward`, `populate_modules`) applies them.

Rule: the lowest opacities go first. Opacities are compared as logits (the stored parameter):
the order is the sigmoid's, without the ties that float32 saturation of sigmoid would add near 0
and 1. Equal opacities (duplicates of one parent, or the seed points, which all start at 0.1) are
broken by a fixed order of the rows, `tie_order`: by default the later row goes first, which
undoes gsplat's newest children (appended at the end) before older Gaussians.

Seed points over the budget all have the same opacity, so the tie order alone picks which survive:
`seed_keep_rows` keeps a seeded random subset. A random subset keeps the SfM points' density,
which is high where the images are textured, i.e. where detail needs Gaussians; a spatially
uniform subset (voxel or farthest-point sampling) would move budget to sparse, flat areas and
cost a spatial pass per cut. The private generator makes the subset the same on every run and
leaves the global RNG (rotations, split offsets) untouched.
"""

from __future__ import annotations

from typing import Optional

import torch

SEED_SUBSET_SEED = 0
"""Seed of the random subset kept when the seed points exceed the budget."""


def check_max_gaussians(value) -> None:
    """Raise a one-line ValueError unless `value` is None (no budget) or an int >= 1: the check of the
    model configs' `max_gaussians` (`StarsBaseModelConfig.check`) and of the commands' --max-gaussians
    before any work; the functions below take a checked value."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_gaussians {value!r}: must be an integer >= 1 (the most Gaussians the model may "
                         "hold), e.g. --pipeline.model.max-gaussians 500000; leave it unset for no budget")


def budget_prune_mask(opacities: torch.Tensor, max_gaussians: int,
                      tie_order: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Rows to remove so that at most `max_gaussians` remain, lowest opacity first.

    Args:
        opacities: [N] or [N, 1] opacities (logits or post-sigmoid: only their order matters).
        max_gaussians: the budget, >= 1.
        tie_order: optional [N] permutation of the rows: among equal opacities, rows earlier in
            it are removed first. Default: descending row index (the last row goes first).

    Returns:
        [N] bool, True = remove; exactly max(0, N - max_gaussians) True, on the opacities' device.
    """
    values = opacities.detach().reshape(opacities.shape[0])
    n = values.shape[0]
    remove = torch.zeros(n, dtype=torch.bool, device=values.device)
    excess = n - max_gaussians
    if excess <= 0:
        return remove
    if tie_order is None:
        tie_order = torch.arange(n - 1, -1, -1, device=values.device)
    tie_order = tie_order.to(values.device)
    # stable sort of the rows in tie order by opacity: ascending opacity, ties in tie order
    order = tie_order[torch.sort(values[tie_order], stable=True).indices]
    remove[order[:excess]] = True
    return remove


def seed_keep_rows(n: int, max_gaussians: Optional[int]) -> Optional[torch.Tensor]:
    """Sorted [max_gaussians] int64 indices of the seed points kept under the budget (a random
    subset drawn with `SEED_SUBSET_SEED`), or None when all `n` fit (or no budget)."""
    if max_gaussians is None or n <= max_gaussians:
        return None
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(SEED_SUBSET_SEED))
    # equal opacities: the tie order alone decides; the same rule as the refine-time prune
    remove = budget_prune_mask(torch.zeros(n), max_gaussians, tie_order=perm)
    return torch.nonzero(~remove).squeeze(-1)
