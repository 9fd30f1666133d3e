"""How long the commands train: the demo's iterations per preset and the refinement stage's steps."""

from __future__ import annotations

from typing import Dict

# Demo schedule per preset: (iterations on CPU, iterations on GPU, TSDF voxel in metres).
DEMO_PRESETS: Dict[str, tuple] = {
    "tiny": (150, 3000, 0.25),
    "small": (1000, 7000, 0.3),
    "city": (1000, 30000, 1.0),
    "city-bench": (500, 6000, 0.6),
}


def refine_steps(iterations: int) -> int:
    """Boundary-refinement steps per region pair: a tenth of the regions' iterations (the paper's
    3,000 of 30,000), as the benchmark does."""
    return max(1, int(iterations) // 10)
