"""The other robots as one agent hears them: their latest States, their liveliness, and
the in-neighbours' clock offsets.

Fed on Zenoh's threads (States, liveliness) or by the loop draining a ring (poses, and
States with ``states_at_tick``), read by the loop once a tick (:meth:`Peers.snapshot`):
the shared state is guarded by one lock. Old, duplicate and restarted senders are
dropped by a seq filter (:class:`~fleet.net.messages.SeqFilter`); the poses repeat some
States' seqs, so they have a filter of their own. A robot whose liveliness token goes
(its agent stopped or crashed, or the link to it is down) is forgotten, seqs and clock
offset, for its next run, which may be on another clock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Collection
from dataclasses import dataclass

from fleet.net.clock_sync import ClockSync, OffsetEstimate
from fleet.net.messages import SeqFilter, State
from fleet.runtime.fleet_clock import FleetClock
from fleet.runtime.stats import AgentStats
from fleet.runtime.timing import TimingRecords

__all__ = ["Peers", "Seen"]

log = logging.getLogger(__name__)

Five = tuple[float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class Seen:
    """Another robot's latest State, with our monotonic receive time (s)."""

    state: State
    rx_mono: float


class Peers:
    """What robot ``robot_id`` knows of the others; ``in_links``, its in-neighbours.

    ``clock_sync`` (set by the agent once its bus is open) gives the in-neighbours'
    offsets; States are counted into ``timing`` and seq drops into ``stats``."""

    def __init__(
        self,
        robot_id: str,
        in_links: Collection[str],
        fleet_clock: FleetClock,
        timing: TimingRecords,
        stats: AgentStats,
    ) -> None:
        self.robot_id = robot_id
        self.in_links = in_links
        self.fleet_clock = fleet_clock
        self.timing = timing
        self.stats = stats
        self.clock_sync: ClockSync | None = None
        self._lock = threading.Lock()
        self._seen: dict[str, Seen] = {}  # every other robot (separation)
        self._seq = SeqFilter()
        self._seq_pose = SeqFilter()
        self._alive: dict[str, bool] = {}  # robot -> its liveliness token is present
        self.liveliness_lost: dict[str, int] = {}

    def offset_ns(self, robot_id: str) -> int | None:
        """An in-neighbour's clock minus ours (ns), or None while unknown."""
        sync = self.clock_sync
        return None if sync is None else sync.offset_ns(robot_id)

    def clock_estimate(self, robot_id: str) -> OffsetEstimate | None:
        sync = self.clock_sync
        return None if sync is None else sync.estimate(robot_id)

    # -- liveliness (Zenoh threads) --------------------------------------------------------

    def on_alive(self, robot_id: str, alive: bool) -> None:
        with self._lock:
            was = self._alive.get(robot_id)
            self._alive[robot_id] = alive
            if alive or not was:
                if alive and was is False:
                    log.info("%s: %s is back (liveliness)", self.robot_id, robot_id)
                return
            self.liveliness_lost[robot_id] = self.liveliness_lost.get(robot_id, 0) + 1
            # Its next States come from a new run: a new seq, maybe another clock.
            self._seq.forget(robot_id)
            self._seq_pose.forget(robot_id)
            self._seen.pop(robot_id, None)
        if robot_id in self.in_links and self.clock_sync is not None:
            self.clock_sync.forget(robot_id)
        log.warning("%s: %s's liveliness token is gone (its agent stopped, or the link "
                    "to it is down)", self.robot_id, robot_id)

    def gone(self, robot_id: str) -> bool:
        """Whether ``robot_id``'s token was seen and has gone since."""
        return self._alive.get(robot_id) is False

    def is_alive(self, robot_id: str) -> bool:
        """Whether ``robot_id``'s token is present now (the arming election's input)."""
        return self._alive.get(robot_id) is True

    # -- other robots' States --------------------------------------------------------------

    def on_pose(self, state: State) -> None:
        # Drained once a tick, so this is up to a period after its arrival: the
        # separation guard's extrapolation (velocity x age) is short by as much, 1 cm at
        # 0.5 m/s and 50 Hz, against margins of decimetres.
        rx_mono = time.monotonic()
        with self._lock:
            if self._alive.get(state.id) is False:
                return  # waited in the ring past its sender's going (see on_alive)
            if self._check_seq(self._seq_pose, state):
                self._seen[state.id] = Seen(state, rx_mono)

    def on_state(self, state: State) -> None:
        rx_wall = self.fleet_clock.ns()
        rx_mono = time.monotonic()
        offset = self.offset_ns(state.id)
        with self._lock:
            if not self._check_seq(self._seq, state):
                return
            self._seen[state.id] = Seen(state, rx_mono)
        latency = None if offset is None else (rx_wall - (state.t_ns - offset)) / 1e9
        self.timing.add_state(state.id, latency)

    def _check_seq(self, seq: SeqFilter, state: State) -> bool:
        verdict = seq.check_state(state)
        if not verdict.accepted:
            key = str(verdict)
            self.stats.seq_drops[key] = self.stats.seq_drops.get(key, 0) + 1
        return verdict.accepted

    def seq_drops(self) -> dict[str, int]:
        """The States the seq filters dropped so far, by reason (old, duplicate)."""
        with self._lock:
            return dict(self.stats.seq_drops)

    def snapshot(self) -> dict[str, Seen]:
        """Every other robot's latest State, as of now."""
        with self._lock:
            return dict(self._seen)

    def in_neighbours(self, seen: dict[str, Seen]) -> tuple[dict[str, Five], str | None]:
        """The in-neighbours' latest States of ``seen`` as ``(t, x0, x1, v0, v1)``, t on
        our monotonic clock (s); and the first in-neighbour with a State but no clock
        offset yet (the States up to it only), or None."""
        out: dict[str, Five] = {}
        to_monotonic = self.fleet_clock.to_monotonic
        for j in self.in_links:
            got = seen.get(j)
            offset = self.offset_ns(j)
            if got is None:
                continue
            if offset is None:
                return out, j
            s = got.state
            (x0, x1), (v0, v1) = s.pos, s.vel
            out[j] = (to_monotonic(s.t_ns - offset), x0, x1, v0, v1)
        return out, None
