"""`stars-gs` command line (tyro subcommands)."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import tyro
from typing_extensions import Annotated


@dataclass
class Scene:
    """Write the built-in tiny COLMAP scene (textured box on a plane) to a folder."""

    output_dir: Path = Path("runs/tiny-scene")
    seed: int = 0
    num_views: int = 10
    width: int = 64
    height: int = 48

    def main(self) -> None:
        from stars_gs_ns.synthetic.tiny import make_tiny_scene

        path = make_tiny_scene(
            self.output_dir, seed=self.seed, num_views=self.num_views, width=self.width, height=self.height
        )
        print(f"scene written to {path}  (train: ns-train stars-gs --data {path})")


@dataclass
class Demo:
    """Generate the built-in scene, train stars-gs on it, export the Gaussians, print a summary."""

    output_dir: Path = Path("runs/demo")
    """Everything goes here: scene/, the nerfstudio run, splat.ply, summary.json."""
    iterations: Optional[int] = None
    """Training iterations (default: 300 on CPU, 3000 on a GPU)."""
    seed: int = 0
    rasterizer: str = "auto"
    """auto | gsplat | torch"""

    def main(self) -> None:
        import torch

        from stars_gs_ns.training.run import export_gaussians, train_stars_gs
        from stars_gs_ns.synthetic.tiny import make_tiny_scene

        cuda = torch.cuda.is_available()
        iterations = self.iterations or (3000 if cuda else 300)
        t0 = time.time()
        scene = make_tiny_scene(self.output_dir / "scene", seed=self.seed)
        t_scene = time.time() - t0
        config_path = train_stars_gs(
            data=scene,
            output_dir=self.output_dir / "train",
            iterations=iterations,
            rasterizer=self.rasterizer,
            extra={"pipeline.model.num_downscales": 0, "pipeline.model.warmup_length": min(500, iterations // 5),
                   "pipeline.model.refine_every": min(100, max(10, iterations // 20))},
        )
        t_train = time.time() - t0 - t_scene
        ply = export_gaussians(config_path, self.output_dir / "splat.ply")
        from stars_gs_ns.evaluation.images import evaluate_images

        metrics = evaluate_images(config_path)
        summary = {
            "scene": str(scene),
            "config": str(config_path),
            "gaussians_ply": str(ply),
            "iterations": iterations,
            "device": "cuda" if cuda else "cpu",
            "seconds_scene": round(t_scene, 1),
            "seconds_train": round(t_train, 1),
            **metrics,
        }
        out = self.output_dir / "summary.json"
        out.write_text(json.dumps(summary, indent=2))
        rows = [(k, v) for k, v in summary.items()]
        width = max(len(k) for k, _ in rows)
        print("\nstars-gs demo")
        for k, v in rows:
            print(f"  {k:<{width}}  {v}")
        print(f"\n  viewer: ns-viewer --load-config {config_path}")


Commands = Union[
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Scene, tyro.conf.subcommand("scene")],
]


def entrypoint() -> None:
    from stars_gs_ns.data.errors import StarsDataError

    cmd = tyro.cli(Commands)
    try:
        cmd.main()
    except StarsDataError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entrypoint()
