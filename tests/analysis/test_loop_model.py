"""fleet.analysis.loop_model and fleet.analysis.asbuilt: the loop as built, checked two ways.

1. Against the continuous analysis: as the rate grows and the lag and the estimator go,
   the as-built margin tends to the exact margin of the paper's system (14), with the
   law's velocity damping k3 too (then the common velocity's root -k3 counts).
2. Against the production code run in time: the fleet's own ConsensusController and
   PlanarEstimator, fed event by event on the same tick grid (encoder reports, UWB fixes,
   States arriving after their delays, wheels with the first-order lag integrated
   exactly), grow or decay at the rate the monodromy's spectral radius predicts. This
   checks the model's bookkeeping (which State is used, the own-state interpolation, the
   filter's order of updates, the command's integration) against what the agent runs.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.asbuilt import (
    _certainly_stable,
    delay_scale_margin,
    loop_radius,
    spectral_radius,
    timing_draws,
    with_timing,
)
from fleet.analysis.loop_model import (
    DelayScaledLoop,
    EstimatorModel,
    LoopModel,
    LoopPlant,
    LoopTiming,
    ages_at_use,
    monodromy,
    ntp_clock_errors,
)
from fleet.analysis.stability import char_system, delay_verdict
from fleet.analysis.stability import delay_scale_margin as continuous_margin
from fleet.analysis.topology import Topology
from fleet.config import load_config
from fleet.control.controller import ConsensusController, ControllerParams, Link, TimedState
from fleet.control.estimator import PlanarEstimator

PHYSICAL = Path(__file__).resolve().parents[2] / "examples" / "paper_physical.toml"
K1, K2 = 1.0, 1.4


def _physical() -> Topology:
    return Topology.from_config(load_config(PHYSICAL))


def _scaled(topo: Topology, s: float) -> Topology:
    return topo.with_delays(topo.delays * s)


def _model(topo: Topology, zeta: float, plant: LoopPlant, phases: tuple[float, ...],
           self_delay: str = "matched", k3: float = 0.0) -> LoopModel:
    return LoopModel(topo, K1, K2, zeta, (plant,) * topo.n, LoopTiming(phases),
                     self_delay, k3=k3)  # type: ignore[arg-type]


def test_the_common_translation_is_a_fixed_point() -> None:
    topo = _physical()
    plant = LoopPlant(50.0, 0.05, 0.003, EstimatorModel(encoder_lead_s=0.007, uwb_lead_s=0.002))
    phi, e = monodromy(_model(topo, 1.0, plant, (0.0, 0.004, 0.011, 0.017)))
    assert np.abs(phi @ e - e).max() < 1e-12


def test_the_ntp_sync_errs_by_half_the_asymmetry_of_a_pair_linked_both_ways() -> None:
    topo = _physical()
    err = ntp_clock_errors(topo)
    r1, r2 = topo.ids.index("r1"), topo.ids.index("r2")
    # r2 -> r1 takes 82 ms, r1 -> r2 77 ms: r1 puts r2's stamps 2.5 ms late, r2 r1's early
    assert err[r1, r2] == pytest.approx(0.0025)
    assert err[r2, r1] == pytest.approx(-0.0025)
    # every other pair is linked one way, and its other direction has the same delay
    assert np.count_nonzero(err) == 2


def test_the_age_at_use_is_the_delay_plus_the_wait_for_the_receivers_tick() -> None:
    topo = _physical()
    phases = (0.0, 0.004, 0.011, 0.017)
    ages, _ = ages_at_use(_model(topo, 1.0, LoopPlant(50.0), phases))
    T = 0.02
    for i in range(4):
        for j in range(4):
            if topo.adjacency[i, j]:
                d = topo.delays[i, j]
                assert d < ages[i, j] <= d + T + 1e-12
                # the State used was stamped at the sender's tick k - m
                ticks = (phases[i] - ages[i, j] - phases[j]) / T
                assert abs(ticks - round(ticks)) < 1e-9


@pytest.mark.parametrize("zeta", [1.0, 2.0])
def test_fast_sampling_without_lag_tends_to_the_continuous_system(zeta: float) -> None:
    topo = _physical()
    exact = continuous_margin(topo, K1, K2, zeta, zeta, "matched")[0]
    # the rightmost root at half the margin, as the rate grows
    half = _scaled(topo, 0.5 * exact)
    continuous = char_system(half, K1, K2, zeta, "matched").rightmost().real
    gaps = []
    for rate in (50.0, 200.0):
        plant = LoopPlant(rate)
        r = spectral_radius(_model(half, zeta, plant, (0.0,) * topo.n))
        gaps.append(abs(r.rightmost_real - continuous))
    # the waits for a tick and the hold are delays of about a period: the gap shrinks
    # about as fast as the period
    assert gaps[1] < 0.4 * gaps[0]
    assert gaps[1] < 0.05 * abs(continuous)
    # and the margin itself: stable just below the continuous one, unstable just above
    fast = LoopPlant(200.0)
    assert spectral_radius(_model(_scaled(topo, 0.95 * exact), zeta, fast, (0.0,) * 4)).stable
    assert not spectral_radius(_model(_scaled(topo, 1.02 * exact), zeta, fast, (0.0,) * 4)).stable


# k3 = 0.3: the slowest mode is the common velocity's decay (-0.3), not a disagreement;
# k3 = 1: a disagreement, slowed by the damping (-0.65 against -0.87 without it)
@pytest.mark.parametrize("k3", [0.3, 1.0])
def test_fast_sampling_without_lag_tends_to_the_continuous_damped_system(k3: float) -> None:
    topo, zeta = _physical(), 1.0
    exact = continuous_margin(topo, K1, K2, zeta, zeta, "matched", k3=k3)[0]
    assert exact > continuous_margin(topo, K1, K2, zeta, zeta, "matched")[0]
    half = _scaled(topo, 0.5 * exact)
    # the whole fleet's rightmost root off the translation: the verdict's
    continuous = delay_verdict(half, K1, K2, zeta, zeta, "matched", k3=k3).rightmost_real
    disagreement = char_system(half, K1, K2, zeta, "matched", k3=k3).rightmost().real
    assert continuous == max(disagreement, -k3)
    gaps = []
    for rate in (50.0, 200.0):
        r = spectral_radius(_model(half, zeta, LoopPlant(rate), (0.0,) * topo.n, k3=k3))
        gaps.append(abs(r.rightmost_real - continuous))
    assert gaps[1] < 0.4 * gaps[0]
    assert gaps[1] < 0.05 * abs(continuous)
    fast = LoopPlant(200.0)
    below = _model(_scaled(topo, 0.95 * exact), zeta, fast, (0.0,) * 4, k3=k3)
    above = _model(_scaled(topo, 1.02 * exact), zeta, fast, (0.0,) * 4, k3=k3)
    assert spectral_radius(below).stable
    assert not spectral_radius(above).stable


def test_with_damping_the_common_velocity_is_no_neutral_mode() -> None:
    """k3 = 0: a common velocity is a fixed point (up to the translation it adds) and its
    eigenvalue 1 is set aside; k3 > 0, however small: it decays and is kept, so the
    radius says how fast (the continuous verdict's -k3)."""
    topo = _physical()
    plant = LoopPlant(50.0)
    tiny = 1e-6
    r0 = spectral_radius(_model(topo, 1.0, plant, (0.0,) * 4))
    r_tiny = spectral_radius(_model(topo, 1.0, plant, (0.0,) * 4, k3=tiny))
    assert r0.rightmost_real < -0.5
    assert r_tiny.stable and r_tiny.rightmost_real == pytest.approx(-tiny, rel=1e-3)
    assert delay_verdict(topo, K1, K2, 1.0, 1.0, k3=tiny).rightmost_real == -tiny


# --------------------------------------------------------------------------- in time


def _run_production_loop(topo: Topology, zeta: float, plant: LoopPlant,
                         phases: tuple[float, ...], duration: float,
                         clock_error: np.ndarray | None = None,
                         seed: int = 1, k3: float = 0.0, common_v: float = 0.0,
                         mean_w: list[float] | None = None,
                         p_sigma: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The fleet's own controller and estimator on one axis, event by event; a State of
    j reaches i stamped ``clock_error[i, j]`` late, as a clock sync's error would move it.
    The controllers damp with ``k3``; every robot starts moving at ``common_v``, from
    positions ``p_sigma`` apart (normal, seeded).

    Returns the times of robot 0's ticks and the disagreement norm there (the spread of
    the true positions and velocities about their means); ``mean_w`` gets the mean true
    velocity at those ticks."""
    n = topo.n
    T = plant.period_s
    est_model = plant.estimator
    assert est_model is not None and plant.dead_time_s == 0.0
    tau = plant.actuator_tau_s
    uwb_every = round(est_model.uwb_period_s / T)
    rng = np.random.default_rng(seed)
    p = rng.normal(0.0, p_sigma, n)
    w = np.full(n, common_v)
    cmd = w.copy()
    t_now = 0.0
    controllers = []
    estimators = []
    for i in range(n):
        links = {topo.ids[j]: Link(topo.adjacency[i, j], (0.0, 0.0))
                 for j in range(n) if topo.adjacency[i, j]}
        controllers.append(ConsensusController(
            ControllerParams(K1, K2, (0.0, 0.0), T, zeta=zeta, history_s=3.0, k3=k3), links))
        e = PlanarEstimator(est_model.params)
        estimators.append(e)
    latest: list[dict[str, TimedState]] = [{} for _ in range(n)]
    last_enc_pos = [None] * n
    pending_enc: list[tuple[float, float] | None] = [None] * n
    pending_fix: list[tuple[float, float] | None] = [None] * n
    events: list[tuple[float, int, int, int, tuple[float, ...]]] = []
    seq = 0

    def push(t: float, kind: int, i: int, payload: tuple[float, ...]) -> None:
        nonlocal seq
        seq += 1
        heapq.heappush(events, (t, kind, seq, i, payload))

    # kinds, in the order of equal times: 0 sample, 1 arrival, 2 tick
    for i in range(n):
        push(phases[i], 2, i, (0.0, 0.0, 0.0))
        push(phases[i] - est_model.encoder_lead_s + T, 0, i, (0.0, 0.0, 0.0))
    times, spread = [], []
    tick_count = [0] * n

    def advance(t: float) -> None:
        nonlocal t_now, p, w
        s = t - t_now
        if s <= 0:
            return
        if tau > 0:
            e = math.exp(-s / tau)
            a = tau * (1 - e)
            p = p + a * w + (s - a) * cmd
            w = e * w + (1 - e) * cmd
        else:
            p = p + s * cmd
            w = cmd.copy()
        t_now = t

    while events:
        t, kind, _, i, payload = heapq.heappop(events)
        if t > duration:
            break
        advance(t)
        if kind == 0:  # an encoder report of robot i stamped now; maybe a fix too
            if last_enc_pos[i] is not None:
                pending_enc[i] = (t, (p[i] - last_enc_pos[i]) / T)
            last_enc_pos[i] = p[i]
            push(t + T, 0, i, (0.0, 0.0, 0.0))
        elif kind == 1:  # a State of robot j arriving at robot i: the newest one wins
            j = int(payload[0])
            late = 0.0 if clock_error is None else float(clock_error[i, j])
            latest[i][topo.ids[j]] = TimedState.of_floats(payload[1] + late, payload[2],
                                                          0.0, payload[3], 0.0)
        else:  # robot i's tick
            k = tick_count[i]
            tick_count[i] += 1
            est = estimators[i]
            if not est.initialized:
                est.initialize(t, (p[i], 0.0), (w[i], 0.0))
            if pending_enc[i] is not None:
                ts, z = pending_enc[i]
                est.update_velocity(ts, (z, 0.0))
                pending_enc[i] = None
            if k % uwb_every == est_model.uwb_tick % uwb_every:
                # the fix was measured uwb_lead_s before this tick: its position then
                t_fix = t - est_model.uwb_lead_s
                pending_fix[i] = (t_fix, float(_position_at(p[i], w[i], cmd[i], tau,
                                                            t_fix - t)))
            if pending_fix[i] is not None:
                tf, zf = pending_fix[i]
                est.update_uwb(tf, (zf, 0.0))
                pending_fix[i] = None
            x0, _, v0, _ = est.estimate_xy(t)
            out = controllers[i].step(t, (x0, 0.0), (v0, 0.0), latest[i])
            cmd[i] = float(out.v_cmd[0])
            for r in range(n):
                if topo.adjacency[r, i]:
                    push(t + topo.delays[r, i], 1, r, (float(i), t, x0, v0))
            push(t + T, 2, i, (0.0, 0.0, 0.0))
            if i == 0:
                times.append(t)
                dp, dw = p - p.mean(), w - w.mean()
                spread.append(math.sqrt(float(dp @ dp + dw @ dw)))
                if mean_w is not None:
                    mean_w.append(float(w.mean()))
    return np.array(times), np.array(spread)


def _position_at(p: float, w: float, c: float, tau: float, dt: float) -> float:
    """The true position dt (< 0: back) from now, the command c held over that span."""
    if tau > 0:
        e = math.exp(-dt / tau)
        a = tau * (1 - e)
        return p + a * w + (dt - a) * c
    return p + dt * c


def _growth(times: np.ndarray, spread: np.ndarray, t0: float) -> float:
    """The disagreement's exponential rate (1/s) after t0, from the envelope's peaks."""
    keep = times >= t0
    t, y = times[keep], np.log(spread[keep])
    # the upper envelope over windows of 1 s removes the oscillation
    edges = np.arange(t[0], t[-1], 1.0)
    peak_t, peak_y = [], []
    for a in edges:
        m = (t >= a) & (t < a + 1.0)
        if m.any():
            k = int(np.argmax(np.where(m, y, -np.inf)))
            peak_t.append(t[k])
            peak_y.append(y[k])
    slope, _ = np.polyfit(peak_t, peak_y, 1)
    return float(slope)


# at these scales the dominant mode is the oscillating disagreement; further below it
# is the estimate's slow offset, which UWB corrects (0.015 of it a fix, about -0.15/s)
# and which a run started from exact estimates does not excite
@pytest.mark.parametrize(("scale", "late"), [(2.7, 0.0), (3.2, 0.0), (3.2, 0.015), (3.2, -0.015)])
def test_the_production_loop_grows_or_decays_as_the_spectrum_predicts(
    scale: float, late: float
) -> None:
    topo = _scaled(_physical(), scale)
    est = EstimatorModel(encoder_lead_s=0.006, uwb_lead_s=0.003, uwb_tick=2)
    plant = LoopPlant(50.0, 0.05, 0.0, est)
    phases = (0.0, 0.0053, 0.0121, 0.0167)
    # every State taken 15 ms late (or early) on the receiver's clock: a clock-sync
    # error that moves the rate from +0.094/s to +0.013/s (or +0.171/s)
    err = late * (topo.adjacency > 0) if late else None
    model = replace(_model(topo, 1.0, plant, phases), clock_error=err)
    predicted = spectral_radius(model)
    times, spread = _run_production_loop(topo, 1.0, plant, phases, duration=40.0,
                                         clock_error=err)
    measured = _growth(times, spread, t0=10.0)
    # the same to 1e-3/s in a test run; 0.01/s allows for the envelope fit
    assert abs(measured - predicted.rightmost_real) < 0.01, (measured, predicted)
    assert (measured < 0) == predicted.stable


# with the damping k3: x3.4 is stable at k3 = 0.5 (the k3 = 0 loop grows at +0.094/s
# already at x3.2), x3.8 beyond the k3 = 1 loop's own margin (x3.50 at zeta = 1)
@pytest.mark.parametrize(("scale", "k3"), [(3.4, 0.5), (3.8, 1.0)])
def test_the_damped_production_loop_grows_or_decays_as_the_spectrum_predicts(
    scale: float, k3: float
) -> None:
    topo = _scaled(_physical(), scale)
    est = EstimatorModel(encoder_lead_s=0.006, uwb_lead_s=0.003, uwb_tick=2)
    plant = LoopPlant(50.0, 0.05, 0.0, est)
    phases = (0.0, 0.0053, 0.0121, 0.0167)
    predicted = spectral_radius(_model(topo, 1.0, plant, phases, k3=k3))
    times, spread = _run_production_loop(topo, 1.0, plant, phases, duration=40.0, k3=k3)
    measured = _growth(times, spread, t0=10.0)
    assert abs(measured - predicted.rightmost_real) < 0.01, (measured, predicted)
    assert (measured < 0) == predicted.stable


@pytest.mark.parametrize("k3", [0.0, 1.0])
def test_the_common_velocity_of_the_production_loop_decays_at_the_damping(k3: float) -> None:
    """A fleet started moving together, in consensus: without damping it keeps moving
    (the neutral mode); with k3 its mean velocity decays at the rate of the loop's real
    eigenvalue next to exp(-k3 P T) (-k3 and a little more: the wheels' lag, the hold,
    the filter; -1.08/s for k3 = 1)."""
    topo = _physical()
    est = EstimatorModel(encoder_lead_s=0.006, uwb_lead_s=0.003, uwb_tick=2)
    plant = LoopPlant(50.0, 0.05, 0.0, est)
    phases = (0.0, 0.0053, 0.0121, 0.0167)
    mean_w: list[float] = []
    times, _ = _run_production_loop(topo, 1.0, plant, phases, duration=6.0, k3=k3,
                                    common_v=0.2, mean_w=mean_w, p_sigma=0.0)
    w = np.abs(np.array(mean_w))
    a, b = np.searchsorted(times, [1.0, 5.0])
    measured = math.log(w[b] / w[a]) / (times[b] - times[a])
    if k3 == 0.0:
        assert abs(measured) < 1e-3 and w[-1] == pytest.approx(0.2, rel=1e-3)
        return
    model = _model(topo, 1.0, plant, phases, k3=k3)
    phi, _ = monodromy(model)
    span = model.hyperperiod * model.period_s
    eigs = np.linalg.eigvals(np.asarray(phi))
    real = eigs[(np.abs(eigs.imag) < 1e-9) & (eigs.real > 0)].real
    lam = real[np.argmin(np.abs(np.log(real) / span + k3))]
    predicted = math.log(lam) / span
    assert -1.1 * k3 < predicted < -k3
    assert abs(measured - predicted) < 0.01 * k3, (measured, predicted)


def test_the_margin_is_the_first_loss_of_stability_over_the_pieces() -> None:
    topo = _physical()
    plant = LoopPlant(50.0, 0.05, 0.0, EstimatorModel())
    draw = timing_draws(topo.n, 0.02, 3)[2]
    plants = with_timing((plant,) * topo.n, draw)

    def build(s: float) -> LoopModel:
        return LoopModel(_scaled(topo, s), K1, K2, 1.0, plants, LoopTiming(draw.phases))

    loop = DelayScaledLoop(build(1.0), s_max=6.0)
    res = delay_scale_margin(loop, 1.0)
    assert res.below is not None and res.below.stable
    assert res.at is not None and not res.at.stable
    # stable everywhere below, on a grid finer than the pieces, each model built anew
    for s in np.linspace(0.05, res.scale - 1e-6, 40):
        assert spectral_radius(build(float(s))).stable, s
    assert not spectral_radius(build(res.scale + 1e-6)).stable


def test_one_assembly_serves_every_scale_and_zeta() -> None:
    """The loop assembled once with the law left open gives, at any scale and zeta, the
    spectrum of the model built anew at that scale (its delays and clock errors)."""
    topo = _physical()
    plant = LoopPlant(50.0, 0.05, 0.004, EstimatorModel(encoder_lead_s=0.009, uwb_tick=3))
    phases = (0.0, 0.0131, 0.0042, 0.0177)
    err = ntp_clock_errors(topo)
    loop = DelayScaledLoop(LoopModel(topo, K1, K2, 1.0, (plant,) * 4, LoopTiming(phases),
                                     clock_error=err), s_max=4.0)
    for s, zeta in ((0.3, 1.0), (1.7, 1.5), (3.9, 2.0)):
        fresh = LoopModel(_scaled(topo, s), K1, K2, zeta, (plant,) * 4, LoopTiming(phases),
                          clock_error=err * s)
        assert loop_radius(loop, s, zeta).radius == pytest.approx(
            spectral_radius(fresh).radius, abs=1e-12)


def test_the_norm_bound_never_passes_an_unstable_piece() -> None:
    topo = _physical()
    plant = LoopPlant(50.0, 0.05, 0.0, EstimatorModel())
    draw = timing_draws(topo.n, 0.02, 3)[1]
    loop = DelayScaledLoop(LoopModel(topo, K1, K2, 1.0, with_timing((plant,) * 4, draw),
                                     LoopTiming(draw.phases)), s_max=5.0)
    scales = np.linspace(0.01, 5.0, 60)
    phis, e = loop.monodromies(scales, 2.0)
    sure = _certainly_stable(phis, e, matched=True)
    radii = np.array([loop_radius(loop, float(s), 2.0).radius for s in scales])
    assert not np.any(sure & (radii >= 1.0))
    # and it does pass the pieces well inside the margin, which is what makes it pay
    assert sure[radii < 0.99].mean() > 0.9
