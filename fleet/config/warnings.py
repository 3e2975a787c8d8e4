"""What a valid ``fleet.toml`` may still get wrong: warnings, not errors.

:func:`config_warnings` returns one line per problem (no printing here: the CLI prints
them on stderr when it loads a file, and goes on). Each is something the file allows
but that is rarely meant:

* a single robot: there is no one to agree with, so no formation to keep;
* robots starting closer than ``[safety] min_separation`` (or at the same point): the
  separation guard lets them only move apart, and two at the same point not at all;
* robots starting outside the room (``[safety] room``, or the anchors' footprint): the
  geofence lets them only move back towards it.
"""

from __future__ import annotations

import math
from typing import Final

from fleet.config.model import FleetConfig

__all__ = ["config_warnings"]

_LISTED: Final = 4  # pairs or robots named in a line, the rest counted


def config_warnings(cfg: FleetConfig) -> list[str]:
    """The warnings of ``cfg``, one line each, as ``<key>: <what and the fix>``."""
    out: list[str] = []
    if len(cfg.robots) == 1:
        out.append(
            f"robots: only one robot ({cfg.robots[0].id}): it has no one to agree with, so "
            "there is no formation to keep; add [[robots]] tables and [[links]] between them"
        )
    out += _close_starts(cfg)
    out += _starts_outside(cfg)
    return out


def _close_starts(cfg: FleetConfig) -> list[str]:
    limit = cfg.safety.min_separation
    close: list[tuple[str, str, float]] = []
    for i, a in enumerate(cfg.robots):
        for b in cfg.robots[i + 1 :]:
            d = math.dist(a.start, b.start)
            # the same point is a problem even with the guard off: two robots cannot be there
            if d < limit or d == 0.0:
                close.append((a.id, b.id, d))
    if not close:
        return []
    shown = ", ".join(f"{a} and {b} ({d:.2g} m)" for a, b, d in close[:_LISTED])
    more = f" and {len(close) - _LISTED} more pairs" if len(close) > _LISTED else ""
    same = any(d == 0.0 for _, _, d in close)
    return [
        f"robots: {shown}{more} start closer than [safety] min_separation ({limit:g} m): "
        "the separation guard lets them only move apart"
        + (", and robots at the same point not at all" if same else "")
        + "; give each robot its own start"
    ]


def _starts_outside(cfg: FleetConfig) -> list[str]:
    (x0, y0), (x1, y1) = cfg.room
    outside = [
        f"{r.id} [{r.start[0]:g}, {r.start[1]:g}]"
        for r in cfg.robots
        if not (x0 <= r.start[0] <= x1 and y0 <= r.start[1] <= y1)
    ]
    if not outside:
        return []
    shown = ", ".join(outside[:_LISTED])
    more = f" and {len(outside) - _LISTED} more" if len(outside) > _LISTED else ""
    where = "[safety] room" if cfg.safety.room is not None else "the anchors' footprint"
    return [
        f"robots: {shown}{more} start outside the room [{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] "
        f"({where}): the geofence lets a robot there only move back towards it; move the "
        "starts inside" + ("" if cfg.safety.room is not None else " or give [safety] room")
    ]
