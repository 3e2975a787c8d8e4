"""The loop as built in the time domain (fleet.analysis.sim.ticks) against the paper's
system, the as-built verdict's spectrum, and the agents' own controller.

* at a high rate with no lag and exact estimates it tends to the ideal simulator
  (first order in the period: the ages at use are the delays plus a wait of up to one
  period, the command is held over it);
* on a linear case (no limit reached, no noise) its decay or growth rate is the
  rightmost root of the lifted tick model (fleet.analysis.loop_model) for the same
  timing, on both sides of the delay-scale margin, with the Kalman filter and without;
* the velocity commands it applies are those a fresh ConsensusController computes from
  the logged inputs, bit for bit;
* the tick phases fitted to measured ages (fleet demo's model check) reproduce them;
* ``fleet sim`` runs it by default and says so; ``--ideal`` is the paper's system.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.asbuilt import delay_scale_margin, spectral_radius
from fleet.analysis.loop_model import (
    DelayScaledLoop,
    EstimatorModel,
    LoopModel,
    LoopPlant,
    LoopTiming,
    ntp_clock_errors,
)
from fleet.analysis.sim import NoiseSpec, SimProblem, simulate
from fleet.analysis.sim.phase_fit import ages_for_phases, measured_timing, phases_for_ages
from fleet.analysis.sim.ticks import LoopSpec, RobotTiming, robot_timings, simulate_ticks
from fleet.analysis.topology import Topology
from fleet.cli.main import main
from fleet.config import load_config
from fleet.control.controller import ConsensusController, TimedState
from fleet.control.robot_view import RobotView

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"  # k3 = 1, fleet demo's
PAPER = ROOT / "examples" / "paper_physical.toml"  # the paper's law, k3 = 0


def _deviation(x: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per output sample, the norm of every robot's distance from its formation place."""
    dev = x - offsets
    dev = dev - dev.mean(axis=1, keepdims=True)
    out: np.ndarray = np.sqrt((dev**2).sum(axis=(1, 2)))
    return out


def test_high_rate_tends_to_the_ideal_system() -> None:
    """No lag, no dead time, exact estimates, no limits, no clock error: the as-built
    run approaches the paper's (14) as the rate grows, at first order (measured: 2.6
    and 0.43 mm largest error over 3 s at 250 and 1000 Hz, random phases)."""
    problem = SimProblem.from_config(load_config(PAPER))
    duration = 3.0
    ideal = simulate(problem, duration=duration, output_dt=0.01)
    errors = []
    for rate in (250.0, 1000.0):
        res, _ = simulate_ticks(
            problem, LoopSpec.ideal(problem.n, rate), duration=duration,
            timing=robot_timings(problem.n, rate, "random", seed=1), clock_error="none",
            output_dt=0.01, warmup_s=0.0,
        )
        assert res.t.shape == ideal.t.shape
        errors.append(float(np.abs(res.x[0] - ideal.x[0]).max()))
    moved = float(np.abs(ideal.x[0, -1] - ideal.x[0, 0]).max())
    assert moved > 0.2  # the comparison is not of robots at rest
    assert errors[1] < 1e-3, errors
    assert errors[0] / errors[1] > 3.0, errors  # 4x the rate: about 4x closer


def _timing(rate: float) -> tuple[RobotTiming, ...]:
    T = 1.0 / rate
    return tuple(dataclasses.replace(t, uwb_lead_s=0.25 * T)
                 for t in robot_timings(4, rate, "random", seed=3))


def _plants(rate: float, timing: tuple[RobotTiming, ...], kalman: bool) -> tuple[LoopPlant, ...]:
    return tuple(
        LoopPlant(rate, 0.05, 0.0, EstimatorModel(
            uwb_period_s=0.1, encoder_lead_s=t.encoder_lead_s, uwb_lead_s=t.uwb_lead_s,
            uwb_latency_s=t.uwb_latency_s, uwb_tick=t.uwb_tick) if kalman else None)
        for t in timing
    )


@pytest.mark.parametrize("kalman", [True, False], ids=["kalman", "exact"])
def test_decay_rate_is_the_rightmost_root_on_both_sides_of_the_margin(kalman: bool) -> None:
    """The lifted model's rightmost root for this timing and zeta = 2, at 0.8 and 1.1
    times its delay-scale margin, against the slope of log(deviation) of a run from
    1 cm off the formation over t in [20, 40] s (after the faster modes have gone).
    Measured: Kalman -0.1518 / +0.1031 (sim -0.1520 / +0.101), exact -0.683 / -0.310
    (the margin is the filter's: without it both pieces are stable). Tolerance 0.01/s."""
    base = SimProblem.from_config(load_config(PHYSICAL))
    rate, zeta = 50.0, 2.0
    timing = _timing(rate)
    plants = _plants(rate, timing, kalman)

    def model(scale: float) -> LoopModel:
        topo = Topology.from_matrices(base.adjacency, base.delays * scale, base.ids)
        return LoopModel(topo, base.k1, base.k2, zeta, plants,
                         LoopTiming(tuple(t.phase_s for t in timing)), "matched",
                         clock_error=ntp_clock_errors(topo), k3=base.k3)

    kalman_plants = _plants(rate, timing, True)
    with_filter = dataclasses.replace(model(1.0), plants=kalman_plants)
    margin = delay_scale_margin(DelayScaledLoop(with_filter, s_max=3.0), zeta).scale
    assert 1.0 < margin < 3.0
    rng = np.random.default_rng(0)
    for scale in (0.8 * margin, 1.1 * margin):
        root = spectral_radius(model(scale)).rightmost_real
        x0 = base.offsets + 1.0 + 0.01 * rng.standard_normal((4, 2))
        problem = dataclasses.replace(base, delays=base.delays * scale, x0=x0)
        res, _ = simulate_ticks(problem, LoopSpec(rate, plants), duration=40.0, timing=timing,
                                noise=NoiseSpec(mode="constant", constant=zeta),
                                output_dt=0.02, warmup_s=5.0)
        dev = _deviation(res.x[0], base.offsets)
        window = (res.t > 20.0) & (res.t < 40.0)
        slope = float(np.polyfit(res.t[window], np.log(dev[window]), 1)[0])
        print(f"scale {scale:.3f}: root {root:+.4f}/s, simulated {slope:+.4f}/s")
        assert abs(slope - root) < 0.01, (scale, root, slope)
        assert float(np.abs(res.v[0]).max()) < 0.5  # linear: no limit was reached


def test_commands_are_the_controllers_tick_for_tick() -> None:
    """Robot r2's logged ticks (estimate from the filter fed noisy fixes, neighbours'
    States, random zeta) stepped through a fresh controller built as the agent builds
    it give the same velocity commands, float for float."""
    cfg = load_config(PHYSICAL)
    problem = SimProblem.from_config(cfg)
    centre = problem.x0.mean(axis=0)
    # the starts three times as far apart: the speed limit binds
    problem = dataclasses.replace(problem, x0=centre + 3.0 * (problem.x0 - centre))
    noise = NoiseSpec(mode="uniform", zeta_min=1.0, zeta_max=2.0)
    res, log = simulate_ticks(problem, LoopSpec.from_config(cfg), duration=6.0,
                              timing=robot_timings(4, 50.0, "random", seed=5), noise=noise,
                              uwb_sigma=0.07, encoder_sigma=0.02, record="r2", seed=4)
    assert log is not None and len(log.t) >= 299
    view = RobotView.of(cfg, "r2")
    ctl = ConsensusController(view.params, view.in_links)
    speeds = []
    for t, est, nbs, z, cmd in zip(log.t, log.est, log.neighbours, log.zeta, log.v_cmd,
                                   strict=True):
        ctl.params = dataclasses.replace(view.params, zeta=z)
        out = ctl.step(t, (est[0], est[1]), (est[2], est[3]),
                       {j: TimedState.of_floats(*s) for j, s in nbs.items()})
        assert (float(out.v_cmd[0]), float(out.v_cmd[1])) == cmd
        speeds.append(float(np.hypot(*cmd)))
    assert len(set(log.zeta)) > 100  # zeta really was random
    assert max(speeds) == pytest.approx(cfg.safety.max_speed)  # the limit was reached
    assert set().union(*log.neighbours) == set(view.in_links)
    assert res.summary()["converged"] is False  # 6 s and 7 cm fixes: not within 1 %


def test_fitted_phases_reproduce_the_ages() -> None:
    """Ages made from known phases and delays (plus a millisecond of noise) give back
    phases whose ages are within that noise; with the clock offsets the diag reports,
    the transport delays and clock errors follow."""
    T = 0.02
    phases = np.array([0.0, 0.013, 0.004, 0.017])
    pairs = np.array([(1, 0), (2, 1), (3, 2), (0, 3), (0, 1), (2, 0), (1, 3)])
    d = np.array([0.078, 0.064, 0.069, 0.083, 0.083, 0.064, 0.078])
    ages = ages_for_phases(phases, pairs, d, T)
    noisy = ages + np.random.default_rng(2).uniform(-1e-3, 1e-3, ages.size)
    keys = [(int(i), int(j)) for i, j in pairs]
    fitted, rms = phases_for_ages(4, dict(zip(keys, noisy, strict=True)),
                                  dict(zip(keys, d, strict=True)), T)
    assert rms < 1e-3
    assert np.abs(ages_for_phases(fitted, pairs, d, T) - ages).max() < 2e-3
    offsets = {keys[0]: 0.0025, keys[4]: -0.0025}
    latencies = {k: float(x) + offsets.get(k, 0.0) for k, x in zip(keys, d, strict=True)}
    measured = {k: float(a) + offsets.get(k, 0.0) for k, a in zip(keys, ages, strict=True)}
    delays, ce, _, rms = measured_timing(4, T, measured, latencies, offsets)
    assert rms < 1e-9
    assert delays[keys[0]] == pytest.approx(d[0]) and ce[keys[0]] == pytest.approx(-0.0025)


def _sim_json(*argv: str) -> tuple[int, dict[str, object]]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(["sim", "-C", str(PHYSICAL), "--json", *argv])
    return status, json.loads(out.getvalue())


def test_fleet_sim_runs_the_loop_as_built_by_default(capsys: pytest.CaptureFixture[str]) -> None:
    status, built = _sim_json("--duration", "30")
    assert status == 0 and built["model"] == "as_built" and built["converged"] is True
    assert str(built["method"]).startswith("ticks at 50 Hz")
    status, ideal = _sim_json("--duration", "30", "--ideal", "--sampled")
    assert status == 0 and ideal["model"] == "ideal" and ideal["sampled_rate_hz"] == 50.0
    assert main(["sim", "-C", str(PHYSICAL), "--sampled", "--duration", "1"]) == 2
    assert "--sampled" in capsys.readouterr().err
    status, noisy = _sim_json("--duration", "5", "--measurement-noise", "uwb",
                              "--phases", "random")
    assert noisy["measurement_sigma"] == 0.07 and noisy["model"] == "as_built"
