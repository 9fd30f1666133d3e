"""Content fingerprints of the files a run writes (keys of the stages that read them)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Union


def file_sha256(path: Union[str, Path], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def file_stamp(path: Union[str, Path]) -> dict:
    """{"size", "mtime_ns"} of a file: a cheap test of whether it changed since it was fingerprinted."""
    st = Path(path).stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def colmap_model_sha256(model_dir: Union[str, Path]) -> str:
    """Hex sha256 of a COLMAP model folder's cameras / images / points3D files (names and bytes, in
    name order): the scene a partition was computed from."""
    model_dir = Path(model_dir)
    h = hashlib.sha256()
    for name in sorted(os.listdir(model_dir)):
        if name.split(".")[0] in ("cameras", "images", "points3D"):
            h.update(name.encode())
            with open(model_dir / name, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()
