"""The step response of wheels through a dead time and a first-order lag: their
speeds from a board's encoder reports, the exact model of what those measure, the fit
and its credibility checks. :mod:`fleet.ops.identify` (``fleet identify``) runs the
step test on a board and hands its recording here.

The measurement. The board latches its encoder counters at ``sample_time_us`` and
reports them at a fixed rate (``fleet identify`` asks for
:data:`~fleet.ops.identify.REPORT_HZ`); a wheel's speed over an interval is the tick
difference (int32, taken modulo 2^32) over the board-time difference (u32 us, also
modulo 2^32). That is the *mean* speed over the interval, not a point sample, so the
model is the mean too: for a step of size ``du`` at ``T``, the wheel angle is
``du * H(t - T - theta)`` with ``H(s) = s - tau (1 - exp(-s / tau))`` for ``s > 0``, and
the predicted mean speed over ``[t0, t1]`` is the difference of the angles over the
interval's length, exactly, for every step superposed. Taking the model's speed at the
interval's end instead would misplace the response by about half an interval (2.5 ms at
200 Hz), a bias of the dead time, or of tau wherever the dead time is held fixed.

The fit. One lag ``tau``, a dead time per step (the way from the host's write to the
motor is not equally long for every command: a USB adapter's polling, a busy board or,
on a busy computer, the emulator's loop; one shared dead time would make tau absorb the
difference) and a gain per wheel, by least squares on every interval of every wheel: a
coarse grid over ``(tau, theta)`` with the gains solved exactly (they are linear) for the
start, then :func:`scipy.optimize.least_squares`, first plain, then robust (soft L1 at 3
robust sigmas of the moving samples: a speed over a short interval whose latch time is
off is wildly off, and must not pull the fit). The dead time reported is the steps'
mean. The uncertainty, for each of tau and the dead time, is the larger of two standard
errors: the spread over the steps (std / sqrt(steps), tau from each step fitted alone;
the steps, not the wheels, are the independent samples: the three counters share one
latch time and one setpoint write) and the joint fit's own from its residuals (which
misses their correlation). A fit that is not credible (the wheels did not move, a wheel
the wrong way, a lag too long for the hold, a response that is not first-order, a tau
not determined) is named by :func:`problems`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from firmware_iface.motor_messages import Fault, Status

__all__ = [
    "DEAD_TIME_MAX_S",
    "DEAD_TIME_MIN_S",
    "DRIVE_FAULTS",
    "GAIN_RANGE",
    "MAX_RELATIVE_SE",
    "MAX_RESIDUAL_FRACTION",
    "MAX_TAU_FRACTION_OF_HOLD",
    "SE_FLOOR_S",
    "TAU_MAX_S",
    "ResponseFit",
    "StepFit",
    "encoder_speeds",
    "fault_names",
    "fit_response",
    "mean_response",
    "problems",
]

FloatArray = npt.NDArray[np.float64]

TAU_MAX_S: Final = 2.0  # [plant] actuator_tau_s's own bound
DEAD_TIME_MAX_S: Final = 1.0  # [plant] dead_time_s's own bound
# A fitted dead time a little below zero is the TIMESYNC offset's error (about half the
# line's asymmetry), not a wheel that moves before it is told to: allowed in the fit,
# written as 0.
DEAD_TIME_MIN_S: Final = -0.02
# Credibility (see problems()): each wheel's gain, steady speed over commanded speed
GAIN_RANGE: Final = (0.5, 1.5)
MAX_RESIDUAL_FRACTION: Final = 0.25  # residual RMS over the step size
MAX_TAU_FRACTION_OF_HOLD: Final = 1.0 / 3.0
MAX_RELATIVE_SE: Final = 0.25
SE_FLOOR_S: Final = 0.002  # a tau this well known is fine however small it is

_U32: Final = 1 << 32
_I32_HALF: Final = 1 << 31
# the drive's own faults: with one of them the wheels cannot follow their setpoint
DRIVE_FAULTS: Final = (
    Fault.UNDERVOLTAGE | Fault.OVERVOLTAGE | Fault.OVERCURRENT | Fault.OVERTEMPERATURE
    | Fault.DRIVER
)


# ------------------------------------------------------------------- from ticks to speed


def _lift_u32(value: int, near: int) -> int:
    """The integer congruent to ``value`` modulo 2^32 closest to ``near``."""
    return near + ((value - near + _I32_HALF) % _U32) - _I32_HALF


def encoder_speeds(
    reports: Sequence[tuple[tuple[int, int, int], int]],
    ticks_per_rev: int,
    ref_board_us: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Each wheel's mean speed between consecutive reports.

    Returns ``(t_start_us, t_end_us, speeds, angle)``: the intervals' ends on the board
    clock in us (64-bit, the first latch time lifted to the 2^32 period nearest
    ``ref_board_us``, a TIMESYNC's board time, so that the setpoints' times fit the
    same axis), the speeds (rad/s, shape (n, 3)) and the total rotation of each wheel
    (rad). Tick differences are int32 differences (modulo 2^32), time differences u32
    ones; a report whose latch time does not move forward (a duplicate) is skipped.
    """
    rad_per_tick = 2.0 * math.pi / ticks_per_rev
    t_start: list[int] = []
    t_end: list[int] = []
    dticks: list[tuple[int, int, int]] = []
    if reports:
        prev_ticks, prev_raw = reports[0]
        prev_us = _lift_u32(prev_raw, ref_board_us)
        for ticks, raw in reports[1:]:
            dt = (raw - prev_raw) % _U32
            if dt == 0 or dt >= _I32_HALF:
                continue  # not after the previous latch: a repeat, or out of order
            now_us = prev_us + dt
            d = tuple(((a - b + _I32_HALF) % _U32) - _I32_HALF for a, b in
                      zip(ticks, prev_ticks, strict=True))
            t_start.append(prev_us)
            t_end.append(now_us)
            dticks.append((d[0], d[1], d[2]))
            prev_ticks, prev_raw, prev_us = ticks, raw, now_us
    a = np.array(t_start, dtype=np.float64)
    b = np.array(t_end, dtype=np.float64)
    dtick = np.array(dticks, dtype=np.float64).reshape(-1, 3)
    speeds = dtick * rad_per_tick / ((b - a) * 1e-6)[:, None] if a.size else dtick
    angle = dtick.sum(axis=0) * rad_per_tick
    return a, b, speeds, angle


# --------------------------------------------------------------------------- the model


_TAU_TINY: Final = 1e-9  # below this the lag is none: H(s) = s


def _ramp_integral(s: FloatArray, tau: float) -> FloatArray:
    """H(s): the angle ``s`` seconds after a unit step through a first-order lag,
    ``s - tau (1 - exp(-s / tau))`` for ``s > 0``, else 0."""
    sp = np.maximum(s, 0.0)
    if tau <= _TAU_TINY:
        return sp
    out: FloatArray = sp + tau * np.expm1(-sp / tau)
    return out


def _ramp_partials(s: FloatArray, tau: float) -> tuple[FloatArray, FloatArray]:
    """dH/ds (the wheel's speed after a unit step, ``1 - exp(-s / tau)``) and dH/dtau
    (``exp(-s / tau) (1 + s / tau) - 1``), both 0 for ``s <= 0``."""
    sp = np.maximum(s, 0.0)
    if tau <= _TAU_TINY:
        on = (s > 0).astype(np.float64)
        return on, -on
    e = np.exp(-sp / tau)
    ds: FloatArray = 1.0 - e
    dtau: FloatArray = np.where(s > 0, e * (1.0 + sp / tau) - 1.0, 0.0)
    return ds, dtau


def mean_response(
    t_start: FloatArray,
    t_end: FloatArray,
    step_times: FloatArray,
    step_sizes: FloatArray,
    tau: float,
    dead_time: float | FloatArray,
) -> FloatArray:
    """The exact mean speed over each interval ``[t_start, t_end]`` of wheels that were
    at rest and got steps ``step_sizes[j]`` at ``step_times[j]`` through a dead time (one,
    or one per step) and a first-order lag. Shapes (n,), (n,), (m,), (m, w); returns
    (n, w)."""
    dt = t_end - t_start
    dead = np.broadcast_to(np.asarray(dead_time, dtype=np.float64), step_times.shape)
    out = np.zeros((t_start.size, step_sizes.shape[1]))
    for T, theta, du in zip(step_times, dead, step_sizes, strict=True):
        if not np.any(du):
            continue
        dh = _ramp_integral(t_end - T - theta, tau) - _ramp_integral(t_start - T - theta, tau)
        out += (dh / dt)[:, None] * du[None, :]
    return out


@dataclass(frozen=True, slots=True)
class StepFit:
    """One step of one wheel fitted alone."""

    step: int  # 1-based, in the plan's order
    wheel: int
    tau_s: float
    dead_time_s: float
    gain: float


@dataclass(frozen=True)
class ResponseFit:
    """The joint fit, its uncertainty and the per-step fits behind it."""

    tau_s: float
    dead_time_s: float  # the mean of the steps' dead times
    step_dead_times_s: tuple[float, ...]  # the joint fit's, one per step
    gains: tuple[float, ...]  # per wheel that moved, in wheel order
    wheels: tuple[int, ...]
    tau_se_s: float  # standard error (``uncertainty`` says how)
    dead_time_se_s: float
    uncertainty: str  # how tau_se_s and dead_time_se_s were obtained
    tau_residual_se_s: float  # the joint fit's own, from its residuals
    dead_time_residual_se_s: float
    tau_spread_se_s: float  # from the spread over the steps (0 with < 3 steps)
    dead_time_spread_se_s: float
    residual_rms_rad_s: float
    residual_sigma_rad_s: float  # robust: 1.4826 x the median absolute residual
    step_rad_s: float  # the largest step size, the scale the residuals are judged by
    samples: int  # speed samples used (intervals x wheels)
    intervals: int
    steps: int
    per_step: tuple[StepFit, ...]
    peak_speed_rad_s: float  # the largest measured |speed|

    @property
    def residual_fraction(self) -> float:
        """The robust residual over the step size: how far from first-order it is."""
        return self.residual_sigma_rad_s / self.step_rad_s if self.step_rad_s > 0 else math.inf


def _gains_for(phi: FloatArray, y: FloatArray) -> FloatArray:
    den = np.einsum("ij,ij->j", phi, phi)
    num = np.einsum("ij,ij->j", phi, y)
    out: FloatArray = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return out


def _robust_sigma(r: FloatArray) -> float:
    """The residuals' standard deviation as their median absolute value tells it (the
    residuals of a fit have median ~0): what outliers do not move."""
    return float(1.4826 * np.median(np.abs(r))) if r.size else 0.0


@dataclass(frozen=True)
class _Problem:
    """The mean-speed model on some intervals and wheels, for least squares over
    ``x = (tau, the free steps' dead times..., the wheels' gains...)``; the other steps'
    dead times stay at ``dead``."""

    t0: FloatArray
    t1: FloatArray
    y: FloatArray  # (n, w)
    steps: FloatArray  # (m,) the changes' times
    sizes: FloatArray  # (m, w)
    dead: FloatArray  # (m,)
    free: tuple[int, ...]  # the steps whose dead time is fitted

    def split(self, x: FloatArray) -> tuple[float, FloatArray, FloatArray]:
        dead = self.dead.copy()
        dead[list(self.free)] = x[1 : 1 + len(self.free)]
        return float(x[0]), dead, x[1 + len(self.free) :]

    def residuals(self, x: FloatArray) -> FloatArray:
        tau, dead, gains = self.split(x)
        model = mean_response(self.t0, self.t1, self.steps, self.sizes, tau, dead)
        r: FloatArray = (model * gains[None, :] - self.y).ravel()
        return r

    def jacobian(self, x: FloatArray) -> FloatArray:
        tau, dead, gains = self.split(x)
        n, w = self.y.shape
        dt = self.t1 - self.t0
        jac = np.zeros((n, w, x.size))
        for j, (T, du) in enumerate(zip(self.steps, self.sizes, strict=True)):
            s_b, s_a = self.t1 - T - dead[j], self.t0 - T - dead[j]
            dh = (_ramp_integral(s_b, tau) - _ramp_integral(s_a, tau)) / dt
            ds_b, dtau_b = _ramp_partials(s_b, tau)
            ds_a, dtau_a = _ramp_partials(s_a, tau)
            jac[:, :, 0] += (((dtau_b - dtau_a) / dt)[:, None] * du[None, :]) * gains[None, :]
            if j in self.free:
                col = 1 + self.free.index(j)
                jac[:, :, col] += (((ds_a - ds_b) / dt)[:, None] * du[None, :]) * gains
            for k in range(w):
                jac[:, k, 1 + len(self.free) + k] += dh * du[k]
        out: FloatArray = jac.reshape(n * w, x.size)
        return out

    def solve(
        self, x0: Sequence[float], bounds: tuple[Sequence[float], Sequence[float]],
        f_scale: float | None = None,
    ) -> Any:
        """Least squares from ``x0``; with ``f_scale``, robust (soft L1: residuals
        beyond ``f_scale`` count linearly, so outliers do not pull the fit)."""
        from scipy.optimize import least_squares  # only the fit pays for scipy's import

        robust: dict[str, Any] = {} if f_scale is None else {
            "loss": "soft_l1", "f_scale": f_scale}
        x = np.clip(np.asarray(x0, dtype=np.float64), bounds[0], bounds[1])
        return least_squares(self.residuals, x, jac=self.jacobian, bounds=bounds,
                             x_scale="jac", method="trf", **robust)


def fit_response(
    t_start: FloatArray,
    t_end: FloatArray,
    speeds: FloatArray,
    step_times: FloatArray,
    setpoints: FloatArray,
    *,
    tau_max_s: float = TAU_MAX_S,
    dead_time_range_s: tuple[float, float] = (DEAD_TIME_MIN_S, DEAD_TIME_MAX_S),
) -> ResponseFit:
    """Fit a lag, a dead time per step and a gain per wheel to the mean speeds
    ``speeds`` (n, 3) over ``[t_start, t_end]`` (s) of wheels at rest before
    ``step_times[0]`` that were commanded ``setpoints[j]`` (m, 3) from ``step_times[j]``
    on. Wheels never commanded are left out. Raises ``ValueError`` for too little data.

    A dead time per step: the way from the host's write to the motor is not equally
    long for every command (a USB adapter's polling, a busy board; the emulator's loop
    on a busy computer), and one shared dead time would make tau absorb the difference.
    The dead time reported is their mean, as the plant model takes it."""
    t_start = np.asarray(t_start, dtype=np.float64)
    t_end = np.asarray(t_end, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64).reshape(-1, 3)
    setpoints = np.asarray(setpoints, dtype=np.float64).reshape(-1, 3)
    all_sizes = np.diff(setpoints, axis=0, prepend=np.zeros((1, 3)))
    changes = np.flatnonzero(np.any(all_sizes != 0.0, axis=1))
    wheels = tuple(int(k) for k in np.flatnonzero(np.any(all_sizes != 0.0, axis=0)))
    if not wheels:
        raise ValueError("no wheel was commanded to move")
    if t_start.size < 10:
        raise ValueError(f"only {t_start.size} encoder intervals; need at least 10")
    steps = np.asarray(step_times, dtype=np.float64)[changes]
    du = all_sizes[changes][:, wheels]
    y = speeds[:, wheels]
    n_s, n_w = steps.size, len(wheels)
    lo_d, hi_d = dead_time_range_s
    spacing = float(np.min(np.diff(steps))) if n_s > 1 else 1.0
    # Start: a grid over (tau, one dead time) with the gains solved exactly (linear).
    best = (math.inf, 0.05, 0.0)
    # (coarse: least squares refines it; tau's grid is 15 % apart, the dead time's ~1/24 of
    # half a hold)
    for tau in (0.0, *np.geomspace(1e-3, min(tau_max_s, 2.0 * spacing), 28)):
        for theta in np.linspace(lo_d, min(hi_d, 0.5 * spacing), 25):
            phi = mean_response(t_start, t_end, steps, du, float(tau), float(theta))
            g = _gains_for(phi, y)
            cost = float(np.sum((phi * g - y) ** 2))
            if cost < best[0]:
                best = (cost, float(tau), float(theta))
    _, tau0, theta0 = best
    g0 = _gains_for(mean_response(t_start, t_end, steps, du, tau0, theta0), y)
    joint = _Problem(t_start, t_end, y, steps, du, np.full(n_s, theta0), tuple(range(n_s)))
    bounds = ([0.0, *[lo_d] * n_s, *[-10.0] * n_w], [tau_max_s, *[hi_d] * n_s, *[10.0] * n_w])
    plain = joint.solve([tau0, *[theta0] * n_s, *g0], bounds)
    # Then robust: a speed over a short interval whose latch time is off by a fraction
    # of a millisecond (a late report on a busy board, or the emulator's world lagging
    # its clock) is wildly off, and a plain fit follows such outliers.
    # The scale is the moving samples' (at rest the residuals are exactly 0, and a scale
    # taken with them would make the fit an L1 one, which finds the median of quantised
    # tick counts, not their mean); 3 sigma keeps the quantisation's own spread quadratic.
    moving = np.abs(mean_response(t_start, t_end, steps, du, tau0, theta0)) > 0.1 * np.max(
        np.abs(du))
    f_scale = 3.0 * max(_robust_sigma(plain.fun.reshape(y.shape)[moving]), 1e-9)
    res = joint.solve(plain.x, bounds, f_scale)
    tau_s, dead, gains_arr = joint.split(res.x)
    gains = tuple(float(g) for g in gains_arr)
    theta_s = float(np.mean(dead))
    m, p = res.fun.size, res.x.size
    # res.jac is the loss-weighted Jacobian, res.cost the loss's: a Gauss-Newton estimate
    s2 = 2.0 * float(res.cost) / max(1, m - p)
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * s2
        tau_rse = float(math.sqrt(max(0.0, cov[0, 0])))
        c_dead = cov[1 : 1 + n_s, 1 : 1 + n_s]
        theta_rse = float(math.sqrt(max(0.0, float(np.sum(c_dead))))) / n_s
    except np.linalg.LinAlgError:
        tau_rse = theta_rse = math.inf

    # Each step of each wheel alone (its tau, its dead time, its gain), on the window
    # from its step to the next, the other steps' dead times kept: the spread of tau.
    per_step: list[StepFit] = []
    for j in range(n_s):
        t_next = steps[j + 1] if j + 1 < n_s else math.inf
        sel = (t_start >= steps[j]) & (t_end <= t_next)
        if np.count_nonzero(sel) < 5:
            continue
        for col, k in enumerate(wheels):
            if du[j, col] == 0.0:
                continue
            one = _Problem(t_start[sel], t_end[sel], y[sel, col : col + 1], steps,
                           du[:, col : col + 1], dead, (j,))
            fit1 = one.solve([tau_s, dead[j], gains[col]],
                             ([0.0, lo_d, -10.0], [tau_max_s, hi_d, 10.0]), f_scale)
            per_step.append(StepFit(j + 1, k, float(fit1.x[0]), float(fit1.x[1]),
                                    float(fit1.x[2])))
    # The wheels of one step share its timing (one latch time for the three counters,
    # one setpoint write), and in a spin their ticks are alike: they are not independent
    # samples, the steps are. So tau's spread is taken over the steps' means.
    by_step: dict[int, list[float]] = {}
    for f in per_step:
        by_step.setdefault(f.step, []).append(f.tau_s)
    step_tau = np.array([np.mean(v) for v in by_step.values()])
    if step_tau.size >= 3 and n_s >= 3:
        tau_sse = float(np.std(step_tau, ddof=1)) / math.sqrt(step_tau.size)
        theta_sse = float(np.std(dead, ddof=1)) / math.sqrt(n_s)
        how = (f"larger of two standard errors: the spread over the {n_s} steps "
               f"(std / sqrt({n_s})) and the joint fit's residual one")
    else:
        tau_sse = theta_sse = 0.0
        how = "the joint fit's residual standard error (too few steps for a spread)"
    # The larger of the two, each quantity on its own: the spread of a few steps is
    # itself uncertain, and the residuals' standard error misses their correlation.
    return ResponseFit(
        tau_s=tau_s,
        dead_time_s=theta_s,
        step_dead_times_s=tuple(float(d) for d in dead),
        gains=gains,
        wheels=wheels,
        tau_se_s=max(tau_sse, tau_rse),
        dead_time_se_s=max(theta_sse, theta_rse),
        uncertainty=how,
        tau_residual_se_s=tau_rse,
        dead_time_residual_se_s=theta_rse,
        tau_spread_se_s=tau_sse,
        dead_time_spread_se_s=theta_sse,
        residual_rms_rad_s=float(np.sqrt(np.mean(res.fun**2))),
        residual_sigma_rad_s=_robust_sigma(res.fun),
        step_rad_s=float(np.max(np.abs(du))),
        samples=int(y.size),
        intervals=int(t_start.size),
        steps=n_s,
        per_step=tuple(per_step),
        peak_speed_rad_s=float(np.max(np.abs(y))) if y.size else 0.0,
    )


# ------------------------------------------------------------------------- credibility


def problems(fit: ResponseFit, hold_s: float, status: Status | None = None) -> list[str]:
    """Why ``fit`` is not to be believed, most basic first; empty when it is."""
    out: list[str] = []
    if fit.peak_speed_rad_s < 0.2 * fit.step_rad_s or max(map(abs, fit.gains)) < 0.2:
        out.append(
            f"the wheels did not move (peak {fit.peak_speed_rad_s:.2f} rad/s for steps of "
            f"{fit.step_rad_s:.2f} rad/s): {_why_still(status)}"
        )
        return out
    lo, hi = GAIN_RANGE
    for k, g in zip(fit.wheels, fit.gains, strict=True):
        if g < 0:
            out.append(f"wheel {k} turned the wrong way (gain {g:+.2f}): its motor or "
                       "encoder is wired the other way round")
        elif not lo <= g <= hi:
            out.append(f"wheel {k} reached {g:.0%} of its setpoint: {_why_still(status)}")
    if out:
        return out
    if fit.residual_fraction > MAX_RESIDUAL_FRACTION:
        out.append(
            f"the response is not a first-order lag with a dead time (residual "
            f"{fit.residual_sigma_rad_s:.2f} rad/s, {fit.residual_fraction:.0%} of the step); "
            "is the drive saturating? try a smaller --speed"
        )
    if fit.tau_s > MAX_TAU_FRACTION_OF_HOLD * hold_s:
        out.append(f"tau {fit.tau_s:.3f} s is too long for a hold of {hold_s:g} s; rerun "
                   f"with --hold {min(5.0, 5 * fit.tau_s):.1f} or more")
    if fit.tau_se_s > max(MAX_RELATIVE_SE * fit.tau_s, SE_FLOOR_S):
        out.append(f"tau is not determined ({fit.tau_s * 1e3:.1f} ± {fit.tau_se_s * 1e3:.1f} "
                   "ms); rerun with a larger --speed or a longer --hold")
    return out


def _why_still(status: Status | None) -> str:
    if status is None:
        return "no STATUS from the board; is it powered?"
    if status.estopped:
        return "the board's e-stop is engaged"
    if status.faults & DRIVE_FAULTS:
        return f"the board reports {fault_names(status.faults)}"
    if status.watchdog_tripped:
        return "the board's watchdog tripped (the host's setpoints came too slowly?)"
    return "is the motor power on, and are the wheels free to turn?"


def fault_names(faults: Fault) -> str:
    """The names of the faults set in ``faults``, for a message."""
    names = [f.name for f in Fault if f.value and faults & f and f.name]
    return ", ".join(n for n in names if n) or f"faults 0x{int(faults):04x}"
