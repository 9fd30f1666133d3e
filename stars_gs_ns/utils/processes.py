"""Process bookkeeping for `stars-gs train`: is a PID alive, what is it running, stop it, and die
with the parent (region processes must not train on after their orchestrator was killed)."""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import sys
import threading
import time
from typing import List, Optional

PARENT_ENV = "STARS_GS_PARENT_PID"
"""Set by the executors: the orchestrator's PID, which a region process watches."""


def hostname() -> str:
    return socket.gethostname()


def pid_alive(pid: int) -> bool:
    """Whether a process `pid` exists on this host (zombies count as gone)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:  # no /proc (macOS): the signal test is all we have
        return True


def cmdline(pid: int) -> List[str]:
    """argv of a live process (empty when unknown or gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def stop(pid: int, grace_s: float = 5.0) -> None:
    """SIGTERM `pid`, then SIGKILL when it is still there after `grace_s`."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 2.0)):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.time() + wait
        while time.time() < deadline:
            if not pid_alive(pid):
                return
            time.sleep(0.05)


def die_with_parent(parent: Optional[int] = None, poll_s: float = 1.0) -> None:
    """Exit this process when `parent` (default: $STARS_GS_PARENT_PID; nothing when unset) dies.

    On Linux the kernel sends SIGKILL at the parent's death (prctl PR_SET_PDEATHSIG); everywhere a
    daemon thread also polls os.getppid() and hard-exits when the process was re-parented.
    """
    if parent is None:
        value = os.environ.get(PARENT_ENV, "")
        if not value.isdigit():
            return
        parent = int(value)
    if sys.platform.startswith("linux"):
        try:
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no libc prctl: the thread below still watches
            pass
    if os.getppid() != parent:  # the parent died before we got here
        os._exit(137)

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(137)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
