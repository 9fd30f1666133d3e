"""Load checkpoints and the files we write without running code from them.

torch 2.6 made `torch.load(weights_only=True)` the default. nerfstudio 1.1.5 calls `torch.load`
without the argument, and its checkpoints hold numpy float64 scalars (the learning rates its
exponential-decay scheduler computes with numpy), which the weights-only unpickler rejects. We
allow exactly those numpy scalar types instead of turning weights_only off.

Everything stars-gs writes with `torch.save` (refinement updates, merged checkpoints) holds only
tensors, numbers, strings and containers, and is read back with `weights_only=True`: a file that
needs anything else (e.g. a pickle that would run code) is refused with a one-line error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np
import torch

from stars_gs_ns.utils.safe_config import load_config

try:  # numpy 1.x keeps the pickle reconstructor here; numpy 2 renames the module
    from numpy.core.multiarray import scalar
except ImportError:  # pragma: no cover - numpy 2
    from numpy._core.multiarray import scalar


def _numpy_scalar_globals() -> list:
    dtypes = [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]
    return [scalar, np.dtype, *dtypes]


def allow_nerfstudio_checkpoints() -> None:
    """Register the numpy scalar types found in nerfstudio checkpoints as weights-only safe."""
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is not None:
        add(_numpy_scalar_globals())


def _first_line(err: BaseException) -> str:
    text = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return text[:200]


def load_safely(path: Union[str, Path], fix: str) -> Any:
    """`torch.load(path, weights_only=True)` on the CPU; a file that is missing, truncated or needs
    more than tensors and plain containers raises a one-line ValueError ending with `fix`."""
    allow_nerfstudio_checkpoints()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} does not exist; {fix}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError (unsafe content), RuntimeError/EOFError (truncated), ...
        raise ValueError(f"{path} cannot be loaded safely (weights_only: {type(err).__name__}: "
                         f"{_first_line(err)}); {fix}") from None


def load_checkpoint(path: Union[str, Path], fix: str) -> dict:
    """A nerfstudio checkpoint ({"step", "pipeline", ...}) loaded with weights_only=True."""
    ckpt = load_safely(path, fix)
    if not isinstance(ckpt, dict) or "pipeline" not in ckpt or "step" not in ckpt:
        raise ValueError(f"{path} is not a nerfstudio checkpoint (no 'pipeline'/'step'); {fix}")
    return ckpt


SPLAT_METHODS = "stars-gs, stars-2dgs, stars-surfels or splatfacto"
"""The runs whose models the export and image-evaluation commands read (nerfstudio's Gaussian splats)."""


def user_config_fix() -> str:
    """How to fix a `--load-config` that is refused."""
    return (f"pass the config.yml of a trained {SPLAT_METHODS} run (add --trust-config only for a config "
            "you trust: loading it may run code it names)")


def check_splat_model(config, path: Path) -> None:
    """One-line ValueError unless the TrainerConfig `config` (read from `path`) trains a Gaussian-splat
    model (splatfacto or a subclass): other nerfstudio models have no Gaussians to export, and building
    them may download weights."""
    from nerfstudio.models.splatfacto import SplatfactoModel

    target = getattr(getattr(getattr(config, "pipeline", None), "model", None), "_target", None)
    if not (isinstance(target, type) and issubclass(target, SplatfactoModel)):
        name = getattr(target, "__name__", type(target).__name__)
        raise ValueError(f"{path} is a {getattr(config, 'method_name', '?')} run (model {name}), not a "
                         f"{SPLAT_METHODS} run: it has no Gaussians; pass the config.yml of such a run")


def checkpoint_dir_of(config, path: Path) -> Path:
    """The checkpoint folder of the run whose config.yml is at `path`: beside the file (nerfstudio
    writes config.yml into the run's base folder), not the recorded `output_dir`, so a copied or
    moved run reads its own checkpoints and never those of the folder it was trained in."""
    return Path(path).parent / config.relative_model_dir


def latest_checkpoint(folder: Path, load_step, fix: str) -> Path:
    """`step-<load_step>.ckpt` in `folder` (default: the highest step); one-line ValueError when absent."""
    found = sorted(Path(folder).glob("step-*.ckpt"))  # zero-padded steps: name order is step order
    if load_step is not None:
        found = [p for p in found if p.name == f"step-{int(load_step):09d}.ckpt"]
    if not found:
        what = "checkpoint (step-*.ckpt)" if load_step is None else f"step-{int(load_step):09d}.ckpt"
        raise ValueError(f"no {what} in {folder}; {fix}")
    return found[-1]


def load_trained_pipeline(path: Union[str, Path], test_mode: str = "inference", trust: bool = False,
                          checkpoint: Union[None, str, Path] = None, fix: Optional[str] = None,
                          say: Optional[Callable[[str], None]] = print):
    """The pipeline of a trained Gaussian-splat run, as nerfstudio's `eval_setup`, but safe: the
    config is read by the safe loader (nerfstudio's loader only with `trust`), the checkpoint
    (default: the latest beside the config) with weights_only=True, and every problem -- not a
    config, not a splat run, no or a damaged checkpoint -- is a one-line ValueError (ending with
    `fix`) before the pipeline is built. `say` gets a notice when the run was trained elsewhere."""
    path = Path(path)
    config = load_config(path, trust=trust, fix=fix or user_config_fix())
    check_splat_model(config, path)
    folder = checkpoint_dir_of(config, path)
    recorded = Path(config.get_base_dir())
    if say is not None and recorded.resolve() != path.parent.resolve():
        say(f"note: {path} records the run folder {recorded}; loading the checkpoints beside the config ({folder})")
    if checkpoint is None:
        checkpoint = latest_checkpoint(folder, config.load_step, fix or (
            f"a run's checkpoints are read from {config.relative_model_dir}/ beside its config.yml; pass the "
            "config.yml of the run folder that holds them"))
    state = load_checkpoint(checkpoint, fix or "the file is damaged (e.g. cut short by a copy or a full disk): "
                                               "copy it again or retrain the run")
    config.load_dir = folder
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    pipeline = config.pipeline.setup(device=device, test_mode=test_mode)
    pipeline.eval()
    pipeline.load_pipeline(state["pipeline"], state["step"])
    if say is not None:
        say(f"loaded {checkpoint}")
    return pipeline
