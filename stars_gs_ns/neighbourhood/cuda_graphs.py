"""CUDA-graph replay of the neighbourhood work that runs every training step (issue D, speed).

At a million Gaussians one training step is launch-bound: the graph losses and the modulation are
about a hundred small edge- and Gaussian-sized kernels, each launched from Python. Between two
changes of the graph (densification, rebuild) every shape and every edge index is fixed, so both
can be captured once as CUDA graphs and replayed with a single launch.

- `GraphedEdgeLosses`: L_nor and L_tan, forward and backward, through
  `torch.cuda.make_graphed_callables`; captured again whenever the edges, the length scale or the
  Gaussian count change.
- `CapturedCall`: a no-grad function on fixed tensors (the modulation's commit) run eagerly the
  first time its tensors are seen and replayed from a captured graph after that.

- `CompiledOnCuda`: the same functions through `torch.compile` (dynamic shapes, so densification
  does not recompile): Inductor fuses the ~30 edge-sized passes of the losses and their backward
  into a few kernels, which cuts the device time as well as the launches.

Off CUDA (and without grad) the graphed objects simply call the eager functions, so CPU results are unchanged.
If a capture fails (an unusual CUDA setup, another thread launching work during capture), the
object warns once and stays eager from then on: slower, never wrong.
"""

from __future__ import annotations

import gc
import warnings
from typing import Callable, Optional, Sequence, Tuple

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


class GraphedEdgeLosses:
    """`edge_losses` with forward and backward replayed from CUDA graphs on CUDA.

    The capture (three warm-up passes and one recorded pass, plus a device sync) is repeated when
    the graph changes; with densification every 100 steps that is about 1 % of the steps.
    """

    def __init__(self) -> None:
        self._fn: Optional[Callable] = None
        self._edges: Optional[Tensor] = None
        self._scale: Optional[Tensor] = None
        self._n = -1
        self.captures = 0
        self.failed = False

    def __call__(self, means: Tensor, quats: Tensor, scales: Tensor, edges: Tensor, length_scale: Tensor
                 ) -> Tuple[Tensor, Tensor]:
        graphable = (means.is_cuda and torch.is_grad_enabled() and means.requires_grad and quats.requires_grad
                     and edges.numel() > 0 and torch.is_tensor(length_scale) and not self.failed)
        if not graphable:
            return edge_losses(means, quats, scales, edges, length_scale)
        # The graph reads edges and length_scale at their addresses: compare the tensors themselves.
        if self._fn is None or edges is not self._edges or length_scale is not self._scale or len(means) != self._n:
            self._fn = None  # frees the old graph's memory pool before the new capture
            gc.collect()  # the graphed function sits in reference cycles
            samples = (means.detach().clone().requires_grad_(True), quats.detach().clone().requires_grad_(True),
                       scales.detach().clone())
            try:
                self._fn = torch.cuda.make_graphed_callables(
                    lambda m, q, s: edge_losses(m, q, s, edges, length_scale), samples)
            except RuntimeError as err:
                self.failed = _give_up("CUDA-graph capture of the graph losses", err)
                return edge_losses(means, quats, scales, edges, length_scale)
            self._edges, self._scale, self._n = edges, length_scale, len(means)
            self.captures += 1
        return self._fn(means, quats, scales.detach())


class CapturedCall:
    """Run `fn(*tensors)` (no grad, fixed shapes) from a CUDA graph once the same tensors repeat.

    The graph reads and writes the tensors at their addresses, so it is valid exactly when the
    current tensors have the captured addresses, shapes and dtypes; that is the cache key. The
    first call with a new key runs eagerly (which also warms up the kernels); the second captures,
    and later ones replay. The outputs of a replayed call are the graph's static tensors: read them
    before the next call.
    """

    def __init__(self, fn: Callable[..., Tensor]) -> None:
        self.fn = fn
        self._graph: Optional[torch.cuda.CUDAGraph] = None
        self._out: Optional[Tensor] = None
        self._key: Tuple = ()
        self._seen: Tuple = ()
        self.captures = 0
        self.failed = False

    @staticmethod
    def _signature(tensors: Sequence[Tensor]) -> Tuple:
        return tuple((t.data_ptr(), tuple(t.shape), t.dtype) for t in tensors)

    @torch.no_grad()
    def __call__(self, *tensors: Tensor) -> Tensor:
        if not tensors[0].is_cuda or self.failed:
            return self.fn(*tensors)
        key = self._signature(tensors)
        if self._graph is not None and key == self._key:
            self._graph.replay()
            return self._out
        if key != self._seen:
            self._seen = key
            return self.fn(*tensors)
        self._graph = self._out = None  # release the old graph's pool before capturing anew
        graph = torch.cuda.CUDAGraph()
        try:
            # thread_local: work that other threads (viewer, loaders) launch meanwhile is not an error
            with torch.cuda.graph(graph, capture_error_mode="thread_local"):
                out = self.fn(*tensors)
        except RuntimeError as err:
            self.failed = _give_up(f"CUDA-graph capture of {getattr(self.fn, '__name__', 'call')}", err)
            return self.fn(*tensors)
        self._graph, self._out, self._key = graph, out, key
        self.captures += 1
        graph.replay()  # capturing records the kernels without running them
        return out


def _give_up(what: str, err: Exception, option: str = "nbr_cuda_graphs=False") -> bool:
    warnings.warn(f"{what} failed ({err}); running it eagerly from now on. Set {option} to skip the attempt.",
                  RuntimeWarning, stacklevel=3)
    return True


class CompiledOnCuda:
    """`fn` through `torch.compile(dynamic=True)` for CUDA inputs, eager for the rest.

    Compilation happens at the first CUDA call (tens of seconds, once: shapes are symbolic). If it
    fails (no Triton, an unsupported op) the object warns once and stays eager. `devices` exists for
    tests, which check the compiled function against the eager one on CPU.
    """

    def __init__(self, fn: Callable, devices: Tuple[str, ...] = ("cuda",)) -> None:
        self.fn = fn
        self.devices = devices
        self._compiled: Optional[Callable] = None
        self.failed = False

    def __call__(self, *args):
        if self.failed or args[0].device.type not in self.devices:
            return self.fn(*args)
        if self._compiled is None:
            self._compiled = torch.compile(self.fn, dynamic=True)
        try:
            return self._compiled(*args)
        except Exception as err:  # dynamo/inductor raise many types; eager is always a valid answer
            self.failed = _give_up(f"torch.compile of {getattr(self.fn, '__name__', 'call')}", err,
                                   "nbr_compile=False")
            return self.fn(*args)
