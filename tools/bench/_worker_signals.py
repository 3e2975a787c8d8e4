"""The benchmark workers' signals: SIGINT and SIGTERM stop, SIGUSR1 starts a fresh
measurement window. Its own module, without numpy or fleet: the bare Zenoh baseline
(tools/bench/_agentbench_bare.py) imports it too and must stay bare."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable


def signal_events() -> tuple[threading.Event, threading.Event]:
    """``(stop, reset)``: set by SIGINT/SIGTERM and by SIGUSR1. Checking ``reset`` is the
    caller's (the bare worker does it in its loop, with no thread of its own)."""
    stop = threading.Event()
    reset = threading.Event()

    def on_stop(signum: int, frame: object) -> None:
        stop.set()

    def on_usr1(signum: int, frame: object) -> None:
        reset.set()

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_usr1)
    return stop, reset


def worker_signals(on_reset: Callable[[], None]) -> threading.Event:
    """An agent worker's stop event; SIGUSR1 runs ``on_reset`` (a fresh measurement
    window) on a helper thread, never inside the signal handler, which interrupts the
    loop, maybe while it holds the agent's lock."""
    stop, reset = signal_events()

    def resetter() -> None:
        while not stop.is_set():
            if reset.wait(0.2):
                reset.clear()
                on_reset()

    threading.Thread(target=resetter, name="bench-reset", daemon=True).start()
    return stop
