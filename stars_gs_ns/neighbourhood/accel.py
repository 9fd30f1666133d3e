"""The fast CUDA paths of the neighbourhood work that runs every training step (`accel auto`).

Each step with the graph on runs L_nor and L_tan with their gradients over every edge and the
modulation's commit over every Gaussian: about 30 edge-sized gathers, products and scatter-adds.
Inductor fuses them into a few kernels (still about five passes over the edges for the losses, since
each scatter and each reduction is its own kernel, and the scatters are float atomics; `kernels`
walks the graph's adjacency once per pass, without atomics, and is the default). Neither
function needs autograd (the losses' gradients are analytic, `losses.graph_losses_and_grads`), so
each step crosses two compiled boundaries: one for the losses, one for the commit.

Measured on an NVIDIA H100 (1M Gaussians, 800x600, `benchmarks/bench_neighbourhood.py`, autograd
losses; benchmarks/RESULTS.md): the plain step 10.20 ms; eager graph work 16.70 ms (1.64x);
compiled 12.92 ms (1.27x). CUDA-graph replay of the eager kernels gives no gain, so it is not used. Compiling costs a few
seconds once, at the first step with the graph on (shapes are symbolic, so densification does not
recompile).

- `edge_losses_and_grads`: (L_nor, L_tan) of the Gaussians' own normals and the gradients of their
  sum, the function that gets compiled.
- `CompiledOnCuda`: a function through `torch.compile` for CUDA inputs; off CUDA it simply calls
  the eager function, so CPU results are unchanged. If compiling fails (no Triton, an unsupported
  op) it warns once and stays eager from then on: slower, never wrong.
- `GraphReplay`: a (compiled) function replayed from a CUDA graph while its inputs keep their
  addresses, one launch instead of one per kernel; captured again when they move.
- `KernelEdgeLosses`: the losses with their edge pass in a hand-written Triton kernel (`kernels`)
  that walks the graph's adjacency without atomics, the node-sized parts compiled.
- `edge_losses_fn`: the one place that picks the eager losses or the fused ones (accel auto);
  `fast_path_report`: what a fused path fell back to, for the strategy's `fast_path` property.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Callable, Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor

from stars_gs_ns.geometry.gaussians import gaussian_normals, gaussian_normals_vjp
from stars_gs_ns.neighbourhood import kernels
from stars_gs_ns.neighbourhood.losses import graph_losses_and_grads


@torch.no_grad()
def edge_losses_and_grads(means: Tensor, quats: Tensor, scales: Tensor, edges: Tensor, length_scale: Tensor
                          ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """(L_nor, L_tan) of the Gaussians' own normals and the gradients of L_nor + L_tan.

    Equals `graph_losses(means, gaussian_normals(quats, scales), edges, length_scale)` and its
    autograd gradients (to rounding).

    Args:
        means: [N, 3]; quats: [N, 4]; scales: [N, 3] (log or linear; only the order is read).
        edges: [E, 2] int64, E > 0; length_scale: scalar tensor (L_tan's length).
    Returns:
        l_nor, l_tan: scalars; grad_means [N, 3]; grad_quats [N, 4].
    """
    l_nor, l_tan, grad_means, grad_normals = graph_losses_and_grads(
        means, gaussian_normals(quats, scales), edges, length_scale)
    return l_nor, l_tan, grad_means, gaussian_normals_vjp(quats, scales, grad_normals)


class KernelEdgeLosses:
    """`edge_losses_and_grads` with its edge pass in one Triton kernel (`kernels.graph_losses_and_grads`,
    given the graph as an `adjacency`; an edge list takes the torch reference) and its node-sized
    parts (the normals, their VJP) through torch.compile. Off CUDA the kernel's torch reference and
    the eager parts run, so results are those of `edge_losses_and_grads`."""

    __name__ = "edge_losses_and_grads"

    def __init__(self) -> None:
        self.parts = (CompiledOnCuda(gaussian_normals), CompiledOnCuda(gaussian_normals_vjp))

    @torch.no_grad()
    def __call__(self, means: Tensor, quats: Tensor, scales: Tensor, edges: Tensor, length_scale: Tensor
                 ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        normals_fn, vjp_fn = self.parts
        l_nor, l_tan, grad_means, grad_normals = kernels.graph_losses_and_grads(
            means, normals_fn(quats, scales), edges, length_scale)
        return l_nor, l_tan, grad_means, vjp_fn(quats, scales, grad_normals)


def _give_up(what: str, err: Exception) -> bool:
    warnings.warn(f"{what} failed ({err}); running it eagerly from now on. Set --pipeline.model.accel eager "
                  "to skip the attempt.",
                  RuntimeWarning, stacklevel=3)
    return True


class CompiledOnCuda:
    """`fn` through `torch.compile(dynamic=True)` for CUDA inputs, eager for the rest.

    Compilation happens at the first CUDA call (seconds, once: shapes are symbolic). If it fails
    the object warns once and stays eager. `fn` must not need autograd (a failure to compile a
    backward would surface later, outside this fallback). `devices` exists for tests, which check
    the compiled function against the eager one on CPU.
    """

    def __init__(self, fn: Callable, devices: Tuple[str, ...] = ("cuda",)) -> None:
        self.fn = fn
        self.devices = devices
        self._compiled: Optional[Callable] = None
        self.failed = False

    @property
    def compiled(self) -> bool:
        """Whether `fn` has been compiled (at its first CUDA call)."""
        return self._compiled is not None

    def __call__(self, *args):
        if self.failed or args[0].device.type not in self.devices:
            return self.fn(*args)
        try:
            if self._compiled is None:
                self._compiled = torch.compile(self.fn, dynamic=True)
            return self._compiled(*args)
        except Exception as err:  # dynamo/inductor raise many types; eager is always a valid answer
            self.failed = _give_up(f"torch.compile of {getattr(self.fn, '__name__', 'call')}", err)
            return self.fn(*args)


def _no_recompile():
    """A context in which torch.compile raises instead of recompiling (torch >= 2.6; else no-op)."""
    set_stance = getattr(torch.compiler, "set_stance", None)
    return set_stance("fail_on_recompile") if set_stance is not None else contextlib.nullcontext()


def _address_key(args) -> tuple:
    """What a captured CUDA graph depends on: each tensor argument's memory and layout (a graph
    replays fixed addresses), each other argument's value."""
    return tuple((a.data_ptr(), tuple(a.shape), a.stride(), a.dtype, a.device) if torch.is_tensor(a) else a
                 for a in args)


class GraphReplay:
    """`fn` replayed from a CUDA graph while its tensor arguments keep their addresses and shapes.

    A compiled call launches its dozen or so Triton kernels one by one from Python, tens of
    microseconds each on a busy host; a graph replay is one launch. The graph reads its inputs'
    memory when it replays, so in-place updates between calls (Adam's steps) are seen; when an
    argument's address or shape changes (densification, a graph rebuild) it is captured again.

    Outputs live in the graph's memory and are overwritten by the next call: use them before
    calling again. A capture first runs `fn` once on copies of the arguments (compilation and lazy
    initialisation must not happen inside a capture, and `fn` may write its inputs). Off CUDA, or
    after a failed capture (it warns once), `fn` is simply called.
    """

    def __init__(self, fn: Callable) -> None:
        self.fn = fn
        self.failed = False
        self.captures = 0
        self._key: Optional[tuple] = None
        self._graph = None
        self._out = None

    def __call__(self, *args):
        if self.failed or not torch.is_tensor(args[0]) or args[0].device.type != "cuda":
            return self.fn(*args)
        if any(torch.is_tensor(a) and (a.requires_grad or type(a) is not torch.Tensor) for a in args):
            raise ValueError("GraphReplay takes plain tensors without grad (pass .detach() views)")
        key = _address_key(args)
        if key != self._key and not self._capture(args, key):
            return self.fn(*args)
        self._graph.replay()
        return self._out

    def _capture(self, args, key: tuple) -> bool:
        self._key = self._graph = self._out = None  # frees the previous graph's memory
        main = torch.cuda.current_stream(args[0].device)
        self.fn(*[a.clone() if torch.is_tensor(a) else a for a in args])  # warm-up, outside the capture
        graph = torch.cuda.CUDAGraph()
        stream = torch.cuda.Stream(device=args[0].device)
        stream.wait_stream(main)
        try:
            with torch.cuda.stream(stream):
                # thread-local: the viewer's thread may use CUDA meanwhile; no gc/empty_cache as
                # in torch.cuda.graph(), which would cost milliseconds at every re-capture
                graph.capture_begin(capture_error_mode="thread_local")
                try:
                    # compiling inside a capture fails and spoils it: a recompile there must raise
                    # (CompiledOnCuda then records eager kernels, which capture fine)
                    with _no_recompile():
                        out = self.fn(*args)
                finally:
                    graph.capture_end()
        except Exception as err:  # an op that cannot be captured: eager kernels are always valid
            self.failed = _give_up(f"CUDA graph capture of {getattr(self.fn, '__name__', 'call')}", err)
            return False
        main.wait_stream(stream)
        self._key, self._graph, self._out = key, graph, out
        self.captures += 1
        return True


def edge_losses_fn(fused: bool) -> Callable:
    """The one choice between the losses' two implementations: `edge_losses_and_grads` (eager torch
    ops, the reference) or, `fused`, `KernelEdgeLosses` replayed from a CUDA graph."""
    return GraphReplay(KernelEdgeLosses()) if fused else edge_losses_and_grads


def fast_path_report(replays: Dict[str, Callable], compiled: Sequence["CompiledOnCuda"]) -> Dict[str, object]:
    """What a fused path ran as: `fell_back` lists the parts that went eager (a failed compile, CUDA
    graph capture or Triton kernel: slower, never wrong), `captures` the CUDA graphs captured per
    replayed function, `compiled` whether every compiled part has compiled yet."""
    fell_back = [name for name, fn in replays.items() if getattr(fn, "failed", False)]
    if any(p.failed for p in compiled):
        fell_back.append("torch.compile")
    if kernels.failed():
        fell_back.append("triton kernels")
    return {"fell_back": fell_back, "captures": {name: getattr(fn, "captures", 0) for name, fn in replays.items()},
            "compiled": bool(compiled) and all(p.compiled for p in compiled)}
