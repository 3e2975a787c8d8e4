"""How long a client waits for a device that is slow to answer: growing timeouts, a total.

A request to a motor board or a UWB tag waits one short timeout (50 ms for a board,
0.3 s for a tag) and a device that works answers well inside it. A device that answers
late (a board still booting, an emulator on a busy computer whose serving thread waits
seconds for the CPU) misses every attempt of the same length, however many there are.
:class:`Patience` asks for attempts whose timeouts grow by ``factor`` from the client's
own, each at most ``max_attempt_s``, until ``total_s`` has passed: the first attempt is
the normal one, so a device that answers at once costs nothing more, and a slow one is
waited for up to a bound the caller states (and can put in its error message).

:meth:`Patience.clock` gives an :class:`AttemptClock`, an iterator of the attempts'
timeouts that counts what it handed out, for the message of the error at the end.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

__all__ = ["AttemptClock", "Patience"]


@dataclass(frozen=True, slots=True)
class Patience:
    """Wait up to ``total_s`` for an answer, in attempts whose timeouts start at the
    client's own and grow by ``factor`` up to ``max_attempt_s``; ``cancel`` ends the
    wait early (a stop asked for while starting); ``on_retry(waited_s, attempts)`` is
    called before each attempt after the first (for a line to the user: keep it short)."""

    total_s: float
    max_attempt_s: float = 0.5
    factor: float = 2.0
    cancel: threading.Event | None = None
    on_retry: Callable[[float, int], None] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.total_s) and self.total_s > 0):
            raise ValueError(f"total_s must be finite and > 0, got {self.total_s!r}")
        if not (math.isfinite(self.max_attempt_s) and self.max_attempt_s > 0):
            raise ValueError(f"max_attempt_s must be finite and > 0, got {self.max_attempt_s!r}")
        if not (math.isfinite(self.factor) and self.factor >= 1.0):
            raise ValueError(f"factor must be finite and >= 1, got {self.factor!r}")

    def clock(self, first_s: float) -> AttemptClock:
        """The attempts of one wait, the first ``first_s`` long (the client's timeout)."""
        return AttemptClock(self, first_s)

    @property
    def cancelled(self) -> bool:
        return self.cancel is not None and self.cancel.is_set()


class AttemptClock:
    """Iterates over the timeouts of one wait's attempts (see :class:`Patience`); the
    last one is cut to what is left of the total. Stops when the total is spent or the
    wait is cancelled; :attr:`attempts`, :attr:`waited_s` and :attr:`longest_s` say what
    it handed out."""

    def __init__(self, patience: Patience, first_s: float) -> None:
        if not (math.isfinite(first_s) and first_s > 0):
            raise ValueError(f"first_s must be finite and > 0, got {first_s!r}")
        self.patience = patience
        self.first_s = first_s
        self.attempts = 0
        self.longest_s = 0.0
        self._next_s = first_s
        self._start = time.monotonic()

    @property
    def waited_s(self) -> float:
        """Seconds since the wait began."""
        return time.monotonic() - self._start

    @property
    def left_s(self) -> float:
        return self.patience.total_s - self.waited_s

    @property
    def cancelled(self) -> bool:
        return self.patience.cancelled

    def __iter__(self) -> Iterator[float]:
        return self

    def __next__(self) -> float:
        p = self.patience
        left = self.left_s
        # The first attempt is always made: a total shorter than one timeout still asks.
        if self.attempts and (left <= 0.0 or p.cancelled):
            raise StopIteration
        if self.attempts and p.on_retry is not None:
            p.on_retry(self.waited_s, self.attempts)
        timeout = self._next_s if not self.attempts else min(self._next_s, max(left, 1e-3))
        self.attempts += 1
        self.longest_s = max(self.longest_s, timeout)
        self._next_s = max(self.first_s, min(self._next_s * p.factor, p.max_attempt_s))
        return timeout

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        """Sleep ``timeout_s`` or until ``event`` or the cancel is set; whether ``event``
        was set (a device gone away, waited for between attempts)."""
        cancel = self.patience.cancel
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            if event.wait(min(left, 0.1)):
                return True
            if cancel is not None and cancel.is_set():
                return False
        return event.is_set()

    def describe(self) -> str:
        """``13 attempts of 0.05-0.50 s over 5.0 s``, for an error message."""
        span = (
            f"{self.first_s:.2f} s" if self.longest_s <= self.first_s
            else f"{self.first_s:.2f}-{self.longest_s:.2f} s"
        )
        n = self.attempts
        return f"{n} attempt{'s' if n != 1 else ''} of {span} over {self.waited_s:.1f} s"
