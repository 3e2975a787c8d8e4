"""Child processes that do not outlive their parent, and a parent that hears Ctrl-C."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["Interrupt", "die_with_parent", "worker_init"]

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


class Interrupt:
    """Ctrl-C and SIGTERM for a command that stops by ``KeyboardInterrupt`` at its own
    waits.

    The handler only remembers the signal; :meth:`check`, called at the command's waits,
    raises ``KeyboardInterrupt`` while one is :attr:`pending`. A handler that raised
    would raise wherever the main thread happened to be, and Python drops an exception
    raised where it cannot propagate: in the fork handler inside ``subprocess.Popen``
    it printed "Exception ignored ... KeyboardInterrupt" with a traceback, and the demo,
    interrupted while it started its agents, ran on for its whole duration. The
    ``except KeyboardInterrupt`` that handles it calls :meth:`handled`, so that the
    cleanup's own waits go on; a second signal after that is the user insisting, and
    raises at once.
    """

    def __init__(self) -> None:
        self._pending = threading.Event()
        self._handled = False

    @property
    def pending(self) -> bool:
        return self._pending.is_set()

    def _on_signal(self, signum: int, frame: object) -> None:
        if self._handled:
            raise KeyboardInterrupt
        self._pending.set()

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` if a signal came and was not handled yet."""
        if self._pending.is_set():
            raise KeyboardInterrupt

    def handled(self) -> None:
        self._pending.clear()
        self._handled = True

    @contextlib.contextmanager
    def installed(self) -> Iterator[Interrupt]:
        """SIGINT and SIGTERM handled so (main thread only); the previous handlers back
        on exit."""
        previous: dict[signal.Signals, Any] = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, self._on_signal)
            yield self
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
