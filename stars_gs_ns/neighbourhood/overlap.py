"""The graph's per-step work on a second CUDA stream, overlapping the main stream (speed).

A training step with the graph on adds edge-sized work that does not depend on the render: L_nor
and L_tan with their gradients need only the Gaussians' parameters, and the modulation's commit
needs only the stepped geometric tensors. On one stream that work runs after the render and after
Adam, in series with them. Here it is queued on a side stream instead, where it runs in the gaps
the main stream leaves (the host-device syncs of camera set-up and tile sorting, and kernels that
do not fill the GPU):

- at `step_cb` (the step's start) the losses and their gradients, collected in `get_loss_dict`;
- after the optimizers have stepped, the commit, joined in `step_post_backward`.

`NeighbourhoodStrategy` (neighbourhood/strategy.py) owns the side stream and makes every join.

`SideStream.run` queues a function after everything already queued on the current stream;
`SideStream.join` makes the current stream wait for all of it. Tensors crossing between the
streams are marked with `record_stream`, so the caching allocator does not hand their memory to
the other stream while it is still in use. Off CUDA (and when disabled) `run` simply calls the
function and `join` does nothing, so CPU results are those of the serial code.

- `PrecomputedLoss`: a scalar whose gradients were computed ahead of the backward pass.
"""

from __future__ import annotations

from typing import Any, Callable, List, Optional

import torch
from torch import Tensor


def _tensors(value: Any) -> List[Tensor]:
    if torch.is_tensor(value):
        return [value]
    if isinstance(value, (tuple, list)):
        return [t for v in value for t in _tensors(v)]
    return []


class SideStream:
    """A second CUDA stream for work that may overlap the current stream's (inline elsewhere)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._stream: Optional[torch.cuda.Stream] = None
        self._handed_out: List[Tensor] = []
        self._pending = False

    def _side(self, device: torch.device) -> Optional[torch.cuda.Stream]:
        if not self.enabled or device.type != "cuda":
            return None
        if self._stream is None or self._stream.device != device:
            self._stream = torch.cuda.Stream(device=device)
        return self._stream

    @property
    def pending(self) -> bool:
        """Whether work was queued since the last `join`."""
        return self._pending

    def run(self, fn: Callable, *args) -> Any:
        """fn(*args), queued on the side stream after all work queued so far on the current stream.

        The result may be read on the current stream only after `join()`; the inputs must not be
        written on the current stream before then.
        """
        tensors = _tensors(args)
        side = self._side(tensors[0].device) if tensors else None
        if side is None:
            return fn(*args)
        side.wait_stream(torch.cuda.current_stream(side.device))
        with torch.cuda.stream(side):
            out = fn(*args)
        for t in tensors:  # allocated on the current stream, read on the side one
            t.record_stream(side)
        self._handed_out.extend(_tensors(out))
        self._pending = True
        return out

    def join(self) -> None:
        """Make the current stream wait for everything queued by `run` (no host sync)."""
        if not self._pending:
            return
        main = torch.cuda.current_stream(self._stream.device)
        main.wait_stream(self._stream)
        for t in self._handed_out:  # allocated on the side stream, used on the current one
            t.record_stream(main)
        self._handed_out.clear()
        self._pending = False


class PrecomputedLoss(torch.autograd.Function):
    """`value` in the autograd graph with given gradients: backward returns grad_out * grad_k for
    each input k. For losses whose gradients were computed in the same pass as their value.

    apply(value [], means [N, 3], quats [N, 4], grad_means [N, 3], grad_quats [N, 4]) -> []
    """

    @staticmethod
    def forward(ctx, value: Tensor, means: Tensor, quats: Tensor, grad_means: Tensor, grad_quats: Tensor) -> Tensor:
        ctx.grads = (grad_means, grad_quats)
        return value.detach().clone()

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        grad_means, grad_quats = ctx.grads
        ctx.grads = None
        return None, grad_out * grad_means, grad_out * grad_quats, None, None
