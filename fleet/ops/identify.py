"""``fleet identify``: measure one robot's actuator lag and dead time with a step test.

Why: the as-built verdict (``[plant]``, :mod:`fleet.analysis.loop_model`) models the
wheels as following their command after a dead time ``dead_time_s`` with a first-order
lag ``actuator_tau_s``. The defaults are the emulator's motor; a real board's are
measured here, on the robot itself, and can be written into its ``plant = {...}``.

The test. The robot spins in place (the three wheels at the same rim speed, so it needs
no room beyond its own footprint and all three wheels carry the same signal), stepping
0 -> +w -> 0 -> -w -> 0: four steps, each held ``hold_s``, after a short baseline at
rest. No step jumps from +w to -w, which would double the acceleration the drive is
asked for and could saturate it (then the response is no longer first-order). The
setpoint is re-sent every :data:`RESEND_S`, as the agent's loop does, to feed the
board's watchdog (:data:`~fleet.runtime.devices.WATCHDOG_MS`); the equal halves bring
the robot back to its starting heading. Whatever happens (an error, Ctrl-C) the wheels
are zeroed in a ``finally``, and once they have moved the e-stop is engaged too, unless
the test ran to its end, as the agent does (:func:`~fleet.runtime.devices.stop_motor`).

The measurement. The board latches its encoder counters at ``sample_time_us`` and
reports them at :data:`REPORT_HZ`; a wheel's speed over an interval is the tick
difference (int32, taken modulo 2^32) over the board-time difference (u32 us, also
modulo 2^32). That is the *mean* speed over the interval, not a point sample, so the
model is the mean too: for a step of size ``du`` at ``T``, the wheel angle is
``du * H(t - T - theta)`` with ``H(s) = s - tau (1 - exp(-s / tau))`` for ``s > 0``, and
the predicted mean speed over ``[t0, t1]`` is the difference of the angles over the
interval's length, exactly, for every step superposed. Taking the model's speed at the
interval's end instead would misplace the response by about half an interval (2.5 ms at
200 Hz), a bias of the dead time, or of tau wherever the dead time is held fixed.

The setpoints' times are the host's (``time.monotonic_ns()`` around the write), put on
the board's clock by TIMESYNC (``PROTOCOL.md`` section 6, the least round trip of a few,
before and after the test, the offset interpolated between them). So the fitted dead
time runs from the host's write to the wheels' response: it includes the serial path,
about half a TIMESYNC round trip on a symmetric line, and the board's own latency, as the
agent's control loop sees them.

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

Refusals (:class:`IdentifyRefusedError`, ``fleet identify`` exits 2): an agent of the fleet
is running (:func:`check_fleet_idle` listens on the fleet's Zenoh, with the session
settings the monitor uses, for States, poses, diags and liveliness tokens), the fleet's
Zenoh cannot be opened for that check, the board's e-stop is engaged (without
``release_estop``), the motor port cannot be opened or is ``"sim"``.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import zenoh

from firmware_iface.errors import DeviceError, FirmwareError
from firmware_iface.motor import MotorBoard, TimeSync
from firmware_iface.motor_messages import EncoderReport, Fault, Info, NackCode, Status
from fleet.config import SIM_DEVICE, FleetConfig, config_from_dict, load_config, to_toml
from fleet.config.model import PlantOverride
from fleet.control.kinematics import OmniGeometry, body_to_wheels, wheels_to_body
from fleet.errors import FleetError
from fleet.net.bus import Bus
from fleet.runtime.devices import check_estop, first_contact, stop_motor

__all__ = [
    "BASELINE_S",
    "DEFAULT_HOLD_S",
    "DEFAULT_SPEED_MPS",
    "FLEET_CHECK_S",
    "REPORT_HZ",
    "FleetCheck",
    "Identification",
    "IdentifyRefusedError",
    "Recording",
    "ResponseFit",
    "StepFit",
    "check_fleet_idle",
    "encoder_speeds",
    "fit_response",
    "identify_robot",
    "mean_response",
    "motor_url_of",
    "plan_steps",
    "problems",
    "record_step_test",
    "render",
    "to_json",
    "write_plant",
]

FloatArray = npt.NDArray[np.float64]

REPORT_HZ: Final = 200  # 5 ms intervals: ~10 samples in a 50 ms lag, well under 1000 Hz
RESEND_S: Final = 0.02  # the agent's 50 Hz: the watchdog (250 ms) never comes near
BASELINE_S: Final = 0.3  # at rest before the first step: the wheels' zero is seen
DEFAULT_SPEED_MPS: Final = 0.1  # rim speed: a step asks ~70 rad/s^2 of a 50 ms motor
DEFAULT_HOLD_S: Final = 0.75  # 15 lags of 50 ms, 5 of 150 ms
FLEET_CHECK_S: Final = 1.0  # an agent publishes its State at 50 Hz and a diag each second
SYNCS: Final = 5  # TIMESYNC exchanges before and after; the least round trip is used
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
_DRIVE_FAULTS: Final = (
    Fault.UNDERVOLTAGE | Fault.OVERVOLTAGE | Fault.OVERCURRENT | Fault.OVERTEMPERATURE
    | Fault.DRIVER
)


class IdentifyRefusedError(FleetError):
    """The test was not started: the fleet runs, the port cannot be used, an e-stop is
    engaged... (``fleet identify`` exits 2 with the one-line message)."""


# ----------------------------------------------------------------------------- the plan


@dataclass(frozen=True, slots=True)
class StepPlan:
    """The wheel setpoints (rad/s) in order and how long each is held (s)."""

    levels: tuple[tuple[float, float, float], ...]
    durations_s: tuple[float, ...]
    speed_mps: float
    wheel_speed_rad_s: tuple[float, float, float]

    @property
    def duration_s(self) -> float:
        return float(sum(self.durations_s))

    @property
    def hold_s(self) -> float:
        return float(min(self.durations_s[1:]))


def plan_steps(geometry: OmniGeometry, speed_mps: float, hold_s: float) -> StepPlan:
    """Spin in place at rim speed ``speed_mps``: baseline 0, then +w, 0, -w, 0."""
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"speed must be a finite number > 0, got {speed_mps!r}")
    if not (math.isfinite(hold_s) and hold_s > 0):
        raise ValueError(f"hold must be a finite number > 0, got {hold_s!r}")
    omega = speed_mps / geometry.wheel_base_m
    w = body_to_wheels([0.0, 0.0, omega], geometry)
    up = (float(w[0]), float(w[1]), float(w[2]))
    down = (-up[0], -up[1], -up[2])
    zero = (0.0, 0.0, 0.0)
    return StepPlan(
        levels=(zero, up, zero, down, zero),
        durations_s=(BASELINE_S, hold_s, hold_s, hold_s, hold_s),
        speed_mps=speed_mps,
        wheel_speed_rad_s=up,
    )


# ------------------------------------------------------------------------ the recording


@dataclass
class Recording:
    """What one step test saw: every ENCODER_REPORT (ticks, u32 latch time), every
    setpoint change (host monotonic ns at the write, the wheel speeds), the TIMESYNCs."""

    reports: list[tuple[tuple[int, int, int], int]] = field(default_factory=list)
    changes: list[tuple[int, tuple[float, float, float]]] = field(default_factory=list)
    sync_before: TimeSync | None = None
    sync_after: TimeSync | None = None
    interrupted: bool = False
    status: Status | None = None
    lost_frames: int = 0
    queue_overflows: int = 0
    wall_s: float = 0.0

    @property
    def moved(self) -> bool:
        """Whether a setpoint other than zero was sent."""
        return any(any(w != 0.0 for w in level) for _, level in self.changes)


def _best_sync(motor: MotorBoard, n: int) -> TimeSync:
    """The TIMESYNC of least round trip of ``n``: its offset's error is at most half of
    that round trip."""
    syncs = [motor.time_sync() for _ in range(n)]
    return min(syncs, key=lambda s: s.round_trip_ns)


def record_step_test(
    motor: MotorBoard,
    plan: StepPlan,
    stop: threading.Event,
    recording: Recording,
    *,
    on_moving: Callable[[], object] | None = None,
) -> Recording:
    """Run ``plan`` on ``motor`` (configured, e-stop released), filling ``recording``
    (given by the caller, so that what was sent is known also when this raises).

    Each level is entered at its scheduled time from the start (no drift from the
    re-sends) and its setpoint re-sent every :data:`RESEND_S`. ``stop`` (Ctrl-C) ends
    the test early (``recording.interrupted``). A refused SETPOINT raises
    :class:`~fleet.errors.FleetError`. Stopping the wheels is the caller's (its
    ``finally``)."""
    recording.sync_before = _best_sync(motor, SYNCS)
    overflows0, lost0 = motor.queue_overflows, motor.lost_frames
    motor.drain_reports()  # reports from before the test belong to no step

    def collect() -> None:
        for rec in motor.drain_reports():
            msg = rec.message
            if isinstance(msg, EncoderReport):
                recording.reports.append((msg.ticks, msg.sample_time_us))

    started = time.monotonic()
    level_start = started
    for level, duration in zip(plan.levels, plan.durations_s, strict=True):
        t0 = time.monotonic_ns()
        seq = motor.set_wheel_speeds(*level)
        recording.changes.append(((t0 + time.monotonic_ns()) // 2, level))
        if on_moving is not None and any(level):
            on_moving()
            on_moving = None
        end = level_start + duration
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            if stop.wait(min(RESEND_S, left)):
                recording.interrupted = True
                break
            motor.set_wheel_speeds(*level)
            collect()
        nack = motor.nack_for(seq)
        if nack is not None:
            why = (
                "its e-stop is engaged (release it: --release-estop)"
                if nack.code == NackCode.ESTOPPED
                else f"{_code_name(nack.code)}"
            )
            raise FleetError(f"{motor.url}: the board refused the SETPOINT {level}: {why}")
        if recording.interrupted:
            break
        level_start = end
    recording.wall_s = time.monotonic() - started
    if not recording.interrupted:
        recording.sync_after = _best_sync(motor, SYNCS)
    collect()
    recording.status = motor.status.message if motor.status is not None else None
    recording.queue_overflows = motor.queue_overflows - overflows0
    recording.lost_frames = motor.lost_frames - lost0
    return recording


def _code_name(code: int) -> str:
    try:
        return NackCode(code).name
    except ValueError:
        return f"code {code}"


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
    if status.faults & _DRIVE_FAULTS:
        return f"the board reports {_fault_names(status.faults)}"
    if status.watchdog_tripped:
        return "the board's watchdog tripped (the host's setpoints came too slowly?)"
    return "is the motor power on, and are the wheels free to turn?"


def _fault_names(faults: Fault) -> str:
    names = [f.name for f in Fault if f.value and faults & f and f.name]
    return ", ".join(n for n in names if n) or f"faults 0x{int(faults):04x}"


# ------------------------------------------------------------------------- the fleet


@dataclass(frozen=True, slots=True)
class FleetCheck:
    """What listening on the fleet's Zenoh before the test heard."""

    checked: bool
    running: tuple[str, ...] = ()
    listened_s: float = 0.0
    zenoh_nodes: int = 0  # peers and routers this session was connected to at the end
    mode: str = ""
    interrupted: bool = False


def check_fleet_idle(
    cfg: FleetConfig,
    zconf: zenoh.Config,
    stop: threading.Event,
    listen_s: float = FLEET_CHECK_S,
) -> FleetCheck:
    """Listen ``listen_s`` on the fleet's prefix for any robot's State, pose, diag or
    liveliness token; :class:`IdentifyRefusedError` when one is heard, or when the session
    cannot be opened. In peer mode, a session that reaches no one opens fine and hears
    nothing: that cannot be told from a stopped fleet (``zenoh_nodes`` says how many
    Zenoh nodes it reached)."""
    try:
        session = zenoh.open(zconf)
    except zenoh.ZError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        first = first.split("  at ", 1)[0].rstrip()  # not the Rust source location
        raise IdentifyRefusedError(
            f"cannot join the fleet's Zenoh to check that no agent is running ({first}); "
            "fix the [zenoh] section or the Zenoh flags, or, with the fleet surely "
            "stopped, rerun with --no-fleet-check"
        ) from None
    heard: set[str] = set()
    lock = threading.Lock()

    def saw(robot_id: str) -> None:
        with lock:
            heard.add(robot_id)

    started = time.monotonic()
    try:
        with Bus(cfg.key_prefix, None, None, session=session) as bus:
            bus.subscribe_states(lambda s: saw(s.id), None, kind="state")
            bus.subscribe_states(lambda s: saw(s.id), None, kind="pose")
            bus.subscribe_diag(lambda rid, _diag: saw(rid))
            bus.subscribe_alive(lambda rid, up: saw(rid) if up else None, history=True)
            interrupted = stop.wait(listen_s)
            info = session.info
            nodes = len(list(info.peers_zid())) + len(list(info.routers_zid()))
    finally:
        session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated
    mode = json.loads(zconf.get_json("mode")) or "peer"  # unset: Zenoh's default, peer
    with lock:
        running = tuple(sorted(heard))
    if running:
        which = ", ".join(running)
        raise IdentifyRefusedError(
            f"{'robot' if len(running) == 1 else 'robots'} {which} of fleet "
            f"{cfg.key_prefix} {'is' if len(running) == 1 else 'are'} running (heard on "
            "Zenoh); stop the fleet first: identify drives the wheels itself"
        )
    return FleetCheck(True, (), time.monotonic() - started, nodes, mode, interrupted)


# -------------------------------------------------------------------------- the whole


def motor_url_of(cfg: FleetConfig, robot_id: str, override: str | None) -> str:
    """The motor port to use: ``override`` (``--motor``) or the robot's configured one;
    :class:`IdentifyRefusedError` for ``"sim"``, which names no port."""
    robot = next(r for r in cfg.robots if r.id == robot_id)
    url = override if override is not None else robot.motor
    if url == SIM_DEVICE:
        raise IdentifyRefusedError(
            f'robot {robot_id}\'s motor is "sim": give the emulated board\'s path with '
            "--motor (fleet emulate prints it)"
        )
    return url


@dataclass
class Identification:
    """One ``fleet identify`` run: the test, the fit and its verdict."""

    robot: str
    port: str
    plan: StepPlan
    info: Info
    recording: Recording
    fit: ResponseFit | None
    problems: list[str]
    configured: dict[str, float]  # the robot's plant now (plant_of)
    net_rotation_deg: float
    fleet_check: FleetCheck
    timesync_rtt_ms: float | None
    written: str | None = None  # the file --write rewrote

    @property
    def credible(self) -> bool:
        return self.fit is not None and not self.problems


def identify_robot(
    cfg: FleetConfig,
    robot_id: str,
    motor_url: str,
    stop: threading.Event,
    *,
    speed_mps: float = DEFAULT_SPEED_MPS,
    hold_s: float = DEFAULT_HOLD_S,
    release_estop: bool = False,
    fleet_check: FleetCheck | None = None,
    on_moving: Callable[[StepPlan], object] | None = None,
) -> Identification:
    """Open the board, run the step test, close it, fit. The wheels are zeroed in a
    ``finally`` (and the e-stop engaged once they have moved, unless the test ran to its
    end). :class:`IdentifyRefusedError` before anything moves; ``FleetError`` for a board
    that does not answer or refuses."""
    if speed_mps > cfg.safety.max_speed:
        raise IdentifyRefusedError(
            f"--speed {speed_mps:g} m/s is above [safety] max_speed {cfg.safety.max_speed:g}"
            " m/s; give a smaller --speed"
        )
    try:
        motor = MotorBoard(motor_url, timeout_s=0.1, queue_size=16_384)
    except DeviceError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        raise IdentifyRefusedError(
            f"{motor_url}: cannot open robot {robot_id}'s motor board ({cause}); check the "
            "cable and the path (or give it with --motor DEV), and that nothing else "
            "holds the port"
        ) from None
    recording = Recording()
    try:
        try:
            info, status = first_contact(motor, REPORT_HZ, robot_id, stop)
            if status.estopped and not release_estop:
                raise IdentifyRefusedError(
                    f"{motor_url}: robot {robot_id}'s e-stop is engaged; release it with "
                    "--release-estop once the robot is clear to spin in place"
                )
            if status.faults & _DRIVE_FAULTS:
                raise IdentifyRefusedError(
                    f"{motor_url}: the board reports {_fault_names(status.faults)}; clear "
                    "the fault first"
                )
            check_estop(motor, status, robot_id, release_estop)
            plan = plan_steps(OmniGeometry(info.wheel_radius_m, info.base_radius_m),
                              speed_mps, hold_s)
            announce = None if on_moving is None else (lambda: on_moving(plan))
            record_step_test(motor, plan, stop, recording, on_moving=announce)
        except FirmwareError as exc:  # no answer, a refusal, the board unplugged
            raise FleetError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                             ) from None
    except BaseException:
        # An error or Ctrl-C while the wheels may turn: stop them and engage the e-stop.
        stop_motor(motor, recording.moved, robot_id)
        motor.close()
        raise
    # Interrupted: the e-stop as the agent's Ctrl-C; the test's end: the wheels zeroed.
    stop_motor(motor, recording.moved and recording.interrupted, robot_id)
    motor.close()
    return _evaluate(cfg, robot_id, motor_url, plan, info, recording, fleet_check)


def _evaluate(
    cfg: FleetConfig,
    robot_id: str,
    port: str,
    plan: StepPlan,
    info: Info,
    recording: Recording,
    fleet_check: FleetCheck | None,
) -> Identification:
    plant = cfg.plant_of(robot_id)
    configured = {"actuator_tau_s": plant.actuator_tau_s, "dead_time_s": plant.dead_time_s}
    check = fleet_check if fleet_check is not None else FleetCheck(checked=False)
    sync = recording.sync_before
    rtt = None if sync is None else sync.round_trip_ns / 1e6
    if recording.sync_after is not None:
        rtt = max(rtt or 0.0, recording.sync_after.round_trip_ns / 1e6)
    result = Identification(robot_id, port, plan, info, recording, None, [], configured, 0.0,
                            check, rtt)
    if recording.interrupted:
        result.problems.append("interrupted before the test's end")
        return result
    if sync is None or len(recording.reports) < 10:
        result.problems.append(
            f"only {len(recording.reports)} encoder reports in {recording.wall_s:.1f} s "
            f"(asked for {REPORT_HZ} Hz): check the board's encoder reports"
        )
        return result
    t0, t1, speeds, angle = encoder_speeds(recording.reports, info.ticks_per_rev,
                                           sync.board_ns // 1000)
    geometry = OmniGeometry(info.wheel_radius_m, info.base_radius_m)
    result.net_rotation_deg = math.degrees(float(wheels_to_body(angle, geometry)[2]))
    ref = float(t0[0]) if t0.size else 0.0
    times = np.array([_board_us(ns, sync, recording.sync_after) for ns, _ in
                      recording.changes]) - ref
    levels = np.array([lv for _, lv in recording.changes], dtype=np.float64)
    try:
        fit = fit_response((t0 - ref) * 1e-6, (t1 - ref) * 1e-6, speeds, times * 1e-6, levels)
    except ValueError as exc:
        result.problems.append(str(exc))
        return result
    result.fit = fit
    result.problems.extend(problems(fit, plan.hold_s, recording.status))
    return result


def _board_us(host_ns: int, before: TimeSync, after: TimeSync | None) -> float:
    """A host monotonic time on the board clock (us), the offset interpolated between
    the TIMESYNCs before and after the test (two crystals drift apart by up to ~1e-4)."""
    mid_before = before.host_ns - before.round_trip_ns / 2
    offset = float(before.board_minus_host_ns)
    if after is not None:
        mid_after = after.host_ns - after.round_trip_ns / 2
        if mid_after > mid_before:
            frac = (host_ns - mid_before) / (mid_after - mid_before)
            offset += frac * (after.board_minus_host_ns - before.board_minus_host_ns)
    return (host_ns + offset) / 1000.0


# ----------------------------------------------------------------------------- writing


def written_values(fit: ResponseFit) -> dict[str, float]:
    """What ``--write`` stores: tau and the dead time, rounded to 0.1 ms, the dead time
    at least 0 (see :data:`DEAD_TIME_MIN_S`)."""
    return {
        "actuator_tau_s": round(min(max(fit.tau_s, 0.0), TAU_MAX_S), 4),
        "dead_time_s": round(min(max(fit.dead_time_s, 0.0), DEAD_TIME_MAX_S), 4),
    }


def write_plant(path: str | os.PathLike[str], robot_id: str, values: dict[str, float]) -> None:
    """Set ``values`` (``[plant]`` keys) in robot ``robot_id``'s ``plant = {...}`` of the
    fleet file ``path``, its other plant keys and the rest of the config kept, rewritten
    by :func:`fleet.config.to_toml` (every key with its value; comments are not kept)
    atomically, and read back to check. Raises :class:`~fleet.errors.ConfigError`."""
    source = os.fspath(path)
    cfg = load_config(source)
    robots = []
    for robot in cfg.robots:
        if robot.id == robot_id:
            own = robot.plant.model_dump(exclude_none=True) if robot.plant is not None else {}
            robot = robot.model_copy(update={"plant": PlantOverride(**{**own, **values})})
        robots.append(robot)
    updated = cfg.model_copy(update={"robots": tuple(robots)})
    # through the loader's checks, so a value out of the model's range fails here
    checked = config_from_dict(updated.model_dump(by_alias=True, exclude_none=True), source)
    target = Path(source)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(to_toml(checked), encoding="utf-8")
        if target.exists():
            os.chmod(tmp, target.stat().st_mode & 0o7777)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    again = load_config(source)
    if again != checked:  # pragma: no cover - the writer's own promise
        raise FleetError(f"{source}: the file written does not read back as written")


# ----------------------------------------------------------------------------- output


def _r(x: float | None, digits: int = 6) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(x, digits)


def to_json(result: Identification) -> dict[str, Any]:
    """Everything as one JSON-able dict (``fleet identify --json``)."""
    fit = result.fit
    rec = result.recording
    out: dict[str, Any] = {
        "robot": result.robot,
        "port": result.port,
        "credible": result.credible,
        "problems": list(result.problems),
        "tau_s": _r(fit.tau_s) if fit else None,
        "tau_se_s": _r(fit.tau_se_s) if fit else None,
        "dead_time_s": _r(fit.dead_time_s) if fit else None,
        "dead_time_se_s": _r(fit.dead_time_se_s) if fit else None,
        "uncertainty": fit.uncertainty if fit else None,
        "spread_se": {"tau_s": _r(fit.tau_spread_se_s),
                      "dead_time_s": _r(fit.dead_time_spread_se_s)} if fit else None,
        "residual_se": {"tau_s": _r(fit.tau_residual_se_s),
                        "dead_time_s": _r(fit.dead_time_residual_se_s)} if fit else None,
        "wheel_gains": {str(k): _r(g, 4) for k, g in zip(fit.wheels, fit.gains, strict=True)}
        if fit else None,
        "step_dead_times_s": [_r(d) for d in fit.step_dead_times_s] if fit else [],
        "per_step": [{"step": f.step, "wheel": f.wheel, "tau_s": _r(f.tau_s),
                      "dead_time_s": _r(f.dead_time_s), "gain": _r(f.gain, 4)}
                     for f in fit.per_step] if fit else [],
        "steps": fit.steps if fit else 0,
        "samples": fit.samples if fit else 0,
        "reports": len(rec.reports),
        "report_rate_hz": REPORT_HZ,
        "residual_rms_rad_s": _r(fit.residual_rms_rad_s, 4) if fit else None,
        "residual_sigma_rad_s": _r(fit.residual_sigma_rad_s, 4) if fit else None,
        "residual_fraction": _r(fit.residual_fraction, 4) if fit else None,
        "speed_mps": result.plan.speed_mps,
        "wheel_speed_rad_s": _r(result.plan.wheel_speed_rad_s[0], 4),
        "hold_s": result.plan.hold_s,
        "duration_s": _r(rec.wall_s, 3),
        "timesync_rtt_ms": _r(result.timesync_rtt_ms, 4),
        "net_rotation_deg": _r(result.net_rotation_deg, 2),
        "lost_frames": rec.lost_frames,
        "configured": dict(result.configured),
        "fleet_check": {
            "checked": result.fleet_check.checked,
            "listened_s": _r(result.fleet_check.listened_s, 2),
            "zenoh_nodes": result.fleet_check.zenoh_nodes,
        },
        "written": result.written,
        "written_values": written_values(fit) if fit and result.written else None,
    }
    return out


def render(result: Identification, out: Any) -> None:
    """The result as a short table and its notes on the rich console ``out``."""
    from rich.table import Table

    fit = result.fit
    plan = result.plan
    rec = result.recording
    title = (f"robot {result.robot}: {fit.steps if fit else 0} steps of "
             f"±{plan.wheel_speed_rad_s[0]:.2f} rad/s")
    table = Table(title=title, title_justify="left")
    for col in ("plant key", "fitted", "± (SE)", "per-step range", "now"):
        table.add_column(col, justify="left" if col == "plant key" else "right")
    if fit is not None:
        per = fit.per_step
        for key, value, se, values in (
            ("actuator_tau_s", fit.tau_s, fit.tau_se_s, [f.tau_s for f in per]),
            ("dead_time_s", fit.dead_time_s, fit.dead_time_se_s, list(fit.step_dead_times_s)),
        ):
            spread = f"{min(values) * 1e3:.1f} .. {max(values) * 1e3:.1f} ms" if values else "—"
            table.add_row(key, f"{value * 1e3:.2f} ms", f"{se * 1e3:.2f} ms", spread,
                          f"{result.configured[key] * 1e3:g} ms")
    out.print(table)
    notes: list[str] = []
    if fit is not None:
        notes.append(
            f"± is the {fit.uncertainty}: tau {fit.tau_spread_se_s * 1e3:.2f} / "
            f"{fit.tau_residual_se_s * 1e3:.2f} ms, dead time "
            f"{fit.dead_time_spread_se_s * 1e3:.2f} / "
            f"{fit.dead_time_residual_se_s * 1e3:.2f} ms (spread / residuals)."
        )
        notes.append(f"Spinning in place at {plan.speed_mps:g} m/s rim speed on {result.port}: "
                     f"{fit.samples} speed samples ({fit.intervals} report intervals x "
                     f"{len(fit.wheels)} wheels at {REPORT_HZ} Hz) over {rec.wall_s:.1f} s; "
                     f"residual {fit.residual_sigma_rad_s:.3f} rad/s robust, "
                     f"{fit.residual_rms_rad_s:.3f} RMS ({fit.residual_fraction:.1%} of the "
                     "step); wheel gains "
                     + ", ".join(f"{g:.3f}" for g in fit.gains) + ".")
    rtt = result.timesync_rtt_ms
    notes.append("The dead time runs from the host's SETPOINT write to the wheels' response: "
                 "it includes the serial path and the host's and board's latency"
                 + (f" (TIMESYNC round trip {rtt:.2f} ms)." if rtt is not None else "."))
    if abs(result.net_rotation_deg) > 2.0:
        notes.append(f"The robot ended {result.net_rotation_deg:+.1f}° from its start "
                     "heading: place it at heading 0 again before starting its agent.")
    check = result.fleet_check
    notes.append(
        f"Fleet check: no agent heard in {check.listened_s:.1f} s (Zenoh {check.mode}, "
        f"{check.zenoh_nodes} node(s) reached)." if check.checked
        else "Fleet check skipped (--no-fleet-check)."
    )
    if result.written is not None and fit is not None:
        stored = written_values(fit)
        notes.append(f"Wrote actuator_tau_s = {stored['actuator_tau_s']:g}, dead_time_s = "
                     f"{stored['dead_time_s']:g} into robot {result.robot}'s plant in "
                     f"{result.written}.")
    elif result.credible:
        notes.append(f"--write stores them in robot {result.robot}'s plant = {{...}}.")
    for note in notes:
        out.print(note, highlight=False)
