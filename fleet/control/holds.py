"""Why a robot holds (wheels at zero), and which reason wins when several do.

A hold reason is a short name, and for a neighbour's reason ``name:<neighbour id>``;
the agent counts holds by the part before ``:`` and sends the whole reason in its diag.
The agent checks, each tick and in this order (the first that holds wins):

1. the motor board (:func:`motor_hold`): its link is lost (``motor_lost``), its e-stop
   is engaged (``estop``; only an operator releases it), or its encoder reports are
   older than ``[safety] motor_stale_s`` (``motor_stale``);
2. the robot's own sensing and its in-neighbours (:func:`sensing_hold`): no position
   yet (``no_position``), a last UWB reading older than ``uwb_stale_s``
   (``uwb_stale``), an in-neighbour whose clock offset is not known yet
   (``clock_sync``), whose liveliness token went (``neighbour_gone``: its agent
   stopped or crashed), whose State is older than ``neighbour_stale_s``
   (``neighbour_stale``) or too far in our future (``clock_sync`` again: an offset that
   cannot be right yet);
3. the delay margin under ``[safety] arming = "strict"`` (the default; ``margin:...``,
   :mod:`fleet.runtime.arming`): no verdict yet (``margin:no verdict yet``, ``... from
   r1``), none fresh (``margin:stale r1 4.2 s``: the elected agent's last verdict is
   that old), a link not measured (``margin:unmeasured r1->r2``), a stable verdict
   outgrown by the ages for a minute (``margin:outdated r1->r2 age 96 ms, judged at 74 ms,
   for 61 s``) or the margin lost
   (``margin:lost r1->r2 delay 231 ms (configured), ...``);
4. until the robot has first moved, ``start_together``: some robot of the fleet has
   not reported itself ready (``waiting_for_fleet``), or the start the fleet agreed on
   has not come (``starting``).

A robot is *ready* (its States say so) when nothing of 1-3 holds it. The functions here
are pure: the agent gathers their inputs (:mod:`fleet.runtime.loop`).

:func:`describe` puts a reason into words for people (the agent's log, its diag's
``safety.why``, the demo's and ``fleet monitor``'s tables, the demo's summary): what the
robot waits for, and for a device what to check.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Final

from fleet.config import SafetySection
from fleet.control.control_step import NO_POSITION

MARGIN: Final = "margin"  # the prefix of every reason of the arming check

__all__ = [
    "CLOCK_SYNC",
    "ESTOP",
    "FUTURE_TOL_S",
    "MARGIN",
    "MOTOR_LOST",
    "MOTOR_STALE",
    "NEIGHBOUR_GONE",
    "NEIGHBOUR_STALE",
    "STARTING",
    "UWB_STALE",
    "WAITING_FOR_FLEET",
    "describe",
    "motor_hold",
    "sensing_hold",
]

ESTOP: Final = "estop"
MOTOR_LOST: Final = "motor_lost"
MOTOR_STALE: Final = "motor_stale"
UWB_STALE: Final = "uwb_stale"
CLOCK_SYNC: Final = "clock_sync"
NEIGHBOUR_STALE: Final = "neighbour_stale"
NEIGHBOUR_GONE: Final = "neighbour_gone"  # its liveliness token went: the agent stopped or crashed
WAITING_FOR_FLEET: Final = "waiting_for_fleet"
STARTING: Final = "starting"  # the fleet is ready; the agreed start time has not come yet
# A neighbour's State stamped further ahead of our clock than this has an offset that
# cannot be right yet (its clock stepped, or it restarted on another): not extrapolated.
FUTURE_TOL_S: Final = 0.1


def motor_hold(
    now: float,
    safety: SafetySection,
    *,
    connected: bool,
    estopped: bool,
    encoder_t: float | None,
) -> str:
    """The motor board's reason to hold at ``now`` (monotonic s), or ``""``:
    ``connected`` false when the link is down or the last write failed; ``encoder_t``
    the host time (s) of the last encoder report, None before the first."""
    if not connected:
        return MOTOR_LOST
    if estopped:
        return ESTOP
    if encoder_t is None or now - encoder_t > safety.motor_stale_s:
        return MOTOR_STALE
    return ""


def sensing_hold(
    now: float,
    safety: SafetySection,
    *,
    positioned: bool,
    uwb_t: float | None,
    in_links: Iterable[str],
    neighbours: Mapping[str, tuple[float, float, float, float, float]],
    unsynced: str | None,
    gone: Callable[[str], bool],
) -> str:
    """The reason to hold of step 2 (module doc) at ``now``, or ``""``: ``positioned``,
    the estimator has a position; ``uwb_t``, the time (s) of the last UWB reading (None:
    none yet); ``neighbours``, the in-neighbours' latest States as ``(t, x0, x1, v0,
    v1)`` with t on our monotonic clock; ``unsynced``, the first in-neighbour with a
    State but no clock offset yet; ``gone``, whether a robot's liveliness token went."""
    if not positioned:
        return NO_POSITION
    if uwb_t is None or now - uwb_t > safety.uwb_stale_s:
        return UWB_STALE
    if unsynced is not None:
        return f"{CLOCK_SYNC}:{unsynced}"
    for j in in_links:
        if gone(j):
            return f"{NEIGHBOUR_GONE}:{j}"
        s = neighbours.get(j)
        if s is None or now - s[0] > safety.neighbour_stale_s:
            return f"{NEIGHBOUR_STALE}:{j}"
        if s[0] - now > FUTURE_TOL_S:
            return f"{CLOCK_SYNC}:{j}"
    return ""


def describe(reason: str, safety: SafetySection | None = None) -> str:
    """``reason`` (a hold reason of this module, with its ``:detail``) in words; ``""``
    for ``""`` (driving). ``safety`` puts the robot's own limits into the words; an
    unknown reason is returned as it is."""
    if not reason:
        return ""
    key, _, detail = reason.partition(":")

    def last(name: str) -> str:
        """``in the last 0.5 s`` with the robot's limit, else ``lately``."""
        return "lately" if safety is None else f"in the last {getattr(safety, name):g} s"

    if key == MOTOR_LOST:
        return "the motor board's link is lost (unplugged, or it stopped answering)"
    if key == ESTOP:
        return ("the motor board's e-stop is engaged (an operator releases it: "
                "fleet agent --release-estop)")
    if key == MOTOR_STALE:
        return f"no encoder reports from the motor board {last('motor_stale_s')}"
    if key == NO_POSITION:
        return "no position from the tag yet"
    if key == UWB_STALE:
        return f"no position from the tag {last('uwb_stale_s')}"
    if key == CLOCK_SYNC:
        return f"the clock offset of {detail or 'a neighbour'} is not known yet (or impossible)"
    if key == NEIGHBOUR_GONE:
        return f"neighbour {detail or '?'} is gone (its agent stopped or crashed)"
    if key == NEIGHBOUR_STALE:
        return f"neighbour {detail or '?'} stale: no State {last('neighbour_stale_s')}"
    if key == MARGIN:
        if detail.startswith("no verdict"):
            who = detail.removeprefix("no verdict yet").removeprefix(" from").strip()
            return ("waiting for the delay-margin verdict"
                    + (f" ({who} computes it)" if who else "") + " (arming = strict)")
        if detail.startswith("stale"):
            who, _, age = detail.removeprefix("stale").strip().partition(" ")
            return (f"no fresh delay-margin verdict (arming = strict): the last from {who or '?'}"
                    f" is {age or '?'} old (its agent stopped, or the link to it is down)")
        if detail.startswith("outdated"):
            what = detail.removeprefix("outdated").strip()
            return ("held by the delay margin (arming = strict): the verdict is outdated, "
                    f"{what} (no newer verdict: the computer that computes it may be too "
                    "busy)")
        if detail.startswith("unmeasured"):
            link = detail.removeprefix("unmeasured").strip()
            return f"held by the delay margin (arming = strict): link {link} not measured yet"
        return f"held by the delay margin (arming = strict): {detail.removeprefix('lost').strip()}"
    if key == WAITING_FOR_FLEET:
        return f"waiting for the fleet: {detail or 'a robot'} not ready"
    if key == STARTING:
        return "the fleet is ready: waiting for the start it agreed on"
    return reason
