"""Run nerfstudio training and export in-process (used by `stars-gs demo` and benchmarks)."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Union

import torch

from method_configs.stars_2dgs import stars_2dgs_trainer_config, stars_surfels_trainer_config
from method_configs.stars_gs import stars_gs_trainer_config
from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
from stars_gs_ns.model.base import StarsBaseModelConfig
from stars_gs_ns.model.budget import check_max_gaussians
from stars_gs_ns.model.schedule import neighbourhood_schedule, short_schedule, surfel_schedule, two_dgs_schedule
from stars_gs_ns.training.ablations import method_overrides
from stars_gs_ns.utils.legacy_options import legacy_option


def set_dotted(config: Any, key: str, value: Any) -> None:
    """Set `a.b.c` on nested dataclasses, as ns-train's `--a.b.c` flags do (dashes allowed). The
    model's flat names from before the neighbourhood had its own config (`nbr_k`, `neighbourhood`
    given a mode) still land on the nested options, as their flags do; a removed speed switch raises."""
    *parents, leaf = key.replace("-", "_").split(".")
    obj = config
    for name in parents:
        obj = getattr(obj, name)
    if isinstance(obj, StarsBaseModelConfig) and (not hasattr(obj, leaf) or (leaf == "neighbourhood"
                                                                               and isinstance(value, str))):
        new = legacy_option(leaf)
        if new is not None:
            return set_dotted(obj, new, value)
    if not hasattr(obj, leaf):
        raise AttributeError(f"{type(obj).__name__} has no option {leaf!r} (from {key!r})")
    expected = _field_type(obj, leaf)
    if not _fits(value, expected, getattr(obj, leaf)):
        raise ValueError(f"{key}={value!r}: {type(obj).__name__}.{leaf} takes {_type_name(expected)}")
    setattr(obj, leaf, value)


def _field_type(obj: Any, name: str) -> Any:
    """The annotated type of dataclass field `name` of `obj` (None when unknown or unresolvable)."""
    if not dataclasses.is_dataclass(obj):
        return None
    try:
        return typing.get_type_hints(type(obj)).get(name)
    except Exception:  # an annotation naming something not importable here: no check
        return None


def _fits(value: Any, tp: Any, current: Any) -> bool:
    """Whether `value` may replace `current` in a field annotated `tp`: only scalar types (bool, int,
    float, Literal, None and unions of them) and nested configs are checked; other types pass."""
    if dataclasses.is_dataclass(current) and not isinstance(current, type):
        return dataclasses.is_dataclass(value)
    if tp is None:
        return True
    origin = typing.get_origin(tp)
    if origin is Union:
        return any(_fits(value, arg, None) for arg in typing.get_args(tp))
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return True


def _type_name(tp: Any) -> str:
    """`tp` as a user reads it: 'one of: a, b', 'int', 'float or None'."""
    origin = typing.get_origin(tp)
    if origin is Union:
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return "one of: " + ", ".join(str(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "None"
    return getattr(tp, "__name__", str(tp))


def parse_value(text: str) -> Any:
    """'3' -> 3, '0.5' -> 0.5, 'true' -> True, anything else stays a string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_overrides(items: Union[Mapping[str, Any], Iterable[Any]]) -> Dict[str, Any]:
    """Dotted overrides from the command line: `KEY=VALUE` words (nested lists of them, as repeated
    flags give), or `KEY VALUE` word pairs; a mapping's string values are parsed the same way.
    Values go through `parse_value`. A key without a value is a one-line ValueError."""
    if isinstance(items, Mapping):
        return {str(k): parse_value(v) if isinstance(v, str) else v for k, v in items.items()}
    words = list(_flatten(items))
    out: Dict[str, Any] = {}
    i = 0
    while i < len(words):
        key, sep, value = words[i].partition("=")
        if not sep:
            if i + 1 >= len(words) or "=" in words[i + 1]:
                raise ValueError(f"--extra {words[i]}: no value; write KEY=VALUE, e.g. pipeline.model.sh_degree=1")
            value, i = words[i + 1], i + 1
        if not key:
            raise ValueError(f"--extra {words[i]}: no key; write KEY=VALUE, e.g. pipeline.model.sh_degree=1")
        out[key] = parse_value(value)
        i += 1
    return out


def _flatten(items: Iterable[Any]) -> Iterable[str]:
    for item in items:
        if isinstance(item, str):
            yield item
        else:
            yield from _flatten(item)


def train_stars_gs(data: Path, output_dir: Path, iterations: int, **options) -> Path:
    """Train `stars-gs` (or, with `baseline=True`, nerfstudio's own splatfacto through our
    dataparser) on a COLMAP folder; returns the run's config.yml. Options as `build_config`."""
    return run_config(build_config(data, output_dir, iterations, **options))


def run_config(config) -> Path:
    """Train a TrainerConfig as `ns-train` does; returns the run's config.yml."""
    # nerfstudio's method registry (loaded by this module) imports every installed method: seconds, so only here
    from nerfstudio.scripts.train import main as ns_train_main

    ns_train_main(config)
    return config.get_base_dir() / "config.yml"


def train_for_demo(scene: Path, output_dir: Path, iterations: int, method: str, rasterizer: str = "auto",
                   overrides: Optional[Dict[str, object]] = None, max_gaussians: Optional[int] = None) -> Path:
    """Train `method` (splatfacto, stars-2dgs, stars-surfels, stars-gs or stars-gs-<ablation>) on a generated scene
    with the demo schedule (`demo_config`); returns the run's config.yml."""
    return run_config(demo_config(scene, output_dir, iterations, method, rasterizer, overrides, max_gaussians))


def demo_config(scene: Path, output_dir: Path, iterations: int, method: str, rasterizer: str = "auto",
                overrides: Optional[Dict[str, object]] = None, max_gaussians: Optional[int] = None):
    """The TrainerConfig `train_for_demo` runs. `max_gaussians`: the model's Gaussian budget (None:
    none); a variant's own `pipeline.model.max_gaussians` in `overrides` wins over it."""
    check_max_gaussians(max_gaussians)
    if max_gaussians is not None and method == "splatfacto":
        raise ValueError("max_gaussians: the splatfacto baseline is nerfstudio's own model and has no Gaussian "
                         "budget; leave splatfacto out or drop the budget")
    extra = short_schedule(iterations)
    if method == "stars-2dgs":
        extra.update(two_dgs_schedule(iterations))
    elif method == "stars-surfels":
        extra.update(surfel_schedule(iterations))
    elif method != "splatfacto":
        extra.update(neighbourhood_schedule(iterations))
        extra.update(method_overrides(method))
    if max_gaussians is not None:
        extra["pipeline.model.max_gaussians"] = max_gaussians
    extra.update(overrides or {})  # study variants: on top of the schedule
    return build_config(data=scene, output_dir=output_dir, iterations=iterations, rasterizer=rasterizer,
                        experiment_name=method, extra=extra, baseline=method == "splatfacto",
                        trainer=method if method in ("stars-2dgs", "stars-surfels") else "stars-gs")


def build_config(
    data: Path,
    output_dir: Path,
    iterations: int,
    rasterizer: str = "auto",
    experiment_name: str = "run",
    extra: Optional[Dict[str, Any]] = None,
    baseline: bool = False,
    trainer: str = "stars-gs",
):
    """The TrainerConfig `train_stars_gs` runs: the `trainer` method (stars-gs, stars-2dgs or stars-surfels; or
    splatfacto with `baseline`) on `data`, `iterations` steps, outputs under
    `output_dir/experiment_name`; `extra` holds dotted overrides (`pipeline.model.sh_degree`: 1)."""
    if baseline:
        if not torch.cuda.is_available():
            raise ValueError("the splatfacto baseline needs a CUDA GPU (nerfstudio's splatfacto has no CPU path)")
        # nerfstudio's method registry (loaded by this module) imports every installed method: seconds, so only here
        from nerfstudio.configs.method_configs import method_configs

        config = method_configs["splatfacto"]
        config.pipeline.datamanager.dataparser = StarsColmapDataParserConfig(load_3D_points=True)
    elif trainer == "stars-2dgs":
        config = stars_2dgs_trainer_config()
    elif trainer == "stars-surfels":
        config = stars_surfels_trainer_config()
    elif trainer == "stars-gs":
        config = stars_gs_trainer_config()
    else:
        raise ValueError(f"unknown trainer {trainer!r}; choose stars-gs, stars-2dgs or stars-surfels")
    config.data = Path(data)
    config.pipeline.datamanager.data = Path(data)
    config.output_dir = Path(output_dir)
    config.experiment_name = experiment_name
    config.timestamp = "latest"
    config.max_num_iterations = iterations
    config.steps_per_save = iterations
    config.steps_per_eval_all_images = 10**9
    config.vis = "tensorboard"
    config.save_only_latest_checkpoint = True
    if not baseline:
        config.pipeline.model.rasterizer = rasterizer
    for key, value in (extra or {}).items():
        set_dotted(config, key, value)
    for name, group in config.optimizers.items():
        sched = group.get("scheduler")
        if sched is not None and hasattr(sched, "max_steps"):
            sched.max_steps = iterations
    return config
