"""Named ablations of stars-gs (the paper's Table 7 rows that are model switches).

Each entry is a set of dotted config overrides on top of the `stars-gs` method; method names are
`stars-gs` (full) and `stars-gs-<ablation>`. Partition and boundary-refinement ablations belong to
region training (`stars-gs train`), not to a single model.
"""

from __future__ import annotations

from typing import Dict

ABLATIONS: Dict[str, Dict[str, object]] = {
    # the neighbourhood organization off: random rotations at init, no graph, no modulation
    "no-neighbourhood": {"pipeline.model.neighbourhood.mode": "off", "pipeline.model.align_init_to_normals": False},
    # the graph and modulation, but random rotations at init (isolates the normal-aligned init)
    "random-init": {"pipeline.model.align_init_to_normals": False},
    # the graph replaced by 2DGS/PGSR-style rendered depth-normal consistency
    "depth-normal": {"pipeline.model.neighbourhood.mode": "depth-normal"},
    # the surface regularization off / with uniform weights
    "no-surface": {"pipeline.model.surface_reg": "none"},
    "uniform-surface": {"pipeline.model.surface_reg": "uniform"},
    # vanilla 3DGS's densification in place of splatfacto's defaults: cull alpha 0.005 (splatfacto 0.1),
    # the plain view-space gradient over 0.0002 (splatfacto: its absolute value over 0.0008), full
    # resolution from the first step (no warm-up)
    "vanilla": {"pipeline.model.cull_alpha_thresh": 0.005, "pipeline.model.densify_grad_thresh": 0.0002,
                "pipeline.model.use_absgrad": False, "pipeline.model.num_downscales": 0},
    # splatfacto with the seed features: the neighbourhood organization and the surface terms both off
    "skeleton": {"pipeline.model.neighbourhood.mode": "off", "pipeline.model.align_init_to_normals": False,
                 "pipeline.model.surface_reg": "none"},
}

METHODS = ("splatfacto", "stars-gs", *(f"stars-gs-{name}" for name in ABLATIONS))


def method_overrides(method: str) -> Dict[str, object]:
    """Config overrides of a stars-gs method name ('stars-gs' or 'stars-gs-<ablation>')."""
    if method == "stars-gs":
        return {}
    name = method[len("stars-gs-"):] if method.startswith("stars-gs-") else None
    if name not in ABLATIONS:
        # only the stars-gs model takes these overrides: splatfacto (in METHODS) is nerfstudio's own model
        names = ", ".join(m for m in METHODS if m != "splatfacto")
        hint = (" (splatfacto is nerfstudio's own model, trained by `stars-gs demo` and `stars-gs benchmark`; "
                "stars-gs-skeleton is the stars-gs model with its features off)" if method == "splatfacto" else "")
        raise ValueError(f"unknown method {method!r}; choose from {names}{hint}")
    return dict(ABLATIONS[name])
