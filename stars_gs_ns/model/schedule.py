"""The model's step options scaled to a run's length: splatfacto's and the paper's schedules as
typed functions from a model config to a model config, and the rule a config follows when its run
is shorter than the paper's.

The paper's schedules: neighbourhood on at 7k over 15k steps, surface at 15k over 7k, of 30k steps.
The weight of a scheduled loss at a step is `regularization.weights.ramp_weight`. Each schedule
returns its input unchanged from 30,000 steps on (the defaults are the paper's), else a copy made
with `dataclasses.replace`, so the config's own `__post_init__` checks the result.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, TypeVar

C = TypeVar("C")
Schedule = Callable[[C, int], C]
"""A schedule: (model config, run length in steps) -> the model config for that run."""

STARS_REFINE_EVERY = 250
"""The paper's densification interval (section 4; the graph is updated after each)."""

PAPER_ITERATIONS = 30000
"""The run length the paper's (and the model defaults') step counts are given for."""


def _clamp(v: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, v)))


def _splat_every(iterations: int) -> int:
    """Splatfacto's densification interval squeezed into `iterations` (every 100, at most 20 rounds)."""
    return _clamp(iterations // 20, 10, 100)


def short_schedule(model: C, iterations: int) -> C:
    """Splatfacto's 30k-step schedule squeezed into `iterations`.

    Densification keeps splatfacto's rhythm where it can (every 100 steps, at most 20 rounds):
    refining every few steps would double the Gaussians each time and a CPU run would drown.
    """
    if iterations >= PAPER_ITERATIONS:
        return model
    return dataclasses.replace(
        model,
        warmup_length=_clamp(iterations // 15, 10, 500),
        refine_every=_splat_every(iterations),
        stop_split_at=iterations // 2,
        sh_degree_interval=_clamp(iterations // 6, 10, 1000),
        resolution_schedule=_clamp(iterations // 6, 10, 3000),
        stop_screen_size_at=_clamp(iterations // 8, 10, 4000),
    )


def neighbourhood_schedule(model: C, iterations: int, rhythm: bool = True) -> C:
    """The paper's schedules (neighbourhood on at 7k, ramp over 15k; surface on at 15k, ramp over
    7k; of 30k steps) scaled to `iterations`, and (with `rhythm`) its densification every 250 steps
    (fewer on schedules too short for it, as `short_schedule`), with splatfacto's opacity-reset
    period in steps."""
    if iterations >= PAPER_ITERATIONS:
        return model
    at = lambda v: int(iterations * v / PAPER_ITERATIONS)  # noqa: E731
    nbr = dataclasses.replace(model.neighbourhood, start=at(7000), ramp=max(1, at(15000)),
                              rebuild_every=max(10, at(3000)))
    options: Dict[str, Any] = dict(neighbourhood=nbr, surf_start_step=at(15000), surf_ramp_steps=max(1, at(7000)))
    if rhythm:
        every = _clamp(iterations // 20, 10, STARS_REFINE_EVERY)
        # gsplat resets opacities every reset_alpha_every x refine_every steps: keep splatfacto's period
        options.update(refine_every=every, reset_alpha_every=max(1, round(30 * _splat_every(iterations) / every)))
    return dataclasses.replace(model, **options)


def two_dgs_schedule(model: C, iterations: int) -> C:
    """2DGS's loss schedule (distortion on at 3k, normal consistency at 7k, of 30k steps) scaled to
    `iterations`."""
    if iterations >= PAPER_ITERATIONS:
        return model
    return dataclasses.replace(model, dist_start_step=int(iterations * 3000 / PAPER_ITERATIONS),
                               normal_start_step=int(iterations * 7000 / PAPER_ITERATIONS))


def surfel_schedule(model: C, iterations: int) -> C:
    """`stars-surfels`' schedule: 2DGS's densification rhythm (splatfacto's, `short_schedule`) and loss
    starts (`two_dgs_schedule`), with the paper's neighbourhood and surface starts and ramps
    (`neighbourhood_schedule` without its densification rhythm), scaled to `iterations`."""
    model = two_dgs_schedule(short_schedule(model, iterations), iterations)
    return neighbourhood_schedule(model, iterations, rhythm=False)


def run_schedule(model: C, iterations: int) -> C:
    """The stars-gs schedule of a run of `iterations` steps: splatfacto's (`short_schedule`) and the
    paper's (`neighbourhood_schedule`) step counts scaled to it. Unchanged from 30,000 steps on (the
    defaults are the paper's). The rule: loss starts, ramps and graph rebuilds scale with the run,
    densification stops at half of it, and densification keeps its rhythm in steps (every 250, fewer
    on short runs; opacity resets every 3,000 steps)."""
    return neighbourhood_schedule(short_schedule(model, iterations), iterations)


def _field_default(obj: Any, name: str) -> Any:
    for f in dataclasses.fields(obj):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            return f.default_factory() if f.default_factory is not dataclasses.MISSING else None
    raise AttributeError(f"{type(obj).__name__} has no option {name!r}")


def _differences(live: Any, want: Any, prefix: str = ""):
    """(owner, field, dotted name, wanted value) for every leaf where `want` differs from `live`."""
    for f in dataclasses.fields(live):
        cur, new = getattr(live, f.name), getattr(want, f.name)
        if cur is new:
            continue
        if dataclasses.is_dataclass(cur) and not isinstance(cur, type):
            yield from _differences(cur, new, f"{prefix}{f.name}.")
        elif cur != new:
            yield live, f.name, prefix + f.name, new


def follow_run_length(model_config: Any, iterations: int, schedule: Schedule = run_schedule) -> Dict[str, object]:
    """Scale the step options of the live model config of a run (the one its trainer saves) that are
    still at their defaults to a run of `iterations` steps, in place; options set to anything else
    are kept. Returns the options changed (dotted names relative to the model config)."""
    changed: Dict[str, object] = {}
    for owner, name, dotted, value in list(_differences(model_config, schedule(model_config, iterations))):
        if getattr(owner, name) == _field_default(owner, name):
            setattr(owner, name, value)
            changed[dotted] = value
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
