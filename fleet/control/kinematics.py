"""Three-wheel omnidirectional kinematics: world-frame velocity <-> body twist <-> wheels.

Conventions (the same as ``sim_hw.world``, which ``fleet`` must not import; a test checks
that the two agree):

* world frame: x, y in the room; heading ``theta`` is the body x axis measured
  counter-clockwise from world x;
* body frame: x forward, y to the left, omega counter-clockwise;
* wheel k = 0, 1, 2 sits at ``alpha_k`` (default 0, 2 pi/3, 4 pi/3) counter-clockwise from
  body x, at distance ``L`` from the centre, and rolls along ``(-sin alpha_k, cos alpha_k)``.

Equations (R(theta) the planar rotation by theta)::

    body  = R(-theta) world            (vx_b, vy_b) from (vx_w, vy_w)
    r w_k = -sin(alpha_k) vx_b + cos(alpha_k) vy_b + L omega          (inverse)
    (vx_b, vy_b, omega) = J^-1 (r w)                                   (forward)

with ``J`` the 3x3 matrix of rows ``(-sin alpha_k, cos alpha_k, L)``. Speeds in m/s,
wheel speeds in rad/s. Every function accepts leading batch axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

__all__ = [
    "WHEEL_ANGLES_RAD",
    "WHEEL_BASE_M",
    "WHEEL_RADIUS_M",
    "OmniGeometry",
    "body_to_wheels",
    "body_to_world",
    "limit_wheel_speeds",
    "limit_wheel_speeds3",
    "wheels_to_body",
    "wheels_to_world",
    "wheels_to_world_xy",
    "world_to_body",
    "world_to_wheels",
    "world_to_wheels_xy",
]

FloatArray = NDArray[np.float64]

# The paper's robot as sim_hw.world models it (checked equal by the tests).
WHEEL_ANGLES_RAD: tuple[float, float, float] = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
WHEEL_BASE_M = 0.1
WHEEL_RADIUS_M = 0.029


@dataclass(frozen=True)
class OmniGeometry:
    """Wheel radius ``r``, base radius ``L`` and wheel angles ``alpha_k`` of one robot."""

    wheel_radius_m: float = WHEEL_RADIUS_M
    wheel_base_m: float = WHEEL_BASE_M
    wheel_angles_rad: tuple[float, float, float] = WHEEL_ANGLES_RAD
    _J: FloatArray = field(init=False, repr=False, compare=False)
    _J_inv: FloatArray = field(init=False, repr=False, compare=False)
    # J / r and J^-1 r as rows of plain floats, for the one-robot functions (*_xy)
    _Jr: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)
    _Jinv_r: tuple[tuple[float, float, float], ...] = field(
        init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        for name in ("wheel_radius_m", "wheel_base_m"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"OmniGeometry.{name} must be a finite number > 0, got {value!r}")
        alpha = np.asarray(self.wheel_angles_rad, dtype=np.float64)
        if alpha.shape != (3,) or not np.all(np.isfinite(alpha)):
            raise ValueError(f"need exactly three finite wheel angles, got {self.wheel_angles_rad}")
        J = np.stack([-np.sin(alpha), np.cos(alpha), np.full(3, float(self.wheel_base_m))], axis=1)
        # a singular J means some twist cannot be driven (e.g. two wheels on one axis)
        if abs(float(np.linalg.det(J))) < 1e-9:
            raise ValueError(f"wheel angles {tuple(alpha)} do not span the plane's twists")
        J_inv = np.linalg.inv(J)
        r = float(self.wheel_radius_m)
        object.__setattr__(self, "_J", J)
        object.__setattr__(self, "_J_inv", J_inv)
        object.__setattr__(self, "_Jr", tuple(tuple(float(a) for a in row) for row in J))
        object.__setattr__(
            self, "_Jinv_r", tuple(tuple(float(a) * r for a in row) for row in J_inv)
        )

    @property
    def matrix(self) -> FloatArray:
        """``J``: rim speeds (m/s) = ``J @ (vx_b, vy_b, omega)``; a copy."""
        return self._J.copy()


_DEFAULT = OmniGeometry()


def _last_axis(a: npt.ArrayLike, size: int, what: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape[-1:] != (size,):
        raise ValueError(f"{what} must end in an axis of {size}, got shape {arr.shape}")
    return arr


def _rotate(v: FloatArray, angle: npt.ArrayLike) -> FloatArray:
    ang = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(ang), np.sin(ang)
    out: FloatArray = np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)
    return out


def world_to_body(v_world: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """Body-frame (vx, vy) of a world-frame velocity ``(..., 2)`` at heading ``theta``."""
    return _rotate(_last_axis(v_world, 2, "world velocity"), -np.asarray(heading, np.float64))


def body_to_world(v_body: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """World-frame (vx, vy) of a body-frame velocity ``(..., 2)`` at heading ``theta``."""
    return _rotate(_last_axis(v_body, 2, "body velocity"), heading)


def body_to_wheels(twist: npt.ArrayLike, geometry: OmniGeometry = _DEFAULT) -> FloatArray:
    """Wheel speeds (rad/s, ``(..., 3)``) for body twists ``(..., 3)`` = (vx, vy, omega)."""
    t = _last_axis(twist, 3, "body twist")
    out: FloatArray = (t @ geometry._J.T) / geometry.wheel_radius_m
    return out


def wheels_to_body(wheels: npt.ArrayLike, geometry: OmniGeometry = _DEFAULT) -> FloatArray:
    """Body twists (vx, vy, omega) for wheel speeds ``(..., 3)`` in rad/s."""
    w = _last_axis(wheels, 3, "wheel speeds")
    out: FloatArray = (w * geometry.wheel_radius_m) @ geometry._J_inv.T
    return out


def world_to_wheels(
    v_world: npt.ArrayLike,
    heading: npt.ArrayLike,
    omega: npt.ArrayLike = 0.0,
    geometry: OmniGeometry = _DEFAULT,
) -> FloatArray:
    """Wheel speeds that drive world velocity ``(..., 2)`` and turn rate ``omega``."""
    vb = world_to_body(v_world, heading)
    om = np.broadcast_to(np.asarray(omega, dtype=np.float64), vb.shape[:-1])
    return body_to_wheels(np.concatenate([vb, om[..., None]], axis=-1), geometry)


def wheels_to_world(
    wheels: npt.ArrayLike, heading: npt.ArrayLike, geometry: OmniGeometry = _DEFAULT
) -> tuple[FloatArray, FloatArray]:
    """World velocity ``(..., 2)`` and turn rate ``(...)`` from wheel speeds (encoders)."""
    twist = wheels_to_body(wheels, geometry)
    return body_to_world(twist[..., :2], heading), twist[..., 2]


def limit_wheel_speeds(wheels: npt.ArrayLike, max_wheel_speed: float) -> FloatArray:
    """Scale all three wheels of each robot by one factor so none exceeds the limit.

    One common factor (rather than clipping each wheel) keeps the twist's direction: the
    robot slows down along the commanded heading of travel instead of veering.
    """
    if not (max_wheel_speed > 0.0):  # also rejects NaN
        raise ValueError(f"max_wheel_speed must be > 0, got {max_wheel_speed!r}")
    w = _last_axis(wheels, 3, "wheel speeds")
    peak = np.max(np.abs(w), axis=-1, keepdims=True)
    scale = np.where(peak > max_wheel_speed, max_wheel_speed / np.maximum(peak, 1e-300), 1.0)
    out: FloatArray = w * scale
    return out


# -- one robot, plain floats --------------------------------------------------------------
# The agent converts one velocity per control step; numpy on 2- and 3-vectors costs more in
# call overhead than the arithmetic (about 50 us a call on the project's 2-core VMs, against
# 2-3 us here). Same equations as the array functions above, to round-off.


def world_to_wheels_xy(
    vx: float, vy: float, heading: float, omega: float = 0.0, geometry: OmniGeometry = _DEFAULT
) -> tuple[float, float, float]:
    """:func:`world_to_wheels` for one world velocity ``(vx, vy)``: wheel speeds (rad/s)."""
    c, s = math.cos(-heading), math.sin(-heading)
    bx = c * vx - s * vy
    by = s * vx + c * vy
    r = geometry.wheel_radius_m
    (a0, b0, c0), (a1, b1, c1), (a2, b2, c2) = geometry._Jr
    return (
        (a0 * bx + b0 * by + c0 * omega) / r,
        (a1 * bx + b1 * by + c1 * omega) / r,
        (a2 * bx + b2 * by + c2 * omega) / r,
    )


def wheels_to_world_xy(
    w0: float, w1: float, w2: float, heading: float, geometry: OmniGeometry = _DEFAULT
) -> tuple[float, float, float]:
    """:func:`wheels_to_world` for one robot: ``(vx, vy, omega)`` in the world frame."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = geometry._Jinv_r
    bx = a0 * w0 + a1 * w1 + a2 * w2
    by = b0 * w0 + b1 * w1 + b2 * w2
    omega = c0 * w0 + c1 * w1 + c2 * w2
    c, s = math.cos(heading), math.sin(heading)
    return c * bx - s * by, s * bx + c * by, omega


def limit_wheel_speeds3(
    w0: float, w1: float, w2: float, max_wheel_speed: float
) -> tuple[float, float, float]:
    """:func:`limit_wheel_speeds` for one robot's three wheels."""
    if not (max_wheel_speed > 0.0):  # also rejects NaN
        raise ValueError(f"max_wheel_speed must be > 0, got {max_wheel_speed!r}")
    peak = max(abs(w0), abs(w1), abs(w2))
    if peak > max_wheel_speed:
        scale = max_wheel_speed / max(peak, 1e-300)
        return w0 * scale, w1 * scale, w2 * scale
    return w0, w1, w2
