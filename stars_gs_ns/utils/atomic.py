"""Write outputs so that a failed or interrupted run never leaves half a file or folder behind."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Union


@contextlib.contextmanager
def atomic_file(path: Union[str, Path]) -> Iterator[Path]:
    """Yield a hidden temporary path next to `path` (same suffix, so writers that infer the format
    from it still work); when the block succeeds it replaces `path`, otherwise it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # per process: concurrent writers never share it
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Union[str, Path], text: str) -> None:
    """Write `text` to `path` through a hidden temporary file in the same folder, then rename."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


@contextlib.contextmanager
def atomic_output_dir(out_dir: Union[str, Path], replace_if: Callable[[Path], bool]) -> Iterator[Path]:
    """Yield a fresh temporary folder next to ``out_dir``; on success it replaces ``out_dir``.

    On any exception (or KeyboardInterrupt) the temporary folder is removed and an existing ``out_dir``
    is left untouched. An existing ``out_dir`` is only replaced when it is empty or ``replace_if(out_dir)``
    is true (e.g. it holds an earlier generated scene); otherwise ``FileExistsError`` is raised before
    anything is written.
    """
    out = Path(out_dir)
    if out.exists():
        if not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a folder; choose another output folder")
        if any(out.iterdir()) and not replace_if(out):
            raise FileExistsError(
                f"{out} exists, is not empty and does not hold a generated scene; "
                "choose another output folder or delete it"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            old.rmdir()
            os.replace(out, old)
            try:
                os.replace(tmp, out)
            except BaseException:
                os.replace(old, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
