"""One `stars-gs train` per output folder: an exclusive lock on OUTPUT_DIR/train.lock.

The lock is `fcntl.flock` on the open file, so the kernel releases it whenever the holder exits,
even on SIGKILL; the file records who holds it (PID, host, start time, command) for the message a
second run prints. A record left behind by a holder that did not exit cleanly (its PID is gone) is
taken over with a warning. The file is never deleted (deleting a flock'ed file lets two processes
lock two different files of the same name); a clean release empties it.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

from stars_gs_ns.utils.processes import hostname, pid_alive

LOCK_NAME = "train.lock"


class FolderBusy(ValueError):
    """Another run holds the folder's lock."""


def _holder_text(rec: dict) -> str:
    return (f"pid {rec.get('pid', '?')} on {rec.get('host', '?')}, started {rec.get('started', '?')}"
            + (f": {rec['command']}" if rec.get("command") else ""))


class RunLock:
    """Context manager: hold OUTPUT_DIR/train.lock for the duration of a run."""

    def __init__(self, folder: Path, what: str = "stars-gs train"):
        self.path = Path(folder) / LOCK_NAME
        self.what = what
        self.fd: Optional[int] = None

    def _record(self) -> dict:
        try:
            return json.loads(os.pread(self.fd, 65536, 0).decode() or "{}")
        except (OSError, ValueError):
            return {}

    def acquire(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            rec = self._record()
            os.close(self.fd)
            self.fd = None
            raise FolderBusy(f"{self.path.parent} is in use by another {self.what} ({_holder_text(rec)}); "
                             f"wait for it to finish or stop it (kill {rec.get('pid', 'PID')}), or choose another "
                             "--output-dir") from None
        old = self._record()
        if old.get("pid"):
            here = old.get("host") == hostname()
            state = "no longer running" if not here or not pid_alive(int(old["pid"])) else "lock released"
            print(f"warning: taking over the stale lock {self.path} of {_holder_text(old)} ({state})",
                  file=sys.stderr)
        rec = {"pid": os.getpid(), "host": hostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
               "command": " ".join(sys.argv)[:500]}
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps(rec).encode(), 0)
        os.fsync(self.fd)
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.ftruncate(self.fd, 0)  # a clean exit leaves no record to take over
        finally:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False
