"""The 3DGS model (stars-gs) and the surfel model (stars-surfels) train as they did before they became
siblings on one base: a fixed-seed CPU run of the tiny scene gives, step by step, the loss values
recorded in a fixture.

Both runs switch on what the base now holds for either representation (the neighbourhood graph and
its losses, L_bin, L_flat, densification with the graph kept in step, the sync-free step) and what
each keeps for itself (L_var on the 3DGS geometry pass; the surfels' distortion and normal terms).
The fixture was recorded with commit e0e12b5's classes (Stars2DGSModel then subclassed StarsGSModel):
`python tests/test_sibling_models.py SCENE OUT` records it again.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

FIXTURE = Path(__file__).parent / "fixtures" / "sibling_losses.json"
ITERATIONS = 30
COMMON = {
    "machine.device_type": "cpu",
    "machine.seed": 11,
    "pipeline.model.schedule": "fixed",
    "pipeline.model.num_downscales": 0,
    "pipeline.model.warmup_length": 5,
    "pipeline.model.refine_every": 10,
    "pipeline.model.stop_split_at": 25,
    "pipeline.model.densify_grad_thresh": 1e-6,
    "pipeline.model.sh_degree_interval": 10,
    "pipeline.model.neighbourhood.start": 4,
    "pipeline.model.neighbourhood.ramp": 10,
    "pipeline.model.neighbourhood.rebuild_every": 15,
    "pipeline.model.surf_start_step": 4,
    "pipeline.model.surf_ramp_steps": 10,
    "pipeline.model.surf_lambda_max": 0.1,
    "pipeline.model.flat_lambda": 0.01,
}
RUNS = {
    "stars-gs": {**COMMON, "pipeline.model.surf_var_weight": 0.01},  # L_var is off by default
    "stars-surfels": {**COMMON, "pipeline.model.dist_start_step": 4, "pipeline.model.normal_start_step": 4},
}
"""Every stage within 30 steps: two densifications (steps 10 and 20), the graph built at step 4 and
rebuilt at 15, L_bin and L_flat from step 4, and each representation's own terms from step 4."""


def train_and_record(scene: Path, out: Path, method: str) -> dict:
    """Train `method` for ITERATIONS steps; its per-step losses and its final Gaussian count."""
    from test_2dgs_model import record_losses

    from stars_gs_ns.training.launch import build_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: tiny tensors, and the same reduction order on every machine
    try:
        torch.manual_seed(0)
        config = build_config(scene, out, ITERATIONS, rasterizer="torch", experiment_name=method,
                              extra=RUNS[method], trainer=method)
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        losses = record_losses(trainer.pipeline.model)
        trainer.train()
        return {"losses": losses, "gaussians": trainer.pipeline.model.num_points}
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("method", sorted(RUNS))
def test_training_gives_the_losses_recorded_before_the_split(tiny_scene, tmp_path, method):
    want = json.loads(FIXTURE.read_text())[method]
    got = train_and_record(tiny_scene, tmp_path, method)
    assert got["gaussians"] == want["gaussians"]  # the same densification decisions
    assert len(got["losses"]) == len(want["losses"]) == ITERATIONS
    for step, (g, w) in enumerate(zip(got["losses"], want["losses"])):
        assert list(g) == list(w), step  # the same terms, summed in the same order
        np.testing.assert_allclose([g[k] for k in w], [w[k] for k in w], rtol=1e-4, atol=1e-7,
                                   err_msg=f"{method} step {step}")
    late = want["losses"][-1]  # the fixture does exercise what it is meant to
    assert {"nbr_graph", "surf_bin", "flat"} <= set(late)
    assert ("surf_var" in late) == (method == "stars-gs")
    assert ("distortion" in late and "normal_consistency" in late) == (method == "stars-surfels")


if __name__ == "__main__":  # record the fixture: python tests/test_sibling_models.py SCENE OUT
    sys.path.insert(0, str(Path(__file__).parent))
    scene, out = Path(sys.argv[1]), Path(sys.argv[2])
    FIXTURE.write_text(json.dumps({m: train_and_record(scene, out / m, m) for m in sorted(RUNS)}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
