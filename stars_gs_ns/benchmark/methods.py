"""Benchmark methods: the rows of the paper's ablation table plus the baselines.

A method is either one model over the whole scene (`single`: nerfstudio method name or a
stars-gs ablation, trained with `ns-train`), the region pipeline of `stars-gs train`
(`regions`: partition method, refinement, region model) or the exact depth of a generated scene
(`truth`: its true mesh ray cast at the training cameras, no training; the protocol's ceiling).
Names are stable: results are keyed by them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Optional, Tuple



@dataclass(frozen=True)
class Method:
    name: str
    kind: str  # "single" | "regions" | "truth"
    model: str = "stars-gs"
    """nerfstudio method (single) or region model (regions): splatfacto, stars-2dgs, stars-surfels, stars-gs,
    stars-gs-<ablation>."""
    partition: str = "structure"
    refine: bool = True
    description: str = ""
    overrides: Tuple[Tuple[str, object], ...] = ()
    """Dotted config overrides on top of the model (study variants, see :func:`get_method`)."""
    steps: str = "per-region"
    """Region methods: "per-region" (each region trains --region-iterations, default the single
    model's --iterations) or "total" (the regions share the single model's steps: iterations / the
    requested region count, --grid M x N; rows record the total actually trained, `total_steps`)."""
    export: Tuple[Tuple[str, object], ...] = ()
    """How the cell's view archive is rendered from its model, not how the model is trained
    (`+export.median_threshold=0.7`, `+export.depth=ray`): the cell re-exports the model of its
    `base` cell (the same name without these options) instead of training one of its own."""

    def option(self, name: str, default: object = None) -> object:
        """The value a study variant gives model option `name`, else `default`."""
        return dict(self.overrides).get(f"{MODEL_PATH}.{name}", default)

    @property
    def base(self) -> str:
        """The name of the cell whose model this one renders: its name without the export options."""
        return "+".join(p for p in self.name.split("+") if not p.startswith("export."))


METHODS: Dict[str, Method] = {m.name: m for m in (
    Method("gt-depth", "truth", model="", description="the true mesh ray cast at the training cameras (exact depth, "
                                                      "no training): the protocol's ceiling"),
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
    Method("2dgs", "single", model="stars-2dgs", description="2DGS surfels (gsplat), same mesh extraction"),
    Method("surfels", "single", model="stars-surfels", description="2DGS surfels with the neighbourhood graph "
                                                                    "and L_bin: beyond the paper"),
)}

TABLE_ORDER = ("gt-depth", "splatfacto", "2dgs", "no-neighbourhood", "depth-normal", "no-surface", "uniform-surface", "stars-gs",
               "surfels", "grid", "density", "no-refine", "full")


EXPORT_OPTIONS = {"median_threshold": float, "depth": str, "consistent_views": int, "consistency_tol": float}
"""`+export.OPTION=VALUE` of a single-model variant: `stars-gs export views`' --median-threshold
(the transmittance at which the median depth is read) and --depth (median, ray or expected), and
`stars-gs export mesh`'s --consistent-views / --consistency-tol (the multi-view depth check,
`export.consistency`), which need no model: they filter the base cell's archive."""

ARCHIVE_OPTIONS = ("consistent_views", "consistency_tol")
"""Export options that work on a view archive alone (no model, no GPU: the mesh stage makes them)."""


def archive_only(method: Method) -> bool:
    """Whether every export option of `method` works on its base cell's archive alone."""
    return bool(method.export) and all(k in ARCHIVE_OPTIONS for k, _ in method.export)

TRAINER_FIELDS = ("pipeline", "machine", "optimizers", "viewer", "logging")
"""First parts of a variant option that name a path from the trainer config, not from the model."""
MODEL_PATH = "pipeline.model"
"""Where a variant's model options sit in the trainer config (its keys, hence its cells' keys)."""


def _option_value(text: str) -> object:
    """A command-line value as the config field would take it: int, float, bool or string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def get_method(name: str) -> Method:
    """A method of the table, or a study variant `BASE+OPTION=VALUE[+...]` of a single-model method:
    OPTION is a model option (`stars-gs+neighbourhood.lambda_max=0.1+refine_every=100`, a Gaussian budget
    `stars-gs+max_gaussians=4000`) or a dotted config path. A region method takes `+steps=total`
    (equal total steps with the single model) or `+steps=per-region` (the default)."""
    base, *options = name.split("+")
    if base not in METHODS:
        raise ValueError(f"unknown benchmark method {base!r}; choose from {', '.join(TABLE_ORDER)}")
    method = METHODS[base]
    if not options:
        return method
    if method.kind == "truth":
        raise ValueError(f"method {name!r}: {base} takes no options (it is the exact depth, nothing is trained)")
    if method.kind != "single":
        if len(options) != 1 or options[0] not in ("steps=total", "steps=per-region"):
            raise ValueError(f"method {name!r}: a region method takes one option, steps=total (the single model's "
                             f"steps shared by the regions) or steps=per-region, e.g. {base}+steps=total")
        steps = options[0].partition("=")[2]
        return replace(method, name=name, steps=steps, description=f"{method.description}, {steps} steps")
    overrides, export = [], []
    for opt in options:
        key, eq, value = opt.partition("=")
        if not eq or not key:
            raise ValueError(f"method {name!r}: write each option as OPTION=VALUE, e.g. stars-gs+nbr_lambda_max=0.1")
        if key.startswith("export."):
            export.append(_export_option(name, key[len("export."):], value))
            if method.model in ("stars-2dgs", "stars-surfels") and dict(export).get("median_threshold", 0.5) != 0.5:
                raise ValueError(f"method {name!r}: 2DGS models read their depth at the T = 0.5 crossing only; "
                                 "export.median_threshold is for 3DGS models (splatfacto, stars-gs)")
            continue
        # a model option (`nbr_lambda_max`, `neighbourhood.lambda_max`) or a path from the trainer's top
        key = key if key.split(".")[0] in TRAINER_FIELDS else f"{MODEL_PATH}.{key}"
        overrides.append((key, _option_value(value)))
    _check_model_options(name, method.model, overrides)
    return replace(method, name=name, overrides=tuple(overrides), export=tuple(export),
                   description=f"{method.description}, {', '.join(options)}")


def _check_model_options(name: str, model: str, overrides) -> None:
    """Apply a variant's model options to its model's default config, so that a wrong name, type or
    value (a budget of 0) is one line before anything trains."""
    from stars_gs_ns.training.launch import model_config_of, with_options

    options = {k[len(MODEL_PATH) + 1:]: v for k, v in overrides if k.startswith(MODEL_PATH + ".")}
    if not options:
        return
    try:
        with_options(model_config_of(model), options)
    except (AttributeError, ValueError, TypeError) as err:
        raise ValueError(f"method {name!r}: {err}") from None


def _export_option(name: str, key: str, value: str) -> Tuple[str, object]:
    """One `+export.KEY=VALUE` option of method `name`, checked before anything is trained."""
    from stars_gs_ns.render import check_median_threshold

    if key not in EXPORT_OPTIONS:
        raise ValueError(f"method {name!r}: unknown export option {key!r}; choose from "
                         f"{', '.join('export.' + k for k in EXPORT_OPTIONS)}")
    if key == "depth":
        if value not in ("median", "ray", "expected"):
            raise ValueError(f"method {name!r}: export.depth={value}: choose median, ray or expected")
        return key, value
    if key in ARCHIVE_OPTIONS:
        from stars_gs_ns.export.consistency import check_consistency

        try:
            number = EXPORT_OPTIONS[key](value)
        except ValueError:
            raise ValueError(f"method {name!r}: export.{key}={value} is not a{'n integer' if key == 'consistent_views' else ' number'}") from None
        try:
            check_consistency(number if key == "consistent_views" else 2, number if key == "consistency_tol" else 0.01, 8)
        except ValueError as err:
            raise ValueError(f"method {name!r}: export.{key}: {err}") from None
        return key, number
    try:
        threshold = float(value)
    except ValueError:
        raise ValueError(f"method {name!r}: export.median_threshold={value} is not a number") from None
    check_median_threshold(threshold, f"method {name!r}: export.median_threshold")
    return key, threshold


def parse_methods(text: Optional[str]):
    names = [n.strip() for n in (text or ",".join(TABLE_ORDER)).split(",") if n.strip()]
    return [get_method(n) for n in names]
