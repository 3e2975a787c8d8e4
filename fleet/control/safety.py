"""The agent's velocity guard: a room geofence and a minimum separation between robots.

The consensus controller knows nothing of walls or of robots it has no link to, so the
agent passes its velocity command through :func:`guard_velocity` before the kinematics.
Both rules cap only the component of the velocity that closes a distance, and cap it at
the speed from which the robot can still brake to zero before the limit::

    v_closing <= sqrt(2 * a_brake * max(0, distance_to_limit))

so a robot slows down as it approaches a wall or another robot and stops at the limit
instead of hitting it, while motion along the wall or away from the other robot is left
alone. A robot already past a limit (pushed, or started there) may only move back.

Separation is symmetric: each robot applies it to every other robot whose position it
knows, so two robots approaching each other both brake. Each robot's rule assumes the
other one stands still; two robots closing on each other, each braking at ``a_brake``,
can end up to twice as close to the limit as one would, which the margin in
``min_separation`` must cover. Plain numpy, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["FENCE", "SEPARATION", "Fence", "Guarded", "guard_velocity"]

FloatArray = NDArray[np.float64]

FENCE = "fence"
SEPARATION = "separation"
_EPS = 1e-9
_PASSES = 8


@dataclass(frozen=True, slots=True)
class Fence:
    """The box a robot's centre must stay in: the room shrunk by a margin on every side."""

    lo: tuple[float, float]
    hi: tuple[float, float]

    @classmethod
    def from_room(
        cls, room: tuple[tuple[float, float], tuple[float, float]], margin: float
    ) -> Fence:
        (x0, y0), (x1, y1) = room
        lo = (x0 + margin, y0 + margin)
        hi = (x1 - margin, y1 - margin)
        if not (lo[0] < hi[0] and lo[1] < hi[1]):
            raise ValueError(
                f"a fence margin of {margin} m leaves nothing of the room "
                f"[{x0}, {x1}] x [{y0}, {y1}]; make the margin smaller or the room larger"
            )
        return cls(lo, hi)

    def contains(self, pos: FloatArray) -> bool:
        return bool(
            self.lo[0] <= pos[0] <= self.hi[0] and self.lo[1] <= pos[1] <= self.hi[1]
        )


@dataclass(frozen=True, slots=True)
class Guarded:
    """The guarded velocity and which rules changed it (``FENCE``, ``SEPARATION``)."""

    v: FloatArray
    actions: frozenset[str]
    nearest_m: float  # distance to the nearest other robot (inf without any)


def _brake_speed(distance: float, brake: float) -> float:
    return math.sqrt(2.0 * brake * distance) if distance > 0.0 else 0.0


def guard_velocity(
    v: FloatArray | Sequence[float],
    pos: FloatArray | Sequence[float],
    fence: Fence | None,
    others: Iterable[FloatArray | Sequence[float]],
    min_separation: float,
    brake_accel: float,
    slide: float = 0.0,
) -> Guarded:
    """``v`` (m/s, world frame) limited for a robot at ``pos`` (see the module doc).

    ``others`` are the positions of the other robots; ``min_separation`` 0 turns the
    separation rule off, ``fence`` None the geofence. ``slide``: the closing speed the
    separation rule takes away is given back this many times over, turned 90 degrees
    clockwise from the direction to the other robot (a "keep right" rule: two robots
    that would stop nose to nose instead turn around each other and pass).

    Vectors may be arrays or plain pairs of floats; the work is done in plain floats
    (the agent calls this every control step with every robot it knows of, where
    numpy's per-call overhead on 2-vectors was most of the cost).
    """
    o0, o1 = float(v[0]), float(v[1])
    p0, p1 = float(pos[0]), float(pos[1])
    # (r, d) per other robot: r = pos - other, d = |r|
    rel = []
    for other in others:
        r0, r1 = p0 - float(other[0]), p1 - float(other[1])
        rel.append((r0, r1, math.hypot(r0, r1)))
    nearest = min((d for _, _, d in rel), default=math.inf)
    actions: set[str] = set()
    # Each rule is a half-plane (or a box) of allowed velocities, and zero is in all of
    # them, so cycling through projections onto them converges; after a bounded number
    # of passes whatever still breaks a rule is replaced by zero, the always-safe answer.
    slid = False
    for _ in range(_PASSES):
        changed = False
        if min_separation > 0.0:
            for r0, r1, d in rel:
                if d < _EPS:
                    # On top of each other: no direction to brake along, so stop.
                    if math.hypot(o0, o1) > 0.0:
                        o0 = o1 = 0.0
                        actions.add(SEPARATION)
                        changed = True
                    continue
                a0, a1 = r0 / d, r1 / d  # away from the other robot
                closing = -(o0 * a0 + o1 * a1)
                allowed = _brake_speed(d - min_separation, brake_accel)
                if closing > allowed + _EPS:
                    removed = closing - allowed
                    o0 += removed * a0
                    o1 += removed * a1
                    if slide > 0.0 and not slid:
                        # toward the other robot is -away; its right is (-away_y, away_x)
                        k = slide * removed
                        o0 += k * -a1
                        o1 += k * a0
                        slid = True  # once per call: later passes only enforce the caps
                    actions.add(SEPARATION)
                    changed = True
        if fence is not None:
            for axis in (0, 1):
                p = p0 if axis == 0 else p1
                o = o0 if axis == 0 else o1
                down = _brake_speed(p - fence.lo[axis], brake_accel)
                up = _brake_speed(fence.hi[axis] - p, brake_accel)
                clipped = min(max(o, -down), up)
                if abs(clipped - o) > _EPS:
                    if axis == 0:
                        o0 = clipped
                    else:
                        o1 = clipped
                    actions.add(FENCE)
                    changed = True
        if not changed:
            break
    else:
        o0 = o1 = 0.0
    return Guarded(np.array((o0, o1)), frozenset(actions), nearest)
