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
from typing import Any, Union

import numpy as np
import torch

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
