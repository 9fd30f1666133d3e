"""The neighbourhood-aware Gaussian organization: the graph as a value and the per-step work over it.

`NeighbourhoodGraph` is the graph over one set of Gaussians (its edges, the adjacency the kernels
walk, L_tan's length scale, the radius and step of the build it descends from). It is never
changed in place: a rebuild or the carry-over after densification makes a new one, so whatever was
computed for a graph (the losses ahead, a captured CUDA graph) belongs to one value.

`NeighbourhoodStrategy` holds the current graph and does the neighbourhood's part of a training step.
The model reaches it through its densification strategy (`model.densify.StarsStrategy`), which
calls, in this order:

- `step_begin(params, step)`: before the render. (Re)builds the graph when missing, stale or due
  and launches L_nor / L_tan with their gradients (on the side stream on CUDA: they overlap the render).
- `loss(params, step, outputs, K)`: the loss terms (`nbr_graph` = lambda (L_nor + L_tan), its
  gradients computed ahead; or the depth-normal ablation's `depth_normal`).
- `metrics(params, step)`: unweighted L_nor and L_tan, for logging.
- `optimizer_step(optimizers, step, step_fn)`: the optimizers' step with the update modulation
  around it (the commit queued on the side stream on CUDA).
- `step_end()`: the side stream's work is done; before anything resizes or reads the Gaussians.
- `after_densify(params, parent, n_old, attributes)`: children inherit the graph from their
  parents; fresh Gaussians re-estimate their structure attributes from their new neighbourhood.

Every wait on the side stream is in this class. `params` is the model's `gauss_params` (means,
quats, scales, and the structure attributes). The graph is not saved with checkpoints: after a
load its node count no longer matches and the next active step rebuilds it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Literal, Mapping, NamedTuple, Optional, Sequence, Tuple, Type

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


@dataclass(frozen=True, eq=False)
class NeighbourhoodGraph:
    """The neighbourhood graph over one set of Gaussians, as a value (never changed in place)."""

    edges: Tensor
    """[E, 2] int64, i < j, over the `nodes` Gaussians (`graph` module docstring)."""
    nodes: int
    """The Gaussian count the graph is over; any other count makes it stale."""
    radius: float
    """The neighbour radius of the full build it descends from (the carry-overs keep it)."""
    built_at: int
    """The step of that build."""
    length_scale: Tensor
    """L_tan's length scale (scalar): the median edge length, or 1 for the paper's sums."""
    adjacency: Optional[Tensor] = None
    """`kernels.adjacency` of the edges where the Triton kernels walk it (accel auto, CUDA); else None."""

    @property
    def passes(self) -> Tensor:
        """What the per-step edge passes read: the adjacency where there is one, else the edge list."""
        return self.edges if self.adjacency is None else self.adjacency


class _Ahead(NamedTuple):
    """The losses launched at `step_begin`, valid while their inputs are what they were then."""

    graph: NeighbourhoodGraph
    versions: tuple
    terms: tuple


def _versions(tensors: Sequence[Tensor]) -> tuple:
    """Each tensor's memory and in-place write count: the one check that a result computed ahead
    (on the side stream) was computed from the values the Gaussians hold now."""
    return tuple((t.data_ptr(), t._version) for t in tensors)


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
        self.graph: Optional[NeighbourhoodGraph] = None
        """The current graph; None: none built yet."""
        self.scene_diagonal: Optional[float] = None
        """The scene's bounding-box diagonal (training frame) for `radius_from` diagonal, set by the
        model; None: the diagonal of the Gaussians' own bounding box."""
        self._ahead: Optional[_Ahead] = None
        self.side = SideStream(enabled=fast)
        self.modulator = ModulatedStep(fused=fast, side=self.side)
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

    def _graph(self, edges: Tensor, means: Tensor, radius: float, built_at: int) -> NeighbourhoodGraph:
        """The graph value of `edges` over the Gaussians at `means` [N, 3], with what the per-step
        passes read made once: L_tan's length scale (a median over the edges is a sort; per step
        it would cost more than the losses) and, where the kernels run, their adjacency."""
        nodes = means.shape[0]
        if self.config.loss_reduction == "sum" or not edges.numel():  # the paper's L_tan: no length scale
            scale = torch.ones((), device=means.device)
        else:
            scale = median_edge_length(means, edges)
        adjacency = None
        # beyond int32 offsets the torch passes read the edge list
        if (edges.numel() and self.accel == "auto" and kernels.usable(edges.device)
                and nodes + 1 + 2 * edges.shape[0] < 2**31):
            adjacency = kernels.adjacency(edges, nodes)
        return NeighbourhoodGraph(edges=edges, nodes=nodes, radius=radius, built_at=built_at, length_scale=scale,
                                  adjacency=adjacency)

    @torch.no_grad()
    def rebuild(self, params: Mapping[str, Tensor], step: int) -> NeighbourhoodGraph:
        """A full build over the current Gaussians (the radius re-read), made the current graph."""
        cfg = self.config
        radius = self.radius(params)
        means = params["means"].detach()
        # sigma of the edge score is the curvature (the paper's "normal and curvature similarity")
        edges = build_graph(means, self.normals(params).detach(), params["curvature"][:, 0], k=cfg.k, r_max=radius,
                            keep_fraction=cfg.keep_fraction)
        self.graph = self._graph(edges, means, radius, step)
        return self.graph

    def current_graph(self, params: Mapping[str, Tensor], step: int) -> Optional[NeighbourhoodGraph]:
        """The graph over the current Gaussians, rebuilt when missing, stale or due; None while off."""
        if not self.graph_on(step):
            return None
        graph, every = self.graph, self.config.rebuild_every
        # a graph over another count (e.g. after a checkpoint load) is stale; compared on the host:
        # no GPU sync per step
        if graph is None or graph.nodes != params["means"].shape[0] or (every > 0 and step - graph.built_at >= every):
            graph = self.rebuild(params, step)
        return graph

    # ---------------------------------------------------------------- the step
    def step_begin(self, params: Mapping[str, Tensor], step: int, training: bool = True) -> None:
        """Before the render: the graph up to date and, training, its losses launched."""
        self.side.join()
        graph = self.current_graph(params, step)
        if graph is not None and training and graph.edges.numel():
            tensors = self._loss_inputs(params)
            terms = self.side.run(self._losses, *tensors, graph.passes, graph.length_scale)  # overlaps the render
            self._ahead = _Ahead(graph, _versions(tensors), terms)

    @staticmethod
    def _loss_inputs(params: Mapping[str, Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
        return params["means"].detach(), params["quats"].detach(), params["scales"].detach()

    def terms(self, params: Mapping[str, Tensor], step: int) -> Optional[tuple]:
        """(L_nor, L_tan, dL/dmeans [N, 3], dL/dquats [N, 4]) of L = L_nor + L_tan over the current
        graph, computed at `step_begin` if the inputs are unchanged since, else now; None: graph off."""
        graph = self.current_graph(params, step)
        if graph is None or not graph.edges.numel():
            return None
        tensors = self._loss_inputs(params)
        self.side.join()  # before a recompute too: the launched call writes the same outputs
        ahead = self._ahead
        if ahead is None or ahead.graph is not graph or ahead.versions != _versions(tensors):
            self._ahead = _Ahead(graph, _versions(tensors), self._losses(*tensors, graph.passes, graph.length_scale))
        return self._ahead.terms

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
                lam = lam * paper_sum_factor(self.graph.edges.shape[0])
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

    def optimizer_step(self, optimizers: Mapping[str, torch.optim.Optimizer], step: int,
                       step_fn: Optional[Callable[[], None]] = None) -> Optional[Tensor]:
        """The training step's optimizer step: `step_fn` (default: each optimizer's `step()`) with
        the update modulation around it while the graph is on (`ModulatedStep.step`). Returns the
        weights [N], or None when nothing was modulated."""
        self.side.join()  # the losses computed ahead read the tensors Adam is about to write
        graph = self.graph if self.config.modulation and self.graph_on(step) else None
        if graph is not None and graph.nodes != self.modulator.rows(optimizers):
            graph = None  # not brought up to date for these Gaussians (no step_begin since they changed)
        return self.modulator.step(optimizers, None if graph is None else graph.passes, step_fn)

    def step_end(self) -> None:
        """Wait for the step's side-stream work (the losses ahead, the modulation's commit): before
        anything resizes or reads the Gaussians (densification, evaluation, a checkpoint)."""
        self.side.join()

    @torch.no_grad()
    def after_densify(self, params: Mapping[str, Tensor], parent: Tensor, n_old: int,
                      attributes: Sequence[str] = ()) -> None:
        """Dynamic graph after gsplat's densification (and any budget prune): every row's parent
        row in `parent` [N_new]; children inherit edges (candidates from the parent's
        neighbourhood), then fresh Gaussians (of a parent with two or more copies) re-estimate
        `attributes` (rows of params, [N, 1]) from their neighbours. No graph yet: nothing to do."""
        old = self.graph
        if old is None or self.config.mode != "graph":
            return
        cfg = self.config
        means = params["means"].detach()
        edges = update_graph_after_densify(old.edges, parent, means, self.normals(params).detach(),
                                           params["curvature"][:, 0], k=cfg.k, r_max=old.radius,
                                           keep_fraction=cfg.keep_fraction)
        self.graph = self._graph(edges, means, old.radius, old.built_at)
        copies = torch.bincount(parent, minlength=n_old)
        fresh = torch.nonzero(copies[parent] >= 2).squeeze(-1)
        if len(fresh):
            for name in attributes:
                values = params[name].data
                values[fresh] = interpolate_attributes(edges, values, fresh)
