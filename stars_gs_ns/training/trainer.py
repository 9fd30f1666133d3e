"""The stars-gs trainer: nerfstudio's Trainer, its optimizer step taken through the model, and a step
whose host work does not wait on the GPU.

nerfstudio's loop is kept as it is (callbacks, writer, evaluation, checkpoints). Its optimizer step
(`Optimizers.optimizer_scaler_step_some`, what `Trainer.train_iteration` calls after the backward
pass) runs inside `model.optimizer_step` (`ModelStepOptimizers`): the model applies the update
modulation around it, so the step the trainer takes is the modulated one.

With the model's `accel` auto the trainer changes two more things, both pure speed changes:

- every Adam of the Gaussian groups is torch's fused Adam (one kernel per parameter tensor instead
  of a dozen multi-tensor launches; the same update to float rounding);
- the model computes its training metrics (PSNR, the graph's unweighted terms) only on the steps
  the writer logs them, so the other steps launch none of that work.

Whatever the accel, TensorBoard's event writing is made cheaper (`fast_events`: records checksummed
in C, and room for 1000 pending records instead of 10): the same event files, less host time.

The rest of the sync-free step lives where the work is (`model.densify.SteadyStrategy`, the
model's loss and camera set-up, the datamanager's host-side image sizes). `accel` eager keeps
nerfstudio's stock step: the reference the speed changes are tested against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Dict, List, Type

from torch.cuda.amp.grad_scaler import GradScaler

from nerfstudio.engine.optimizers import AdamOptimizerConfig, Optimizers
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.misc import step_check

from stars_gs_ns.data.seed_features import forward_model_options
from stars_gs_ns.training.fast_events import install_fast_crc, tensorboard_queue


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """Adam through torch's fused kernel (`torch.optim.Adam(fused=True)`)."""

    fused: bool = True


def fused_optimizers(optimizers: Dict[str, Dict]) -> Dict[str, Dict]:
    """A copy of a trainer's optimizer table with every plain Adam made fused (other optimizers,
    and Adams with options the fused kernel lacks, are kept)."""
    out = {}
    for name, group in optimizers.items():
        opt = group.get("optimizer")
        if type(opt) is AdamOptimizerConfig:
            opt = FusedAdamOptimizerConfig(**{f.name: getattr(opt, f.name) for f in dataclasses.fields(opt)})
        out[name] = {**group, "optimizer": opt}
    return out


class ModelStepOptimizers(Optimizers):
    """nerfstudio's Optimizers whose training step runs inside the model's `optimizer_step` (where
    a model has one): the trainer's step is then the one the model modulates."""

    def __init__(self, config: Dict, param_groups: Dict, model) -> None:
        super().__init__(config, param_groups)
        self.model = model

    def optimizer_scaler_step_some(self, grad_scaler: GradScaler, param_groups: List[str]) -> None:
        step = super().optimizer_scaler_step_some
        around = getattr(self.model, "optimizer_step", None)
        if around is None:
            step(grad_scaler, param_groups)
        else:
            around(lambda: step(grad_scaler, param_groups))


def lean_step(model) -> bool:
    """Whether `model` trains with the sync-free step (a stars-gs model with `accel` auto)."""
    return getattr(model, "sync_free_step", False)


@dataclass
class StarsTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig, building :class:`StarsTrainer`."""

    _target: Type = field(default_factory=lambda: StarsTrainer)
    fused_adam: bool = True
    """With the model's accel auto: the Gaussians' Adams through torch's fused kernel. The update
    is the same to float rounding (~1e-7 after 300 steps), but over a densifying run those ulps
    move a few Gaussians across the split thresholds, so runs compared bit for bit turn it off."""


class StarsTrainer(Trainer):
    """See the module docstring."""

    config: StarsTrainerConfig

    def setup(self, test_mode="val") -> None:
        """nerfstudio's set-up, with TensorBoard writing the same records for less host time; the
        model's partition and feature options reach the dataparser, which reads them."""
        forward_model_options(self.config.pipeline)
        install_fast_crc()  # TensorBoard's pure-Python CRC: tens of µs a scalar, ~0.1 s an eval image
        with tensorboard_queue():  # a 10-record queue makes the loop wait on TensorBoard's thread
            super().setup(test_mode)

    def setup_optimizers(self) -> Optimizers:
        table = self.config.optimizers.copy()
        if self.config.fused_adam and lean_step(self.pipeline.model):
            table = fused_optimizers(table)
        return ModelStepOptimizers(table, self.pipeline.get_param_groups(), self.pipeline.model)

    def train_iteration(self, step: int):
        model = self.pipeline.model
        if lean_step(model):
            model.metrics_due = step_check(step, self.config.logging.steps_per_log, run_at_zero=True)
        try:
            return super().train_iteration(step)
        finally:
            model.metrics_due = True  # evaluation and other callers always get metrics

