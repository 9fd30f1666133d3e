"""Run nerfstudio training and export in-process (used by `stars-gs demo` and benchmarks)."""

from __future__ import annotations

import copy
import dataclasses
import typing
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Union

import torch

from method_configs.stars_2dgs import stars_2dgs_trainer_config, stars_surfels_trainer_config
from method_configs.stars_gs import stars_gs_trainer_config
from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig
from stars_gs_ns.model.base import StarsBaseModelConfig
from stars_gs_ns.model.schedule import Schedule, run_schedule, short_schedule, surfel_schedule, two_dgs_schedule
from stars_gs_ns.training.ablations import ablation
from stars_gs_ns.utils.legacy_options import legacy_option


def with_option(config: Any, key: str, value: Any) -> Any:
    """`config` with the option at dotted path `key` (`pipeline.model.sh_degree`, dashes allowed) set
    to `value`, as ns-train's `--a.b.c` flag would: a new config, every level on the path rebuilt
    with `dataclasses.replace` (a dict level copied), so each config's `__post_init__` checks it.
    The one place option strings become config: command-line options, study variants and a region
    job's options. The model's flat names from before the neighbourhood had its own config (`nbr_k`,
    `neighbourhood` given a mode) still land on the nested options, as their flags do; a removed speed
    switch raises. A wrong name or type is a one-line error naming the option."""
    return _with_path(config, key.replace("-", "_").split("."), value, key)


def with_options(config: Any, options: Optional[Mapping[str, Any]]) -> Any:
    """`config` with every `{dotted key: value}` of `options` set by `with_option`, in order."""
    for key, value in (options or {}).items():
        config = with_option(config, key, value)
    return config


def _with_path(obj: Any, path: list, value: Any, key: str) -> Any:
    name, rest = path[0], path[1:]
    if rest:
        if isinstance(obj, Mapping):
            if name not in obj:
                raise AttributeError(f"{key!r}: no entry {name!r} (there are: {', '.join(map(str, obj))})")
            return {**obj, name: _with_path(obj[name], rest, value, key)}
        if not hasattr(obj, name):
            raise AttributeError(f"{type(obj).__name__} has no option {name!r} (from {key!r})")
        return _replaced(obj, name, _with_path(getattr(obj, name), rest, value, key))
    if isinstance(obj, StarsBaseModelConfig) and (not hasattr(obj, name) or (name == "neighbourhood"
                                                                              and isinstance(value, str))):
        new = legacy_option(name)
        if new is not None:
            return _with_path(obj, new.split("."), value, key)
    if isinstance(obj, Mapping):
        return {**obj, name: value}
    if not hasattr(obj, name):
        raise AttributeError(f"{type(obj).__name__} has no option {name!r} (from {key!r})")
    expected = _field_type(obj, name)
    if not _fits(value, expected, getattr(obj, name)):
        raise ValueError(f"{key}={value!r}: {type(obj).__name__}.{name} takes {_type_name(expected)}")
    return _replaced(obj, name, value)


def _replaced(obj: Any, name: str, value: Any) -> Any:
    """`obj` with attribute `name` = `value`: dataclasses through `replace` (their `__post_init__`
    runs), anything else as a shallow copy."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{name: value})
    out = copy.copy(obj)
    setattr(out, name, value)
    return out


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


def model_config_of(method: str) -> Any:
    """The default model config of a method name (splatfacto, stars-2dgs, stars-surfels, stars-gs or
    stars-gs-<ablation>), before any schedule."""
    if method == "splatfacto":
        from nerfstudio.models.splatfacto import SplatfactoModelConfig

        return SplatfactoModelConfig()
    if method == "stars-2dgs":
        return stars_2dgs_trainer_config().pipeline.model
    if method == "stars-surfels":
        return stars_surfels_trainer_config().pipeline.model
    return ablation(method)(stars_gs_trainer_config().pipeline.model)


def method_schedule(method: str) -> Schedule:
    """The model-config function of a method name at a run length: its schedule (`model.schedule`)
    and, for a stars-gs ablation, the ablation on top (`training.ablations`)."""
    if method == "splatfacto":
        return short_schedule
    if method == "stars-2dgs":
        return lambda m, iterations: two_dgs_schedule(short_schedule(m, iterations), iterations)
    if method == "stars-surfels":
        return surfel_schedule
    switch = ablation(method)
    return lambda m, iterations: switch(run_schedule(m, iterations))


def demo_config(scene: Path, output_dir: Path, iterations: int, method: str, rasterizer: str = "auto",
                overrides: Optional[Dict[str, object]] = None, max_gaussians: Optional[int] = None):
    """The TrainerConfig `train_for_demo` runs. `max_gaussians`: the model's Gaussian budget (None:
    none); `overrides` (dotted options from the command line, `with_options`) go on top of the
    method's schedule, so a variant's own `pipeline.model.max_gaussians` wins over `max_gaussians`."""
    if max_gaussians is not None and method == "splatfacto":
        raise ValueError("max_gaussians: the splatfacto baseline is nerfstudio's own model and has no Gaussian "
                         "budget; leave splatfacto out or drop the budget")
    config = build_config(data=scene, output_dir=output_dir, iterations=iterations, rasterizer=rasterizer,
                          experiment_name=method, baseline=method == "splatfacto",
                          trainer=method if method in ("stars-2dgs", "stars-surfels") else "stars-gs")
    model = method_schedule(method)(config.pipeline.model, iterations)
    if max_gaussians is not None:
        model = dataclasses.replace(model, max_gaussians=max_gaussians)
    return with_options(with_parts(config, model=model), overrides)


def with_parts(config: Any, model: Any = None, datamanager: Any = None) -> Any:
    """A TrainerConfig with its pipeline's model and/or datamanager config replaced (None: kept)."""
    pipeline = config.pipeline
    parts = {k: v for k, v in (("model", model), ("datamanager", datamanager)) if v is not None}
    return dataclasses.replace(config, pipeline=dataclasses.replace(pipeline, **parts))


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
    `output_dir/experiment_name`; `extra` holds dotted options from a command line (`pipeline.model.sh_degree`: 1,
    `with_options`)."""
    if baseline:
        if not torch.cuda.is_available():
            raise ValueError("the splatfacto baseline needs a CUDA GPU (nerfstudio's splatfacto has no CPU path)")
        # nerfstudio's method registry (loaded by this module) imports every installed method: seconds, so only here
        from nerfstudio.configs.method_configs import method_configs

        config = method_configs["splatfacto"]
        # splatfacto seeds from the points alone: no structure features to compute
        config.pipeline.datamanager.dataparser = StarsColmapDataParserConfig(load_3D_points=True, point_features=False)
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
    config = with_options(config, extra)
    for name, group in config.optimizers.items():
        sched = group.get("scheduler")
        if sched is not None and hasattr(sched, "max_steps"):
            sched.max_steps = iterations
    return config
