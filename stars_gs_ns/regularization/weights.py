"""When and how strongly a loss term acts: the weight of a scheduled loss at a step.

The neighbourhood strategy and the models both weight their terms with these, so they live below
both of them.
"""

from __future__ import annotations


def ramp_weight(step: int, start: int, ramp: int, lam_max: float, start_fraction: float = 0.5) -> float:
    """lambda at `step`: 0 before `start`, then linear from start_fraction * lam_max to lam_max
    over `ramp` steps, then lam_max."""
    if step < start or lam_max <= 0:
        return 0.0
    if ramp <= 0:
        return float(lam_max)
    t = min(1.0, (step - start) / ramp)
    return float(lam_max * (start_fraction + (1.0 - start_fraction) * t))


def start_weight(step: int, start: int, lam: float) -> float:
    """lam after `start` steps (strictly after, as gsplat's trainer), else 0."""
    return lam if step > start else 0.0
