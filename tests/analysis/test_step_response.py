"""The step test's model and fit (`fleet.analysis.step_response`) on synthetic data with
known answers: a board's encoder reports, quantised, wrapping and jittered, of wheels
whose lag and dead times are given.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from firmware_iface.motor_messages import Fault, Status
from fleet.analysis.step_response import (
    ResponseFit,
    encoder_speeds,
    fit_response,
    mean_response,
    problems,
)

TPR = 2000
W = 3.448  # rad/s: 0.1 m/s at the rim of the default 29 mm wheel


def _angles(t: np.ndarray, steps: np.ndarray, sizes: np.ndarray, tau: float,
            dead: np.ndarray) -> np.ndarray:
    """The wheels' exact angles at ``t`` (closed form)."""
    out = np.zeros((t.size, sizes.shape[1]))
    for T, th, du in zip(steps, dead, sizes, strict=True):
        s = np.maximum(t - T - th, 0.0)
        out += (s - tau * (1.0 - np.exp(-s / tau)))[:, None] * du[None, :]
    return out


def test_mean_response_is_the_average_of_the_lagged_speed() -> None:
    """The model of one interval's measured speed against a fine simulation of the
    wheel: the first-order lag stepped exactly every microsecond, averaged."""
    tau, dead = 0.05, 0.007
    steps, sizes = np.array([0.01, 0.08]), np.array([[2.0], [-3.0]])
    h = 1e-6
    t = np.arange(0.0, 0.2, h)
    target = np.where(t >= 0.08 + dead, -1.0, np.where(t >= 0.01 + dead, 2.0, 0.0))
    speed = np.empty_like(t)
    w, decay = 0.0, math.exp(-h / tau)
    for i, u in enumerate(target):
        speed[i] = w
        w = u + (w - u) * decay
    edges = np.array([0.0, 0.013, 0.0185, 0.04, 0.081, 0.0875, 0.092, 0.15, 0.1999])
    fine = [speed[round(a / h) : round(b / h)].mean() for a, b in itertools.pairwise(edges)]
    model = mean_response(edges[:-1], edges[1:], steps, sizes, tau, dead)[:, 0]
    np.testing.assert_allclose(model, fine, atol=2e-3)
    # the interval's end-point value is not the measurement: off by far more
    end_point = mean_response(edges[1:] - 1e-6, edges[1:], steps, sizes, tau, dead)[:, 0]
    assert np.max(np.abs(end_point - fine)) > 0.2


def _board_reports(
    tau: float, dead: list[float], *, seed: int, rate_hz: float = 200.0, hold: float = 0.75,
    jitter_us: float = 150.0, gain: float = 1.0, tick0: int = 2**31 - 2500,
    time0_us: int = 2**32 - 1_500_000,
) -> tuple[list[tuple[tuple[int, int, int], int]], np.ndarray, np.ndarray, int]:
    """ENCODER_REPORTs of a board whose wheels follow the identify plan with ``tau`` and
    a dead time per step: the counters quantised to ticks and wrapping (int32) soon, the
    latch times in us wrapping (u32) soon, the stamps jittered."""
    rng = np.random.default_rng(seed)
    levels = np.array([[0, 0, 0], [W, W, W], [0, 0, 0], [-W, -W, -W], [0, 0, 0]], float)
    change_t = np.cumsum([0.0, 0.3, hold, hold, hold]) + 0.0123
    sizes = np.diff(levels, axis=0, prepend=np.zeros((1, 3)))
    latch = np.arange(0.0, change_t[-1] + hold, 1.0 / rate_hz) + rng.uniform(0, 1 / rate_hz)
    angle = gain * _angles(latch, change_t[1:], sizes[1:], tau, np.array(dead))
    ticks = np.floor(angle * TPR / (2 * math.pi)).astype(np.int64) + tick0
    ticks = (ticks + 2**31) % 2**32 - 2**31
    stamp = np.round(latch * 1e6 + rng.normal(0, jitter_us, latch.size)).astype(np.int64)
    stamp = (stamp + time0_us) % 2**32
    reports = [((int(a), int(b), int(c)), int(s)) for (a, b, c), s in
               zip(ticks, stamp, strict=True)]
    return reports, change_t, levels, time0_us


def _fit(reports: list[Any], change_t: np.ndarray, levels: np.ndarray,
         time0_us: int) -> ResponseFit:
    t0, t1, speeds, _ = encoder_speeds(reports, TPR, time0_us + 2_000)
    ref = t0[0]
    steps = change_t + time0_us * 1e-6 - ref * 1e-6  # the setpoints on the same axis
    return fit_response((t0 - ref) * 1e-6, (t1 - ref) * 1e-6, speeds, steps, levels)


def test_encoder_speeds_take_the_int32_and_u32_wraps() -> None:
    reports = [((2**31 - 3, -(2**31) + 1, 0), 2**32 - 2_000),
               ((-(2**31) + 7, 2**31 - 9, 5), 3_000)]  # both counters and the clock wrap
    t0, t1, speeds, angle = encoder_speeds(reports, TPR, 2**32 - 1_000 + 2**32)
    assert t1[0] - t0[0] == 5_000
    assert t0[0] == 2**32 - 2_000 + 2**32  # lifted to the reference's period
    np.testing.assert_allclose(speeds[0] * 0.005 * TPR / (2 * math.pi), [10, -10, 5])
    np.testing.assert_allclose(angle, np.array([10, -10, 5]) * 2 * math.pi / TPR)


@pytest.mark.parametrize(
    ("tau", "dead"),
    [(0.05, [0.0004, 0.0012, 0.0003, 0.0020]), (0.15, [0.010, 0.012, 0.009, 0.011]),
     (0.03, [0.030, 0.030, 0.030, 0.030])],
)
def test_fit_recovers_tau_and_dead_time_from_noisy_wrapping_reports(
    tau: float, dead: list[float]
) -> None:
    errors = []
    for seed in range(3):
        fit = _fit(*_board_reports(tau, dead, seed=seed))
        assert not problems(fit, 0.75), problems(fit, 0.75)
        errors.append(fit.tau_s - tau)
        assert abs(fit.tau_s - tau) < 0.05 * tau
        assert abs(fit.tau_s - tau) < 4 * fit.tau_se_s, (fit.tau_s, fit.tau_se_s)
        assert abs(fit.dead_time_s - np.mean(dead)) < 0.0015
        assert abs(fit.dead_time_s - np.mean(dead)) < 4 * fit.dead_time_se_s + 2e-4
        np.testing.assert_allclose(fit.step_dead_times_s, dead, atol=0.003)
        np.testing.assert_allclose(fit.gains, 1.0, atol=0.02)
        assert fit.steps == 4 and fit.samples == 3 * fit.intervals
    print(f"tau {tau}: errors {np.round(np.array(errors) * 1e3, 2)} ms")


def test_fit_is_not_credible_when_the_wheels_do_not_move() -> None:
    fit = _fit(*_board_reports(0.05, [0.0] * 4, seed=0, gain=0.0))
    still = Status(12_600, Fault.NONE, False, True, 0)  # e-stopped
    found = problems(fit, 0.75, still)
    assert len(found) == 1 and "did not move" in found[0] and "e-stop" in found[0], found
    backwards = _fit(*_board_reports(0.05, [0.0] * 4, seed=0, gain=-1.0))
    assert any("wrong way" in p for p in problems(backwards, 0.75)), problems(backwards, 0.75)
    slow = _fit(*_board_reports(0.6, [0.0] * 4, seed=0, hold=0.75))
    assert any("--hold" in p for p in problems(slow, 0.75)), problems(slow, 0.75)
