"""Read a nerfstudio `config.yml` that stars-gs wrote, without letting the file run code.

nerfstudio saves its TrainerConfig with `yaml.dump` and reads it back with `yaml.Loader`, which
constructs any Python object a file names: a `config.yml` is code to nerfstudio. Where we read a
config ourselves (region configs and the merged run's template), this loader builds only what our
configs contain: dataclasses and enums defined in nerfstudio or stars_gs_ns, references to classes
of those packages (and of torch.optim), paths and tuples. Anything else is refused.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import pathlib
from pathlib import Path
from typing import Any, Union

import yaml

PACKAGES = ("nerfstudio", "stars_gs_ns", "method_configs")
"""Modules whose dataclasses, enums and classes a config may name."""
CLASS_PACKAGES = PACKAGES + ("torch.optim",)
"""Modules whose classes a config may reference (`!!python/name:`, e.g. an optimizer's _target)."""
PATHS = {"pathlib.PosixPath": pathlib.PosixPath, "pathlib.Path": pathlib.Path,
         "pathlib.PurePosixPath": pathlib.PurePosixPath, "pathlib.WindowsPath": pathlib.PurePosixPath}


class UnsafeConfigError(ValueError):
    """The config names an object this loader does not build."""


def _within(module: str, packages) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def _resolve(dotted: str, packages) -> Any:
    """The attribute `dotted` (module.Name) when its module lies in `packages`, imported."""
    module, _, name = dotted.rpartition(".")
    if not module or not _within(module, packages):
        raise UnsafeConfigError(f"{dotted} is outside {', '.join(packages)}")
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


class TrustedConfigLoader(yaml.SafeLoader):
    """SafeLoader plus exactly the python/* tags of a nerfstudio TrainerConfig dump."""


def _tuple(loader, node):
    return tuple(loader.construct_sequence(node, deep=True))


def _name(loader, suffix, node):
    obj = _resolve(suffix, CLASS_PACKAGES)
    if not isinstance(obj, type):
        raise UnsafeConfigError(f"!!python/name:{suffix} is not a class")
    return obj


def _apply(loader, suffix, node):
    args = loader.construct_sequence(node, deep=True) if isinstance(node, yaml.SequenceNode) else []
    if suffix in PATHS:
        return PATHS[suffix](*args)
    cls = _resolve(suffix, PACKAGES)
    if isinstance(cls, type) and issubclass(cls, enum.Enum):
        return cls(*args)  # an enum lookup by value
    raise UnsafeConfigError(f"!!python/object/apply:{suffix} is neither a path nor an enum")


def _object(loader, suffix, node):
    cls = _resolve(suffix, PACKAGES)
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise UnsafeConfigError(f"!!python/object:{suffix} is not a config dataclass")
    obj = cls.__new__(cls)  # as yaml.Loader: no __init__, fields from the mapping
    yield obj
    state = loader.construct_mapping(node, deep=True)
    if hasattr(obj, "__setstate__"):  # as yaml.Loader: a config that maps its older fields
        obj.__setstate__(state)
    else:
        obj.__dict__.update(state)


TrustedConfigLoader.add_constructor("tag:yaml.org,2002:python/tuple", _tuple)
TrustedConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/name:", _name)
TrustedConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object/apply:", _apply)
TrustedConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object:", _object)


REBUILD = "delete it (or the run folder it is in) and rerun to rebuild it"
"""The fix for a config stars-gs wrote itself: it can be rebuilt."""


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:200]


def load_config(path: Union[str, Path], trust: bool = False, fix: str = REBUILD):
    """The TrainerConfig of a `config.yml`, built by :class:`TrustedConfigLoader` (with `trust`: by
    nerfstudio's own `yaml.Loader`, which runs whatever the file names). A missing, unreadable,
    non-text or non-YAML file, one naming anything beyond config dataclasses, enums, class
    references and paths, or one that holds no TrainerConfig is a one-line ValueError ending with `fix`."""
    from nerfstudio.engine.trainer import TrainerConfig

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"{path} cannot be read ({err.strerror}); {fix}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a YAML config.yml (binary data, not text: a mesh, image or checkpoint?); "
                         f"{fix}") from None
    try:
        config = yaml.load(text, Loader=yaml.Loader if trust else TrustedConfigLoader)
    except Exception as err:  # UnsafeConfigError, YAMLError, ImportError; with `trust` whatever the file runs
        raise ValueError(f"{path} is not a config stars-gs wrote ({_first_line(err)}); {fix}") from None
    if not isinstance(config, TrainerConfig):
        raise ValueError(f"{path} is not a nerfstudio config.yml (it holds a {type(config).__name__}, "
                         f"not a TrainerConfig); {fix}")
    return config
