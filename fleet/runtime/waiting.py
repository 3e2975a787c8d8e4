"""What a robot that does not drive waits for: kept for the diag, and said in its log.

Why: a fleet that never moves used to tell nothing. An agent started by hand printed
nothing for the 12 s it waited for the rest of the fleet, and a demo's summary showed
empty hold counts for a robot that held from its first tick to its last (the counts are
of holds that *began* while driving). :class:`HoldBook` keeps, in the agent's
:class:`~fleet.runtime.stats.AgentStats`, the time held by reason from the loop's start,
since when the present reason holds and when the robot first drove; the diag carries
them (:mod:`fleet.net.diag`). :class:`StartTalk` says in the log what the robot waits
for, in words (:func:`fleet.control.holds.describe`), once a second until it first
drives (then every :data:`QUIET_EVERY_S` after :data:`QUIET_AFTER_S`, so that a robot
left waiting for hours does not fill a disk), at once when the reason changes, and
then that it drives.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from fleet.runtime.stats import AgentStats

__all__ = ["QUIET_AFTER_S", "QUIET_EVERY_S", "SAY_EVERY_S", "HoldBook", "StartTalk"]

log = logging.getLogger(__name__)

SAY_EVERY_S = 1.0
QUIET_AFTER_S = 60.0
QUIET_EVERY_S = 10.0


def reason_key(reason: str) -> str:
    """The part of a hold reason before ``:`` (``neighbour_stale:r2`` -> ``neighbour_stale``)."""
    return reason.split(":", 1)[0]


class HoldBook:
    """The time the robot held, by reason key, from ``start`` (monotonic s) on, into
    ``stats`` (``held_s``, ``hold_since``, ``drove_after_s``); :meth:`tick` once a step."""

    def __init__(self, stats: AgentStats, start: float) -> None:
        self.stats = stats
        self.start = start
        self._last: float | None = None
        self._key = "\0"  # none yet
        stats.hold_since = start

    def tick(self, now: float, reason: str) -> None:
        """The step at ``now`` held for ``reason`` (``""``: it drove)."""
        st = self.stats
        dt = 0.0 if self._last is None else max(0.0, now - self._last)
        self._last = now
        key = reason_key(reason)
        if key and self._key == key:
            st.held_s[key] = st.held_s.get(key, 0.0) + dt
        elif key:
            st.held_s.setdefault(key, 0.0)
            st.hold_since = now
        elif st.drove_after_s is None:
            st.drove_after_s = now - self.start
        self._key = key


class StartTalk:
    """Says what the robot waits for until it first drives (module doc)."""

    def __init__(self, robot_id: str, start: float) -> None:
        self.robot_id = robot_id
        self.start = start
        self.done = False
        self._said_at: float | None = None
        self._said_key = ""

    def due(self, now: float, reason: str) -> bool:
        """Whether a line is due at ``now`` for ``reason`` (a new reason: at once)."""
        if self.done:
            return False
        if self._said_at is None or reason_key(reason) != self._said_key:
            return True
        every = SAY_EVERY_S if now - self.start < QUIET_AFTER_S else QUIET_EVERY_S
        return now - self._said_at >= every

    def tick(self, now: float, reason: str, words: Callable[[], str]) -> None:
        """The step at ``now``: ``reason`` held it (``words()`` says it for people), or
        ``""``, it drives."""
        if self.done:
            return
        if not reason:
            self.done = True
            log.info("%s: driving (%.1f s after its loop started)", self.robot_id,
                     now - self.start)
            return
        if self.due(now, reason):
            self._said_at = now
            self._said_key = reason_key(reason)
            text = words()
            if not text.startswith("waiting"):
                text = f"waiting: {text}"
            log.info("%s: %s (%.0f s)", self.robot_id, text, now - self.start)
