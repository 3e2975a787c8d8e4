"""Clock offsets to the neighbours, from ping exchanges, as NTP's clock filter does.

Robots need not share a clock: each State carries its sender's ``t_ns``, and the
receiver maps it onto its own clock by subtracting the sender-minus-receiver offset.
One ping exchange (``Bus.ping``) gives a one-way delay and an offset whose error is at
most half the round-trip asymmetry; queueing only ever adds delay, so among the last
few samples the one with the smallest delay has the most trustworthy offset (NTP's
"clock filter"). :class:`OffsetFilter` keeps that; :class:`ClockSync` runs the pings
on a thread of its own so the control loop never waits on the network.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from firmware_iface.threads import ThreadRunner, stop_all

__all__ = ["ClockSync", "OffsetEstimate", "OffsetFilter", "wall_minus_monotonic_ns"]

log = logging.getLogger(__name__)

Pinger = Callable[[str, float], "tuple[float, float] | None"]


def wall_minus_monotonic_ns(clock: Callable[[], int] = time.time_ns, tries: int = 50) -> int:
    """``clock() - time.monotonic_ns()``, read so that a preemption between the two reads
    cannot bias it: the monotonic read is bracketed by two wall reads, and the tightest
    of ``tries`` brackets wins. (A single pair of reads is off by up to the length of a
    preemption: 0.2 ms was seen on this project's CI VMs, in every State's stamp.)"""
    best: tuple[int, int] | None = None
    for _ in range(tries):
        w0 = clock()
        m = time.monotonic_ns()
        w1 = clock()
        if best is None or w1 - w0 < best[0]:
            best = (w1 - w0, (w0 + w1) // 2 - m)
    assert best is not None
    return best[1]


@dataclass(frozen=True, slots=True)
class OffsetEstimate:
    offset_ns: int  # the peer's clock minus ours
    delay_ns: float  # one-way delay of the sample it came from
    samples: int


class OffsetFilter:
    """The offset of the minimum-delay sample among the last ``window`` ones.

    A step of the peer's clock (it restarted on another clock, or its clock was set) is
    told from noise by the error bound of a sample: the true offset lies within one
    one-way delay of each sample's offset (half the round trip), so a sample whose
    interval does not meet the current estimate's (``STEP_TOL_NS`` aside) means the
    offset itself changed. The older samples are then dropped, or the filter would keep
    the old offset until they leave the window."""

    STEP_TOL_NS = 2_000_000

    def __init__(self, window: int = 8) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)
        self.total = 0
        self.steps = 0

    def add(self, delay_ns: float, offset_ns: float) -> bool:
        """Add a sample; True if it showed a step of the offset (and restarted the
        window)."""
        step = False
        if self._samples:
            d, o = min(self._samples)
            if abs(offset_ns - o) > d + delay_ns + self.STEP_TOL_NS:
                self._samples.clear()
                self.steps += 1
                step = True
        self._samples.append((delay_ns, offset_ns))
        self.total += 1
        return step

    def clear(self) -> None:
        self._samples.clear()
        self.total = 0

    def estimate(self) -> OffsetEstimate | None:
        if not self._samples:
            return None
        delay, offset = min(self._samples)
        return OffsetEstimate(round(offset), delay, self.total)


class ClockSync:
    """Ping each peer every ``interval_s`` (faster until it has ``warmup`` samples), each
    on a thread of its own, waiting up to ``timeout_s`` for a reply.

    ``pinger(peer, timeout_s)`` returns ``(delay_ns, offset_ns)`` or None (``Bus.ping``).
    :meth:`offset_ns` is None for a peer never reached: its stamps cannot be placed on
    our clock yet, and the agent does not use them.
    """

    def __init__(
        self,
        pinger: Pinger,
        peers: Iterable[str],
        *,
        interval_s: float = 1.0,
        warmup: int = 4,
        timeout_s: float = 3.0,
    ) -> None:
        self._pinger = pinger
        self.peers = tuple(peers)
        self.interval_s = interval_s
        self.warmup = warmup
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._filters = {p: OffsetFilter() for p in self.peers}
        # each peer's current offset, replaced (never mutated) after every exchange: the
        # agent reads it for every State it receives, without taking the lock
        self._offsets: dict[str, int] = {}
        self.failures = dict.fromkeys(self.peers, 0)
        # shared by the peers' threads, and watched by poll_once
        self._stop = threading.Event()
        # One thread per peer: a peer that does not answer (or a slow link, whose round
        # trip is most of the timeout) must not delay the others' exchanges.
        self._threads = [
            ThreadRunner(
                f"clock-sync-{peer}",
                functools.partial(self._run, peer),
                stop_event=self._stop,
                what=f"clock sync with {peer}",
                logger=log,
            )
            for peer in self.peers
        ]

    def start(self) -> ClockSync:
        for runner in self._threads:
            runner.start()
        return self

    def stop(self, wait: bool = True) -> None:
        """Stop the exchanges; ``wait``: for the threads (each within a ping's timeout),
        re-raising a thread's crash."""
        self._stop.set()
        if wait:
            stop_all(self._threads, self.timeout_s + 1.0)

    def estimate(self, peer: str) -> OffsetEstimate | None:
        with self._lock:
            f = self._filters.get(peer)
            return None if f is None else f.estimate()

    def offset_ns(self, peer: str) -> int | None:
        return self._offsets.get(peer)

    def forget(self, peer: str) -> None:
        """Drop what is known of ``peer`` (its agent went: the next one may run on
        another clock); its offset is unknown until the next exchanges, which come at
        the warm-up pace."""
        with self._lock:
            f = self._filters.get(peer)
            if f is not None:
                f.clear()
            self._offsets = {k: v for k, v in self._offsets.items() if k != peer}

    def steps(self, peer: str) -> int:
        """How many steps of ``peer``'s clock the exchanges have shown."""
        with self._lock:
            f = self._filters.get(peer)
            return 0 if f is None else f.steps

    def poll_once(self) -> None:
        """One ping to every peer, one after the other (for tests and tools)."""
        for peer in self.peers:
            if self._stop.is_set():
                return
            self._ping(peer)

    def _ping(self, peer: str) -> None:
        try:
            got = self._pinger(peer, self.timeout_s)
        except Exception:  # a closing session, say: count it, keep the thread alive
            log.debug("ping %s failed", peer, exc_info=True)
            got = None
        with self._lock:
            if got is None:
                self.failures[peer] += 1
            else:
                f = self._filters[peer]
                if f.add(*got):
                    log.warning("clock of %s stepped: offset now %.1f ms", peer, got[1] / 1e6)
                est = f.estimate()
                assert est is not None
                self._offsets = {**self._offsets, peer: est.offset_ns}

    def _run(self, peer: str) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            self._ping(peer)
            with self._lock:
                warming = self._filters[peer].total < self.warmup
            wait = (0.05 if warming else self.interval_s) - (time.monotonic() - started)
            self._stop.wait(max(0.0, wait))
