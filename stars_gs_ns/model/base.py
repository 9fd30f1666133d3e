"""StarsBaseModel: what the 3DGS model (`stars_gs.StarsGSModel`) and the surfel model
(`two_dgs.Stars2DGSModel`) share, so that either representation takes the neighbourhood organization
(D) and the adaptive surface regularization (E).

The base is splatfacto with a device-agnostic, offline set-up (no `.cuda()`, no LPIPS download),
seed Gaussians carrying persistent structure attributes (planarity, curvature) and, optionally, their
shortest axes on the seed points' normals (tensors in the dataparser's metadata,
`data/seed_features.py`: the model reads no partition or COLMAP file), one strategy for gsplat's
densification and the neighbourhood (`densify.StarsStrategy`; the model calls it at each stage of the
step and steps its optimizers through `optimizer_step`), L_bin and L_flat, the photometric
(region-masked, sync-free) losses, metrics and evaluation images. A subclass renders: `_render`
rasterizes its representation, and it gives its own median depth, densification gradient key
(`gradient_key`) and run-length schedule (`run_schedule`).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
from torch.nn import Parameter
from torchmetrics.image import PeakSignalNoiseRatio
from typing_extensions import Annotated

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.model_components.lib_bilagrid import BilateralGrid
from nerfstudio.models.splatfacto import (
    RGB2SH,
    SplatfactoModel,
    SplatfactoModelConfig,
    num_sh_bases,
    random_quat_tensor,
)
from nerfstudio.utils.colors import get_color
from nerfstudio.utils.rich_utils import CONSOLE

from stars_gs_ns import render
from stars_gs_ns.evaluation.lpips import LazyLPIPS
from stars_gs_ns.geometry.gaussians import gaussian_normals, quats_from_normals
from stars_gs_ns.data import seed_features
from stars_gs_ns.model import budget, camera_tensors, densify
from stars_gs_ns.model.ray_bundle import camera_from_ray_bundle
from stars_gs_ns.model.schedule import follow_run_length, schedule_line
from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig, NeighbourhoodStrategy
from stars_gs_ns.partition.features import DENSITY_QUANTILE, covariance_features
from stars_gs_ns.partition.io import scene_diagonal
from stars_gs_ns.regularization.photometric import masked_photometric_loss, masked_psnr
from stars_gs_ns.regularization.surface import binarization_loss, flatness_loss
from stars_gs_ns.regularization.ssim import SSIM
from stars_gs_ns.regularization.weights import ramp_weight
from stars_gs_ns.utils.checkpoints import allow_nerfstudio_checkpoints
from stars_gs_ns.utils.legacy_options import REMOVED_SPEED_MESSAGE, removed_speed_aliases, upgrade_flat_options

# Loading the config.yml of any stars model imports this module (through its model's module) before
# any checkpoint is read.
allow_nerfstudio_checkpoints()

# Per-Gaussian attributes that are carried through densification but never optimized.
STRUCTURE_ATTRIBUTES = ("planarity", "curvature")


@dataclass
class StarsBaseModelConfig(SplatfactoModelConfig):
    """The options both representations read: set-up, neighbourhood (D), surface regularization (E),
    densification rhythm, schedule, budget."""

    _target: Type = field(default_factory=lambda: StarsBaseModel)
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    """auto: gsplat on CUDA, the pure-torch rasterizer on CPU."""
    feature_knn: int = seed_features.FEATURE_KNN
    """Neighbours (within feature_r_max_fraction x the scene diagonal, widened where the points are
    sparse) from which the seed points' planarity, curvature and robust normals are derived: the
    same features `stars-gs partition` computes with its --knn and --r-max-fraction. The stars-colmap
    dataparser computes those of the SfM points (the trainer forwards this value to its feature_knn);
    the model uses it for seeds without them (random seeds, other dataparsers)."""
    feature_r_max_fraction: float = seed_features.FEATURE_R_MAX_FRACTION
    """The seed features' neighbourhood radius as a share of the scene diagonal (the paper's 0.005);
    forwarded like feature_knn."""
    align_init_to_normals: bool = True
    """Seed Gaussians get their shortest axis along the seed points' normal (scales flattened
    along it by init_flatten); off: splatfacto's random rotations and isotropic scales."""
    partition: Optional[Path] = None
    """A partition folder (`stars-gs partition`): its robust normals, planarity and curvature
    initialise the seed Gaussians they cover (matched by COLMAP point id); others use kNN features.
    The stars-colmap dataparser reads it (its `partition`: the trainer forwards this value there);
    the model itself takes the features from the metadata."""
    init_flatten: float = 0.2
    """Scale along the normal relative to the in-plane scales at initialisation."""
    neighbourhood: NeighbourhoodConfig = field(default_factory=NeighbourhoodConfig)
    """Neighbourhood constraints: `neighbourhood.mode` graph (L_nor + L_tan + update modulation),
    depth-normal or off (ablations), and the graph's options."""
    accel: Literal["auto", "eager"] = "auto"
    """auto: a training step that does not wait on the GPU (fused Adam, metrics on logging steps only,
    no host syncs: `training/trainer.py`) and, on CUDA, the neighbourhood's per-step work on its
    fastest measured path (Triton edge kernels, torch.compile, CUDA-graph replay, a side stream);
    eager: nerfstudio's stock step and plain torch ops (debugging; the reference the fast paths are
    tested against)."""
    removed_speed_switch: Annotated[Optional[str], removed_speed_aliases()] = None
    """Removed: the nbr-backend/compile/overlap/triton/cuda-graphs/spatial-order switches are
    --pipeline.model.accel now."""
    surface_reg: Literal["adaptive", "uniform", "none"] = "adaptive"
    """Surface regularization (L_bin, and L_var on 3DGS): curvature/planarity-adaptive weights,
    uniform weights (ablation) or off (ablation)."""
    surf_lambda_max: float = 0.01
    surf_start_step: int = 15000
    surf_ramp_steps: int = 7000
    """lambda_surf ramps linearly from 0.5 to 1 x surf_lambda_max over this many steps after the start."""
    surf_bin_weight: float = 1.0
    """Weight of L_bin inside L_surf (0: L_var alone on 3DGS, nothing on surfels)."""
    flat_lambda: float = 0.0
    """Weight of L_flat = mean(s_min / s_max), our addition (PGSR/GOF flatten Gaussians the same
    way): 0 = off (the paper). Applies from flat_start_step."""
    flat_start_step: int = 0
    refine_every: int = 250
    """Densify every this many steps (the paper's 250; splatfacto: 100); the graph is updated after each."""
    reset_alpha_every: int = 12
    """Reset opacities every this many densifications: 12 x 250 keeps splatfacto's 3,000 steps."""
    schedule: Literal["run-length", "fixed"] = "run-length"
    """run-length: the step options still at their 30,000-step defaults (neighbourhood and surface
    starts and ramps, graph rebuilds, densification and warm-ups) are scaled to the trainer's
    --max-num-iterations when training starts (`model.schedule.run_schedule`, the benchmark's
    and `stars-gs train`'s schedule); fixed: every step option is used as given."""
    max_gaussians: Optional[int] = None
    """Gaussian budget: the model never holds more than this many Gaussians after a densification
    (refine) step; when densification grows past it, the lowest-opacity Gaussians are pruned down to
    it (their structure attributes and graph nodes with them). Seed points beyond it are cut at
    set-up to a fixed random subset (`model/budget.py` says why). None: no budget."""

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        """The one check of the options that a type alone does not say; run by every way a config is
        made (construction and `dataclasses.replace`, a config.yml load) and at model set-up (after
        a script's direct assignment)."""
        budget.check_max_gaussians(self.max_gaussians)
        if self.removed_speed_switch is not None:
            raise ValueError(REMOVED_SPEED_MESSAGE)

    def __setstate__(self, state: Dict) -> None:
        # a config.yml from before the neighbourhood options were nested (yaml.Loader calls this)
        self.__dict__.update(upgrade_flat_options(state, NeighbourhoodConfig))
        self.check()


class StarsBaseModel(SplatfactoModel, metaclass=abc.ABCMeta):
    """The Gaussian model both STARS-GS representations build on: splatfacto with the neighbourhood
    organization and the surface regularization (docs/method.md). Abstract: a subclass renders
    (`_render`, `get_median_depth`) and names its `gradient_key` and `run_schedule`."""

    config: StarsBaseModelConfig
    gradient_key: str
    """The rasterizer's `info` entry whose 2D gradient drives densification (the subclass's)."""
    run_schedule: Callable[[int], Dict[str, object]]
    """Step options scaled to the run's length (with `schedule` run-length): dotted name -> value."""

    # ---------------------------------------------------------------- set-up
    def populate_modules(self):
        # Splatfacto's version calls .cuda() and builds LPIPS (downloads AlexNet); this one does
        # neither, so the model builds on CPU-only and offline machines.
        cfg = self.config
        cfg.check()
        if self.seed_points is not None and not cfg.random_init:
            means = self.seed_points[0].float()
            seed_rgb = self.seed_points[1]
        else:
            means = (torch.rand((cfg.num_random, 3)) - 0.5) * cfg.random_scale
            seed_rgb = None
        all_means = means
        # the SfM points' features and the site's diagonal, from the stars-colmap dataparser (a partition's
        # on region runs: StarsGSDataManager)
        meta = self.kwargs.get("metadata") or {}
        seeded = self.seed_points is not None and not cfg.random_init
        # the budget from the start: seed Gaussians share one opacity, so a fixed random subset
        seed_rows = budget.seed_keep_rows(means.shape[0], cfg.max_gaussians)
        if seed_rows is not None:
            CONSOLE.log(f"max_gaussians {cfg.max_gaussians}: keeping a fixed random subset of the {means.shape[0]} "
                        "seed points")
            means = means[seed_rows]
            seed_rgb = None if seed_rgb is None else seed_rgb[seed_rows]
        scene_diag = (float(meta[seed_features.DIAGONAL]) if seeded and seed_features.DIAGONAL in meta
                      else scene_diagonal(all_means.double().numpy()))
        n = means.shape[0]
        distances, _ = self.k_nearest_sklearn(means, 3)
        avg_dist = torch.from_numpy(distances).mean(dim=-1, keepdim=True).clamp_min(1e-7)
        dim_sh = num_sh_bases(cfg.sh_degree)
        if seed_rgb is not None and seed_rgb.shape[0] > 0:
            rgb = seed_rgb.float() / 255.0
            shs = torch.zeros((n, dim_sh, 3))
            shs[:, 0, :] = RGB2SH(rgb) if cfg.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            features_dc, features_rest = shs[:, 0, :], shs[:, 1:, :]
        else:
            features_dc, features_rest = torch.rand(n, 3), torch.zeros((n, dim_sh - 1, 3))
        shape = self._seed_features(means, meta, seed_rows, seeded)
        if cfg.partition is not None and seeded and meta.get(seed_features.SOURCE) != "partition":
            CONSOLE.log(f"[yellow]partition {cfg.partition}: the stars-colmap dataparser reads it (its --partition; "
                        "the stars-gs trainer forwards the model's), so these seeds take the metadata's features")
        scales = torch.log(avg_dist.repeat(1, 3))
        quats = random_quat_tensor(n)
        if cfg.align_init_to_normals and self.seed_points is not None and not cfg.random_init:
            quats = quats_from_normals(torch.from_numpy(shape["normal"]).float())
            scales[:, 2] += math.log(cfg.init_flatten)  # local z = the normal: the shortest axis
        self.gauss_params = torch.nn.ParameterDict(
            {
                "means": Parameter(means),
                "scales": Parameter(scales),
                "quats": Parameter(quats),
                "features_dc": Parameter(features_dc),
                "features_rest": Parameter(features_rest),
                "opacities": Parameter(torch.logit(0.1 * torch.ones(n, 1))),
                # not optimized, so no optimizer (an Adam step costs launches every step even at lr 0)
                "planarity": Parameter(torch.from_numpy(shape["planarity"]).float()[:, None], requires_grad=False),
                "curvature": Parameter(torch.from_numpy(shape["curvature"]).float()[:, None], requires_grad=False),
            }
        )
        self.camera_optimizer = cfg.camera_optimizer.setup(num_cameras=self.num_train_data, device="cpu")

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = SSIM(data_range=1.0)  # pytorch_msssim's values, its ten convolutions as two
        self.lpips = LazyLPIPS()
        self.step = 0
        self.crop_box = None
        if cfg.background_color == "random":
            self.background_color = torch.tensor([0.1490, 0.1647, 0.2157])  # viser's background
        else:
            self.background_color = get_color(cfg.background_color)
        if cfg.use_bilateral_grid:
            self.bil_grids = BilateralGrid(
                num=self.num_train_data, grid_X=cfg.grid_shape[0], grid_Y=cfg.grid_shape[1], grid_W=cfg.grid_shape[2]
            )
        self.metrics_due = True
        """Whether this training step computes its metrics (the stars-gs trainer clears it on the
        steps the writer does not log, with `accel` auto)."""
        neighbourhood = cfg.neighbourhood.setup(accel=cfg.accel)
        neighbourhood.scene_diagonal = scene_diag
        self._make_strategy(neighbourhood)

    def get_training_callbacks(self, training_callback_attributes):
        trainer = getattr(training_callback_attributes, "trainer", None)
        total = getattr(getattr(trainer, "config", None), "max_num_iterations", None)
        if total is not None:
            self.follow_run_length(int(total), trainer.config)
        return super().get_training_callbacks(training_callback_attributes)

    def follow_run_length(self, iterations: int, trainer_config=None) -> Dict[str, object]:
        """Scale the schedule to a run of `iterations` steps (with `schedule` run-length), rebuild the
        densification strategy from it and print it; the trainer config's config.yml is rewritten
        when anything changed, so evaluation and reloads read the schedule that ran."""
        cfg = self.config
        changed = follow_run_length(cfg, iterations, self.run_schedule) if cfg.schedule == "run-length" else {}
        if changed:
            self._make_strategy()
            if trainer_config is not None and hasattr(trainer_config, "save_config"):
                trainer_config.save_config()
        CONSOLE.log(schedule_line(cfg, iterations))
        return changed

    def _make_strategy(self, neighbourhood: Optional[NeighbourhoodStrategy] = None) -> None:
        """The strategy (and a fresh state) from the config; the neighbourhood, with its graph, is
        the current strategy's unless one is given."""
        cfg = self.config
        if neighbourhood is None:
            neighbourhood = self.strategy.neighbourhood
        self.strategy = densify.make_strategy(cfg, self.num_train_data, self.gradient_key, steady=self.sync_free_step,
                                              neighbourhood=neighbourhood, structure=STRUCTURE_ATTRIBUTES)
        self.strategy_state = self.strategy.initialize_state(scene_scale=1.0)

    @property
    def neighbourhood(self) -> NeighbourhoodStrategy:
        """The strategy's neighbourhood part (its graph, losses and modulation), for inspection."""
        return self.strategy.neighbourhood

    def _seed_features(self, means: torch.Tensor, meta: Dict, seed_rows: Optional[torch.Tensor],
                       from_points: bool) -> Dict:
        """Planarity, curvature and normals [M] of the seed Gaussians: with `from_points` (the seeds are
        the SfM points) the metadata's features of those points (`data/seed_features.py`), and for
        the seeds without them (random seeds, other dataparsers, points a partition does not hold)
        covariance features of the seeds with the same k and radius rule."""
        cfg = self.config
        keys = seed_features.FEATURE_KEYS
        known = None
        if from_points and seed_features.KNOWN in meta and all(k in meta for k in keys.values()):
            rows = slice(None) if seed_rows is None else seed_rows.numpy()
            known = np.asarray(meta[seed_features.KNOWN])[rows]
            given = {name: np.asarray(meta[key], np.float64)[rows] for name, key in keys.items()}
            if known.all():
                return given
        xyz = means.double().numpy()
        shape = covariance_features(xyz, k=cfg.feature_knn, r_max=cfg.feature_r_max_fraction * scene_diagonal(xyz),
                                    density_quantile=DENSITY_QUANTILE)
        if known is not None:
            for name in keys:
                shape[name][known] = given[name][known]
        return shape

    def load_state_dict(self, state_dict, **kwargs):
        super().load_state_dict(state_dict, **kwargs)  # splatfacto re-creates every Gaussian tensor
        for name in STRUCTURE_ATTRIBUTES:
            self.gauss_params[name].requires_grad_(False)

    @property
    def sync_free_step(self) -> bool:
        """Whether training runs the step without host syncs (`accel` auto; `training/trainer.py`)."""
        return self.config.accel == "auto"

    @property
    def planarity(self) -> torch.Tensor:
        return self.gauss_params["planarity"]

    @property
    def curvature(self) -> torch.Tensor:
        return self.gauss_params["curvature"]

    @property
    def backend(self) -> render.Backend:
        return render.resolve_backend(self.config.rasterizer, self.device)

    # ---------------------------------------------------------------- rendering
    def _camera_tensors(self, camera: Cameras) -> Tuple[torch.Tensor, torch.Tensor, int, int]:
        """World-to-camera [1, 4, 4], intrinsics [1, 3, 3], width, height at the current scale."""
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            c2w = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w = camera.camera_to_worlds
        scale = 1 / self._get_downscale_factor()
        # nerfstudio's rescale/get_viewmat/get_intrinsics_matrices values, built without host syncs
        W, H = camera_tensors.image_size(camera, scale)
        return camera_tensors.world_to_camera(c2w), camera_tensors.intrinsics(camera, scale).to(self.device), W, H

    def _crop_ids(self) -> Optional[torch.Tensor]:
        if self.crop_box is not None and not self.training:
            return self.crop_box.within(self.means).squeeze()
        return None

    def _params(self, crop_ids: Optional[torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Every Gaussian tensor, cut to the crop box's rows when `crop_ids` (`_crop_ids`) names them."""
        return {k: (v if crop_ids is None else v[crop_ids]) for k, v in self.gauss_params.items()}

    def _gaussian_colors(self, means, features, viewmat, backend) -> torch.Tensor:
        """Per-Gaussian RGB [N, 3] for one camera, evaluated outside the rasterizer so that the
        geometry channels can share its pass."""
        if self.config.sh_degree > 0:
            degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
            # the camera centre -R^T t of the world-to-camera matrix (linalg.inv checks for
            # singular input: a host sync every step)
            cam_center = -viewmat[0, :3, :3].T @ viewmat[0, :3, 3]
            dirs = means - cam_center[None, :]
            return torch.clamp_min(render.eval_sh(backend, degree, dirs, features) + 0.5, 0.0)
        return torch.sigmoid(features[:, 0, :])

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, List]]:
        """One camera's render: the subclass's `_render` of the (cropped) Gaussians, composited over
        the background (through the bilateral grid of a training view), with its own outputs."""
        if not isinstance(camera, Cameras):
            CONSOLE.print(f"[red]{type(self).__name__}.get_outputs needs a Cameras object")
            return {}
        viewmat, K, W, H = self._camera_tensors(camera)
        self.last_size = (H, W)
        self.last_K = K[0]
        crop_ids = self._crop_ids()
        if crop_ids is not None and crop_ids.sum() == 0:
            return self.get_empty_outputs(W, H, self.background_color)
        colour, alpha, own = self._render(self._params(crop_ids), viewmat, K, W, H)
        if self.training:  # densification reads the gradient of info[gradient_key]
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step,
                                            self.info)
        background = self._get_background_color()
        rgb = torch.clamp(colour + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training:
            if camera.metadata is not None and "cam_idx" in camera.metadata:
                rgb = self._apply_bilateral_grid(rgb[None], camera.metadata["cam_idx"], H, W)[0]
        outputs: Dict[str, Union[torch.Tensor, List]] = {
            "rgb": rgb,
            "accumulation": alpha,
            "background": background.expand(H, W, 3) if not self.training else background,
        }
        outputs.update(own)
        return outputs

    @abc.abstractmethod
    def _render(self, params: Dict[str, torch.Tensor], viewmat: torch.Tensor, K: torch.Tensor, W: int, H: int
                ) -> Tuple[torch.Tensor, torch.Tensor, Dict[str, torch.Tensor]]:
        """Rasterize `params` (Gaussian tensors) for one camera: colour [H, W, 3] before the background,
        alpha [H, W, 1] and the representation's own outputs; sets `self.info` (densification's input)."""

    # ---------------------------------------------------------------- schedules and the step
    def surface_weight(self, step: Optional[int] = None) -> float:
        cfg = self.config
        if cfg.surface_reg == "none":
            return 0.0
        return ramp_weight(self.step if step is None else step, cfg.surf_start_step, cfg.surf_ramp_steps,
                           cfg.surf_lambda_max)

    def gaussian_normals(self) -> torch.Tensor:
        """[N, 3] differentiable normals (shortest axes) of all Gaussians."""
        return gaussian_normals(self.quats, torch.exp(self.scales))

    def step_cb(self, optimizers, step):
        super().step_cb(optimizers, step)
        self.strategy.step_begin(self.gauss_params, self.step, self.training)

    def optimizer_step(self, step_fn: Optional[Callable[[], None]] = None) -> None:
        """The training step's optimizer step: `step_fn` steps the optimizers (default: `step()` of
        each of the model's), with the update modulation around it. The stars-gs trainer takes its
        step through here; a loop of one's own calls it in place of stepping the optimizers."""
        self.strategy.optimizer_step(self.optimizers, self.step, step_fn)

    def step_post_backward(self, step):
        self.strategy.step_post_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)

    # ---------------------------------------------------------------- losses
    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        """Photometric loss, surface terms (E), L_flat and the neighbourhood's losses (D), in the order
        nerfstudio sums them; subclasses add their own terms after these."""
        if "mask" in batch:
            loss = self._masked_loss_dict(outputs, batch)
        elif self.sync_free_step and not (self.config.use_scale_regularization or self.config.use_bilateral_grid):
            loss = self._photometric_loss_dict(outputs, batch)
        else:
            loss = super().get_loss_dict(outputs, batch, metrics_dict)
        surf = self.surface_weight() if self.training else 0.0
        if surf > 0:
            loss.update(self._surface_losses(outputs, surf))
        if self.training and self.config.flat_lambda > 0 and self.step >= self.config.flat_start_step:
            loss["flat"] = self.config.flat_lambda * flatness_loss(torch.exp(self.scales))
        if self.training:
            loss.update(self.strategy.loss(self.gauss_params, self.step, outputs, self.last_K))
        return loss

    def _surface_losses(self, outputs, surf: float) -> Dict[str, torch.Tensor]:
        """The surface terms at weight lambda_surf = `surf` > 0: L_bin over the Gaussians this view sees
        (the 3DGS model adds L_var after it)."""
        cfg = self.config
        if not cfg.surf_bin_weight > 0:
            return {}
        radii = self.info["radii"]
        visible = radii.reshape(radii.shape[0], radii.shape[1], -1).amax(-1)[0] > 0
        return {"surf_bin": surf * cfg.surf_bin_weight * binarization_loss(
            torch.sigmoid(self.opacities)[:, 0], visible, self.planarity[:, 0], cfg.surface_reg)}

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        if self.training and not self.metrics_due:
            return {}
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            metrics.update(self.strategy.metrics(self.gauss_params, self.step))
        if "mask" in batch:  # region runs: training PSNR over the region's pixels
            metrics["psnr"] = masked_psnr(outputs["rgb"], self.composite_with_background(
                self.get_gt_img(batch["image"]), outputs["background"]),
                self._region_mask(batch))
        return metrics

    def _region_mask(self, batch) -> torch.Tensor:
        """The batch's mask at the current resolution: a coarse pixel of the early downscaled steps
        counts only when its whole block is inside (its averaged colour must not mix in outside)."""
        return self._downscale_if_required(batch["mask"].float()).to(self.device) > 1.0 - 1e-6

    def _photometric_loss_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        """Splatfacto's loss without its per-step host syncs (its zero scale_reg is a CPU tensor
        copied to the GPU) and with its SSIM in a few launches (`regularization.ssim`): the same values."""
        gt = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        pred = outputs["rgb"]
        l1 = torch.abs(gt - pred).mean()
        sim = 1 - self.ssim(gt.permute(2, 0, 1)[None, ...], pred.permute(2, 0, 1)[None, ...])
        lam = self.config.ssim_lambda
        loss = {"main_loss": (1 - lam) * l1 + lam * sim, "scale_reg": pred.new_zeros(())}
        if self.training:
            self.camera_optimizer.get_loss_dict(loss)
        return loss

    def _masked_loss_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        """Splatfacto's L1 + SSIM loss inside a region mask, normalized by the mask's area."""
        if self.config.use_scale_regularization or self.config.use_bilateral_grid:
            raise ValueError("region masks do not support use_scale_regularization / use_bilateral_grid; "
                             "turn them off for region training")
        gt = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        mask = self._region_mask(batch)
        loss = {"main_loss": masked_photometric_loss(outputs["rgb"], gt, mask, self.ssim, self.config.ssim_lambda)}
        if self.training:
            self.camera_optimizer.get_loss_dict(loss)
        return loss

    # ---------------------------------------------------------------- exports
    @abc.abstractmethod
    def get_median_depth(self, camera: Cameras, surface: render.MedianSurface = "centre",
                         threshold: float = 0.5) -> torch.Tensor:
        """Median depth [H, W, 1] of one camera at full resolution (0 where no surface), what the mesh
        stage fuses: each representation's own."""

    @torch.no_grad()
    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle) -> Dict[str, torch.Tensor]:
        """Render a full-image pinhole ray bundle with the rasterizer (what `ns-export tsdf` and
        `poisson` call; splatfacto leaves this empty). `stars-gs export mesh` is the scalable path."""
        camera = camera_from_ray_bundle(camera_ray_bundle).to(self.device)
        return self.get_outputs_for_camera(camera)

    def get_rgba_image(self, outputs: Dict[str, torch.Tensor], output_name: str = "rgb") -> torch.Tensor:
        """RGBA [H, W, 4]: the rendered colour with the accumulated opacity as alpha (nerfstudio's
        base version reads a NeRF renderer this model does not have)."""
        return torch.cat((outputs[output_name], outputs[output_name.replace("rgb", "accumulation")]), dim=-1)

    # ---------------------------------------------------------------- metrics
    def get_image_metrics_and_images(
        self, outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, torch.Tensor]]:
        gt_rgb = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        predicted_rgb = outputs["rgb"]
        combined_rgb = torch.cat([gt_rgb, predicted_rgb], dim=1)
        gt = torch.moveaxis(gt_rgb, -1, 0)[None, ...]
        pred = torch.moveaxis(predicted_rgb, -1, 0)[None, ...]
        metrics = {"psnr": float(self.psnr(gt, pred).item()), "ssim": float(self.ssim(gt, pred))}
        if "mask" in batch:  # region runs: PSNR over the region's pixels
            metrics["psnr"] = float(masked_psnr(predicted_rgb, gt_rgb, batch["mask"].to(self.device).bool()))
        lpips = self.lpips(gt, pred)
        if lpips is not None:  # unavailable offline: reported by omission, never as 0
            metrics["lpips"] = float(lpips)
        return metrics, {"img": combined_rgb}
