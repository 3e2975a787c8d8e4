"""Kinematics, the agent's consensus controller and the UWB/encoder estimator.

The closed-loop check runs N controllers in a discrete loop (ideal sensing, a delay line of
published states per link) and compares it with ``fleet.analysis.sim.simulate`` of the same
digital controller (``sampled_rate_hz``, zero-order hold).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

import sim_hw.world as world
from fleet.analysis.sim import NoiseSpec, SimProblem, simulate, spread
from fleet.config import load_config, parse_config
from fleet.control import kinematics as kin
from fleet.control.controller import (
    ConsensusController,
    ControllerParams,
    Link,
    StateHistory,
    TimedState,
)
from fleet.control.estimator import EstimatorParams, PlanarEstimator
from fleet.control.robot_view import RobotView

PHYSICAL = Path(__file__).resolve().parents[2] / "examples" / "paper_physical.toml"

# ----------------------------------------------------------------------------- kinematics


def test_kinematics_constants_match_sim_hw() -> None:
    assert kin.WHEEL_ANGLES_RAD == world.WHEEL_ANGLES_RAD
    assert kin.WHEEL_BASE_M == world.WHEEL_BASE_M
    assert kin.WHEEL_RADIUS_M == world.WHEEL_RADIUS_M
    np.testing.assert_array_equal(kin.OmniGeometry().matrix, world.wheel_matrix())


def test_kinematics_agree_with_sim_hw_and_round_trip() -> None:
    rng = np.random.default_rng(1)
    twists = rng.uniform(-1.5, 1.5, size=(200, 3))
    wheels = kin.body_to_wheels(twists)
    np.testing.assert_allclose(wheels, world.inverse_kinematics(twists), rtol=0, atol=1e-12)
    np.testing.assert_allclose(kin.wheels_to_body(wheels), twists, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        kin.wheels_to_body(wheels), world.forward_kinematics(wheels), rtol=0, atol=1e-12
    )
    # a non-default geometry goes through the same formulas
    geo = kin.OmniGeometry(wheel_radius_m=0.05, wheel_base_m=0.2, wheel_angles_rad=(0.3, 2.0, 4.5))
    ref = world.inverse_kinematics(
        twists, wheel_radius_m=0.05, wheel_base_m=0.2, wheel_angles_rad=(0.3, 2.0, 4.5)
    )
    np.testing.assert_allclose(kin.body_to_wheels(twists, geo), ref, rtol=0, atol=1e-12)

    # world frame: heading rotates the command into the body frame and back
    v_world = rng.uniform(-1.0, 1.0, size=(200, 2))
    heading = rng.uniform(-math.pi, math.pi, size=200)
    omega = rng.uniform(-2.0, 2.0, size=200)
    w = kin.world_to_wheels(v_world, heading, omega)
    back, om = kin.wheels_to_world(w, heading)
    np.testing.assert_allclose(back, v_world, rtol=0, atol=1e-12)
    np.testing.assert_allclose(om, omega, rtol=0, atol=1e-12)


def test_kinematics_conventions() -> None:
    # sim_hw.world's docstring: +x translation spins wheel 0 not at all, 1 back, 2 forward
    w = kin.body_to_wheels([1.0, 0.0, 0.0])
    assert abs(w[0]) < 1e-12 and w[1] < 0 < w[2]
    # facing world +y (heading pi/2), a world +y velocity is body forward
    np.testing.assert_allclose(kin.world_to_body([0.0, 1.0], math.pi / 2), [1.0, 0.0], atol=1e-15)
    # pure rotation: every rim at L omega
    np.testing.assert_allclose(
        kin.body_to_wheels([0.0, 0.0, 2.0]) * kin.WHEEL_RADIUS_M, [0.2] * 3, atol=1e-15
    )


def test_wheel_limit_keeps_direction() -> None:
    v = np.array([1.2, -0.7])
    w = kin.world_to_wheels(v, 0.4)
    lim = 0.5 * float(np.max(np.abs(w)))
    wl = kin.limit_wheel_speeds(w, lim)
    assert float(np.max(np.abs(wl))) == pytest.approx(lim)
    vl, om = kin.wheels_to_world(wl, 0.4)
    np.testing.assert_allclose(vl, 0.5 * v, atol=1e-12)  # same direction, half the speed
    assert abs(float(om)) < 1e-12
    np.testing.assert_array_equal(kin.limit_wheel_speeds(w, 1e3), w)  # under the limit: as is
    with pytest.raises(ValueError):
        kin.limit_wheel_speeds(w, 0.0)


# ----------------------------------------------------------------------------- controller

K1, K2, T = 1.0, 1.4, 0.02


def _own(t: float) -> tuple[list[float], list[float]]:
    # own x-axis motion under a constant acceleration 2 m/s^2 (what a held u produces)
    return [1.0 + 0.5 * t + t * t, 2.0], [0.5 + 2.0 * t, 0.0]


def _controller(self_delay: str, interpolation: str = "hermite",
                k3: float = 0.0) -> ConsensusController:
    params = ControllerParams(
        k1=K1,
        k2=K2,
        offset=np.array([0.3, 0.3]),
        period_s=T,
        self_delay=self_delay,  # type: ignore[arg-type]
        interpolation=interpolation,  # type: ignore[arg-type]
        k3=k3,
    )
    ctrl = ConsensusController(params, {"j": Link(1.0, np.array([-0.3, 0.3]))})
    for t in (0.0, 0.02):
        ctrl.history.push(t, *_own(t))
    return ctrl


NEIGHBOUR = {"j": TimedState(0.03, np.array([0.5, 2.0]), np.array([0.1, 0.0]))}


@pytest.mark.parametrize(
    ("self_delay", "interpolation", "u_x"),
    [
        # own state at t_j = 0.03 (exact for Hermite): x = 1.0159, v = 0.56;
        # u = -[k1 (1.0159 - 0.5 - (0.3 - -0.3)) + k2 (0.56 - 0.1)] = -(-0.0841 + 0.644)
        ("matched", "hermite", -0.5599),
        # linear: x = (1.0104 + 1.0216) / 2 = 1.016, v = 0.56: -(-0.084 + 0.644)
        ("matched", "linear", -0.56),
        # fresh own state at now = 0.04: x = 1.0216, v = 0.58: -(-0.0784 + 1.4 * 0.48)
        ("none", "hermite", -0.5936),
    ],
)
def test_single_step_by_hand(self_delay: str, interpolation: str, u_x: float) -> None:
    ctrl = _controller(self_delay, interpolation)
    x, v = _own(0.04)
    out = ctrl.step(0.04, x, v, NEIGHBOUR)
    # y: same position after offsets (F_i - F_j = 0 in y) and both at rest: no force
    np.testing.assert_allclose(out.u, [u_x, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.u_law, out.u, rtol=0, atol=1e-12)
    # v_cmd starts from the estimated velocity and integrates u over the period
    np.testing.assert_allclose(out.v_cmd, [0.58 + u_x * T, 0.0], rtol=0, atol=1e-12)
    assert out.used == ("j",) and out.clamped == ()
    # a second step integrates from v_cmd, not from the estimate
    out2 = ctrl.step(0.06, *_own(0.06), {})
    np.testing.assert_allclose(out2.v_cmd, out.v_cmd, atol=0)


@pytest.mark.parametrize("self_delay", ["matched", "none"])
def test_damping_acts_on_the_fresh_own_velocity(self_delay: str) -> None:
    """k3 takes the own estimate of this tick (v = 0.58 at now = 0.04; matched compares
    the neighbour with the own state at t_j = 0.03, where v = 0.56): not the history,
    not scaled by zeta, and with no neighbour at all too."""
    undamped = _controller(self_delay).step(0.04, *_own(0.04), NEIGHBOUR)
    ctrl = _controller(self_delay, k3=0.5)
    x, v = _own(0.04)
    out = ctrl.step(0.04, x, v, NEIGHBOUR)
    np.testing.assert_allclose(out.u_law, undamped.u_law - 0.5 * np.array(v), rtol=0, atol=1e-15)
    assert out.used == ("j",)
    # zeta scales the coupling only
    params = dataclasses.replace(ctrl.params, zeta=2.0)
    twice = ConsensusController(params, ctrl.links)
    for t in (0.0, 0.02):
        twice.history.push(t, *_own(t))
    out2 = twice.step(0.04, x, v, NEIGHBOUR)
    np.testing.assert_allclose(out2.u_law, 2.0 * undamped.u_law - 0.5 * np.array(v), atol=1e-15)
    # neighbours gone (stale or not heard yet): the robot brakes instead of coasting
    alone = ctrl.step(0.06, [1.0, 2.0], [0.4, -0.2], {})
    np.testing.assert_allclose(alone.u_law, [-0.2, 0.1], rtol=0, atol=1e-15)
    assert alone.used == ()


def test_damping_of_zero_is_the_papers_law_bit_for_bit() -> None:
    # the law written out as the paper has it, against the controller with k3 = 0
    rng = np.random.default_rng(5)
    ctrl = _controller("matched", k3=0.0)
    for k in range(2, 40):
        t = k * T
        x, v = rng.normal(size=2).tolist(), rng.normal(size=2).tolist()
        nb = TimedState(t - 0.013, rng.normal(size=2), rng.normal(size=2))
        out = ctrl.step(t, x, v, {"j": nb})
        xi0, xi1, vi0, vi1, _ = ctrl.history.at_xy(nb.t)
        want = (-(K1 * (xi0 - nb.xy[0] - 0.6) + K2 * (vi0 - nb.xy[2])),
                -(K1 * (xi1 - nb.xy[1] - 0.0) + K2 * (vi1 - nb.xy[3])))
        assert (float(out.u_law[0]), float(out.u_law[1])) == want


def test_the_robot_view_gives_the_controller_the_configs_damping() -> None:
    base = '[[robots]]\nid = "a"\n[[robots]]\nid = "b"\n[[links]]\nfrom = "a"\nto = "b"\n'
    from fleet.config.model import K3_DEFAULT

    assert K3_DEFAULT > 0
    assert RobotView.of(parse_config(base), "b").params.k3 == K3_DEFAULT
    paper = parse_config("[gains]\nk3 = 0\n" + base)
    assert RobotView.of(paper, "b").params.k3 == 0.0
    # the paper's files are the paper's law, explicitly
    for name in ("paper_exp1.toml", "paper_exp2.toml", "paper_physical.toml"):
        assert load_config(PHYSICAL.parent / name).gains.k3 == 0.0
    with pytest.raises(ValueError, match="k3"):
        ControllerParams(k1=1.0, k2=1.0, offset=np.zeros(2), period_s=T, k3=-0.1)
    with pytest.raises(ValueError, match="k3"):
        ControllerParams(k1=1.0, k2=1.0, offset=np.zeros(2), period_s=T, k3=math.nan)


def test_limits_keep_direction_and_stale_or_unknown_neighbours() -> None:
    params = ControllerParams(
        k1=K1, k2=K2, offset=np.zeros(2), period_s=T, max_accel=1.0, max_speed=0.1, max_age_s=0.5
    )
    ctrl = ConsensusController(params, {"j": Link(2.0, np.zeros(2))})
    far = TimedState(0.0, np.array([3.0, 4.0]), np.zeros(2))
    out = ctrl.step(0.0, [0.0, 0.0], [0.0, 0.0], {"j": far, "stranger": far})
    np.testing.assert_allclose(out.u_law, [6.0, 8.0])  # -2 * 1 * (0 - (3, 4))
    np.testing.assert_allclose(out.u, [0.6, 0.8])  # |u| limited to 1, same direction
    for k in range(1, 20):
        out = ctrl.step(k * T, [0.0, 0.0], out.v_cmd, {"j": far})
    np.testing.assert_allclose(out.v_cmd, [0.06, 0.08])  # |v| limited to 0.1
    assert out.used == ("j",)
    assert ctrl.step(1.0, [0.0, 0.0], [0.0, 0.0], {"j": far}).used == ()  # 1 s old: stale


def test_history_interpolation_and_edges() -> None:
    h = StateHistory(4)
    for k in range(6):  # overwrites the two oldest
        t = k * T
        h.push(t, *_own(t))
    x, v, clamped = h.at(0.05)  # between samples: exact for piecewise-constant acceleration
    np.testing.assert_allclose(x, _own(0.05)[0], atol=1e-13)
    np.testing.assert_allclose(v, _own(0.05)[1], atol=1e-13)
    assert not clamped
    x, _, clamped = h.at(0.105)  # ahead of the newest: constant velocity
    np.testing.assert_allclose(x[0], _own(0.1)[0][0] + 0.005 * _own(0.1)[1][0])
    assert not clamped
    x, _, clamped = h.at(0.0)  # older than the buffer (holds 0.04 .. 0.1): the oldest
    np.testing.assert_allclose(x, _own(0.04)[0])
    assert clamped


class _DelayLine:
    """A link's channel: a published state arrives ``tau`` later; the receiver keeps the latest."""

    def __init__(self, tau: float) -> None:
        self.tau = tau
        self.queue: deque[tuple[float, TimedState]] = deque()
        self.latest: TimedState | None = None

    def publish(self, s: TimedState) -> None:
        self.queue.append((s.t + self.tau, s))

    def receive(self, now: float) -> TimedState | None:
        while self.queue and self.queue[0][0] <= now + 1e-9:
            self.latest = self.queue.popleft()[1]
        return self.latest


def _closed_loop(problem: SimProblem, rate: float, duration: float) -> np.ndarray:
    """N controllers at ``rate`` with ideal sensing and velocity tracking; x at each tick."""
    n, period = problem.n, 1.0 / rate
    ids = problem.ids
    ctrls = []
    lines: dict[tuple[int, int], _DelayLine] = {}
    for i in range(n):
        links = {
            ids[j]: Link(float(problem.adjacency[i, j]), problem.offsets[j])
            for j in range(n)
            if problem.adjacency[i, j] > 0
        }
        params = ControllerParams(
            k1=problem.k1,
            k2=problem.k2,
            offset=problem.offsets[i],
            period_s=period,
            self_delay=problem.self_delay,
            k3=problem.k3,
        )
        ctrls.append(ConsensusController(params, links))
        for j in range(n):
            if problem.adjacency[i, j] > 0:
                lines[(i, j)] = _DelayLine(float(problem.delays[i, j]))
    x = problem.x0.copy()
    v = problem.v0.copy()
    # the robots sat at their starts before t = 0: simulate's constant history
    pre = math.ceil(float(problem.delays.max()) * rate) + 1
    for (_, j), line in lines.items():
        for m in range(pre, 0, -1):
            line.publish(TimedState(-m * period, problem.x0[j], problem.v0[j]))
    steps = round(duration * rate)
    out = np.empty((steps + 1, n, 2))
    for k in range(steps + 1):
        t = k * period
        out[k] = x
        if k == steps:
            break
        for (_, j), line in lines.items():
            line.publish(TimedState(t, x[j], v[j]))
        u = np.empty((n, 2))
        for i in range(n):
            nb = {}
            for (ii, j), line in lines.items():
                s = line.receive(t) if ii == i else None
                if s is not None:
                    nb[ids[j]] = s
            res = ctrls[i].step(t, x[i], v[i], nb)
            u[i] = res.u
            v_cmd_i = res.v_cmd
            # ideal velocity tracking: the command is the velocity at the next tick
            assert np.allclose(v_cmd_i, v[i] + u[i] * period, atol=1e-12)
        x = x + v * period + 0.5 * u * period * period  # zero-order hold, exact
        v = v + u * period
    return out


def _drift(problem: SimProblem) -> np.ndarray:
    A = problem.adjacency
    lap = np.diag(A.sum(axis=1)) - A
    w, vecs = np.linalg.eig(lap.T)
    p = np.real(vecs[:, np.argmin(np.abs(w))])
    p /= p.sum()
    y = problem.x0 - problem.offsets
    g = np.einsum("ij,ij,ijk->ik", A, problem.delays, y[:, None, :] - y[None, :, :])
    out: np.ndarray = -problem.k1 * (p @ g)
    return out


def _quantised(problem: SimProblem, rate: float) -> SimProblem:
    # a state published at the ticks and delayed tau is, at tick t, the one from tick
    # t - ceil(tau * rate) / rate: the delay the digital loop really sees
    q = np.ceil(problem.delays * rate - 1e-9) / rate
    return dataclasses.replace(problem, delays=np.where(problem.adjacency > 0, q, 0.0))


@pytest.mark.parametrize(("self_delay", "k3"), [("none", 0.8), ("matched", 0.8)])
def test_damped_closed_loop_matches_simulate(self_delay: str, k3: float) -> None:
    """The controllers with k3 against the simulator's sampled law with k3 (its loop over
    samples): the same to round-off; and the drift the undamped loop keeps is gone."""
    cfg = load_config(PHYSICAL)
    rate, duration = float(cfg.fleet.rate_hz), 30.0
    problem = SimProblem.from_config(cfg, self_delay=self_delay)  # type: ignore[arg-type]
    assert problem.k3 == 0.0  # the paper's file
    quant = _quantised(dataclasses.replace(problem, k3=k3), rate)
    loop = _closed_loop(quant, rate, duration)
    res = simulate(quant, duration=duration, dt=1e-3, noise=NoiseSpec(mode="constant",
                   constant=1.0), sampled_rate_hz=rate, output_dt=1 / rate)
    assert "sampled-loop" in res.method
    assert float(np.max(np.abs(loop - res.x[0]))) < 1e-9
    v_end = (loop[-1] - loop[-2]) * rate
    assert float(np.max(np.abs(v_end))) < 1e-6
    if self_delay == "matched":
        assert float(np.max(np.abs(_drift(quant)))) > 1e-3  # what k3 = 0 would keep


@pytest.mark.parametrize("self_delay", ["matched", "none"])
def test_closed_loop_matches_simulate(self_delay: str) -> None:
    cfg = load_config(PHYSICAL)
    rate = float(cfg.fleet.rate_hz)
    duration = 30.0
    problem = SimProblem.from_config(cfg, self_delay=self_delay)  # type: ignore[arg-type]
    quant = _quantised(problem, rate)
    loop = _closed_loop(quant, rate, duration)
    noise = NoiseSpec(mode="constant", constant=1.0)

    def sim(p: SimProblem) -> np.ndarray:
        res = simulate(
            p, duration=duration, dt=1e-3, noise=noise, sampled_rate_hz=rate, output_dt=1 / rate
        )
        assert res.t.shape == (loop.shape[0],)
        np.testing.assert_allclose(res.t, np.arange(loop.shape[0]) / rate, atol=1e-9)
        return np.asarray(res.x[0])

    # same law, same delays as the loop sees them, same hold: only round-off differs
    err_same = float(np.max(np.abs(loop - sim(quant))))
    assert err_same < 1e-9, err_same

    # the configured delays: simulate reads the continuous state at t - tau exactly, the
    # loop the latest tick at or before it, up to 18 ms older (0.082 s -> 0.1 s). The
    # formation's shape then differs by about peak speed x extra delay, and, with
    # matched self delay, the common drift velocity of the fleet depends on the delays
    # (docs/analysis.md), so the whole formation slides apart linearly in time.
    ref = sim(problem)
    diff = loop - ref
    common = diff.mean(axis=1, keepdims=True)
    shape_err = float(np.max(np.abs(diff - common)))
    extra = float(np.max(quant.delays - problem.delays))
    peak_speed = float(np.max(np.abs(np.diff(ref, axis=0)))) * rate
    assert shape_err < 1.25 * peak_speed * extra, (shape_err, peak_speed, extra)
    if self_delay == "matched":
        # the drift each run ends with is the first-order one, -zeta k1 p^T sum_ij a_ij
        # tau_ij (y_i - y_j)(0), p the left null vector of L, evaluated at its own delays
        for run, p in ((loop, quant), (ref, problem)):
            v_end = (run[-1] - run[-2]).mean(axis=0) * rate
            np.testing.assert_allclose(v_end, _drift(p), rtol=0, atol=2e-5)
    err_cfg = float(np.max(np.abs(diff)))
    assert err_cfg < 0.03, err_cfg

    # the formation: offsets reached, velocities agree
    final_spread = float(spread(loop[-1:], problem.offsets)[0])
    initial_spread = float(spread(loop[:1], problem.offsets)[0])
    assert final_spread < 1e-3 * initial_spread, (final_spread, initial_spread)
    v_end = (loop[-1] - loop[-2]) * rate
    assert float(np.max(np.abs(v_end - v_end.mean(axis=0)))) < 1e-4
    print(
        f"{self_delay}: |loop - sim| same delays {err_same:.2e} m; configured delays "
        f"{err_cfg:.2e} m (shape {shape_err:.2e} m)"
    )


# ----------------------------------------------------------------------------- estimator


def _truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.stack([1.0 + 0.5 * np.sin(0.5 * t), 2.0 + 0.3 * np.cos(0.3 * t)], axis=-1)
    v = np.stack([0.25 * np.cos(0.5 * t), -0.09 * np.sin(0.3 * t)], axis=-1)
    return x, v


def _run_filter(
    est: PlanarEstimator, rng: np.random.Generator, duration: float, uwb_every: int = 5
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    p = est.params
    ts = np.arange(0.0, duration, T)
    xs, vs = _truth(ts)
    ex, ev = [], []
    for k, t in enumerate(ts):
        if est.initialized:
            est.predict(t)
        est.update_velocity(t, vs[k] + rng.normal(0.0, p.sigma_encoder, 2))
        if k % uwb_every == 0:  # 10 Hz UWB, 50 Hz encoders
            est.update_uwb(t, xs[k] + rng.normal(0.0, p.sigma_uwb, 2))
        e = est.estimate()
        ex.append(e.x)
        ev.append(e.v)
    return ts, xs, vs, np.array(ex), np.array(ev)


def test_estimator_converges_and_is_consistent() -> None:
    rng = np.random.default_rng(7)
    est = PlanarEstimator()
    est.update_uwb(0.0, [0.0, 0.0])  # a bad first fix: 1 m and 2 m off
    ts, xs, vs, ex, ev = _run_filter(est, rng, 20.0)
    settled = ts > 3.0
    pos_rms = float(np.sqrt(np.mean((ex[settled] - xs[settled]) ** 2)))
    vel_rms = float(np.sqrt(np.mean((ev[settled] - vs[settled]) ** 2)))
    # fusing 10 Hz fixes with 50 Hz velocity beats a single fix (7 cm) several times over
    assert pos_rms < 0.035, pos_rms
    # the velocity estimate tracks the encoders, a little smoother than one reading (2 cm/s)
    assert vel_rms < est.params.sigma_encoder, vel_rms
    e = est.estimate()
    assert np.all(e.var_x < 0.07**2) and np.all(e.var_v < 0.02**2)
    # the reported variance is honest: normalised squared error of order one
    errs = []
    for _trial in range(20):
        est2 = PlanarEstimator()
        _, xs2, _, ex2, _ = _run_filter(est2, rng, 4.0)
        errs.append((ex2[-1] - xs2[-1]) ** 2 / est2.estimate().var_x)
    nees = float(np.mean(errs))
    assert 0.3 < nees < 3.0, nees


def test_velocity_follows_encoder_step() -> None:
    est = PlanarEstimator()
    est.update_uwb(0.0, [1.0, 1.0])
    for k in range(1, 100):
        est.predict(k * T)
        est.update_velocity(k * T, [0.0, 0.0])
    for k in range(100, 110):  # encoders report 0.5 m/s in x for 0.2 s
        est.predict(k * T)
        est.update_velocity(k * T, [0.5, 0.0])
    assert est.estimate().v[0] == pytest.approx(0.5, abs=0.02)


def test_outlier_fix_is_gated_then_persistent_ones_are_believed() -> None:
    rng = np.random.default_rng(3)
    est = PlanarEstimator(EstimatorParams(max_rejects=4))
    _run_filter(est, rng, 5.0)
    t = est.t
    assert t is not None
    before = est.estimate()
    xs, _ = _truth(np.array([t]))
    assert not est.update_uwb(t, xs[0] + [0.8, -0.5])  # multipath: 94 cm off
    after = est.estimate()
    np.testing.assert_array_equal(after.x, before.x)
    assert est.rejected == 1
    assert est.update_uwb(t, xs[0] + [0.05, 0.0])  # a normal fix passes
    # the robot was carried 1 m away: after max_rejects fixes the filter follows
    moved = xs[0] + [1.0, 0.0]
    accepted = [est.update_uwb(t + 0.1 * k, moved) for k in range(1, 5)]
    assert accepted == [False, False, False, True]
    assert est.estimate().x[0] == pytest.approx(moved[0], abs=1e-9)


def test_late_fix_is_moved_forward() -> None:
    est = PlanarEstimator()
    est.initialize(0.0, [0.0, 0.0], [1.0, 0.0], var_x=0.05**2)
    for k in range(1, 11):
        est.predict(k * T)
        est.update_velocity(k * T, [1.0, 0.0])
    # a fix taken at 0.1 s arrives at 0.2 s: it is where the robot was 0.1 s ago
    before = est.estimate().x[0]
    assert est.update_uwb(0.1, [0.1, 0.0])
    assert est.estimate().x[0] == pytest.approx(before, abs=1e-6)
    assert not est.update_uwb(-1.0, [0.0, 0.0])  # beyond max_lag_s: dropped


def test_plain_float_paths_agree_with_the_array_functions() -> None:
    """The agent's per-step paths (kinematics *_xy, estimate_xy, step with float pairs)
    give what the array functions give, to round-off."""
    rng = np.random.default_rng(11)
    g = kin.OmniGeometry(0.03, 0.12)
    for _ in range(200):
        v, h, om = rng.normal(size=2), float(rng.uniform(-3, 3)), float(rng.normal())
        np.testing.assert_allclose(
            kin.world_to_wheels_xy(float(v[0]), float(v[1]), h, om, g),
            kin.world_to_wheels(v, h, om, g), rtol=0, atol=1e-12,
        )
        w = rng.normal(size=3) * 10
        vw, o = kin.wheels_to_world(w, h, g)
        np.testing.assert_allclose(
            kin.wheels_to_world_xy(*map(float, w), h, g), [*vw, o], rtol=0, atol=1e-12
        )
        lim = float(rng.uniform(0.1, 20))
        np.testing.assert_allclose(
            kin.limit_wheel_speeds3(*map(float, w), lim), kin.limit_wheel_speeds(w, lim),
            rtol=0, atol=1e-12,
        )
    est = PlanarEstimator()
    est.update_uwb(0.0, [1.0, 2.0])
    est.update_velocity(0.01, [0.1, -0.2])
    e = est.estimate(0.03)
    assert est.estimate_xy(0.03) == (e.x[0], e.x[1], e.v[0], e.v[1])
    a, b = _controller("matched"), _controller("matched")
    out_a = a.step(0.04, np.array([1.02, 2.0]), np.array([0.58, 0.0]), NEIGHBOUR)
    out_b = b.step(0.04, (1.02, 2.0), (0.58, 0.0), NEIGHBOUR)
    np.testing.assert_array_equal(out_a.v_cmd, out_b.v_cmd)
    fast = TimedState.of_floats(0.03, 0.5, 2.0, 0.1, 0.0)
    out_c = _controller("matched").step(0.04, (1.02, 2.0), (0.58, 0.0), {"j": fast})
    np.testing.assert_array_equal(out_c.v_cmd, out_b.v_cmd)
