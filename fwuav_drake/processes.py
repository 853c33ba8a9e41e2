"""Worker processes that end with their parent.

A ``concurrent.futures.ProcessPoolExecutor`` worker waits on a pipe for its next task; when the
parent is killed (SIGKILL gives it no chance to shut the pool down) a forked worker may never see
the end of that pipe, since its siblings hold it open too, and lives on. Pass
:func:`exit_with_parent` as the pool's ``initializer``: on Linux the kernel then kills the worker
when its parent dies (``prctl(PR_SET_PDEATHSIG, SIGKILL)``); elsewhere a daemon thread checks
the parent once a second and ends the worker when it is gone.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

__all__ = ["exit_with_parent", "PARENT_CHECK_S"]

#: Interval of the parent check where ``PR_SET_PDEATHSIG`` is not available [s].
PARENT_CHECK_S = 1.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _kernel_kills_us_with_parent() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_CHECK_S)
    os._exit(1)  # no clean-up: the parent that owned the work is gone


def exit_with_parent(parent: int | None = None) -> None:
    """Make this process end when its parent process ends (a process-pool ``initializer``).

    ``parent``: the pid of the process that started this one (``initargs=(os.getpid(),)``); a
    spawned worker runs its initializer only after its start-up imports, and a parent gone by then
    is noticed only when it is known (default: the parent at the time of the call).

    ``PR_SET_PDEATHSIG`` fires when the parent *thread* that started the worker ends; pools are
    started from the thread that submits their work and waits for it, so that is the same."""
    parent = os.getppid() if parent is None else int(parent)
    if os.getppid() != parent:  # gone already
        os._exit(1)
    if _kernel_kills_us_with_parent():
        if os.getppid() != parent:  # the parent died before the request took effect
            os._exit(1)
        return
    threading.Thread(target=_watch, args=(parent,), name="exit-with-parent", daemon=True).start()
