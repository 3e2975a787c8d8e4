"""The agent's fleet clock: what every State, ping and diag of a robot is stamped with.

It is the robot's wall clock read once, at start, then moved on by
``time.monotonic()``: a step of the wall clock while the agent runs (NTP, an operator)
moves no stamp, so the stamps of the States and of the pings that measure their offset
stay on one timeline (:mod:`fleet.runtime.agent`, "Clocks"). A neighbour's stamp minus
its offset (:class:`~fleet.net.clock_sync.ClockSync`) is on our fleet clock, hence on
our monotonic clock, the controller's time base.
"""

from __future__ import annotations

import time

from fleet.net.clock_sync import wall_minus_monotonic_ns

__all__ = ["FleetClock"]


class FleetClock:
    """The fleet clock of one agent; ``clock_offset_ns`` shifts its wall clock (a robot
    without NTP, for tests on one host)."""

    def __init__(self, clock_offset_ns: int = 0) -> None:
        self.clock_offset_ns = int(clock_offset_ns)
        self.wall_minus_mono_ns = wall_minus_monotonic_ns(self.wall_ns)

    def wall_ns(self) -> int:
        """This robot's wall clock (ns since the epoch, plus ``clock_offset_ns``)."""
        return time.time_ns() + self.clock_offset_ns

    def ns(self) -> int:
        """The fleet clock now (ns)."""
        return time.monotonic_ns() + self.wall_minus_mono_ns

    def of_monotonic(self, t_s: float) -> int:
        """The fleet-clock stamp (ns) of the monotonic instant ``t_s`` (s)."""
        return round(t_s * 1e9) + self.wall_minus_mono_ns

    def to_monotonic(self, stamp_ns: int) -> float:
        """The monotonic instant (s) of a stamp (ns) on this fleet clock."""
        return (stamp_ns - self.wall_minus_mono_ns) / 1e9
