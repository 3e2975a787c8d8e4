"""The consensus law (paper eq. 5/14 with formation offsets, eq. 35) as one robot runs it.

Per control period, for robot i and both axes at once (x and y are independent
one-dimensional second-order systems; every quantity below is a 2-vector)::

    u_i = -zeta * sum_j a_ij [ k1 (x_i(t_j) - x_j - (F_i - F_j)) + k2 (v_i(t_j) - v_j) ]
          - k3 v_i(now)

where ``(t_j, x_j, v_j)`` is neighbour j's latest State, its timestamp already on this
robot's clock, and the robot's own state in each term is

* ``matched`` (default, eq. 14): its own state *at the neighbour's timestamp* t_j, read
  from a short history of its own timestamped estimates (the own state then enters with
  the same delay as the neighbour's, which is what the theory covers);
* ``none``: its own current state ``x_i(now), v_i(now)``.

The sign is that of the paper's matrix form ``Psi = I(x)A - L(x)B`` (docs/analysis.md).

The last term anchors the formation. The consensus part only compares robots with each
other, so it makes the velocities agree but not agree on zero: a common velocity is left
free, and whatever sets one (different delays on a digraph, the limits and the guard
while the fleet forms up, estimator bias) slides the whole formation until a robot meets
the fence. ``k3`` (``[gains] k3``, 1/s) damps each robot's own estimated velocity at
the tick (not a neighbour's, not at its timestamp: no delay, no noise gain zeta), so the
common velocity decays at the rate k3 and only the formation's place stays free.
``k3 = 0`` is the paper's law.
The output is the acceleration ``u`` and the velocity command integrated over the period::

    u       <- u * min(1, a_max / |u|)           (acceleration limit, keeps direction)
    v_cmd   <- v_cmd + u dt
    v_cmd   <- v_cmd * min(1, v_max / |v_cmd|)   (speed limit, keeps direction)
    u_eff    = (v_cmd_new - v_cmd_old) / dt      (the acceleration actually commanded)

``v_cmd`` integrates from its own previous value, not from the estimated velocity, so
estimator noise is not fed straight into the motors; it starts from the first estimated
velocity and :meth:`ConsensusController.reset` re-seeds it (after a stop, for instance).
With ideal velocity tracking and u held over the period this is exactly the zero-order
hold of the digital controller that ``fleet.analysis.sim.simulate(..., sampled_rate_hz=...)``
integrates.

Own-state history: a ring buffer of ``(t, x, v)``. Between two samples ``hermite`` uses
the cubic Hermite interpolant of x with slopes v and linear v (both exact when u is held
between the samples, as in the digital loop); ``linear`` interpolates x and v linearly.
A time after the newest sample is extrapolated at constant velocity (a neighbour's clock
a little ahead of ours); a time before the oldest sample is clamped to it (the history is
too short for that delay: size it with ``history_s``; clamping is counted in
``StepOutput.clamped``).

Plain numpy and dataclasses, no I/O, no clocks: the caller passes the time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

__all__ = [
    "ConsensusController",
    "ControllerParams",
    "Interpolation",
    "Link",
    "SelfDelay",
    "StateHistory",
    "StepOutput",
    "TimedState",
]

FloatArray = NDArray[np.float64]
SelfDelay = Literal["matched", "none"]
Interpolation = Literal["hermite", "linear"]


def _pair(value: npt.ArrayLike, what: str) -> tuple[float, float]:
    """Two finite floats: a tuple of two floats as it is, anything else as :func:`_vec2`
    checks it."""
    if isinstance(value, tuple) and len(value) == 2:
        a, b = value
        if type(a) is float and type(b) is float and math.isfinite(a) and math.isfinite(b):
            return a, b
    arr = _vec2(value, what)
    return float(arr[0]), float(arr[1])


def _vec2(value: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be two finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class TimedState:
    """A robot's state at time ``t`` (s, on the reading robot's clock): x, v are (2,)."""

    t: float
    x: FloatArray
    v: FloatArray
    # (x0, x1, v0, v1) as plain floats: what the law reads
    xy: tuple[float, float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not math.isfinite(self.t):
            raise ValueError(f"TimedState.t must be finite, got {self.t!r}")
        x = _vec2(self.x, "TimedState.x")
        v = _vec2(self.v, "TimedState.v")
        object.__setattr__(self, "t", float(self.t))
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "xy", (float(x[0]), float(x[1]), float(v[0]), float(v[1])))

    @classmethod
    def of_floats(cls, t: float, x0: float, x1: float, v0: float, v1: float) -> TimedState:
        """A TimedState from plain floats the caller has already checked to be finite
        (a decoded State: fleet.net.messages rejects non-finite numbers), without the checks
        and conversions of the constructor."""
        self = object.__new__(cls)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "x", np.array((x0, x1)))
        object.__setattr__(self, "v", np.array((v0, v1)))
        object.__setattr__(self, "xy", (x0, x1, v0, v1))
        return self


class StateHistory:
    """Ring buffer of the robot's own timestamped states, read at arbitrary times.

    Kept in plain Python floats: the agent pushes once and reads once per neighbour per
    control step, where numpy's per-call overhead on 2-vectors was most of the cost."""

    def __init__(self, capacity: int, interpolation: Interpolation = "hermite") -> None:
        if capacity < 2:
            raise ValueError(f"history capacity must be >= 2, got {capacity}")
        if interpolation not in ("hermite", "linear"):
            raise ValueError(f"interpolation must be 'hermite' or 'linear', got {interpolation!r}")
        self.capacity = int(capacity)
        self.interpolation: Interpolation = interpolation
        self._t = [0.0] * capacity
        self._s: list[tuple[float, float, float, float]] = [(0.0, 0.0, 0.0, 0.0)] * capacity
        self._count = 0
        self._head = 0  # slot of the next write

    def __len__(self) -> int:
        return self._count

    def push(self, t: float, x: npt.ArrayLike, v: npt.ArrayLike) -> None:
        """Append a state; times must increase (an equal time replaces the newest)."""
        xa, va = np.asarray(x, dtype=np.float64), np.asarray(v, dtype=np.float64)
        self.push_xy(float(t), float(xa[0]), float(xa[1]), float(va[0]), float(va[1]))

    def push_xy(self, t: float, x0: float, x1: float, v0: float, v1: float) -> None:
        """:meth:`push` with plain floats."""
        if self._count:
            newest = (self._head - 1) % self.capacity
            if t < self._t[newest]:
                raise ValueError(f"history time went backwards: {t} < {self._t[newest]}")
            if t == self._t[newest]:
                self._s[newest] = (x0, x1, v0, v1)
                return
        self._t[self._head] = t
        self._s[self._head] = (x0, x1, v0, v1)
        self._head = (self._head + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)

    def at(self, t: float) -> tuple[FloatArray, FloatArray, bool]:
        """``(x, v, clamped)`` at time ``t``; ``clamped``: t was before the oldest sample."""
        x0, x1, v0, v1, clamped = self.at_xy(float(t))
        return np.array((x0, x1)), np.array((v0, v1)), clamped

    def at_xy(self, t: float) -> tuple[float, float, float, float, bool]:
        """:meth:`at` as plain floats: ``(x0, x1, v0, v1, clamped)``."""
        if self._count == 0:
            raise ValueError("the state history is empty")
        cap = self.capacity
        times = self._t
        k = (self._head - 1) % cap
        if t >= times[k]:
            # a neighbour's clock slightly ahead of ours: constant-velocity extrapolation
            dt = t - times[k]
            x0, x1, v0, v1 = self._s[k]
            return x0 + dt * v0, x1 + dt * v1, v0, v1, False
        # walk back from the newest: neighbours' timestamps lag by a few periods only
        for _ in range(self._count - 1):
            j = (k - 1) % cap
            if times[j] <= t:
                return (*self._between(j, k, t), False)
            k = j
        return (*self._s[k], True)

    def _between(self, a: int, b: int, t: float) -> tuple[float, float, float, float]:
        t0, t1 = self._t[a], self._t[b]
        h = t1 - t0
        s = (t - t0) / h
        xa0, xa1, va0, va1 = self._s[a]
        xb0, xb1, vb0, vb1 = self._s[b]
        v0 = (1.0 - s) * va0 + s * vb0
        v1 = (1.0 - s) * va1 + s * vb1
        if self.interpolation == "linear":
            return (1.0 - s) * xa0 + s * xb0, (1.0 - s) * xa1 + s * xb1, v0, v1
        s2, s3 = s * s, s * s * s
        c0 = 2 * s3 - 3 * s2 + 1
        c1 = (s3 - 2 * s2 + s) * h
        c2 = -2 * s3 + 3 * s2
        c3 = (s3 - s2) * h
        return (
            c0 * xa0 + c1 * va0 + c2 * xb0 + c3 * vb0,
            c0 * xa1 + c1 * va1 + c2 * xb1 + c3 * vb1,
            v0,
            v1,
        )


@dataclass(frozen=True)
class Link:
    """One in-neighbour j of this robot: weight ``a_ij`` > 0 and its formation offset F_j."""

    weight: float
    offset: FloatArray

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight > 0):
            raise ValueError(f"link weight must be a finite number > 0, got {self.weight!r}")
        object.__setattr__(self, "weight", float(self.weight))
        object.__setattr__(self, "offset", _vec2(self.offset, "link offset"))


@dataclass(frozen=True)
class ControllerParams:
    """Gains, own offset F_i, period and limits of one robot's controller.

    ``k3`` is the absolute velocity damping (module doc; 0: the paper's law).
    ``zeta`` is the nominal coupling gain (1: no noise). ``max_speed`` (m/s) and
    ``max_accel`` (m/s^2) limit the norm of the commands (None: unlimited). Neighbour
    states older than ``max_age_s`` are ignored (None: always used). ``history_s`` sets
    the own-state history length; it must exceed the largest delay plus a period.
    """

    k1: float
    k2: float
    offset: FloatArray
    period_s: float
    zeta: float = 1.0
    self_delay: SelfDelay = "matched"
    interpolation: Interpolation = "hermite"
    max_speed: float | None = None
    max_accel: float | None = None
    max_age_s: float | None = None
    history_s: float = 1.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "zeta", "k3"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ControllerParams.{name} must be finite")
        if self.k3 < 0:
            raise ValueError(f"ControllerParams.k3 must be >= 0, got {self.k3!r}")
        for name in ("period_s", "history_s", "max_speed", "max_accel", "max_age_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"ControllerParams.{name} must be a number > 0, got {value!r}")
        if self.self_delay not in ("matched", "none"):
            raise ValueError(f"self_delay must be 'matched' or 'none', got {self.self_delay!r}")
        object.__setattr__(self, "offset", _vec2(self.offset, "ControllerParams.offset"))


@dataclass(frozen=True)
class StepOutput:
    """One control step: ``u`` (m/s^2, after limits), ``v_cmd`` (m/s), diagnostics.

    ``u_law`` is the law's value before the limits; ``used`` the neighbours that entered;
    ``clamped`` those whose timestamp was older than the own history.
    """

    t: float
    u: FloatArray
    v_cmd: FloatArray
    u_law: FloatArray
    used: tuple[str, ...]
    clamped: tuple[str, ...] = field(default=())


def _limit_norm_xy(a: float, b: float, limit: float | None) -> tuple[float, float]:
    if limit is None:
        return a, b
    norm = math.hypot(a, b)
    if norm > limit:
        scale = limit / norm
        return a * scale, b * scale
    return a, b


class ConsensusController:
    """Robot i's consensus controller; call :meth:`step` once per control period."""

    def __init__(self, params: ControllerParams, links: Mapping[str, Link]) -> None:
        self.params = params
        self.links = dict(links)
        capacity = max(2, math.ceil(params.history_s / params.period_s) + 2)
        self.history = StateHistory(capacity, params.interpolation)
        self.v_cmd: FloatArray | None = None
        # per link: (id, weight, F_i - F_j) in plain floats
        off = params.offset
        self._terms = [
            (j, link.weight, float(off[0] - link.offset[0]), float(off[1] - link.offset[1]))
            for j, link in self.links.items()
        ]

    def reset(self, v: npt.ArrayLike | None = None) -> None:
        """Re-seed the velocity command (None: from the next step's estimate)."""
        self.v_cmd = None if v is None else _vec2(v, "reset velocity")

    def law(
        self, now: float, x: FloatArray, v: FloatArray, neighbours: Mapping[str, TimedState]
    ) -> tuple[FloatArray, tuple[str, ...], tuple[str, ...]]:
        """The law's ``u`` from the current history and neighbours (no state change)."""
        x0, x1 = _pair(x, "own position")
        v0, v1 = _pair(v, "own velocity")
        u0, u1, used, clamped = self._law_xy(now, x0, x1, v0, v1, neighbours)
        return np.array((u0, u1)), used, clamped

    def _law_xy(
        self,
        now: float,
        x0: float,
        x1: float,
        v0: float,
        v1: float,
        neighbours: Mapping[str, TimedState],
    ) -> tuple[float, float, tuple[str, ...], tuple[str, ...]]:
        p = self.params
        k1, k2, max_age = p.k1, p.k2, p.max_age_s
        matched = p.self_delay == "matched"
        acc0 = acc1 = 0.0
        used: list[str] = []
        clamped: list[str] = []
        for j, weight, df0, df1 in self._terms:
            s = neighbours.get(j)
            if s is None or (max_age is not None and now - s.t > max_age):
                continue
            if matched:
                xi0, xi1, vi0, vi1, was_clamped = self.history.at_xy(s.t)
                if was_clamped:
                    clamped.append(j)
            else:
                xi0, xi1, vi0, vi1 = x0, x1, v0, v1
            sx0, sx1, sv0, sv1 = s.xy
            acc0 += weight * (k1 * (xi0 - sx0 - df0) + k2 * (vi0 - sv0))
            acc1 += weight * (k1 * (xi1 - sx1 - df1) + k2 * (vi1 - sv1))
            used.append(j)
        u0, u1 = -p.zeta * acc0, -p.zeta * acc1
        k3 = p.k3
        if k3:
            # the anchoring term: the own velocity now, whatever neighbours are used
            u0 -= k3 * v0
            u1 -= k3 * v1
        return u0, u1, tuple(used), tuple(clamped)

    def step(
        self,
        now: float,
        x: npt.ArrayLike,
        v: npt.ArrayLike,
        neighbours: Mapping[str, TimedState],
    ) -> StepOutput:
        """Record the own estimate ``(x, v)`` at ``now``, compute ``u``, integrate ``v_cmd``.

        ``neighbours`` maps ids to their latest :class:`TimedState` on this robot's
        clock; ids without a link are ignored, linked ids missing here are skipped.
        ``x`` and ``v`` are best given as pairs of floats (the agent's path: no arrays).
        """
        x0, x1 = _pair(x, "own position")
        v0, v1 = _pair(v, "own velocity")
        p = self.params
        self.history.push_xy(now, x0, x1, v0, v1)
        ul0, ul1, used, clamped = self._law_xy(now, x0, x1, v0, v1, neighbours)
        u0, u1 = _limit_norm_xy(ul0, ul1, p.max_accel)
        if self.v_cmd is None:
            o0, o1 = v0, v1
        else:
            o0, o1 = float(self.v_cmd[0]), float(self.v_cmd[1])
        n0, n1 = _limit_norm_xy(o0 + u0 * p.period_s, o1 + u1 * p.period_s, p.max_speed)
        # report what was commanded, so a log replays to the same velocity
        v_new = np.array((n0, n1))
        self.v_cmd = v_new
        return StepOutput(
            t=now,
            u=np.array(((n0 - o0) / p.period_s, (n1 - o1) / p.period_s)),
            v_cmd=v_new.copy(),
            u_law=np.array((ul0, ul1)),
            used=used,
            clamped=clamped,
        )
