"""When and how strongly a scheduled loss acts (paper: neighbourhood on at 7k over 15k steps, surface at 15k over 7k)."""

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
