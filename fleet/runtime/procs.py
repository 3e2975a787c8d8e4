"""Child processes that do not outlive their parent."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal

__all__ = ["die_with_parent", "worker_init"]

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Ask the kernel for SIGTERM when the parent goes, however it goes (``kill -9``
    too). Linux only; elsewhere the parent's own cleanup is the only one. Safe between
    fork and exec (only a prctl call, no locks taken)."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def worker_init(parent_pid: int) -> None:
    """A multiprocessing worker's initializer: :func:`die_with_parent`, and leave at once
    if the parent is already gone (it may die before the prctl)."""
    die_with_parent()
    if os.getppid() != parent_pid:
        os._exit(0)
