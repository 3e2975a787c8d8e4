"""Position/velocity estimate of one robot: UWB fixes fused with wheel-encoder velocity.

One constant-velocity Kalman filter per world axis (x and y are independent, as in the
controller), state ``s = (p, w)`` (position m, velocity m/s), covariance ``P`` (2x2):

predict to time t (dt = t - t_last > 0), with the commanded acceleration ``u`` if known::

    p <- p + w dt + u dt^2 / 2,   w <- w + u dt
    P <- F P F^T + q [[dt^3/3, dt^2/2], [dt^2/2, dt]],   F = [[1, dt], [0, 1]]

(``q`` = ``accel_psd``, the spectral density of the unmodelled acceleration, m^2/s^3).

UWB position fix ``z`` (H = [1, 0], variance ``sigma_uwb^2``) and encoder velocity ``z``
(H = [0, 1], variance ``sigma_enc^2``) are the standard update::

    S = H P H^T + R,   K = P H^T / S,   s <- s + K (z - H s),   P <- (I - K H) P

written in Joseph form, which keeps P symmetric and positive under round-off.

Outlier gate: a UWB fix is rejected when the Mahalanobis distance of its innovation over
both axes, ``d^2 = sum_axes (z - p)^2 / S``, exceeds ``gate_chi2`` (default 13.8, the
99.9 % point of chi-square with 2 degrees of freedom), since a multipath fix is one bad
2-D point. After ``max_rejects`` rejections in a row the filter believes the fixes again
(re-initialising the position from the fix): otherwise a robot that really moved while
its estimate drifted, or was picked up, would be locked out forever.

Timestamps: a measurement newer than the filter predicts up to it first. One older than
the filter's time (a UWB fix delivered late) is not retrodicted: it is moved forward with
the estimated velocity, ``z + w (t_last - t)``, and its variance grows by
``P_ww (t_last - t)^2``, first-order exact and cheap; fixes older than ``max_lag_s`` are
dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

__all__ = ["Estimate", "EstimatorParams", "PlanarEstimator"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class EstimatorParams:
    """Noise model and gate. Defaults: the paper's UWB (7 cm), a 50 Hz encoder velocity."""

    sigma_uwb: float = 0.07
    sigma_encoder: float = 0.02
    accel_psd: float = 0.1
    gate_chi2: float = 13.8
    max_rejects: int = 5
    max_lag_s: float = 0.5
    init_sigma_v: float = 1.0

    def __post_init__(self) -> None:
        for name in ("sigma_uwb", "sigma_encoder", "accel_psd", "gate_chi2", "max_lag_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EstimatorParams.{name} must be a number > 0, got {value!r}")
        if not (math.isfinite(self.init_sigma_v) and self.init_sigma_v > 0):
            raise ValueError("EstimatorParams.init_sigma_v must be a number > 0")
        if self.max_rejects < 1:
            raise ValueError("EstimatorParams.max_rejects must be >= 1")


@dataclass(frozen=True)
class Estimate:
    """The estimate at time ``t``: x, v (2,) and their variances var_x, var_v (2,)."""

    t: float
    x: FloatArray
    v: FloatArray
    var_x: FloatArray
    var_v: FloatArray


# One axis's filter: [p, w, P00, P01, P10, P11] (plain floats: the agent runs a predict and
# an update per control step, and numpy's per-call overhead on 2x2 matrices was about ten
# times the arithmetic; the equations are the module doc's, term by term).
_Axis = list[float]


def _pair(value: npt.ArrayLike, what: str) -> tuple[float, float]:
    """Two floats from a 2-sequence or anything numpy reshapes to (2,)."""
    if isinstance(value, tuple | list) and len(value) == 2:
        return float(value[0]), float(value[1])
    arr = np.asarray(value, dtype=np.float64).reshape(2)
    return float(arr[0]), float(arr[1])


def _predict_axis(a: _Axis, dt: float, acc: float, q: float) -> None:
    p, w, P00, P01, P10, P11 = a
    a[0] = p + (w * dt + 0.5 * acc * dt * dt)
    a[1] = w + acc * dt
    # P <- F P F^T + Q, F = [[1, dt], [0, 1]]
    A00 = P00 + dt * P10
    A01 = P01 + dt * P11
    a[2] = (A00 + A01 * dt) + q * (dt**3 / 3.0)
    a[3] = A01 + q * (dt**2 / 2.0)
    a[4] = (P10 + P11 * dt) + q * (dt**2 / 2.0)
    a[5] = P11 + q * dt


def _update_axis(a: _Axis, comp: int, z: float, r: float) -> None:
    p, w, P00, P01, P10, P11 = a
    # column comp of P, S = H P H^T + r, K = P H^T / S
    if comp == 0:
        S = P00 + r
        K0, K1 = P00 / S, P10 / S
        innov = z - p
    else:
        S = P11 + r
        K0, K1 = P01 / S, P11 / S
        innov = z - w
    a[0] = p + K0 * innov
    a[1] = w + K1 * innov
    # Joseph form: P <- (I - K H) P (I - K H)^T + r K K^T
    if comp == 0:
        I00, I01, I10, I11 = 1.0 - K0, 0.0, -K1, 1.0
    else:
        I00, I01, I10, I11 = 1.0, -K0, 0.0, 1.0 - K1
    M00 = I00 * P00 + I01 * P10
    M01 = I00 * P01 + I01 * P11
    M10 = I10 * P00 + I11 * P10
    M11 = I10 * P01 + I11 * P11
    a[2] = (M00 * I00 + M01 * I01) + r * (K0 * K0)
    a[3] = (M00 * I10 + M01 * I11) + r * (K0 * K1)
    a[4] = (M10 * I00 + M11 * I01) + r * (K1 * K0)
    a[5] = (M10 * I10 + M11 * I11) + r * (K1 * K1)


class PlanarEstimator:
    """Two per-axis constant-velocity Kalman filters sharing timestamps and the UWB gate."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self.params = params or EstimatorParams()
        self.t: float | None = None
        self._ax: tuple[_Axis, _Axis] = ([0.0] * 6, [0.0] * 6)  # x, y: p, w, P (row-major)
        self.rejected = 0  # UWB fixes gated out in total
        self._reject_run = 0

    @property
    def initialized(self) -> bool:
        return self.t is not None

    def initialize(
        self, t: float, x: npt.ArrayLike, v: npt.ArrayLike = (0.0, 0.0), *, var_x: float = -1.0
    ) -> None:
        """Start at position ``x`` (variance ``sigma_uwb^2`` unless given) and velocity v."""
        p = self.params
        self.t = float(t)
        px, py = _pair(x, "position")
        wx, wy = _pair(v, "velocity")
        vx = p.sigma_uwb**2 if var_x < 0 else var_x
        vv = p.init_sigma_v**2
        self._ax = ([px, wx, vx, 0.0, 0.0, vv], [py, wy, vx, 0.0, 0.0, vv])
        self._reject_run = 0

    def predict(self, t: float, u: npt.ArrayLike | None = None) -> None:
        """Propagate to time ``t`` (no-op if t is not later), with acceleration u if known."""
        if self.t is None:
            raise RuntimeError("predict before the estimator is initialised")
        dt = float(t) - self.t
        if dt <= 0:
            return
        ux, uy = (0.0, 0.0) if u is None else _pair(u, "acceleration")
        q = self.params.accel_psd
        _predict_axis(self._ax[0], dt, ux, q)
        _predict_axis(self._ax[1], dt, uy, q)
        self.t = float(t)

    def _align(
        self, t: float, z: tuple[float, float], comp: int
    ) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """Bring a measurement of component ``comp`` to the filter's time: (z, extra var)."""
        assert self.t is not None
        if t > self.t:
            self.predict(t)
            return z, (0.0, 0.0)
        lag = self.t - t
        if lag > self.params.max_lag_s:
            return None
        if comp == 0:
            # a late fix: shift it forward along the estimated velocity
            ax, ay = self._ax
            return (
                (z[0] + ax[1] * lag, z[1] + ay[1] * lag),
                (ax[5] * lag * lag, ay[5] * lag * lag),
            )
        return z, (0.0, 0.0)  # velocity: constant over a short lag by the model

    def update_uwb(self, t: float, pos: npt.ArrayLike, sigma: float | None = None) -> bool:
        """Fuse a UWB fix; returns False if it was gated out (or too late). Initialises."""
        z = _pair(pos, "position")
        if not (math.isfinite(z[0]) and math.isfinite(z[1])):
            return False
        sig = self.params.sigma_uwb if sigma is None else float(sigma)
        if self.t is None:
            self.initialize(t, z, var_x=sig * sig)
            return True
        aligned = self._align(float(t), z, 0)
        if aligned is None:
            return False
        z, extra = aligned
        ax, ay = self._ax
        rx, ry = sig * sig + extra[0], sig * sig + extra[1]
        d2 = (z[0] - ax[0]) ** 2 / (ax[2] + rx) + (z[1] - ay[0]) ** 2 / (ay[2] + ry)
        if d2 > self.params.gate_chi2:
            self.rejected += 1
            self._reject_run += 1
            if self._reject_run < self.params.max_rejects:
                return False
            # persistent disagreement: the estimate is what is wrong, start over from the fix
            self.initialize(self.t, z, (ax[1], ay[1]), var_x=sig * sig)
            return True
        self._reject_run = 0
        _update_axis(ax, 0, z[0], rx)
        _update_axis(ay, 0, z[1], ry)
        return True

    def update_velocity(self, t: float, vel: npt.ArrayLike, sigma: float | None = None) -> bool:
        """Fuse a world-frame velocity from the wheel encoders; False if dropped."""
        if self.t is None:
            return False  # no position yet: the first UWB fix starts the filter
        z = _pair(vel, "velocity")
        if not (math.isfinite(z[0]) and math.isfinite(z[1])):
            return False
        sig = self.params.sigma_encoder if sigma is None else float(sigma)
        aligned = self._align(float(t), z, 1)
        if aligned is None:
            return False
        z, extra = aligned
        r = sig * sig
        _update_axis(self._ax[0], 1, z[0], r + extra[0])
        _update_axis(self._ax[1], 1, z[1], r + extra[1])
        return True

    def _predicted(self, t: float | None) -> tuple[float, _Axis, _Axis]:
        if self.t is None:
            raise RuntimeError("no estimate before the first UWB fix")
        ax, ay, t0 = self._ax[0], self._ax[1], self.t
        if t is not None and t > t0:
            dt = t - t0
            ax, ay = list(ax), list(ay)
            q = self.params.accel_psd
            _predict_axis(ax, dt, 0.0, q)
            _predict_axis(ay, dt, 0.0, q)
            t0 = t
        return t0, ax, ay

    def estimate(self, t: float | None = None) -> Estimate:
        """The estimate, predicted to ``t`` without changing the filter (None: its time)."""
        t0, ax, ay = self._predicted(t)
        return Estimate(
            t=t0,
            x=np.array([ax[0], ay[0]]),
            v=np.array([ax[1], ay[1]]),
            var_x=np.array([ax[2], ay[2]]),
            var_v=np.array([ax[5], ay[5]]),
        )

    def estimate_xy(self, t: float | None = None) -> tuple[float, float, float, float]:
        """:meth:`estimate`'s position and velocity as plain floats ``(x, y, vx, vy)``
        (the control loop's path: no arrays)."""
        _, ax, ay = self._predicted(t)
        return ax[0], ay[0], ax[1], ay[1]
