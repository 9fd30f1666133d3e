"""View archives: median depth rendered on one machine, fused into a mesh on another.

Rendering needs the GPU and the trained model; fusion needs open3d and RAM, and either can be the
scarce one (a GPU node without open3d's CUDA build, a workstation without a GPU). A view archive
is a folder

    views.json       format, frame ("colmap"), and per view: file, K [3, 3], w2c [4, 4]
    00000.npz ...    depth_q uint16 [H, W] (0 = no depth), depth_offset, depth_step, rgb uint8 [H, W, 3]

with depth in COLMAP-frame units: depth = depth_offset + depth_q * depth_step. The step adapts per
view so the view's depth range fits 65,534 levels; at the default 5 mm it is far below any TSDF voxel.
Views are written and read one at a time, so memory stays flat in the number of views.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence, Tuple, Union

import numpy as np

from stars_gs_ns.utils.atomic import atomic_output_dir

ARCHIVE_FORMAT = 1
_LEVELS = 65534  # q = 0 marks "no depth"

View = Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # depth [H, W], rgb [H, W, 3], K, w2c


def encode_depth(depth: np.ndarray, min_step: float = 0.005) -> Tuple[np.ndarray, float, float]:
    """Quantize depth [H, W] (0 or negative = invalid) to uint16; returns (q [H, W], offset, step)."""
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape, np.uint16), 0.0, float(min_step)
    lo, hi = float(depth[valid].min()), float(depth[valid].max())
    step = max(float(min_step), (hi - lo) / (_LEVELS - 1))
    q = np.zeros(depth.shape, np.uint16)
    q[valid] = (1 + np.rint((depth[valid] - lo) / step)).astype(np.uint16)
    return q, lo - step, step


def decode_depth(q: np.ndarray, offset: float, step: float) -> np.ndarray:
    """Depth [H, W] float32 from :func:`encode_depth`'s output; 0 where there was no depth."""
    depth = (offset + q.astype(np.float64) * step).astype(np.float32)
    depth[q == 0] = 0.0
    return depth


def _is_archive(path: Path) -> bool:
    return (path / "views.json").exists()


def write_view_archive(views: Iterable[View], out_dir: Union[str, Path], *, with_rgb: bool = True,
                       min_step: float = 0.005) -> dict:
    """Stream `views` into a view archive at `out_dir` (replaced only if it holds an archive)."""
    out_dir = Path(out_dir)
    entries = []
    with atomic_output_dir(out_dir, replace_if=_is_archive) as tmp:
        for i, (depth, rgb, K, w2c) in enumerate(views):
            q, offset, step = encode_depth(np.asarray(depth), min_step)
            arrays = dict(depth_q=q, depth_offset=np.float64(offset), depth_step=np.float64(step))
            if with_rgb:
                arrays["rgb"] = (np.clip(np.asarray(rgb), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            name = f"{i:05d}.npz"
            np.savez_compressed(tmp / name, **arrays)
            entries.append(dict(file=name, K=np.asarray(K, float).tolist(), w2c=np.asarray(w2c, float).tolist(),
                                size=[int(q.shape[1]), int(q.shape[0])]))
        if not entries:
            raise ValueError("no views to write; check the camera selection")
        index = dict(format=ARCHIVE_FORMAT, frame="colmap", with_rgb=with_rgb, views=entries)
        (tmp / "views.json").write_text(json.dumps(index))
    return index


def view_entries(archive: Union[str, Path]) -> list:
    """The per-view entries (file, K, w2c, size) of one archive's views.json, checked."""
    index_path = Path(archive) / "views.json"
    if not index_path.exists():
        raise FileNotFoundError(f"{archive} is not a view archive (no views.json); write one with `stars-gs export views`")
    index = json.loads(index_path.read_text())
    if index.get("format") != ARCHIVE_FORMAT:
        raise ValueError(f"{index_path}: view archive format {index.get('format')!r}, this version reads "
                         f"{ARCHIVE_FORMAT}; re-export it with this version")
    return index["views"]


def read_view(archive: Union[str, Path], entry: dict) -> View:
    """One view (depth, rgb float [0, 1] or grey if none was stored, K, w2c) of an archive."""
    with np.load(Path(archive) / entry["file"]) as z:
        depth = decode_depth(z["depth_q"], float(z["depth_offset"]), float(z["depth_step"]))
        rgb = z["rgb"].astype(np.float32) / 255.0 if "rgb" in z else np.full(depth.shape + (3,), 0.5, np.float32)
    return depth, rgb, np.array(entry["K"]), np.array(entry["w2c"])


def read_view_archive(dirs: Union[str, Path, Sequence[Union[str, Path]]]) -> Iterator[View]:
    """Yield (depth, rgb float [0, 1] or grey if none was stored, K, w2c) from one or more archives."""
    if isinstance(dirs, (str, Path)):
        dirs = [dirs]
    for d in map(Path, dirs):
        for entry in view_entries(d):
            yield read_view(d, entry)


def repack_for_transport(archive: Union[str, Path], step: Optional[float] = None) -> int:
    """Rewrite the archive's views uncompressed (xz with a delta filter packs them to about half of
    the archives' own deflate), with depth re-quantized to `step` metres when given (a coarser step
    packs smaller: 1 cm instead of 5 mm saves ~10 %); a view whose range needs a coarser step keeps
    its own. Each file is replaced atomically. Returns the number of views rewritten."""
    archive = Path(archive)
    index = json.loads((archive / "views.json").read_text())
    for entry in index["views"]:
        path = archive / entry["file"]
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        if step is not None and step > float(arrays["depth_step"]):
            depth = decode_depth(arrays["depth_q"], float(arrays["depth_offset"]), float(arrays["depth_step"]))
            q, offset, new_step = encode_depth(depth, step)
            arrays.update(depth_q=q, depth_offset=np.float64(offset), depth_step=np.float64(new_step))
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    return len(index["views"])


def view_coverage(dirs: Union[str, Path, Sequence[Union[str, Path]]]) -> float:
    """Mean over the archived views of the fraction of pixels that have a surface (depth > 0).

    A merged region model that leaves parts of the images empty (e.g. ground outside every
    region's hull in oblique views) shows it here, and its whole-image PSNR drops with it.
    """
    fractions = [float((depth > 0).mean()) for depth, _, _, _ in read_view_archive(dirs)]
    return sum(fractions) / len(fractions)



def camera_centre(w2c: np.ndarray) -> np.ndarray:
    """[3] centre -R^T t of a world-to-camera matrix w2c = [R | t] ([3, 4] or [4, 4])."""
    w2c = np.asarray(w2c, float)
    return -w2c[:3, :3].T @ w2c[:3, 3]


def camera_centres(dirs: Union[str, Path, Sequence[Union[str, Path]]]) -> np.ndarray:
    """[C, 3] camera centres (COLMAP frame) of the archived views, read from the index alone."""
    dirs = [dirs] if isinstance(dirs, (str, Path)) else dirs
    return np.array([camera_centre(v["w2c"]) for d in map(Path, dirs)
                     for v in json.loads((d / "views.json").read_text())["views"]]).reshape(-1, 3)
