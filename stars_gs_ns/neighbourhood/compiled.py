"""torch.compile of the neighbourhood work that runs every training step (issue D, speed).

Each step with the graph on runs L_nor and L_tan (forward and backward) over every edge and the
modulation's commit over every Gaussian: about 30 edge-sized gathers, products and scatter-adds
whose device time, not their launches, dominates the extra cost. Inductor fuses them into a few
kernels that read each edge once.

Measured on an NVIDIA H100 (1M Gaussians, 800x600, `benchmarks/bench_neighbourhood.py`): the plain
step 10.20 ms; eager graph work 16.70 ms (1.64x); compiled 12.92 ms (1.27x). CUDA-graph replay of
the eager kernels gave 16.74 ms (no gain: the work is device-bound, not launch-bound) and was
removed. The compiled run trains like eager to rounding (max |d means| 3.8e-4 after 30 steps, the
same as the noise of index_add's atomics order), with and without densification. Compiling costs
about 8 s once, at the first step with the graph on (shapes are symbolic, so densification does
not recompile).

- `edge_losses`: (L_nor, L_tan) of the Gaussians' own normals, the function that gets compiled.
- `CompiledOnCuda`: a function through `torch.compile` for CUDA inputs; off CUDA it simply calls
  the eager function, so CPU results are unchanged. The first call also runs the compiled
  backward once on copies of the inputs, so that a failure to compile either pass (no Triton, an
  unsupported op) is caught there: it warns once and stays eager from then on: slower, never wrong.
"""

from __future__ import annotations

import warnings
from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

from stars_gs_ns.model.geometry import gaussian_normals
from stars_gs_ns.neighbourhood.losses import graph_losses


def edge_losses(means: Tensor, quats: Tensor, scales: Tensor, edges: Tensor, length_scale: Tensor
                ) -> Tuple[Tensor, Tensor]:
    """(L_nor, L_tan) of the Gaussians' own normals: `graph_losses` of `gaussian_normals`.

    Args:
        means: [N, 3]; quats: [N, 4]; scales: [N, 3] (log or linear; only the order is read).
        edges: [E, 2] int64; length_scale: scalar tensor (L_tan's length).
    Returns:
        two scalar tensors.
    """
    return graph_losses(means, gaussian_normals(quats, scales), edges, length_scale)


def _give_up(what: str, err: Exception, option: str = "nbr_compile=False") -> bool:
    warnings.warn(f"{what} failed ({err}); running it eagerly from now on. Set {option} to skip the attempt.",
                  RuntimeWarning, stacklevel=3)
    return True


class CompiledOnCuda:
    """`fn` through `torch.compile(dynamic=True)` for CUDA inputs, eager for the rest.

    Compilation happens at the first CUDA call (seconds, once: shapes are symbolic). If it fails
    the object warns once and stays eager. `devices` exists for tests, which check the compiled
    function against the eager one on CPU.
    """

    def __init__(self, fn: Callable, devices: Tuple[str, ...] = ("cuda",)) -> None:
        self.fn = fn
        self.devices = devices
        self._compiled: Optional[Callable] = None
        self.failed = False

    def __call__(self, *args):
        if self.failed or args[0].device.type not in self.devices:
            return self.fn(*args)
        try:
            if self._compiled is None:
                self._compiled = torch.compile(self.fn, dynamic=True)
                self._probe(args)
            return self._compiled(*args)
        except Exception as err:  # dynamo/inductor raise many types; eager is always a valid answer
            self.failed = _give_up(f"torch.compile of {getattr(self.fn, '__name__', 'call')}", err)
            return self.fn(*args)

    def _probe(self, args) -> None:
        """Run the compiled function once on copies of the inputs, backward included where grad is
        on: the backward is compiled lazily, at the first backward, and a failure there would
        surface in the trainer's `loss.backward()`, outside this object's fallback."""
        copies = [a.detach().clone().requires_grad_(a.requires_grad) if torch.is_tensor(a) else a for a in args]
        out = self._compiled(*copies)
        outs = [o for o in (out if isinstance(out, (tuple, list)) else (out,)) if torch.is_tensor(o) and o.requires_grad]
        leaves = [c for c in copies if torch.is_tensor(c) and c.requires_grad]
        if outs and leaves:
            torch.autograd.grad(sum(o.sum() for o in outs), leaves, allow_unused=True)
