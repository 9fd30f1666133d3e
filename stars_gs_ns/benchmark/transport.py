"""Unpacking what `benchmarks/device_benchmark.sh` packed on the GPU machine, for `--stage mesh`.

The script writes one ``NAME__METHOD.tar.xz`` per cell (and ``NAME__logs.tar.xz``); a file over the
return limit is split into ``NAME__METHOD.tar.xz.part00``, ``.part01``, ... :func:`unpack_cells`
joins the parts in order and unpacks every pack under the benchmark root, the same relative paths
the cells recorded on the machine. Every pack is checked (no part missing) before anything is
unpacked, and each is extracted into a temporary folder first, so a truncated pack leaves the
earlier cells as they were.
"""

from __future__ import annotations

import io
import lzma
import os
import re
import shutil
import tarfile
import tempfile
from pathlib import Path
from typing import Dict, List

_PART = re.compile(r"^(?P<pack>.+\.tar\.xz)\.part(?P<n>\d+)$")


def pack_files(folder: Path) -> Dict[str, List[Path]]:
    """Pack name -> its files in order (the pack itself, or its parts part00, part01, ...) of the
    packs in `folder`; raises a one-line ValueError when a pack is both whole and split or a part
    is missing."""
    found: Dict[str, Dict[int, Path]] = {}
    for path in sorted(Path(folder).iterdir()):
        m = _PART.match(path.name)
        if m:
            found.setdefault(m["pack"], {})[int(m["n"])] = path
        elif path.name.endswith(".tar.xz"):
            found.setdefault(path.name, {})[-1] = path
    packs = {}
    for name, files in sorted(found.items()):
        if -1 in files and len(files) > 1:
            raise ValueError(f"{folder}: {name} is there both whole and in parts; delete one of them")
        if -1 not in files:
            missing = sorted(set(range(max(files) + 1)) - set(files))
            if missing:
                raise ValueError(f"{folder}: {name}.part{missing[0]:02d} is missing (have parts "
                                 f"{', '.join(f'{n:02d}' for n in sorted(files))}); fetch every part of the pack")
        packs[name] = [files[n] for n in sorted(files)]
    return packs


class _Joined(io.RawIOBase):
    """The concatenation of files, read in order (a split pack read as one stream)."""

    def __init__(self, paths: List[Path]):
        self._paths, self._fh = list(paths), None

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        while True:
            if self._fh is None:
                if not self._paths:
                    return 0
                self._fh = open(self._paths.pop(0), "rb")
            n = self._fh.readinto(buffer)
            if n:
                return n
            self._fh.close()
            self._fh = None

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        super().close()


def _replace(src: Path, dst: Path) -> None:
    """Move `src` to `dst`, replacing a file or folder there."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_dir() and not dst.is_symlink():
        shutil.rmtree(dst)
    os.replace(src, dst)


def _units(tree: Path) -> List[Path]:
    """The entries a pack replaces as a whole, relative to its tree: a cell's files and folders
    (cells/SCENE/METHOD/*), and the files of any other top-level folder (logs/*)."""
    out = []
    for top in tree.iterdir():
        depth = 3 if top.name == "cells" else 1
        level = [top]
        for _ in range(depth):
            level = [c for p in level if p.is_dir() for c in p.iterdir()]
        out += [p.relative_to(tree) for p in level]
    return out


def unpack_cells(folder: Path, root: Path) -> List[str]:
    """Unpack every pack (whole or split) in `folder` under the benchmark root `root`; returns
    the packs' names. A cell's train.json, views/ and run/ replace those already there."""
    if not Path(folder).is_dir():
        raise ValueError(f"{folder} is not a folder; give the folder the GPU call's files were fetched to")
    packs = pack_files(folder)
    if not packs:
        raise ValueError(f"{folder} holds no NAME.tar.xz or NAME.tar.xz.partNN packs; give the folder the "
                         "GPU call's files were fetched to")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for name, files in packs.items():
        tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=root))
        try:
            with _Joined(files) as raw, io.BufferedReader(raw) as stream, tarfile.open(fileobj=stream, mode="r|xz") as tar:
                tar.extractall(tmp, filter="data")
            for rel in _units(tmp):
                _replace(tmp / rel, root / rel)
        except (tarfile.TarError, lzma.LZMAError, EOFError, OSError) as err:
            raise ValueError(f"{name} ({len(files)} file(s)) is not a complete xz tar pack ({err}); fetch it "
                             "again") from err
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return list(packs)
