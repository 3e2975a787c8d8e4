"""The lifecycle of a background thread: started once, stopped promptly, no lost crash.

The long-running threads of the serial clients (motor-board reader and heartbeat, UWB
poller), of the emulator (world clock, device loop) and of the fleet (clock sync, margin
watch, monitor, recorder, agent log) run as a :class:`ThreadRunner`. It lives in the
bottom layer so that ``fleet`` and ``sim_hw`` can both use it.

The rules it keeps: a thread is started once; stopping it sets its stop event, wakes
it if its wait is elsewhere (a pipe, a condition), joins it within a timeout and raises
:class:`TimeoutError` naming it when it does not end; whatever the thread raised is
logged when it happened and raised again by the stop, so a crash is never silently
lost. Threads are daemons: a process that exits without stopping one does not hang.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import sys
import threading
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Self

__all__ = ["ThreadRunner", "name_native_thread", "stop_all"]

_PR_SET_NAME = 15


def name_native_thread(name: str) -> None:
    """Give the calling thread ``name`` where the kernel shows it (``top -H``, ``ps -L``,
    ``/proc/<pid>/task/<tid>/comm``; its first 15 bytes), so that a robot's CPU can be
    told apart by thread: otherwise every thread Python starts is called after the
    program. Linux only; elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode(errors="replace")[:15] + b"\0")


class ThreadRunner:
    """What runs on one daemon thread of its own; a context manager.

    ``start()`` once; ``stop(timeout)`` is :meth:`request_stop` (set the stop event,
    wake the thread) and :meth:`join` (wait, then re-raise the thread's error).

    The thread runs ``target``, or a subclass's ``_run``; either watches
    :attr:`stop_event`. Subclasses may hook ``_starting`` (before the thread),
    ``_wake`` (to cut a wait short) and ``_stopped`` (after the join).

    ``stop_event``: an event the owner shares (threads stopped together, or the owner's
    own waits that a stop must end); a new one by default. ``wake``: how to cut the
    thread's wait short when it does not wait on the stop event. ``what``: the thread
    in the crash log and the timeout's message. ``logger``: where the crash is logged
    (by default the subclass's module's logger).
    """

    _what = "thread"

    def __init__(
        self,
        thread_name: str,
        target: Callable[[], object] | None = None,
        *,
        stop_event: threading.Event | None = None,
        wake: Callable[[], object] | None = None,
        what: str | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        if target is None and type(self)._run is ThreadRunner._run:
            raise TypeError(f"{type(self).__name__} needs a target or a _run of its own")
        self._thread_name = thread_name
        self._target = target
        self._stop = stop_event if stop_event is not None else threading.Event()
        self._wake_thread = wake
        if what is not None:
            self._what = what
        self._logger = logger if logger is not None else logging.getLogger(type(self).__module__)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def stop_event(self) -> threading.Event:
        """Set once a stop was asked for; the thread's loop watches (and waits on) it."""
        return self._stop

    @property
    def running(self) -> bool:
        """True while the thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Self:
        """Start the thread; it runs once."""
        if self._thread is not None:
            raise RuntimeError(f"{self._what} already started")
        self._starting()
        self._thread = threading.Thread(target=self._main, name=self._thread_name, daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Set the stop event and wake the thread; do not wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._wake()

    def join(self, timeout: float | None = 5.0) -> None:
        """Wait for the thread to end; re-raise its error, if any.

        Raises :class:`TimeoutError` if it is still running after ``timeout`` seconds.
        """
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"{self._what} did not stop within {timeout} s")
        self._stopped()
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def stop(self, timeout: float | None = 5.0) -> None:
        """Stop and join the thread; re-raise its error, if any."""
        self.request_stop()
        self.join(timeout)

    def _main(self) -> None:
        name_native_thread(self._thread_name)
        try:
            self._run()
        except BaseException as exc:  # handed to join(), the thread has no other outlet
            self._logger.exception("%s stopped by an error", self._what)
            self._error = exc

    def _run(self) -> None:
        assert self._target is not None  # checked in __init__
        self._target()

    def _starting(self) -> None:
        pass

    def _wake(self) -> None:
        if self._wake_thread is not None:
            self._wake_thread()

    def _stopped(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def stop_all(runners: Iterable[ThreadRunner], timeout: float | None = 5.0) -> None:
    """Stop several threads together: every one is asked first, so their last waits
    overlap, then each is joined (within ``timeout``); the first error or timeout is
    raised once all were joined."""
    runners = list(runners)
    for runner in runners:
        runner.request_stop()
    first: Exception | None = None
    for runner in runners:
        try:
            runner.join(timeout)
        except Exception as exc:  # joined the others first, then raised
            if first is None:
                first = exc
    if first is not None:
        raise first
