"""The timing an agent reports: its loop's periods and step times, and each in-link's
latency and State ages, for the diag message (DESIGN.md, :mod:`fleet.net.diag`) and the
link survey (:mod:`fleet.net.survey`).

Written by the loop and by Zenoh's threads (a State's latency on arrival), read by the
diag, the survey's thread and benchmarks (:meth:`TimingRecords.clear`): every access
takes one lock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.net.clock_sync import OffsetEstimate
from fleet.net.diag import RingStats, percentiles_ms

__all__ = ["PROCESSING_WINDOW_S", "TIMING_WINDOW_S", "TimingRecords"]

TIMING_WINDOW_S = 60.0
PROCESSING_WINDOW_S = 10.0


@dataclass
class _LinkRecord:
    """One in-neighbour's numbers for the diag message."""

    latency: RingStats
    states: int = 0
    ages: list[float] = field(default_factory=list)  # ages at use since the last diag


class TimingRecords:
    """The timing records of an agent of ``rate_hz`` with the in-neighbours ``in_links``."""

    def __init__(self, in_links: Iterable[str], rate_hz: float) -> None:
        window = max(1, round(TIMING_WINDOW_S * rate_hz))
        self._lock = threading.Lock()
        self._periods = RingStats(window)
        self._links = {j: _LinkRecord(RingStats(window)) for j in in_links}
        # step time, sensing to wheel command (s), over a shorter window than the periods:
        # the survey's and the margin's processing term should not keep start-up's slow
        # steps (imports, first connections) for a minute
        self._processing = RingStats(max(1, round(PROCESSING_WINDOW_S * rate_hz)))
        self._last_ages: dict[str, tuple[float | None, float | None]] = {}  # ms, last diag

    def add_period(self, period_s: float) -> None:
        with self._lock:
            self._periods.add(period_s)

    def add_processing(self, step_s: float) -> None:
        with self._lock:
            self._processing.add(step_s)

    def add_state(self, sender: str, latency_s: float | None) -> None:
        """A State of ``sender`` passed the seq filter; ``latency_s``, its age on arrival
        (None while the sender's clock offset is unknown). Only in-links are recorded."""
        with self._lock:
            link = self._links.get(sender)
            if link is not None:
                link.states += 1
                if latency_s is not None:
                    link.latency.add(latency_s)

    def add_ages(
        self,
        now: float,
        neighbours: Mapping[str, tuple[float, float, float, float, float]],
        stale_s: float,
    ) -> None:
        """The ages at ``now`` of the in-neighbours' States the step uses (t first, on our
        monotonic clock). Ages are the links' effective delays whether or not the robot
        moves (strict arming judges them before the start), but a State older than
        ``stale_s`` is a link down, which holds the robot anyway, not a delay."""
        with self._lock:
            for j, got in neighbours.items():
                if now - got[0] <= stale_s:
                    self._links[j].ages.append(now - got[0])

    def clear(self) -> None:
        """Start the timing windows afresh (periods, step times, latencies, ages)."""
        with self._lock:
            self._periods.clear()
            for link in self._links.values():
                link.latency.clear()
                link.ages.clear()
            self._processing.clear()

    def periods(self) -> np.ndarray:
        """The loop's periods (s) over the last TIMING_WINDOW_S."""
        with self._lock:
            return self._periods.values()

    def processing_ms(self) -> dict[str, Any]:
        """The step time (sensing to wheel command) over the last PROCESSING_WINDOW_S:
        ``p50``, ``p99``, ``max`` (ms, ``None`` before the first step) and ``n``."""
        with self._lock:
            values = self._processing.values()
        stats = percentiles_ms(values)
        return {**stats, "n": int(values.size)}

    def last_ages(self) -> dict[str, tuple[float | None, float | None]]:
        """Each in-neighbour's (mean, max) age at use over the last diag's second (ms)."""
        with self._lock:
            return dict(self._last_ages)

    def neighbour_states(self) -> int:
        """States from in-neighbours that passed the seq filter, in all."""
        with self._lock:
            return sum(link.states for link in self._links.values())

    def links_diag(
        self,
        estimate: Callable[[str], OffsetEstimate | None],
        processing_p99_ms: float | None,
    ) -> dict[str, Any]:
        """The diag's ``neighbours`` map: each in-link's ages since the last call (then
        forgotten, and kept for :meth:`last_ages`), latency, clock offset and round trip
        (``estimate``: the link's offset estimate, None while unknown), State count, and
        ``tau_ms``, the link's effective delay for the stability verdict (the largest age
        plus the step time's p99)."""
        out: dict[str, Any] = {}
        with self._lock:
            for j, link in self._links.items():
                ages = np.array(link.ages)
                link.ages.clear()
                est = estimate(j)
                age = None if ages.size == 0 else round(float(ages.mean()) * 1e3, 3)
                age_max = None if ages.size == 0 else round(float(ages.max()) * 1e3, 3)
                self._last_ages[j] = (age, age_max)
                out[j] = {
                    "age_ms": age,
                    "age_max_ms": age_max,
                    "tau_ms": None
                    if age_max is None or processing_p99_ms is None
                    else round(age_max + processing_p99_ms, 3),
                    "latency_ms": percentiles_ms(link.latency.values()),
                    "offset_ms": None if est is None else est.offset_ns / 1e6,
                    "rtt_ms": None if est is None else 2.0 * est.delay_ns / 1e6,
                    "states": link.states,
                }
        return out
