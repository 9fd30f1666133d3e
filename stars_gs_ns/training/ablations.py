"""Named ablations of stars-gs (the paper's Table 7 rows that are model switches).

Each ablation is a typed function from a stars-gs model config to the ablated one
(`dataclasses.replace`, so the config checks its own options); method names are `stars-gs` (full)
and `stars-gs-<ablation>`. Partition and boundary-refinement ablations belong to region training
(`stars-gs train`), not to a single model.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Dict

from stars_gs_ns.model.base import StarsBaseModelConfig

Ablation = Callable[[StarsBaseModelConfig], StarsBaseModelConfig]


def _without_neighbourhood(m: StarsBaseModelConfig) -> StarsBaseModelConfig:
    # no graph, no modulation, and splatfacto's random rotations at init
    return replace(m, neighbourhood=replace(m.neighbourhood, mode="off"), align_init_to_normals=False)


ABLATIONS: Dict[str, Ablation] = {
    "no-neighbourhood": _without_neighbourhood,
    # the graph and modulation, but random rotations at init (isolates the normal-aligned init)
    "random-init": lambda m: replace(m, align_init_to_normals=False),
    # the graph replaced by 2DGS/PGSR-style rendered depth-normal consistency
    "depth-normal": lambda m: replace(m, neighbourhood=replace(m.neighbourhood, mode="depth-normal")),
    # the surface regularization off / with uniform weights
    "no-surface": lambda m: replace(m, surface_reg="none"),
    "uniform-surface": lambda m: replace(m, surface_reg="uniform"),
    # vanilla 3DGS's densification in place of splatfacto's defaults: cull alpha 0.005 (splatfacto 0.1),
    # the plain view-space gradient over 0.0002 (splatfacto: its absolute value over 0.0008), full
    # resolution from the first step (no warm-up)
    "vanilla": lambda m: replace(m, cull_alpha_thresh=0.005, densify_grad_thresh=0.0002, use_absgrad=False,
                                 num_downscales=0),
    # splatfacto with the seed features: the neighbourhood organization and the surface terms both off
    "skeleton": lambda m: replace(_without_neighbourhood(m), surface_reg="none"),
}

METHODS = ("splatfacto", "stars-gs", *(f"stars-gs-{name}" for name in ABLATIONS))


def ablation(method: str) -> Ablation:
    """The model-config function of a stars-gs method name ('stars-gs': unchanged, or 'stars-gs-<ablation>')."""
    if method == "stars-gs":
        return lambda m: m
    name = method[len("stars-gs-"):] if method.startswith("stars-gs-") else None
    if name not in ABLATIONS:
        # only the stars-gs model takes these: splatfacto (in METHODS) is nerfstudio's own model
        names = ", ".join(m for m in METHODS if m != "splatfacto")
        hint = (" (splatfacto is nerfstudio's own model, trained by `stars-gs demo` and `stars-gs benchmark`; "
                "stars-gs-skeleton is the stars-gs model with its features off)" if method == "splatfacto" else "")
        raise ValueError(f"unknown method {method!r}; choose from {names}{hint}")
    return ABLATIONS[name]
