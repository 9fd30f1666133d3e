"""Content fingerprints of the files a run writes and of the options it ran with (keys of the stages
that read them)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Union


def json_sha256(obj: Any) -> str:
    """Hex sha256 of `obj` as canonical JSON (keys sorted, anything JSON lacks as its str)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def config_key(obj: Any) -> str:
    """A stage's key: the first 16 hex digits of :func:`json_sha256` of its inputs and options."""
    return json_sha256(obj)[:16]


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
