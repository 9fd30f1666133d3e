"""Benchmark methods: the rows of the paper's ablation table plus the baselines.

A method is either one model over the whole scene (`single`: nerfstudio method name or a
stars-gs ablation, trained with `ns-train`) or the region pipeline of `stars-gs train`
(`regions`: partition method, refinement, region model). Names are stable: results are keyed by them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional


@dataclass(frozen=True)
class Method:
    name: str
    kind: str  # "single" | "regions"
    model: str = "stars-gs"
    """nerfstudio method (single) or region model (regions): splatfacto, stars-gs, stars-gs-<ablation>."""
    partition: str = "structure"
    refine: bool = True
    description: str = ""


METHODS: Dict[str, Method] = {m.name: m for m in (
    Method("full", "regions", description="structure-aware partition, D + E, boundary refinement"),
    Method("grid", "regions", partition="grid", description="camera-grid partition (VastGaussian-like)"),
    Method("density", "regions", partition="density", description="kd density partition (BlockGaussian-like)"),
    Method("no-refine", "regions", refine=False, description="no boundary refinement"),
    # Model-component ablations train one model over the whole scene: compared with `stars-gs`, they
    # isolate the component from the partition, at a quarter of a region method's cost.
    Method("no-neighbourhood", "single", model="stars-gs-no-neighbourhood", description="stars-gs without neighbourhood constraints"),
    Method("depth-normal", "single", model="stars-gs-depth-normal", description="stars-gs, depth & normal instead of the graph"),
    Method("no-surface", "single", model="stars-gs-no-surface", description="stars-gs without surface regularization"),
    Method("uniform-surface", "single", model="stars-gs-uniform-surface", description="stars-gs, uniform regularization"),
    Method("stars-gs", "single", description="one stars-gs model over the whole scene"),
    Method("splatfacto", "single", model="splatfacto", description="nerfstudio splatfacto, same mesh extraction"),
)}

TABLE_ORDER = ("splatfacto", "no-neighbourhood", "depth-normal", "no-surface", "uniform-surface", "stars-gs",
               "grid", "density", "no-refine", "full")


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown benchmark method {name!r}; choose from {', '.join(TABLE_ORDER)}")
    return METHODS[name]


def parse_methods(text: Optional[str]):
    names = [n.strip() for n in (text or ",".join(TABLE_ORDER)).split(",") if n.strip()]
    return [get_method(n) for n in names]
