"""When and how strongly the neighbourhood constraints act (paper: on at 7k, ramp over 15k steps)."""

from __future__ import annotations


def neighbourhood_weight(step: int, start: int, ramp: int, lam_max: float, start_fraction: float = 0.5) -> float:
    """lambda_nbr at `step`: 0 before `start`, then linear from start_fraction * lam_max to lam_max
    over `ramp` steps, then lam_max."""
    if step < start or lam_max <= 0:
        return 0.0
    if ramp <= 0:
        return float(lam_max)
    t = min(1.0, (step - start) / ramp)
    return float(lam_max * (start_fraction + (1.0 - start_fraction) * t))
