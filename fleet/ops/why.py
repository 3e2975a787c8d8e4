"""Why a local fleet's robots do not drive, and whether this computer keeps up with it:
the words of ``fleet demo``'s live view and summary (and ``fleet monitor``'s table).

Each agent says in its diag why it holds (``safety.reason``, in words ``safety.why``),
for how long, whether it ever drove and how long it held by reason
(:mod:`fleet.net.diag`). :func:`robot_why` makes of a robot's last diag one sentence for
the summary: a robot that never drove says so, a reason that names another robot
(``neighbour_stale:r1``, ``waiting_for_fleet:r1``) carries that robot's own reason after
it, and a robot without any diag is explained by its agent's exit and last log line.

The computer. The emulator steps its world on the wall clock and, when it cannot keep
up, drops the backlog: the world falls behind (``sim_hw.world``, "world clock ... behind",
in ``logs/emulate.log``), the boards' and tags' answers come late and the agents miss
them. The truth log (``truth.jsonl``: wall clock ``t_ns`` and world time ``world_s`` on
every line) measures that directly: the wall time between two lines less the world time
between them. :class:`LagWatch` reads it while the run goes on, :func:`machine_report`
judges the run: :data:`TOO_SLOW_BEHIND_S` behind or more, and the demo says in one line
that the machine is too slow for this many robots and what to try.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from fleet.control.control_step import NO_POSITION
from fleet.control.holds import (
    MOTOR_LOST,
    MOTOR_STALE,
    NEIGHBOUR_GONE,
    NEIGHBOUR_STALE,
    UWB_STALE,
    WAITING_FOR_FLEET,
    describe,
)

__all__ = [
    "TOO_SLOW_BEHIND_S",
    "LagWatch",
    "WorldLag",
    "agent_log_text",
    "holding_words",
    "machine_report",
    "print_why",
    "robot_why",
    "slow_suffix",
    "state_words",
    "too_slow_note",
    "world_lag",
]

# The emulated world this far behind the wall clock over a run: its devices' answers
# came that late, and the agents waited for them in vain (a healthy run: 0; one backlog
# dropped: 0.25-0.4 s; the 16-robot runs that never drove on 2 cores: 2-4.5 s).
TOO_SLOW_BEHIND_S: Final = 1.0
# reasons a late emulator explains: the devices' answers that did not come in time
_DEVICE_REASONS: Final = frozenset({NO_POSITION, UWB_STALE, MOTOR_STALE, MOTOR_LOST})
_NAMES_A_ROBOT: Final = frozenset({NEIGHBOUR_STALE, NEIGHBOUR_GONE, WAITING_FOR_FLEET,
                                   "clock_sync"})
_TAIL_BYTES: Final = 16384


@dataclass(frozen=True, slots=True)
class WorldLag:
    """How far the emulated world fell behind the wall clock over ``span_s`` of it."""

    behind_s: float
    span_s: float


def _point(line: str) -> tuple[float, float] | None:
    """(wall s, world s) of one truth-log line, or None (a torn line)."""
    try:
        obj = json.loads(line)
        return float(obj["t_ns"]) / 1e9, float(obj["world_s"])
    except (ValueError, KeyError, TypeError):
        return None


def world_lag(truth_path: str | os.PathLike[str], until_wall_s: float | None = None
              ) -> WorldLag | None:
    """The world's lag over the truth log (up to wall time ``until_wall_s``); None
    without two lines."""
    first: tuple[float, float] | None = None
    last: tuple[float, float] | None = None
    try:
        with open(truth_path, encoding="utf-8") as f:
            for line in f:
                pt = _point(line)
                if pt is None:
                    continue
                if until_wall_s is not None and pt[0] > until_wall_s:
                    break
                first = first or pt
                last = pt
    except OSError:
        return None
    if first is None or last is None or last is first:
        return None
    return WorldLag((last[0] - first[0]) - (last[1] - first[1]), last[0] - first[0])


class LagWatch:
    """The emulated world's lag as of the truth log's last line, read as the run goes
    (the first line once, then only the file's end)."""

    def __init__(self, truth_path: str | os.PathLike[str]) -> None:
        self.path = Path(truth_path)
        self._first: tuple[float, float] | None = None

    def behind_s(self) -> float | None:
        """Seconds behind the wall clock now; None before the log has two lines."""
        try:
            with open(self.path, "rb") as f:
                if self._first is None:
                    self._first = _point(f.readline().decode("utf-8", "replace"))
                    if self._first is None:
                        return None
                size = f.seek(0, os.SEEK_END)
                f.seek(max(0, size - _TAIL_BYTES))
                lines = f.read().decode("utf-8", "replace").splitlines()
        except OSError:
            return None
        for line in reversed(lines):
            pt = _point(line)
            if pt is not None:
                return (pt[0] - self._first[0]) - (pt[1] - self._first[1])
        return None


def _safety(diag: Mapping[str, Any] | None) -> Mapping[str, Any]:
    s = (diag or {}).get("safety")
    return s if isinstance(s, Mapping) else {}


def _text(x: object, most: int = 200) -> str:
    return x[:most] if isinstance(x, str) else ""


def state_words(diag: Mapping[str, Any] | None) -> tuple[str, str]:
    """A robot's state for a live table, from its last diag, and its style:
    ``driving``, ``waiting: <why>`` (it never drove yet), ``hold: <why>``."""
    if not diag:
        return "starting", "dim"
    safety = _safety(diag)
    if safety.get("driving"):
        return "driving", "green"
    reason = _text(safety.get("reason"))
    why = _text(safety.get("why")) or describe(reason) or "?"
    if safety.get("drove") is False:  # it never drove: it waits (say so once)
        return (why if why.startswith("waiting") else f"waiting: {why}"), "yellow"
    return f"hold: {why}", "yellow"


def _about(reason: str) -> str | None:
    """The robot a reason names (``neighbour_stale:r2`` -> ``r2``), if any."""
    key, _, detail = reason.partition(":")
    return detail if key in _NAMES_A_ROBOT and detail else None


def _last_line_of(log_text: str, robot_id: str) -> str:
    """The last line of an agent's log that is about ``robot_id`` (a grouped process's
    log has several robots' lines), else its last line."""
    lines = [ln.strip() for ln in log_text.strip().splitlines() if ln.strip()]
    mine = [ln for ln in lines if f"{robot_id}:" in ln or ln.startswith("fleet")]
    pick = mine or lines
    return pick[-1][:300] if pick else ""


def robot_why(
    robot_id: str,
    diags: Mapping[str, Mapping[str, Any]],
    *,
    exit_code: int | None = None,
    log_text: str = "",
    behind_s: float | None = None,
) -> str | None:
    """Why ``robot_id`` was not driving at the end, in one sentence (module doc); None
    when it was driving. ``diags``: every robot's last diag; ``exit_code`` and
    ``log_text``, its agent's; ``behind_s``, the world's lag over the run."""

    def own(rid: str) -> tuple[str, str] | None:
        """(reason, words) of a robot that held at its last diag; None if driving."""
        d = diags.get(rid)
        if not d:
            return None
        safety = _safety(d)
        if safety.get("driving"):
            return None
        reason = _text(safety.get("reason"))
        return reason, _text(safety.get("why")) or describe(reason) or reason or "?"

    diag = diags.get(robot_id)
    if not diag:
        line = _last_line_of(log_text, robot_id)
        if exit_code not in (None, 0):
            return (f"its agent exited (code {exit_code}) before it reported"
                    + (f": {line}" if line else ""))
        return "its agent never reported (no diag)" + (f"; its log: {line}" if line else "")
    got = own(robot_id)
    if got is None:
        return None
    reason, words = got
    safety = _safety(diag)
    for_s = safety.get("for_s")
    text = ("never drove: " if safety.get("drove") is False else "holding: ") + words
    if isinstance(for_s, int | float) and math.isfinite(for_s) and for_s >= 1.0:
        text += f" (for {for_s:.0f} s)"
    other = _about(reason)
    if other is not None and other in diags:
        theirs = own(other)
        if theirs is not None and _about(theirs[0]) != robot_id:
            text += f"; {other}: {theirs[1]}"
    key = reason.partition(":")[0]
    if behind_s is not None and behind_s >= TOO_SLOW_BEHIND_S and key in _DEVICE_REASONS:
        text += f"; the emulator fell {behind_s:.1f} s behind"
    return text


def _overrun_share(diags: Mapping[str, Mapping[str, Any]]) -> float | None:
    """The median over the robots of their loops' share of missed periods."""
    shares = []
    for d in diags.values():
        loop = d.get("loop")
        if not isinstance(loop, Mapping):
            continue
        n, late = loop.get("loops"), loop.get("overruns")
        if isinstance(n, int) and isinstance(late, int) and n > 0:
            shares.append(late / n)
    if not shares:
        return None
    shares.sort()
    return shares[len(shares) // 2]


def machine_report(
    lag: WorldLag | None,
    diags: Mapping[str, Mapping[str, Any]],
    robots: int,
    source: str = "",
) -> dict[str, Any]:
    """Whether this computer kept up with the run: ``emulator_behind_s`` (over the
    run; null unmeasured), ``loop_overrun_share`` (median of the agents'), ``too_slow``
    and ``note``, the one line to say (null when it kept up)."""
    behind = None if lag is None else round(lag.behind_s, 2)
    share = _overrun_share(diags)
    too_slow = behind is not None and behind >= TOO_SLOW_BEHIND_S
    return {
        "emulator_behind_s": behind,
        "loop_overrun_share": None if share is None else round(share, 3),
        "too_slow": too_slow,
        "note": too_slow_note(behind, robots, source) if too_slow else None,
    }


def too_slow_note(behind_s: float | None, robots: int, source: str = "") -> str | None:
    """``the emulator fell 4.5 s behind: this machine is too slow for 16 robots; try
    --robots 8`` when ``behind_s`` reaches :data:`TOO_SLOW_BEHIND_S`, else None."""
    if behind_s is None or behind_s < TOO_SLOW_BEHIND_S:
        return None
    if robots <= 4:
        advice = "close other programs"
    elif source.startswith("ring of"):
        advice = f"try --robots {max(2, robots // 2)}, or close other programs"
    else:
        advice = "try fewer robots, or close other programs"
    return (f"the emulator fell {behind_s:.1f} s behind: this machine is too slow for "
            f"{robots} robots; {advice}")


def slow_suffix(watch: LagWatch, robots: int, source: str = "") -> str:
    """``; <too_slow_note>`` while the world is that far behind now, else ``""``: for
    an error that a slow computer may explain (an agent that gave up on its board)."""
    note = too_slow_note(watch.behind_s(), robots, source)
    return "" if note is None else f"; {note}"


def agent_log_text(log_dir: str | os.PathLike[str], robot_id: str) -> str:
    """The end of ``logs/agent-<id>.log`` (a grouped process's log through its link)."""
    path = Path(log_dir) / f"agent-{robot_id}.log"
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - _TAIL_BYTES))
            return f.read().decode("utf-8", "replace")
    except OSError:
        return ""


def holding_words(diags: Mapping[str, Mapping[str, Any]]) -> str:
    """``3 waiting for the fleet, 1 no position from the tag yet``: the robots not
    driving, counted by what they wait for (the words before any ``:``)."""
    counts: dict[str, int] = {}
    for d in diags.values():
        text, _ = state_words(d)
        if text == "driving":
            continue
        what = text.removeprefix("hold: ").removeprefix("waiting: ")
        what = what.split(":", 1)[0].split(" (", 1)[0]  # the kind, not its figures
        counts[what] = counts.get(what, 0) + 1
    return ", ".join(f"{n} {what}" for what, n in sorted(counts.items(), key=lambda kv: -kv[1]))


def print_why(summary: Mapping[str, Any], console: Any) -> None:
    """The demo summary's lines of why (a rich console): the machine's note, then the
    robots not driving at the end, those with the same sentence on one line."""
    machine = summary.get("machine") or {}
    if machine.get("note"):
        console.print(f"[red]{machine['note']}[/]", highlight=False)
    by_text: dict[str, list[str]] = {}
    for rid, robot in (summary.get("per_robot") or {}).items():
        why = robot.get("why")
        if why:
            by_text.setdefault(why, []).append(rid)
    for text, ids in by_text.items():
        console.print(f"[yellow]{', '.join(ids)}[/]: {text}", highlight=False)
