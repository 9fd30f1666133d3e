"""The model's step options scaled to a run's length: splatfacto's and the paper's schedules as
overrides of a model config, and the rule a config follows when its run is shorter than the paper's.

The paper's schedules: neighbourhood on at 7k over 15k steps, surface at 15k over 7k, of 30k steps.
The weight of a scheduled loss at a step is `regularization.weights.ramp_weight`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict

STARS_REFINE_EVERY = 250
"""The paper's densification interval (section 4; the graph is updated after each)."""


def short_schedule(iterations: int) -> Dict[str, object]:
    """Splatfacto's 30k-step schedule squeezed into `iterations`.

    Densification keeps splatfacto's rhythm where it can (every 100 steps, at most 20 rounds):
    refining every few steps would double the Gaussians each time and a CPU run would drown.
    """
    if iterations >= 30000:
        return {}
    clamp = lambda v, lo, hi: int(max(lo, min(hi, v)))  # noqa: E731
    return {
        "pipeline.model.warmup_length": clamp(iterations // 15, 10, 500),
        "pipeline.model.refine_every": clamp(iterations // 20, 10, 100),
        "pipeline.model.stop_split_at": iterations // 2,
        "pipeline.model.sh_degree_interval": clamp(iterations // 6, 10, 1000),
        "pipeline.model.resolution_schedule": clamp(iterations // 6, 10, 3000),
        "pipeline.model.stop_screen_size_at": clamp(iterations // 8, 10, 4000),
    }


def neighbourhood_schedule(iterations: int) -> Dict[str, object]:
    """The paper's schedules (neighbourhood on at 7k, ramp over 15k; surface on at 15k, ramp over
    7k; of 30k steps) scaled to `iterations`, and its densification every 250 steps (fewer on
    schedules too short for it, as `short_schedule`), with splatfacto's opacity-reset period in steps."""
    if iterations >= 30000:
        return {}
    at = lambda v: int(iterations * v / 30000)  # noqa: E731
    splat_every = short_schedule(iterations)["pipeline.model.refine_every"]
    every = int(max(10, min(STARS_REFINE_EVERY, iterations // 20)))
    return {
        "pipeline.model.neighbourhood.start": at(7000),
        "pipeline.model.neighbourhood.ramp": max(1, at(15000)),
        "pipeline.model.neighbourhood.rebuild_every": max(10, at(3000)),
        "pipeline.model.surf_start_step": at(15000),
        "pipeline.model.surf_ramp_steps": max(1, at(7000)),
        "pipeline.model.refine_every": every,
        # gsplat resets opacities every reset_alpha_every x refine_every steps: keep splatfacto's period
        "pipeline.model.reset_alpha_every": max(1, round(30 * splat_every / every)),
    }


def two_dgs_schedule(iterations: int) -> Dict[str, object]:
    """2DGS's loss schedule (distortion on at 3k, normal consistency at 7k, of 30k steps) scaled to
    `iterations`."""
    if iterations >= 30000:
        return {}
    return {
        "pipeline.model.dist_start_step": int(iterations * 3000 / 30000),
        "pipeline.model.normal_start_step": int(iterations * 7000 / 30000),
    }


def surfel_schedule(iterations: int) -> Dict[str, object]:
    """`stars-surfels`' schedule: 2DGS's densification rhythm (splatfacto's, `short_schedule`) and loss
    starts (`two_dgs_schedule`), with the paper's neighbourhood and surface starts and ramps
    (`neighbourhood_schedule` without its densification rhythm), scaled to `iterations`."""
    rhythm = ("pipeline.model.refine_every", "pipeline.model.reset_alpha_every")
    nbr = {k: v for k, v in neighbourhood_schedule(iterations).items() if k not in rhythm}
    return {**short_schedule(iterations), **two_dgs_schedule(iterations), **nbr}


PAPER_ITERATIONS = 30000
"""The run length the paper's (and the model defaults') step counts are given for."""


def run_schedule(iterations: int) -> Dict[str, object]:
    """The stars-gs schedule of a run of `iterations` steps, as dotted overrides: splatfacto's
    (`short_schedule`) and the paper's (`neighbourhood_schedule`) step counts scaled to it. Empty
    from 30,000 steps on (the defaults are the paper's). The rule: loss starts, ramps and graph
    rebuilds scale with the run, densification stops at half of it, and densification keeps its
    rhythm in steps (every 250, fewer on short runs; opacity resets every 3,000 steps)."""
    return {**short_schedule(iterations), **neighbourhood_schedule(iterations)}


def _field_default(obj: Any, name: str) -> Any:
    for f in dataclasses.fields(obj):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            return f.default_factory() if f.default_factory is not dataclasses.MISSING else None
    raise AttributeError(f"{type(obj).__name__} has no option {name!r}")


def follow_run_length(model_config: Any, iterations: int, schedule=None) -> Dict[str, object]:
    """Scale the step options of a model config (`pipeline.model.*` of `schedule`, default
    `run_schedule`) that are still at their defaults to a run of `iterations` steps, in place; options
    set to anything else are kept. Returns the options changed (dotted names relative to the model config)."""
    changed: Dict[str, object] = {}
    for key, value in (schedule or run_schedule)(iterations).items():
        *parents, leaf = key[len("pipeline.model."):].split(".")
        obj = model_config
        for name in parents:
            obj = getattr(obj, name)
        current = getattr(obj, leaf)
        if current == _field_default(obj, leaf) and current != value:
            setattr(obj, leaf, value)
            changed[".".join(parents + [leaf])] = value
    return changed


def schedule_line(model_config: Any, iterations: int) -> str:
    """One line of the schedule a stars-gs model config runs for `iterations` steps."""
    c, n = model_config, model_config.neighbourhood
    on = lambda start: "" if start < iterations else " (past the end: never on)"  # noqa: E731
    nbr = "off" if n.mode == "off" else (f"{n.mode} from step {n.start:,}{on(n.start)}, ramp {n.ramp:,}, "
                                          f"rebuild every {n.rebuild_every:,}")
    surf = "off" if c.surface_reg == "none" else (f"from step {c.surf_start_step:,}{on(c.surf_start_step)}, "
                                                  f"ramp {c.surf_ramp_steps:,}")
    return (f"schedule for {iterations:,} steps: neighbourhood {nbr}; surface {surf}; densify every "
            f"{c.refine_every:,} from {c.warmup_length:,} to {c.stop_split_at:,}, opacity reset every "
            f"{c.reset_alpha_every * c.refine_every:,} steps")
