"""Physics of N three-wheeled omnidirectional robots in a rectangular room.

This is what the emulated motor boards and UWB tags read and drive: wheel setpoints go
in, wheel encoder ticks, true poses and anchor ranges come out. It knows nothing about
serial protocols or the fleet; ``sim_hw`` must not import ``fleet``, so the three-wheel
kinematics the physics needs is defined here.

Conventions (SI units throughout: m, s, rad, rad/s):

* World frame: origin in a corner of the room, x along its width (0..``room_width_m``),
  y along its length (0..``room_length_m``), z up; the default UWB anchors sit in the
  four corners. Heading ``theta`` is the body x axis measured counter-clockwise from
  world x, kept in (-pi, pi].
* Body frame: x forward, y to the left, omega counter-clockwise.
* Wheel k = 0, 1, 2 (the motor protocol's order; array index k) sits at angle
  ``alpha_k`` (default 0, 2 pi/3, 4 pi/3) counter-clockwise from body x, at distance
  ``L = wheel_base_m`` from the centre, and rolls along the tangent
  ``(-sin alpha_k, cos alpha_k)``. A positive wheel speed pushes the robot
  counter-clockwise about its centre, so its rim speed is
  ``r w_k = -sin(alpha_k) vx + cos(alpha_k) vy + L omega`` (body frame). Wheel 0 on body
  +x therefore drives along body +y; a pure +x translation spins wheel 0 not at all,
  wheel 1 backwards and wheel 2 forwards. ``L`` is the motor protocol's base radius.
* Encoders count the wheel's own rotation, positive with positive wheel speed:
  ``ticks = floor(angle / (2 pi) * ticks_per_rev)``, reported wrapped to int32.

Model, per robot and wheel:

* the effective setpoint is the commanded one limited in body space (translation speed
  ``max_linear_speed_mps``, ``|omega| <= max_angular_speed_rad_s``, the paper's 1.2 m/s
  and 6.6 rad/s, as the board firmware would), then scaled by the motor's gain
  (``wheel_gain_sigma`` draws a per-wheel mismatch from the seed), then saturated at
  the motor's ``max_wheel_speed_rad_s`` by scaling all three wheels together;
* the wheel speed follows its effective setpoint with a first-order lag (time constant
  ``motor_time_constant_s``), and no wheel changes faster than
  ``max_wheel_accel_rad_s2``. When the limit bites, the whole change of the three
  wheels is scaled down by one factor, so the robot keeps its heading of travel instead
  of veering, and the wheel speeds stay a convex combination of the previous speeds and
  the setpoint: the speed limits above can never be exceeded, also while accelerating;
* the pose integrates the body twist exactly on the group SE(2) over substeps of at most
  ``substep_s`` (wheel speeds averaged over the substep), so rotating while translating
  traces the right arc;
* walls: the robot's disc (``body_radius_m``) stays inside the room; its centre is
  clipped and the velocity component into the wall is zeroed, so it slides along the
  wall. Its wheels keep turning (they slip on the floor), so encoders keep counting
  while the robot is pinned, like the real robot's would;
* collisions between robots are not modelled: discs may overlap. The paper's robots
  avoid each other in their own firmware, outside the formation law.

Thread safety: every public method of :class:`World` holds the world's lock, so emulated
boards on other threads may set setpoints and read encoders while :class:`WorldClock`
steps it. :meth:`World.wait_for_time` lets them pace themselves by simulated time, which
runs faster than the wall clock when the clock's ``speed`` exceeds 1.

Errors: invalid parameters or arguments raise ``ValueError`` (``IndexError`` for a
robot index out of range).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_iface.threads import ThreadRunner

__all__ = [
    "DEFAULT_ANCHORS",
    "WHEEL_ANGLES_RAD",
    "RealtimeSchedule",
    "RobotState",
    "World",
    "WorldClock",
    "WorldConfig",
    "forward_kinematics",
    "inverse_kinematics",
    "run_realtime",
    "wheel_matrix",
]

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

WHEEL_ANGLES_RAD: tuple[float, float, float] = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
# The paper's Table 1 gives only the 235 mm diameter; the wheels' contact points sit
# inside the chassis, so the wheel base is taken a little under the 0.1175 m radius.
WHEEL_BASE_M = 0.1
WHEEL_RADIUS_M = 0.029

DEFAULT_ANCHORS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 2.0),
    (4.0, 0.0, 2.0),
    (4.0, 5.0, 2.0),
    (0.0, 5.0, 2.0),
)

_INT32_SPAN = 1 << 32
_INT32_HALF = 1 << 31


# --------------------------------------------------------------------------- kinematics


def wheel_matrix(
    wheel_angles_rad: Sequence[float] = WHEEL_ANGLES_RAD,
    wheel_base_m: float = WHEEL_BASE_M,
) -> FloatArray:
    """The 3x3 matrix ``J`` with ``rim_speeds = J @ (vx, vy, omega)`` in the body frame."""
    alpha = np.asarray(wheel_angles_rad, dtype=np.float64)
    if alpha.shape != (3,):
        raise ValueError(f"need exactly three wheel angles, got {alpha.shape}")
    J = np.stack([-np.sin(alpha), np.cos(alpha), np.full(3, float(wheel_base_m))], axis=1)
    if abs(np.linalg.det(J)) < 1e-9:
        raise ValueError(f"wheel angles {tuple(alpha)} do not span the plane's twists")
    return J


def inverse_kinematics(
    body_velocity: npt.ArrayLike,
    *,
    wheel_radius_m: float = WHEEL_RADIUS_M,
    wheel_base_m: float = WHEEL_BASE_M,
    wheel_angles_rad: Sequence[float] = WHEEL_ANGLES_RAD,
) -> FloatArray:
    """Wheel angular speeds (rad/s) for body twists ``(..., 3)`` = (vx, vy, omega)."""
    twist = np.asarray(body_velocity, dtype=np.float64)
    if twist.shape[-1:] != (3,):
        raise ValueError(f"body velocity must end in an axis of 3, got shape {twist.shape}")
    J = wheel_matrix(wheel_angles_rad, wheel_base_m)
    out: FloatArray = (twist @ J.T) / wheel_radius_m
    return out


def forward_kinematics(
    wheel_speeds: npt.ArrayLike,
    *,
    wheel_radius_m: float = WHEEL_RADIUS_M,
    wheel_base_m: float = WHEEL_BASE_M,
    wheel_angles_rad: Sequence[float] = WHEEL_ANGLES_RAD,
) -> FloatArray:
    """Body twists (vx, vy, omega) for wheel angular speeds ``(..., 3)`` in rad/s."""
    w = np.asarray(wheel_speeds, dtype=np.float64)
    if w.shape[-1:] != (3,):
        raise ValueError(f"wheel speeds must end in an axis of 3, got shape {w.shape}")
    J_inv = np.linalg.inv(wheel_matrix(wheel_angles_rad, wheel_base_m))
    out: FloatArray = (w * wheel_radius_m) @ J_inv.T
    return out


# --------------------------------------------------------------------------- config


def _positive(
    name: str, value: float, *, allow_zero: bool = False, allow_inf: bool = False
) -> None:
    ok_range = value >= 0.0 if allow_zero else value > 0.0
    if math.isnan(value) or not ok_range or (math.isinf(value) and not allow_inf):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"WorldConfig.{name} must be finite and {bound}, got {value!r}")


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of the room and the robots; defaults follow the paper's section 5.

    ``max_wheel_speed_rad_s=None`` derives the motor limit from the translation limit,
    ``max_linear_speed_mps / wheel_radius_m`` (41.4 rad/s by default): the slowest
    direction of travel needs one wheel at full rim speed, so that is the least motor
    speed that reaches 1.2 m/s in every direction.
    """

    room_width_m: float = 4.0
    room_length_m: float = 5.0
    body_radius_m: float = 0.1175
    wheel_base_m: float = WHEEL_BASE_M
    wheel_radius_m: float = WHEEL_RADIUS_M
    wheel_angles_rad: tuple[float, float, float] = WHEEL_ANGLES_RAD
    motor_time_constant_s: float = 0.05
    # About 3 m/s^2 at the rim with the default wheel: brisk for a 1.5 kg robot, and
    # slow enough that the consensus law's velocity steps are visibly rate limited.
    max_wheel_accel_rad_s2: float = 100.0
    max_wheel_speed_rad_s: float | None = None
    max_linear_speed_mps: float = 1.2
    max_angular_speed_rad_s: float = 6.6
    ticks_per_rev: int = 2000
    wheel_gain_sigma: float = 0.0
    substep_s: float = 0.001
    anchors: tuple[tuple[float, float, float], ...] = DEFAULT_ANCHORS
    tag_height_m: float = 0.15

    def __post_init__(self) -> None:
        for name in ("room_width_m", "room_length_m", "body_radius_m", "wheel_base_m"):
            _positive(name, getattr(self, name))
        _positive("wheel_radius_m", self.wheel_radius_m)
        _positive("motor_time_constant_s", self.motor_time_constant_s, allow_zero=True)
        _positive("max_wheel_accel_rad_s2", self.max_wheel_accel_rad_s2, allow_inf=True)
        if self.max_wheel_speed_rad_s is not None:
            _positive("max_wheel_speed_rad_s", self.max_wheel_speed_rad_s, allow_inf=True)
        _positive("max_linear_speed_mps", self.max_linear_speed_mps, allow_inf=True)
        _positive("max_angular_speed_rad_s", self.max_angular_speed_rad_s, allow_inf=True)
        _positive("wheel_gain_sigma", self.wheel_gain_sigma, allow_zero=True)
        _positive("substep_s", self.substep_s)
        _positive("tag_height_m", self.tag_height_m, allow_zero=True)
        if isinstance(self.ticks_per_rev, bool) or not isinstance(self.ticks_per_rev, int):
            raise ValueError(
                f"WorldConfig.ticks_per_rev must be an int, got {self.ticks_per_rev!r}"
            )
        if self.ticks_per_rev <= 0:
            raise ValueError(f"WorldConfig.ticks_per_rev must be > 0, got {self.ticks_per_rev}")
        if 2.0 * self.body_radius_m >= min(self.room_width_m, self.room_length_m):
            raise ValueError(
                f"WorldConfig: a robot of radius {self.body_radius_m} m does not fit in a "
                f"{self.room_width_m} m x {self.room_length_m} m room"
            )
        wheel_matrix(self.wheel_angles_rad, self.wheel_base_m)
        for k, a in enumerate(self.anchors):
            if len(a) != 3 or not all(math.isfinite(c) for c in a):
                raise ValueError(f"WorldConfig.anchors[{k}] must be a finite (x, y, z), got {a!r}")

    @property
    def wheel_speed_limit_rad_s(self) -> float:
        """The motor's speed limit in effect (rad/s)."""
        if self.max_wheel_speed_rad_s is not None:
            return self.max_wheel_speed_rad_s
        return self.max_linear_speed_mps / self.wheel_radius_m

    def inverse_kinematics(self, body_velocity: npt.ArrayLike) -> FloatArray:
        """:func:`inverse_kinematics` with this robot's geometry."""
        return inverse_kinematics(
            body_velocity,
            wheel_radius_m=self.wheel_radius_m,
            wheel_base_m=self.wheel_base_m,
            wheel_angles_rad=self.wheel_angles_rad,
        )

    def forward_kinematics(self, wheel_speeds: npt.ArrayLike) -> FloatArray:
        """:func:`forward_kinematics` with this robot's geometry."""
        return forward_kinematics(
            wheel_speeds,
            wheel_radius_m=self.wheel_radius_m,
            wheel_base_m=self.wheel_base_m,
            wheel_angles_rad=self.wheel_angles_rad,
        )


@dataclass(frozen=True)
class RobotState:
    """One robot at one instant, taken under the world's lock (world frame, SI units).

    ``vx, vy, omega`` is the true world-frame velocity, wall contact included;
    ``wheel_setpoints`` the effective setpoints after limits, gain and saturation.
    """

    index: int
    time_s: float
    x: float
    y: float
    theta: float
    vx: float
    vy: float
    omega: float
    wheel_speeds: tuple[float, float, float]
    wheel_setpoints: tuple[float, float, float]
    encoder_ticks: tuple[int, int, int]
    at_wall: bool
    estopped: bool


def _row(a: FloatArray, k: int) -> FloatArray:
    return np.array(a[k], dtype=np.float64)


def _triple_f(a: FloatArray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


# --------------------------------------------------------------------------- world


@dataclass
class _Arrays:
    """Per-robot state, one row per robot; kept apart so a step is array operations."""

    pose: FloatArray  # (N, 3) x, y, theta
    wheel: FloatArray  # (N, 3) wheel angular speeds
    target: FloatArray  # (N, 3) effective setpoints
    angle: FloatArray  # (N, 3) accumulated wheel angles
    gain: FloatArray  # (N, 3) motor gain mismatch
    braking: npt.NDArray[np.bool_]  # (N,) e-stopped, braking at the acceleration limit


class World:
    """N robots in a room; see the module docstring for the model and conventions.

    ``starts`` holds one ``(x, y)`` or ``(x, y, theta)`` per robot; each robot's disc must
    lie inside the room. ``seed`` feeds ``numpy.random.default_rng``, the only source of
    randomness (the per-wheel gain mismatch).
    """

    def __init__(
        self,
        config: WorldConfig | None = None,
        starts: Sequence[Sequence[float]] = ((0.5, 0.5),),
        seed: int | None = 0,
    ) -> None:
        self.config = config if config is not None else WorldConfig()
        cfg = self.config
        n = len(starts)
        if n == 0:
            raise ValueError("World needs at least one robot start")
        pose = np.zeros((n, 3), dtype=np.float64)
        for i, s in enumerate(starts):
            if len(s) not in (2, 3) or not all(math.isfinite(float(c)) for c in s):
                raise ValueError(f"start of robot {i} must be finite (x, y[, theta]), got {s!r}")
            pose[i, : len(s)] = [float(c) for c in s]
        self._lo = np.array([cfg.body_radius_m, cfg.body_radius_m])
        self._hi = np.array(
            [cfg.room_width_m - cfg.body_radius_m, cfg.room_length_m - cfg.body_radius_m]
        )
        outside = np.any((pose[:, :2] < self._lo) | (pose[:, :2] > self._hi), axis=1)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise ValueError(
                f"start of robot {i} {tuple(pose[i, :2])} puts its {cfg.body_radius_m} m disc "
                f"outside the {cfg.room_width_m} m x {cfg.room_length_m} m room"
            )
        pose[:, 2] = _wrap_angle(pose[:, 2])

        self._rng = np.random.default_rng(seed)
        gain = np.ones((n, 3), dtype=np.float64)
        if cfg.wheel_gain_sigma > 0.0:
            gain += cfg.wheel_gain_sigma * self._rng.standard_normal((n, 3))
            # A motor that runs backwards is a wiring fault, not a calibration error.
            np.maximum(gain, 0.05, out=gain)
        self._s = _Arrays(
            pose=pose,
            wheel=np.zeros((n, 3)),
            target=np.zeros((n, 3)),
            angle=np.zeros((n, 3)),
            gain=gain,
            braking=np.zeros(n, dtype=bool),
        )
        self._J = wheel_matrix(cfg.wheel_angles_rad, cfg.wheel_base_m)
        self._J_inv = np.linalg.inv(self._J)
        self._w_max = cfg.wheel_speed_limit_rad_s
        self._ticks_per_rad = cfg.ticks_per_rev / (2.0 * math.pi)  # as _ticks has it
        self._time_s = 0.0
        self._lock = threading.RLock()
        self._ticked = threading.Condition(self._lock)
        # Robots braking (s.braking set): a step skips the masking while there are none.
        self._n_braking = 0
        self._n = n

    # ---- queries

    @property
    def n_robots(self) -> int:
        """Number of robots."""
        return int(self._s.pose.shape[0])

    @property
    def time_s(self) -> float:
        """Simulated time since the start (s)."""
        with self._lock:
            return self._time_s

    @property
    def lock(self) -> threading.RLock:
        """The world's re-entrant lock, for callers that need several reads to agree."""
        return self._lock

    def pose(self, i: int) -> tuple[float, float, float]:
        """``(x, y, theta)`` of robot ``i`` in the world frame."""
        with self._lock:
            return _triple_f(self._s.pose[self._index(i)])

    def poses(self) -> FloatArray:
        """A copy of all poses, shape ``(N, 3)``."""
        with self._lock:
            return self._s.pose.copy()

    def true_velocity(self, i: int) -> tuple[float, float, float]:
        """World-frame ``(vx, vy, omega)`` of robot ``i``, with wall contact applied."""
        with self._lock:
            k = self._index(i)
            return _triple_f(self._world_velocity()[k])

    def wheel_speeds(self, i: int) -> FloatArray:
        """Actual wheel angular speeds of robot ``i`` (rad/s), a copy."""
        with self._lock:
            return _row(self._s.wheel, self._index(i))

    def wheel_setpoints(self, i: int) -> FloatArray:
        """Effective setpoints of robot ``i`` after limits, gain and saturation (rad/s)."""
        with self._lock:
            return _row(self._s.target, self._index(i))

    def wheel_angles(self, i: int) -> FloatArray:
        """Accumulated wheel rotation of robot ``i`` since the start (rad), a copy."""
        with self._lock:
            return _row(self._s.angle, self._index(i))

    def encoder_ticks(self, i: int) -> npt.NDArray[np.int32]:
        """Encoder counters of robot ``i``'s three wheels, wrapped to int32."""
        with self._lock:
            return _ticks(self._s.angle[self._index(i)], self.config.ticks_per_rev)

    def encoder_counts(self, i: int) -> tuple[int, int, int]:
        """:meth:`encoder_ticks` as plain ints: the same counts, for the boards' reports."""
        per_rad = self._ticks_per_rad
        with self._lock:
            a0, a1, a2 = self._s.angle[self._index(i)].tolist()
        return (
            _wrap_int32(math.floor(a0 * per_rad)),
            _wrap_int32(math.floor(a1 * per_rad)),
            _wrap_int32(math.floor(a2 * per_rad)),
        )

    def xy(self, i: int) -> tuple[float, float]:
        """``(x, y)`` of robot ``i`` in the world frame."""
        with self._lock:
            x, y, _ = self._s.pose[self._index(i)].tolist()
        return (x, y)

    def anchor_ranges(self, i: int) -> FloatArray:
        """True distances (m) from robot ``i``'s tag to each configured anchor."""
        anchors = np.asarray(self.config.anchors, dtype=np.float64).reshape(-1, 3)
        with self._lock:
            x, y, _ = self._s.pose[self._index(i)]
        tag = np.array([x, y, self.config.tag_height_m])
        out: FloatArray = np.linalg.norm(anchors - tag, axis=1)
        return out

    def state(self, i: int) -> RobotState:
        """A consistent snapshot of robot ``i``."""
        with self._lock:
            return self._state(self._index(i), self._world_velocity())

    def states(self) -> list[RobotState]:
        """Consistent snapshots of every robot at the same instant."""
        with self._lock:
            vel = self._world_velocity()
            return [self._state(k, vel) for k in range(self.n_robots)]

    # ---- commands

    def set_wheel_setpoints(self, i: int, w0: float, w1: float, w2: float) -> None:
        """Command robot ``i``'s wheel speeds 0, 1, 2 (rad/s); clears an e-stop.

        The command is limited as described in the module docstring; read back what
        the motors aim for with :meth:`wheel_setpoints`.
        """
        w0, w1, w2 = float(w0), float(w1), float(w2)
        if not (math.isfinite(w0) and math.isfinite(w1) and math.isfinite(w2)):
            raise ValueError(f"wheel setpoints of robot {i} must be finite, got {(w0, w1, w2)}")
        with self._lock:
            k = self._index(i)
            s = self._s
            s.target[k] = self._limit(w0, w1, w2, s.gain[k])
            if s.braking[k]:
                s.braking[k] = False
                self._n_braking -= 1

    def set_body_velocity(self, i: int, vx: float, vy: float, omega: float) -> None:
        """Command a body-frame twist through the inverse kinematics; a test convenience."""
        w = self.config.inverse_kinematics([vx, vy, omega])
        self.set_wheel_setpoints(i, float(w[0]), float(w[1]), float(w[2]))

    def stop(self, i: int) -> None:
        """E-stop robot ``i``: setpoints to zero, wheels brake at the acceleration limit.

        The brake bypasses the motor lag, as a driver shorting its windings would; the
        next :meth:`set_wheel_setpoints` releases it.
        """
        with self._lock:
            k = self._index(i)
            self._s.target[k] = 0.0
            if not self._s.braking[k]:
                self._s.braking[k] = True
                self._n_braking += 1

    def stop_all(self) -> None:
        """E-stop every robot."""
        with self._lock:
            self._s.target[:] = 0.0
            self._s.braking[:] = True
            self._n_braking = self.n_robots

    def step(self, dt: float) -> None:
        """Advance every robot by ``dt`` seconds, in equal substeps of <= ``substep_s``."""
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f"step dt must be finite and >= 0, got {dt!r}")
        if dt == 0.0:
            return
        n_sub = max(1, math.ceil(dt / self.config.substep_s - 1e-9))
        h = dt / n_sub
        tau = self.config.motor_time_constant_s
        decay = math.exp(-h / tau) if tau > 0.0 else 0.0
        # Mean of the exponential approach over a substep, as a fraction of the gap.
        mean_gap = tau / h * (1.0 - decay) if tau > 0.0 else 0.0
        with self._lock:
            for _ in range(n_sub):
                self._substep(h, decay, mean_gap)
            self._time_s += dt
            self._ticked.notify_all()

    def wait_for_time(self, t_s: float, timeout: float | None = None) -> bool:
        """Block until simulated time reaches ``t_s``; False if ``timeout`` ran out first."""
        with self._ticked:
            return self._ticked.wait_for(lambda: self._time_s >= t_s, timeout)

    # ---- internals (callers hold the lock)

    def _index(self, i: int) -> int:
        if type(i) is int and 0 <= i < self._n:
            return i
        # Negative indices would silently address another robot through numpy.
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise IndexError(f"robot index must be an int, got {i!r}")
        if not 0 <= int(i) < self.n_robots:
            raise IndexError(f"robot index {i} out of range for {self.n_robots} robots")
        return int(i)

    def _limit(self, w0: float, w1: float, w2: float, gain: FloatArray) -> FloatArray:
        # The matrix products stay numpy's (3x3 @ 3, as ever: BLAS may round them
        # otherwise than a plain sum); the rest is on Python floats, the same values.
        cfg = self.config
        r = cfg.wheel_radius_m
        vx, vy, om = (self._J_inv @ np.array([w0 * r, w1 * r, w2 * r])).tolist()
        speed = math.hypot(vx, vy)
        if speed > cfg.max_linear_speed_mps:
            # Scale rather than clip per axis, so the direction of travel is kept.
            vx, vy = vx * cfg.max_linear_speed_mps / speed, vy * cfg.max_linear_speed_mps / speed
        om = min(max(om, -cfg.max_angular_speed_rad_s), cfg.max_angular_speed_rad_s)
        w: FloatArray = self._J @ np.array([vx, vy, om])
        w /= r
        w *= gain
        a, b, c = w.tolist()
        peak = max(abs(a), abs(b), abs(c))
        w_max = self._w_max
        if peak > w_max:
            w *= w_max / peak
        return w

    def _substep(self, h: float, decay: float, mean_gap: float) -> None:
        # The same arithmetic, operation for operation, as the plain form in the module
        # docstring (so a seeded run gives the same bits), in fewer numpy calls: at 1 kHz
        # the calls' own overhead, not the few dozen numbers, is what a step costs.
        s = self._s
        cfg = self.config
        wheel, target = s.wheel, s.target
        gap = wheel - target
        lagged = gap * decay
        lagged += target
        if self._n_braking:
            lagged[s.braking] = 0.0
        change = lagged
        change -= wheel
        scale = np.abs(change).max(axis=1)
        np.maximum(scale, 1e-300, out=scale)
        np.divide(cfg.max_wheel_accel_rad_s2 * h, scale, out=scale)
        np.minimum(scale, 1.0, out=scale)
        ramped = scale < 1.0
        change *= scale[:, None]
        new_wheel = change
        new_wheel += wheel
        # Free wheels follow the exponential exactly, so integrate it exactly; rate-limited
        # or braking wheels ramp linearly, for which the trapezoid is exact.
        if self._n_braking:
            ramped |= s.braking
        if ramped.any():
            mean_wheel = np.where(
                ramped[:, None], 0.5 * (wheel + new_wheel), target + gap * mean_gap
            )
        else:
            mean_wheel = gap
            mean_wheel *= mean_gap
            mean_wheel += target
        s.wheel = new_wheel
        s.angle += mean_wheel * h

        mean_wheel *= cfg.wheel_radius_m
        twist = mean_wheel @ self._J_inv.T
        vx, vy, om = twist[:, 0], twist[:, 1], twist[:, 2]
        dth = om * h
        # Exact displacement under a constant twist, written with sin(x)/x so that
        # omega -> 0 needs no special case (np.sinc's own steps, inlined).
        along = _sinc(dth / np.pi)
        along *= h
        half = 0.5 * dth
        across = np.sin(half)
        across *= h
        across *= _sinc(half / np.pi)
        dxb = along * vx
        dxb -= across * vy
        dyb = across * vx
        dyb += along * vy
        pose = s.pose
        th = pose[:, 2]
        c, sn = np.cos(th), np.sin(th)
        dx = c * dxb
        dx -= sn * dyb
        pose[:, 0] += dx
        sn *= dxb
        c *= dyb
        sn += c
        pose[:, 1] += sn
        th += dth
        pose[:, 2] = _wrap_angle(th)
        xy = pose[:, :2]
        np.maximum(xy, self._lo, out=xy)
        np.minimum(xy, self._hi, out=xy)

    def _world_velocity(self) -> FloatArray:
        s = self._s
        twist = (s.wheel * self.config.wheel_radius_m) @ self._J_inv.T
        th = s.pose[:, 2]
        c, sn = np.cos(th), np.sin(th)
        vel = np.empty_like(twist)
        vel[:, 0] = c * twist[:, 0] - sn * twist[:, 1]
        vel[:, 1] = sn * twist[:, 0] + c * twist[:, 1]
        vel[:, 2] = twist[:, 2]
        xy = s.pose[:, :2]
        into_low = (xy <= self._lo) & (vel[:, :2] < 0.0)
        into_high = (xy >= self._hi) & (vel[:, :2] > 0.0)
        vel[:, :2][into_low | into_high] = 0.0
        return vel

    def _state(self, k: int, vel: FloatArray) -> RobotState:
        s = self._s
        xy = s.pose[k, :2]
        ticks = _ticks(s.angle[k], self.config.ticks_per_rev)
        return RobotState(
            index=k,
            time_s=self._time_s,
            x=float(s.pose[k, 0]),
            y=float(s.pose[k, 1]),
            theta=float(s.pose[k, 2]),
            vx=float(vel[k, 0]),
            vy=float(vel[k, 1]),
            omega=float(vel[k, 2]),
            wheel_speeds=_triple_f(s.wheel[k]),
            wheel_setpoints=_triple_f(s.target[k]),
            encoder_ticks=(int(ticks[0]), int(ticks[1]), int(ticks[2])),
            at_wall=bool(np.any((xy <= self._lo) | (xy >= self._hi))),
            estopped=bool(s.braking[k]),
        )


_SINC_EPS = float(np.finfo(np.float64).eps)


def _sinc(x: FloatArray) -> FloatArray:
    """``np.sinc(x)``, the same operations without its argument handling."""
    x = np.pi * x
    y = np.where(x, x, _SINC_EPS)
    out: FloatArray = np.sin(y)
    out /= y
    return out


def _wrap_angle(a: FloatArray) -> FloatArray:
    out: FloatArray = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return out


def _wrap_int32(count: int) -> int:
    return (count + _INT32_HALF) % _INT32_SPAN - _INT32_HALF


def _ticks(angle: FloatArray, ticks_per_rev: int) -> npt.NDArray[np.int32]:
    counts = np.floor(angle * (ticks_per_rev / (2.0 * math.pi))).astype(np.int64)
    # Two's-complement wrap, as a 32-bit hardware counter overflows.
    wrapped = (counts + _INT32_HALF) % _INT32_SPAN - _INT32_HALF
    return wrapped.astype(np.int32)


# --------------------------------------------------------------------------- real time


def check_rate(rate_hz: float, speed: float) -> None:
    """A world's stepping rate and speed factor, or ``ValueError`` naming the bad one."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    if math.isnan(speed) or speed <= 0.0:
        raise ValueError(f"speed must be > 0, got {speed!r}")


class RealtimeSchedule:
    """When the world's next step is due on ``clock``, and the catch-up rule.

    Steps are scheduled against the clock (the ``k``-th at ``start + k * period``), not
    slept one after the other, so the rate does not drift. A late stepper takes the
    missed steps back to back; once it is more than ``max_catchup_s`` of wall time
    behind, :meth:`drop_backlog_if_behind` drops the backlog (logged), and simulated time
    falls behind the wall clock instead of racing to catch up. Shared by
    :func:`run_realtime` (a thread that only steps) and
    :class:`sim_hw.device_loop.DeviceLoop` (which steps between serving devices).
    """

    def __init__(
        self,
        rate_hz: float,
        speed: float = 1.0,
        *,
        max_catchup_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        check_rate(rate_hz, speed)
        self.dt = 1.0 / rate_hz
        self.period = self.dt / speed  # 0.0 for speed=math.inf: as fast as possible
        self.max_catchup_s = max_catchup_s
        self.clock = clock
        self._start = clock()
        self._due = 0

    @property
    def next_at(self) -> float:
        """The clock time the next step is due."""
        return self._start + self._due * self.period

    def taken(self) -> None:
        """One step was taken."""
        self._due += 1

    def drop_backlog_if_behind(self, now: float, world_time_s: float) -> bool:
        """Drop the backlog (and log it) when more than ``max_catchup_s`` behind at ``now``."""
        behind = now - self.next_at
        if behind <= self.max_catchup_s:
            return False
        _log.warning(
            "world clock %.3f s behind at t=%.3f s; dropping the backlog", behind, world_time_s
        )
        self._start, self._due = now, 0
        return True


def run_realtime(
    world: World,
    rate_hz: float,
    stop_event: threading.Event,
    speed: float = 1.0,
    *,
    max_catchup_s: float = 0.25,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Step ``world`` by ``1 / rate_hz`` at ``rate_hz * speed`` steps per wall second.

    Blocks until ``stop_event`` is set and returns the number of steps taken, on the
    schedule and catch-up rule of :class:`RealtimeSchedule`. ``speed=math.inf`` steps as
    fast as possible.
    """
    schedule = RealtimeSchedule(rate_hz, speed, max_catchup_s=max_catchup_s, clock=clock)
    ticks = 0
    while not stop_event.is_set():
        world.step(schedule.dt)
        ticks += 1
        schedule.taken()
        if schedule.period == 0.0:
            continue
        now = clock()
        wait = schedule.next_at - now
        if wait > 0.0:
            stop_event.wait(wait)
        else:
            schedule.drop_backlog_if_behind(now, world.time_s)
    return ticks


class WorldClock(ThreadRunner):
    """Runs :func:`run_realtime` on a daemon thread; a context manager.

    ``stop()`` sets the stop event, joins the thread and re-raises whatever the loop
    raised, so a crashed physics thread is not silently lost.
    """

    _what = "world clock thread"

    def __init__(self, world: World, rate_hz: float = 1000.0, speed: float = 1.0) -> None:
        check_rate(rate_hz, speed)
        super().__init__("sim_hw-world-clock")
        self.world = world
        self.rate_hz = rate_hz
        self.speed = speed
        self.ticks = 0

    def _run(self) -> None:
        self.ticks = run_realtime(self.world, self.rate_hz, self._stop, self.speed)
