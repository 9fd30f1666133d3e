"""The neighbourhood-aware Gaussian organization as one object the model calls (after gsplat's
`Strategy`: a small config, explicit state, a few named hooks).

`NeighbourhoodStrategy` owns the graph's whole lifecycle: the edges, the radius they were built
with, the length scale of L_tan, the adjacency the kernels walk, the losses computed ahead, the
side stream and the update modulation. A training step calls, in this order:

- `step_begin(params, optimizers, step)`: nerfstudio's step callback, before the render. (Re)builds
  the graph when missing, stale or due, attaches the modulation to the optimizers' step hooks and
  launches L_nor / L_tan with their gradients (on the side stream on CUDA: they overlap the render).
- `loss(params, step, outputs, K)`: the loss terms (`nbr_graph` = lambda (L_nor + L_tan), its
  gradients computed ahead; or the depth-normal ablation's `depth_normal`).
- `metrics(params, step)`: unweighted L_nor and L_tan, for logging.
- `join()`: before anything resizes or reads the Gaussians outside the step (densification, eval).
- `after_densify(params, parent, n_old, attributes)`: children inherit the graph from their
  parents; fresh Gaussians re-estimate their structure attributes from their new neighbourhood.

`params` is the model's `gauss_params` (means, quats, scales, and the structure attributes).
The graph is not saved with checkpoints: after a load its node count no longer matches and the
next active step rebuilds it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Type

import torch
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor
from typing_extensions import Annotated

from stars_gs_ns.geometry.gaussians import gaussian_normals
from stars_gs_ns.neighbourhood import kernels
from stars_gs_ns.neighbourhood.accel import CompiledOnCuda, edge_losses_fn, fast_path_report
from stars_gs_ns.neighbourhood.graph import build_graph, interpolate_attributes, update_graph_after_densify
from stars_gs_ns.neighbourhood.losses import depth_normal_consistency_loss, median_edge_length, paper_sum_factor
from stars_gs_ns.neighbourhood.modulation import ModulatedStep
from stars_gs_ns.neighbourhood.overlap import PrecomputedLoss, SideStream
from stars_gs_ns.regularization.weights import ramp_weight
from stars_gs_ns.utils.legacy_options import flat_alias

Accel = Literal["auto", "eager"]


@dataclass
class NeighbourhoodConfig(InstantiateConfig):
    """The neighbourhood constraints (`--pipeline.model.neighbourhood.*`)."""

    _target: Type = field(default_factory=lambda: NeighbourhoodStrategy)
    mode: Annotated[Literal["graph", "depth-normal", "off"], flat_alias("mode")] = "graph"
    """graph: the geometry-aware graph (L_nor + L_tan + update modulation); depth-normal: the
    conventional per-pixel depth-normal consistency (ablation); off: none (ablation)."""
    k: Annotated[int, flat_alias("k")] = 20
    """Nearest Gaussians considered per node."""
    r_max: Annotated[float, flat_alias("r_max")] = 0.0
    """Neighbour radius (training-frame units); 0: from `radius_from`, re-read at each full rebuild."""
    radius_from: Annotated[Literal["scales", "diagonal"], flat_alias("radius_from")] = "scales"
    """With r_max = 0: scales = 3 x the median largest Gaussian scale (follows densification);
    diagonal = the paper's 0.005 x the scene diagonal (the bounding box of the whole site's SfM
    points, also when training one region of it)."""
    loss_reduction: Annotated[Literal["mean", "sum"], flat_alias("loss_reduction")] = "mean"
    """mean: L_nor and L_tan are means over the edges and L_tan is divided by the squared median
    edge length, so lambda means the same at any scene size and Gaussian count; sum: the paper's
    sums over i and j in N(i) (each edge twice), L_tan in training-frame units (scale lambda down by
    about twice the edge count)."""
    keep_fraction: Annotated[float, flat_alias("keep_fraction")] = 0.5
    """Share of each node's best-scoring candidate edges kept (then symmetric union)."""
    lambda_max: Annotated[float, flat_alias("lambda_max")] = 0.01
    start: Annotated[int, flat_alias("start")] = 7000
    """First step with the constraints on (the paper's 7k of 30k)."""
    ramp: Annotated[int, flat_alias("ramp")] = 15000
    """lambda ramps linearly from 0.5 to 1 x lambda_max over this many steps after the start."""
    modulation: Annotated[bool, flat_alias("modulation")] = True
    """Scale each Gaussian's committed geometric update by w = exp(-|n_hat - n_bar|)."""
    rebuild_every: Annotated[int, flat_alias("rebuild_every")] = 3000
    """Full graph rebuild every this many steps (safety net for the incremental updates); 0: never."""


class NeighbourhoodStrategy:
    """The graph, its losses and the update modulation over one model's Gaussians.

    `accel`: auto = on CUDA the fastest measured path (the edge passes as Triton kernels over the
    graph's adjacency, the node-sized parts through torch.compile, both replayed from CUDA graphs
    and queued on a side stream); eager = plain torch ops on one stream (the reference, for
    debugging). On CPU both run plain torch ops.
    """

    def __init__(self, config: NeighbourhoodConfig, accel: Accel = "auto") -> None:
        if accel not in ("auto", "eager"):
            raise ValueError(f"accel {accel!r}: choose auto (the fast CUDA paths) or eager (plain torch)")
        self.config = config
        self.accel = accel
        fast = accel == "auto"
        self.edges: Optional[Tensor] = None
        """[E, 2] int64 over the `nodes` Gaussians it was built or updated for; None: no graph yet."""
        self.nodes = -1
        self.built_at = -1
        self.radius_used: Optional[float] = None
        """The neighbour radius of the last full build (kept by the incremental updates)."""
        self.scene_diagonal: Optional[float] = None
        """The scene's bounding-box diagonal (training frame) for `radius_from` diagonal, set by the
        model; None: the diagonal of the Gaussians' own bounding box."""
        self._length: Optional[Tuple[Tensor, Tensor]] = None  # (edges, L_tan's length scale)
        self._adjacency: Optional[Tuple[Tensor, Tensor]] = None  # (edges, kernels.adjacency)
        self._terms: Optional[Tuple[tuple, tuple]] = None  # (inputs key, losses and gradients)
        self._hooked: Optional[Mapping] = None  # the optimizers the modulation is attached to
        self.side = SideStream(enabled=fast)
        self.modulator = ModulatedStep(enabled=False, fused=fast, side=self.side)
        self._losses = edge_losses_fn(fused=fast)

    @property
    def compiled_parts(self) -> List[CompiledOnCuda]:
        """The torch.compile'd parts of the fused path (losses, then the commit); none when eager."""
        return [*getattr(getattr(self._losses, "fn", None), "parts", ()), *self.modulator.parts]

    @property
    def fast_path(self) -> Dict[str, object]:
        """What runs the per-step work: `mode` (fused with accel auto, else eager) and, fused, the
        parts that fell back to eager torch ops, the CUDA graphs captured and whether the compiled
        parts have compiled (at their first CUDA call): `accel.fast_path_report`."""
        if self.accel != "auto":
            return {"mode": "eager"}
        replays = {"losses": self._losses, "commit": self.modulator.replay}
        return {"mode": "fused", **fast_path_report(replays, self.compiled_parts)}

    # ---------------------------------------------------------------- schedule
    def weight(self, step: int) -> float:
        """lambda at `step` (0 before the start, or when off)."""
        cfg = self.config
        return 0.0 if cfg.mode == "off" else ramp_weight(step, cfg.start, cfg.ramp, cfg.lambda_max)

    def graph_on(self, step: int) -> bool:
        return self.config.mode == "graph" and self.weight(step) > 0

    def needs_geometry(self, step: int) -> bool:
        """Whether the render must produce depth and normal channels for this strategy's loss."""
        return self.config.mode == "depth-normal" and self.weight(step) > 0

    # ---------------------------------------------------------------- the graph
    @staticmethod
    def normals(params: Mapping[str, Tensor]) -> Tensor:
        """[N, 3] differentiable normals (shortest axes) of all Gaussians."""
        return gaussian_normals(params["quats"], torch.exp(params["scales"]))

    def radius(self, params: Mapping[str, Tensor]) -> float:
        cfg = self.config
        if cfg.r_max > 0:
            return float(cfg.r_max)
        if cfg.radius_from == "diagonal":
            if self.scene_diagonal is not None:
                return 0.005 * float(self.scene_diagonal)
            means = params["means"].detach()
            return 0.005 * float((means.amax(0) - means.amin(0)).norm())
        return 3.0 * float(torch.exp(params["scales"].detach()).amax(-1).median())

    @torch.no_grad()
    def rebuild(self, params: Mapping[str, Tensor], step: int) -> Tensor:
        cfg = self.config
        self.radius_used = self.radius(params)
        # sigma of the edge score is the curvature (the paper's "normal and curvature similarity")
        self.edges = build_graph(params["means"].detach(), self.normals(params).detach(), params["curvature"][:, 0],
                                 k=cfg.k, r_max=self.radius_used, keep_fraction=cfg.keep_fraction)
        self.built_at = step
        self.nodes = params["means"].shape[0]
        return self.edges

    def current_edges(self, params: Mapping[str, Tensor], step: int) -> Optional[Tensor]:
        """The graph over the current Gaussians, rebuilt when missing, stale or due; None while off."""
        if not self.graph_on(step):
            return None
        every = self.config.rebuild_every
        # the graph is over the Gaussians it was built/updated for; any other count (e.g. after a
        # checkpoint load) makes it stale. Compared on the host: no GPU sync per step.
        stale = self.edges is None or self.nodes != params["means"].shape[0]
        if stale or (every > 0 and step - self.built_at >= every):
            self.rebuild(params, step)
        return self.edges

    def length_scale(self, params: Mapping[str, Tensor]) -> Tensor:
        """L_tan's length scale: the median edge length, re-read whenever the graph changes (a
        median over millions of edges is a sort; per step it would cost more than the losses)."""
        if self._length is None or self._length[0] is not self.edges:
            edges = self.edges
            if self.config.loss_reduction == "sum" or not edges.numel():  # the paper's L_tan: no length scale
                scale = torch.ones((), device=params["means"].device)
            else:
                scale = median_edge_length(params["means"].detach(), edges)
            self._length = (edges, scale)
        return self._length[1]

    def step_graph(self, edges: Optional[Tensor]) -> Optional[Tensor]:
        """The graph as the per-step passes read it: where the Triton kernels run (accel auto, CUDA),
        the adjacency they walk (`kernels.adjacency`), made once per graph; else the edge list."""
        if edges is None or not edges.numel() or self.accel != "auto" or not kernels.usable(edges.device):
            return edges
        if self.nodes + 1 + 2 * edges.shape[0] >= 2**31:  # beyond int32 offsets: the torch passes
            return edges
        if self._adjacency is None or self._adjacency[0] is not edges:
            self._adjacency = (edges, kernels.adjacency(edges, self.nodes))
        return self._adjacency[1]

    # ---------------------------------------------------------------- hooks
    def step_begin(self, params: Mapping[str, Tensor], optimizers: Mapping[str, torch.optim.Optimizer], step: int,
                   training: bool = True) -> None:
        """Before the render: graph up to date, modulation attached, losses launched."""
        self.join()
        edges = self.current_edges(params, step)
        active = self.config.modulation and edges is not None
        if active and self._hooked is not optimizers:
            # hooks on the optimizers themselves: nerfstudio's trainer calls optimizer.step()
            self.modulator.attach(optimizers, lambda: self.step_graph(self.edges))
            self._hooked = optimizers
        self.modulator.enabled = active
        if edges is not None and training and edges.numel():
            key, inputs = self._inputs(params, edges)
            self._terms = (key, self.side.run(self._losses, *inputs))  # overlaps the render

    def _inputs(self, params: Mapping[str, Tensor], edges: Tensor) -> Tuple[tuple, tuple]:
        """The losses' inputs and a key that changes when any of them does (new tensor or an
        in-place write: `_version`), so a result computed ahead is used only for these values."""
        tensors = (params["means"], params["quats"], params["scales"])
        key = tuple((t.data_ptr(), t._version) for t in tensors) + (id(edges),)
        return key, tuple(t.detach() for t in tensors) + (self.step_graph(edges), self.length_scale(params))

    def terms(self, params: Mapping[str, Tensor], step: int) -> Optional[tuple]:
        """(L_nor, L_tan, dL/dmeans [N, 3], dL/dquats [N, 4]) of L = L_nor + L_tan over the current
        graph, computed at `step_begin` if the inputs are unchanged since, else now; None: graph off."""
        edges = self.current_edges(params, step)
        if edges is None or not edges.numel():
            return None
        key, inputs = self._inputs(params, edges)
        self.join()  # before a recompute too: the launched call writes the same outputs
        if self._terms is None or self._terms[0] != key:
            self._terms = (key, self._losses(*inputs))
        return self._terms[1]

    def loss(self, params: Mapping[str, Tensor], step: int, outputs: Mapping[str, Tensor],
             K: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """The weighted loss terms of a training step ({} while off)."""
        lam = self.weight(step)
        if lam <= 0:
            return {}
        if self.config.mode == "graph":
            terms = self.terms(params, step)
            if terms is None:
                return {}
            l_nor, l_tan, grad_means, grad_quats = terms
            if self.config.loss_reduction == "sum":
                lam = lam * paper_sum_factor(self.edges.shape[0])
            # one term, L_nor + L_tan, with the gradients computed alongside (no edge pass in backward)
            return {"nbr_graph": lam * PrecomputedLoss.apply(l_nor + l_tan, params["means"], params["quats"],
                                                             grad_means, grad_quats)}
        if self.config.mode == "depth-normal" and "normal_cam" in outputs:
            return {"depth_normal": lam * depth_normal_consistency_loss(outputs["depth"], outputs["normal_cam"], K,
                                                                        outputs["accumulation"])}
        return {}

    def metrics(self, params: Mapping[str, Tensor], step: int) -> Dict[str, Tensor]:
        """Unweighted L_nor and L_tan (the loss dict has lambda (L_nor + L_tan) as nbr_graph)."""
        if not self.graph_on(step):
            return {}
        terms = self.terms(params, step)
        if terms is None:
            return {}
        # copies: a CUDA graph's outputs are overwritten at its next replay
        return {"nbr_normal": terms[0].detach().clone(), "nbr_tangent": terms[1].detach().clone()}

    def join(self) -> None:
        """Wait for side-stream work (losses ahead, the modulation's commit) that reads the Gaussians."""
        self.side.join()

    @torch.no_grad()
    def after_densify(self, params: Mapping[str, Tensor], parent: Tensor, n_old: int,
                      attributes: Sequence[str] = ()) -> None:
        """Dynamic graph after gsplat's densification (and any budget prune): every row's parent
        row in `parent` [N_new]; children inherit edges (candidates from the parent's
        neighbourhood), then fresh Gaussians (of a parent with two or more copies) re-estimate
        `attributes` (rows of params, [N, 1]) from their neighbours. No graph yet: nothing to do."""
        if self.edges is None or self.config.mode != "graph":
            return
        cfg = self.config
        self.nodes = params["means"].shape[0]
        self.edges = update_graph_after_densify(
            self.edges, parent, params["means"].detach(), self.normals(params).detach(), params["curvature"][:, 0],
            k=cfg.k, r_max=self.radius_used,  # set by the build that made self.edges
            keep_fraction=cfg.keep_fraction,
        )
        copies = torch.bincount(parent, minlength=n_old)
        fresh = torch.nonzero(copies[parent] >= 2).squeeze(-1)
        if len(fresh):
            for name in attributes:
                values = params[name].data
                values[fresh] = interpolate_attributes(self.edges, values, fresh)
