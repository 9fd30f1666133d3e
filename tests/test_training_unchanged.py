"""The fixed-seed CPU training of the tiny scene ends with the Gaussians recorded in a fixture, so a
change meant to leave training alone fails here when it does not.

The run switches on every stage of the training step: densification, the graph (built, updated
after each densification and rebuilt), its losses, the update modulation and the surface terms.
The fixture can be recorded with the flat option names too (`old`, below): both give the same run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_training.json"
ITERATIONS = 120
# every neighbourhood and surface stage inside the 120 steps, graph rebuilt twice
OVERRIDES = {
    "pipeline.model.num_downscales": 0,
    "pipeline.model.warmup_length": 10,
    "pipeline.model.refine_every": 15,
    "pipeline.model.stop_split_at": 80,
    "pipeline.model.sh_degree_interval": 30,
    "pipeline.model.densify_grad_thresh": 2e-4,
    "pipeline.model.neighbourhood.start": 20,
    "pipeline.model.neighbourhood.ramp": 40,
    "pipeline.model.neighbourhood.rebuild_every": 40,
    "pipeline.model.neighbourhood.lambda_max": 0.1,
    "pipeline.model.surf_start_step": 50,
    "pipeline.model.surf_ramp_steps": 30,
    "pipeline.model.surf_lambda_max": 0.1,
    "pipeline.model.surf_var_weight": 0.01,  # L_var is off by default; the fixture runs it
    "machine.seed": 7,
    "pipeline.model.schedule": "fixed",  # the steps above as given, the rest at their defaults
    # fused Adam rounds differently from the Adam the fixture was recorded with (test_step_speed
    # compares the two); everything else of the sync-free step (accel auto) is in the run
    "fused_adam": False,
}
ROWS = 6  # leading rows stored verbatim besides the per-parameter sums


def train_and_summarise(scene: Path, out: Path, overrides=OVERRIDES, device: str = "cpu", rasterizer: str = "torch",
                        iterations: int = ITERATIONS) -> dict:
    """Train, load the final checkpoint and reduce its Gaussians to a few numbers (on CUDA with gsplat:
    `benchmarks/bench_parity.py`)."""
    from stars_gs_ns.training.launch import train_stars_gs

    torch.manual_seed(0)
    config = train_stars_gs(data=scene, output_dir=out, iterations=iterations, rasterizer=rasterizer,
                            experiment_name="fixture", extra={**overrides, "machine.device_type": device})
    ckpt = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))[-1]
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["pipeline"]
    summary = {}
    for key, value in sorted(state.items()):
        if ".gauss_params." not in key:
            continue
        name = key.rsplit(".", 1)[-1]
        v = value.detach().double().reshape(value.shape[0], -1)
        summary[name] = {"rows": int(v.shape[0]), "sum": float(v.sum()), "abs_sum": float(v.abs().sum()),
                         "head": v[:ROWS].tolist()}
    return summary


def test_tiny_training_ends_with_the_gaussians_recorded_before_the_move(tiny_scene, tmp_path):
    want = json.loads(FIXTURE.read_text())
    got = train_and_summarise(tiny_scene, tmp_path)
    assert sorted(got) == sorted(want)
    for name, w in want.items():
        g = got[name]
        assert g["rows"] == w["rows"], name  # the same densification decisions
        scale = max(1.0, abs(w["abs_sum"]))
        assert abs(g["sum"] - w["sum"]) <= 1e-4 * scale, (name, g["sum"], w["sum"])
        assert abs(g["abs_sum"] - w["abs_sum"]) <= 1e-4 * scale, (name, g["abs_sum"], w["abs_sum"])
        np.testing.assert_allclose(np.array(g["head"]), np.array(w["head"]), rtol=1e-4, atol=1e-5, err_msg=name)


if __name__ == "__main__":  # record the fixture: python tests/test_training_unchanged.py SCENE OUT [old]
    scene, out = Path(sys.argv[1]), Path(sys.argv[2])
    overrides = OVERRIDES
    if len(sys.argv) > 3 and sys.argv[3] == "old":  # the flat names (utils.legacy_options)
        old = {"start": "nbr_start_step", "ramp": "nbr_ramp_steps", "rebuild_every": "nbr_rebuild_every",
               "lambda_max": "nbr_lambda_max"}
        overrides = {(f"pipeline.model.{old[k.rsplit('.', 1)[1]]}" if ".neighbourhood." in k else k): v
                     for k, v in OVERRIDES.items()}
    FIXTURE.write_text(json.dumps(train_and_summarise(scene, out, overrides), indent=1) + "\n")
    print(f"wrote {FIXTURE}")
