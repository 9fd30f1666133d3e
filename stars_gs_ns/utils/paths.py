"""Up-front checks of the folders a command reads and writes, and one-line wording of OS errors.

A command that writes into a read-only folder, or into a path that is a file, must say so before
it partitions, trains or fuses anything, not end minutes later in a traceback.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Optional


def _first_existing(path: Path) -> Path:
    """`path` itself, or the nearest ancestor of it that exists (what mkdir(parents=True) starts from)."""
    probe = path
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    return probe


def check_output_dir(path: Path, flag: str) -> None:
    """One-line ``ValueError`` unless ``path`` is a folder this process may write into, or one that
    can be created (its nearest existing ancestor is a writable folder). ``flag`` names the option."""
    path = Path(path)
    probe = _first_existing(path)
    if not probe.is_dir():
        where = "is a file" if probe == path else f"cannot be created: {probe} is a file"
        raise ValueError(f"{flag} {path} {where}; give a folder path (it is created when missing)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {probe} is not writable; choose a folder you can write to "
                         "or fix its permissions")


def check_input_dir(path: Path, flag: str, what: str) -> None:
    """One-line ``ValueError`` unless ``path`` is an existing folder; ``what`` says what it should hold."""
    path = Path(path)
    if path.is_dir():
        return
    state = "is a file, not a folder" if path.exists() else "does not exist"
    raise ValueError(f"{flag} {path} {state}; pass the folder with {what}")


_FIXES = {
    errno.EACCES: "choose a folder you can write to (e.g. --output-dir) or fix its permissions",
    errno.EPERM: "choose a folder you can write to (e.g. --output-dir) or fix its permissions",
    errno.EROFS: "the file system is read-only: choose an output folder on a writable one",
    errno.ENOTDIR: "a part of this path is a file, not a folder: choose another path",
    errno.EISDIR: "this path is a folder where a file is expected: choose another path or remove the folder",
    errno.EEXIST: "something is in the way at this path: choose another path or remove it",
    errno.ENOSPC: "the disk is full: free some space or choose an output folder on another disk",
}


def os_error_line(err: OSError) -> Optional[str]:
    """`<what> (<path>): <how to fix>` for an OSError with a known errno and a file name, else None
    (the caller then prints the error's own message)."""
    fix = _FIXES.get(err.errno)
    if fix is None or not err.filename:
        return None
    what = (err.strerror or os.strerror(err.errno)).lower()
    return f"{what} ({err.filename}): {fix}"
