"""Let nerfstudio 1.1.5 checkpoints load under torch >= 2.6.

torch 2.6 made `torch.load(weights_only=True)` the default. nerfstudio 1.1.5 calls `torch.load`
without the argument, and its checkpoints hold numpy float64 scalars (the learning rates its
exponential-decay scheduler computes with numpy), which the weights-only unpickler rejects. We
allow exactly those numpy scalar types instead of turning weights_only off.
"""

from __future__ import annotations

import numpy as np
import torch


def _numpy_scalar_globals() -> list:
    try:  # numpy 1.x keeps the pickle reconstructor here; numpy 2 renames the module
        from numpy.core.multiarray import scalar
    except ImportError:  # pragma: no cover - numpy 2
        from numpy._core.multiarray import scalar
    dtypes = [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]
    return [scalar, np.dtype, *dtypes]


def allow_nerfstudio_checkpoints() -> None:
    """Register the numpy scalar types found in nerfstudio checkpoints as weights-only safe."""
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is not None:
        add(_numpy_scalar_globals())
