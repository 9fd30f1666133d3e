"""``synth``: generate the procedural aerial survey scene (:mod:`stars_gs_ns.synthetic.aerial`).

A dataclass usable as a tyro subcommand; :meth:`Synth.main` writes the scene, prints a short summary
and the command that trains on it.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Literal, Optional

import numpy as np

from stars_gs_ns.synthetic.aerial import make_aerial_scene

try:
    import pycolmap
except ImportError:  # e.g. a GPU machine without it: only reading a scene's COLMAP model needs it
    pycolmap = None


@dataclass
class Synth:
    """Generate a procedural aerial survey (images, COLMAP model, true mesh, airborne-LiDAR cloud)."""

    output_dir: Path = Path("runs/scene")
    """Scene folder. Regenerating replaces only the files the previous scene's manifest
    (.stars_gs_scene.json) lists; anything else (stars_gs_run/, notes) is kept, and a folder the
    generator writes (images/, sparse/, gt/) holding other files is refused."""
    preset: Literal["tiny", "small", "city", "city-bench"] = "small"
    """tiny: CI (seconds); small: CPU demo (~10 s); city: GPU benchmark (a few minutes to render)."""
    seed: int = 0
    """Same preset + seed (+ overrides) -> byte-identical files."""
    num_views: Optional[int] = None
    """Total number of images (nadir + oblique); default: the preset's. 0: as many as the overlaps give."""
    width: Optional[int] = None
    """Image width in pixels; default: the preset's."""
    height: Optional[int] = None
    """Image height in pixels; default: the preset's."""
    altitude: Optional[float] = None
    """Flying height above the mean terrain (m); default: the preset's."""
    progress: bool = True
    """Show progress bars."""

    def main(self) -> None:
        t0 = time.time()
        path = make_aerial_scene(
            self.output_dir,
            preset=self.preset,
            seed=self.seed,
            progress=self.progress,
            num_views=self.num_views,
            width=self.width,
            height=self.height,
            altitude=self.altitude,
        )
        info = summarize_scene(path)
        info["seconds"] = round(time.time() - t0, 1)
        rows = [
            ("scene", str(path)),
            ("preset / seed", f"{self.preset} / {self.seed}"),
            ("images", f"{info['images']} ({info['width']}x{info['height']}, "
                       f"{info['nadir']} nadir + {info['oblique']} oblique)"),
            ("sparse points", f"{info['points']} ({info['points_track_ge_5']} with track >= 5)"),
            ("mean track length", f"{info['mean_track_length']:.2f}"),
            ("buildings / trees", f"{info['buildings']} / {info['trees']}"),
            ("GT LiDAR points", str(info["lidar_points"])),
            ("seconds", f"{info['seconds']:.1f}"),
        ]
        w = max(len(k) for k, _ in rows)
        print("\nsynthetic aerial scene")
        for k, v in rows:
            print(f"  {k:<{w}}  {v}")
        gt = path / "gt"
        print(f"  {'ground truth':<{w}}  {gt / 'lidar.ply'}, {gt / 'mesh.ply'} (crop: {gt / 'meta.json'})")
        print(f"\n  next: ns-train stars-gs --data {path}")


def summarize_scene(path: Path) -> Dict[str, Any]:
    """Counts of a generated scene folder (images, sparse points and tracks, GT) as a dict."""
    if pycolmap is None:
        raise ModuleNotFoundError("reading the scene's COLMAP model needs pycolmap: pip install pycolmap")
    path = Path(path)
    meta = json.loads((path / "gt" / "meta.json").read_text())
    rec = pycolmap.Reconstruction(str(path / "sparse" / "0"))
    tracks = np.array([p.track.length() for p in rec.points3D.values()], dtype=np.int64)
    stats = meta["stats"]
    return {
        "path": str(path),
        "images": len([f for f in (path / "images").iterdir() if f.is_file()]),
        "width": meta["image_size"][0],
        "height": meta["image_size"][1],
        "nadir": stats["num_nadir"],
        "oblique": stats["num_oblique"],
        "points": int(len(tracks)),
        "points_track_ge_5": int((tracks >= 5).sum()),
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "buildings": stats["num_buildings"],
        "trees": stats["num_trees"],
        "lidar_points": stats["num_lidar_points"],
    }


if __name__ == "__main__":
    import tyro

    tyro.cli(Synth).main()
