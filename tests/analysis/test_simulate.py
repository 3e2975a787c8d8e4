"""Tests of fleet.analysis.sim (paper eq. 14 under delay and noise) and fleet.report.plotting."""

from __future__ import annotations

import itertools
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

import fleet.analysis.sim.plan as sim_plan
from fleet.analysis.sim import NoiseSpec, SimProblem, SimResult, noise_from_config, simulate
from fleet.analysis.sim.engine import Engine
from fleet.analysis.sim.problem import sim_options
from fleet.config import parse_config
from fleet.errors import FleetError, SimulationError
from fleet.report.plotting import plot_run

FloatArray = NDArray[np.float64]
ZETA2 = NoiseSpec(mode="constant", constant=2.0)


# ----------------------------------------------------------------------------- problems


def make_problem(
    adjacency: FloatArray,
    delays: FloatArray | float,
    x0: FloatArray,
    *,
    k1: float = 1.0,
    k2: float = 1.0,
    v0: FloatArray | None = None,
    offsets: FloatArray | None = None,
    self_delay: str = "matched",
    k3: float = 0.0,
) -> SimProblem:
    n = adjacency.shape[0]
    d = np.where(adjacency > 0, np.broadcast_to(np.asarray(delays, float), (n, n)), 0.0)
    return SimProblem(
        ids=tuple(f"r{i + 1}" for i in range(n)),
        adjacency=adjacency,
        delays=d,
        k1=k1,
        k2=k2,
        x0=x0,
        v0=np.zeros((n, 2)) if v0 is None else v0,
        offsets=np.zeros((n, 2)) if offsets is None else offsets,
        self_delay=self_delay,  # type: ignore[arg-type]
        k3=k3,
    )


def paper4(
    delays: tuple[float, ...] = (0.13, 0.12, 0.11, 0.10), self_delay: str = "matched"
) -> SimProblem:
    """Paper Experiment 2: directed ring 1->2->3->4->1, start x = (1, 2, 3, 4), v = 0."""
    n = 4
    a = np.zeros((n, n))
    d = np.zeros((n, n))
    for (i, j), tau in zip(((1, 0), (2, 1), (3, 2), (0, 3)), delays, strict=True):
        a[i, j] = 1.0
        d[i, j] = tau
    x0 = np.zeros((n, 2))
    x0[:, 0] = [1.0, 2.0, 3.0, 4.0]
    return make_problem(a, d, x0, self_delay=self_delay)


def ring(n: int, bidirectional: bool = True) -> FloatArray:
    a = np.zeros((n, n))
    for i in range(n):
        a[(i + 1) % n, i] = 1.0
        if bidirectional:
            a[i, (i + 1) % n] = 1.0
    return a


def dde_reference(
    problem: SimProblem, zeta: float, duration: float, axis: int = 0
) -> Callable[[FloatArray], FloatArray]:
    """Independent method-of-steps solution with scipy's DOP853 (dense output), one axis.

    Integrates between breakpoints (sums of up to three delays) with tight tolerances;
    delayed states come from the stitched dense outputs, constant history before 0.
    """
    n = problem.n
    tg, src, w, tau = problem.edges()
    y0 = np.concatenate([problem.x0[:, axis] - problem.offsets[:, axis], problem.v0[:, axis]])
    segs: list[tuple[float, Callable[[float], FloatArray]]] = []

    def past(times: FloatArray, nodes: NDArray[np.intp]) -> FloatArray:
        out = np.empty((2, times.size))
        for k, (tq, node) in enumerate(zip(times, nodes, strict=True)):
            if tq <= 0:  # the history: constant at the initial state (x0, v0)
                out[:, k] = (y0[node], y0[n + node])
                continue
            for start, sol in reversed(segs):
                if tq >= start - 1e-15:
                    z = sol(tq)
                    out[:, k] = (z[node], z[n + node])
                    break
        return out

    now = tau == 0  # zero-delay links use the current state

    def rhs(t: float, z: FloatArray) -> FloatArray:
        hj = past(t - tau, src)
        hj[:, now] = z[src[now]], z[n + src[now]]
        if problem.self_delay == "matched":
            hi = past(t - tau, tg)
            hi[:, now] = z[tg[now]], z[n + tg[now]]
        else:
            hi = np.stack([z[:n][tg], z[n:][tg]])
        term = problem.k1 * (hi[0] - hj[0]) + problem.k2 * (hi[1] - hj[1])
        u = -zeta * np.bincount(tg, weights=w * term, minlength=n) - problem.k3 * z[n:]
        return np.concatenate([z[n:], u])

    taus = np.unique(tau[tau > 0])
    points = {0.0}
    level = {0.0}
    for _ in range(3):
        level = {a + b for a in level for b in taus if a + b <= duration}
        points |= level
    grid = np.array(sorted(points | set(np.arange(0.0, duration, 0.999 * taus.min())) | {duration}))
    z = y0.copy()
    for a, b in itertools.pairwise(grid):
        if b - a < 1e-12:
            continue
        sol = solve_ivp(rhs, (a, b), z, method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
        segs.append((a, sol.sol))
        z = sol.y[:, -1]

    def at(times: FloatArray) -> FloatArray:
        out = np.empty((times.size, 2 * n))
        for k, t in enumerate(times):
            for start, sol in reversed(segs):
                if t >= start - 1e-12:
                    out[k] = sol(t)
                    break
        return out

    return at


# ----------------------------------------------------------------------------- accuracy


def test_paper4_accuracy_against_fine_step() -> None:
    p = paper4()
    coarse = simulate(p, duration=30.0, dt=1e-3, noise=ZETA2, n_out=1501)
    fine = simulate(p, duration=30.0, dt=1e-3 / 16, noise=ZETA2, n_out=1501)
    np.testing.assert_allclose(coarse.t, fine.t, atol=1e-12)
    assert np.abs(coarse.x - fine.x).max() <= 1e-5
    assert np.abs(coarse.x - fine.x).max() <= 1e-9  # what the method actually achieves
    assert coarse.summary()["converged"]


@pytest.mark.parametrize(("self_delay", "k3"),
                         [("matched", 0.0), ("none", 0.0), ("matched", 0.8), ("none", 0.8)])
def test_against_independent_solver(self_delay: str, k3: float) -> None:
    # off-grid delays exercise the interpolated taps; start velocities the t = 0 kink;
    # k3 > 0 the law's fresh damping (matched then takes the exponential scan)
    p = paper4((0.1313, 0.1207, 0.1111, 0.1033), self_delay)
    p = make_problem(
        p.adjacency,
        p.delays,
        p.x0,
        v0=np.array([[0.2, 0.0], [0.0, 0.0], [-0.1, 0.0], [0.0, 0.0]]),
        self_delay=self_delay,
        k3=k3,
    )
    ref = dde_reference(p, 2.0, 4.0)
    res = simulate(p, duration=4.0, dt=1e-3, noise=ZETA2, n_out=201)
    if k3:
        assert "expm-scan" in res.method
    z = ref(res.t)
    assert np.abs(res.x[0, :, :, 0] - z[:, :4]).max() < 1e-8
    assert np.abs(res.v[0, :, :, 0] - z[:, 4:]).max() < 1e-8


@pytest.mark.parametrize("rate", [None, 50.0])
def test_damping_stops_the_drift_the_delays_leave(rate: float | None) -> None:
    """Experiment 2's ring from rest: different delays on a digraph leave the matched law
    a common drift velocity (the first-order one of tests/control), which k3 damps;
    continuous and sampled, general path and fast-forward agree with each other."""
    p = paper4()
    drift = simulate(p, duration=40.0, noise=ZETA2, sampled_rate_hz=rate, n_out=401)
    damped_p = make_problem(p.adjacency, p.delays, p.x0, k3=0.5)
    damped = simulate(damped_p, duration=40.0, noise=ZETA2, sampled_rate_hz=rate, n_out=401)
    v_drift = drift.v[0, -1].mean(axis=0)
    assert abs(v_drift[0]) > 1e-3  # about -5 mm/s, forever
    assert np.abs(damped.v[0, -1]).max() < 1e-6
    # at rest where the transient left it: the centre moved less than without damping
    assert abs(damped.x[0, -1, :, 0].mean() - 2.5) < abs(drift.x[0, -1, :, 0].mean() - 2.5)
    if rate is None:
        assert damped.fast_forward_from_s is not None  # the damped fill of the consensus
        full = simulate(damped_p, duration=40.0, noise=ZETA2, n_out=401, fast_forward=False)
        assert np.abs(full.x - damped.x).max() <= 1e-9


def test_damped_consensus_motion_is_filled_in_exactly() -> None:
    # in formation and moving together: only the damping acts, v = v0 exp(-k3 t)
    n, k3 = 4, 0.7
    offsets = np.random.default_rng(3).uniform(-2, 2, (n, 2))
    x0 = offsets + np.array([1.0, -0.5])
    v0 = np.tile([0.3, -0.2], (n, 1))
    p = make_problem(ring(n), 0.07, x0, v0=v0, offsets=offsets, k2=1.4, k3=k3)
    t_end = 10.0
    for freeze in (True, False):
        if freeze:
            res = simulate(p, duration=t_end, noise=ZETA2, n_out=41)
        else:
            options = sim_options(duration=t_end, noise=ZETA2, n_out=41)
            res = Engine(sim_plan.build_plan(p, options, axes=(0, 1))).run()
        gone = -np.expm1(-k3 * res.t) / k3
        exact = x0[None] + gone[:, None, None] * v0[None]
        assert np.abs(res.x[0] - exact).max() < 1e-10
        assert np.abs(res.v[0] - np.exp(-k3 * res.t)[:, None, None] * v0[None]).max() < 1e-10


def test_convergence_order_off_grid_delays() -> None:
    p = paper4((0.1313, 0.1207, 0.1111, 0.1033))
    ref = simulate(p, duration=10.0, dt=2.5e-4 / 4, noise=ZETA2, n_out=101)
    err = {}
    for dt in (4e-3, 2e-3, 1e-3):
        res = simulate(p, duration=10.0, dt=dt, noise=ZETA2, n_out=101)
        err[dt] = float(np.abs(res.x - ref.x).max())
    assert err[1e-3] < 1e-8
    assert err[4e-3] / err[1e-3] > 32  # at least third order (2.5 in log2 of 4x)
    assert err[2e-3] / err[1e-3] > 4


@pytest.mark.parametrize("self_delay", ["matched", "none"])
def test_two_robots_zero_delay_closed_form(self_delay: str) -> None:
    # r2 uses r1 with weight 1.5 and no delay; r1 listens to no one and stays put
    a = np.zeros((2, 2))
    a[1, 0] = 1.5
    x0 = np.array([[0.0, 0.0], [1.0, -2.0]])
    p = make_problem(a, 0.0, x0, k2=1.4, self_delay=self_delay)
    res = simulate(p, duration=4.0, dt=1e-3, noise=ZETA2, n_out=101)
    # x'' + 4.2 x' + 3 x = 0 (zeta a k2 = 4.2, zeta a k1 = 3), x(0) = 1, x'(0) = 0
    s1, s2 = (-4.2 + math.sqrt(4.2**2 - 12.0)) / 2.0, (-4.2 - math.sqrt(4.2**2 - 12.0)) / 2.0
    exact = (s2 * np.exp(s1 * res.t) - s1 * np.exp(s2 * res.t)) / (s2 - s1)
    assert np.abs(res.x[0, :, 1, 0] - exact).max() < 1e-10
    assert np.abs(res.x[0, :, 1, 1] + 2.0 * exact).max() < 1e-10
    assert np.abs(res.x[0, :, 0]).max() == 0.0
    assert "rk4" in res.method


@pytest.mark.parametrize("freeze", [True, False])
def test_constant_velocity_consensus_stays_exact(freeze: bool) -> None:
    # in formation and moving together: the matched law applies no force at all
    n = 5
    offsets = np.random.default_rng(3).uniform(-2, 2, (n, 2))
    x0 = offsets + np.array([1.0, -0.5])
    v0 = np.tile([0.3, -0.2], (n, 1))
    delays = np.random.default_rng(4).uniform(0.05, 0.09, (n, n))
    p = make_problem(ring(n), delays, x0, v0=v0, offsets=offsets, k2=1.4)
    if freeze:
        res = simulate(p, duration=20.0, noise=ZETA2, n_out=41)
    else:
        # the integrator on both axes, though both start in consensus motion
        options = sim_options(duration=20.0, noise=ZETA2, n_out=41)
        res = Engine(sim_plan.build_plan(p, options, axes=(0, 1))).run()
    exact = x0[None] + res.t[:, None, None] * v0[None]
    assert np.abs(res.x[0] - exact).max() < 1e-11  # round-off only
    assert np.abs(res.v[0] - v0).max() < 1e-13
    assert ("0 active" in res.method) == freeze


def test_zero_links_move_at_constant_velocity() -> None:
    x0 = np.array([[0.0, 1.0], [2.0, 0.0], [5.0, 5.0]])
    v0 = np.array([[1.0, 0.0], [0.0, -1.0], [0.5, 0.5]])
    p = make_problem(np.zeros((3, 3)), 0.0, x0, v0=v0)
    res = simulate(p, duration=5.0, n_out=11)
    assert np.abs(res.x[0, -1] - (x0 + 5.0 * v0)).max() < 1e-12
    assert not res.summary()["converged"]


def test_small_and_tiny_delays(caplog: pytest.LogCaptureFixture) -> None:
    a = np.zeros((2, 2))
    a[1, 0] = a[0, 1] = 1.0
    x0 = np.array([[0.0, 0.0], [1.0, 0.0]])
    zero = simulate(make_problem(a, 0.0, x0), duration=1.5, noise=ZETA2, n_out=51)
    # a delay below dt shrinks the step rather than rounding the delay
    small = simulate(make_problem(a, 4e-4, x0), duration=1.5, noise=ZETA2, n_out=51)
    assert small.dt <= 4e-4 + 1e-15
    finer = simulate(make_problem(a, 4e-4, x0), duration=1.5, dt=1e-4, noise=ZETA2, n_out=51)
    assert np.abs(small.x - finer.x).max() < 1e-9
    # a delay below dt/16 counts as zero, with a warning
    with caplog.at_level(logging.WARNING, logger="fleet.analysis.sim"):
        tiny = simulate(make_problem(a, 1e-5, x0), duration=1.5, noise=ZETA2, n_out=51)
    assert "treated as zero" in caplog.text
    assert np.abs(tiny.x - zero.x).max() == 0.0


# ----------------------------------------------------------------------------- behaviour


def test_offsets_produce_the_formation() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    x0 = np.array([[0.83, 2.20], [0.35, 1.74], [0.67, 0.88], [0.56, 0.48]])
    p = make_problem(ring(4), 0.077, x0, k2=1.4, offsets=square)
    res = simulate(p, duration=40.0, noise=ZETA2)
    s = res.summary()
    assert s["converged"]
    final = res.x[0, -1]
    rel = (final - final[0]) - (square - square[0])
    assert np.abs(rel).max() < 1e-3
    # the formation's velocity settles too
    assert s["velocity_spread"] < 1e-3


def test_no_spanning_tree_does_not_converge() -> None:
    # two separate pairs: each pair agrees, the pairs never do
    a = np.zeros((4, 4))
    a[0, 1] = a[1, 0] = a[2, 3] = a[3, 2] = 1.0
    x0 = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [6.0, 0.0]])
    s = simulate(make_problem(a, 0.05, x0, k2=1.4), duration=30.0, noise=ZETA2).summary()
    assert s["converged"] is False
    assert s["position_spread"] > 1.0
    # two robots that listen to no one, one that listens to both
    b = np.zeros((3, 3))
    b[2, 0] = b[2, 1] = 1.0
    x1 = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]])
    s = simulate(make_problem(b, 0.05, x1, k2=1.4), duration=30.0, noise=ZETA2).summary()
    assert s["converged"] is False


def uniform_delay_margin(lam: float, zeta: float, k1: float, k2: float) -> float:
    a, b = zeta * lam * k2, zeta * lam * k1
    w = math.sqrt((a * a + math.sqrt(a**4 + 4 * b * b)) / 2)
    return math.atan(k2 * w / k1) / w


@pytest.mark.parametrize(("factor", "stable"), [(0.9, True), (1.1, False)])
def test_stability_on_both_sides_of_the_exact_margin(factor: float, stable: bool) -> None:
    # undirected 4-ring: L has eigenvalues 0, 2, 2, 4; the largest sets the margin
    k1, k2, zeta = 1.0, 1.4, 2.0
    tau = uniform_delay_margin(4.0, zeta, k1, k2)
    assert tau == pytest.approx(0.13430, abs=1e-4)
    rng = np.random.default_rng(42)
    x0, v0 = rng.uniform(-1, 1, (4, 2)), rng.uniform(-0.5, 0.5, (4, 2))
    p = make_problem(ring(4), factor * tau, x0, v0=v0, k1=k1, k2=k2)
    s = simulate(p, duration=90.0, noise=ZETA2).summary()
    assert s["converged"] is stable
    if not stable:
        assert s["position_spread"] > 100 * s["initial_position_spread"]


def test_none_self_delay_converges() -> None:
    p = paper4(self_delay="none")
    s = simulate(p, duration=30.0, noise=ZETA2).summary()
    assert s["converged"]
    assert s["self_delay"] == "none"


def test_divergence_is_reported_not_raised() -> None:
    p = paper4((0.5, 0.5, 0.5, 0.5))
    res = simulate(p, duration=2000.0, dt=1e-2, noise=ZETA2)
    s = res.summary()
    assert s["converged"] is False and s["diverged"] is True
    assert math.isfinite(s["max_abs_state"]) and s["max_abs_state"] > 1e50
    assert s["t_end"] < 2000.0  # stopped early
    json.dumps(s, allow_nan=False)
    assert all(math.isfinite(c) for c in s["final"]["r1"]["pos"])


# ----------------------------------------------------------------------------- fast path


def random_digraph_problem(seed: int, n: int, density: float, path: bool) -> SimProblem:
    """Random weighted digraph with on-grid and off-grid delays, offsets, start speeds."""
    rng = np.random.default_rng(seed)
    a = (rng.random((n, n)) < density) * rng.uniform(0.5, 1.5, (n, n))
    np.fill_diagonal(a, 0.0)
    if path:
        a[np.arange(1, n), np.arange(n - 1)] = 1.0  # a path: spanning tree
    delays = rng.choice([0.05, 0.061, 0.0555, 0.0723], size=(n, n))
    return make_problem(
        a,
        delays,
        rng.uniform(-2, 2, (n, 2)),
        k2=1.4,
        v0=rng.uniform(-0.3, 0.3, (n, 2)),
        offsets=rng.uniform(-1, 1, (n, 2)),
    )


def test_fast_path_matches_general_path(monkeypatch: pytest.MonkeyPatch) -> None:
    # two axes, two runs, offsets and start velocities: the fast path (one sparse and a
    # few dense products per block) must reproduce the general one up to round-off
    p = random_digraph_problem(7, 12, 0.3, path=False)
    kw = {"duration": 6.1, "noise": ZETA2, "runs": 2, "n_out": 123, "fast_forward": False}
    fast = simulate(p, **kw)  # type: ignore[arg-type]
    monkeypatch.setattr(sim_plan, "_FAST_MAX_ROWS", 0)
    general = simulate(p, **kw)  # type: ignore[arg-type]
    assert "fast" in fast.method and "fast" not in general.method
    assert np.abs(fast.x - general.x).max() < 1e-12
    assert np.abs(fast.v - general.v).max() < 1e-12


def test_lifted_block_map_matches_the_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    # a small fleet at a coarse step runs each block as one product with the block map
    # probed from the fast path itself: same answer, up to summation order
    p = random_digraph_problem(11, 6, 0.4, path=True)
    kw = {"duration": 20.0, "dt": 0.01, "noise": ZETA2, "runs": 2, "n_out": 123}
    lifted = simulate(p, fast_forward=False, **kw)  # type: ignore[arg-type]
    monkeypatch.setattr(sim_plan, "_LIFT_MAX_ENTRIES", 0)
    plain = simulate(p, fast_forward=False, **kw)  # type: ignore[arg-type]
    assert "lifted" in lifted.method and "lifted" not in plain.method
    assert np.abs(lifted.x).max() > 0.5  # a real trajectory, not a collapsed one
    assert np.abs(lifted.x - plain.x).max() < 1e-12
    assert np.abs(lifted.v - plain.v).max() < 1e-12


# ----------------------------------------------------------------------------- fast-forward


def unstable_ring(factor: float, x0: FloatArray, v0: FloatArray | None = None) -> SimProblem:
    """Undirected 4-ring, zeta = 2: ``factor`` times its exact delay margin."""
    tau = uniform_delay_margin(4.0, 2.0, 1.0, 1.4)
    return make_problem(ring(4), factor * tau, x0, v0=v0, k1=1.0, k2=1.4)


@pytest.mark.parametrize(
    ("self_delay", "moving"), [("matched", False), ("matched", True), ("none", False)]
)
def test_fast_forward_matches_full_integration(self_delay: str, moving: bool) -> None:
    if self_delay == "matched":
        p = paper4()
        if moving:  # converges to a moving formation
            p = make_problem(p.adjacency, p.delays, p.x0, v0=np.tile([0.3, -0.2], (4, 1)))
        duration = 80.0
    else:
        x0 = np.zeros((3, 2))
        x0[:, 0] = [0.0, 0.5, 1.0]
        p = make_problem(ring(3), 0.05, x0, k2=1.4, self_delay="none")
        duration = 60.0
    on = simulate(p, duration=duration, noise=ZETA2, n_out=801)
    off = simulate(p, duration=duration, noise=ZETA2, n_out=801, fast_forward=False)
    t_ff = on.fast_forward_from_s
    assert t_ff is not None and 10.0 < t_ff < duration - 10.0
    assert off.fast_forward_from_s is None
    assert "fast-forward" in on.method and "fast-forward" not in off.method
    assert on.summary()["fast_forward_from_s"] == t_ff
    assert off.summary()["fast_forward_from_s"] is None
    np.testing.assert_array_equal(on.t, off.t)
    assert np.abs(on.x - off.x).max() <= 1e-9
    assert np.abs(on.v - off.v).max() <= 1e-9
    np.testing.assert_allclose(on.max_abs_state, off.max_abs_state, rtol=1e-10)
    assert on.summary()["converged"] and off.summary()["converged"]
    if moving:
        assert np.abs(on.v[0, -1] - on.v[0, -1].mean(axis=0)).max() < 1e-12
        assert np.abs(on.v[0, -1]).max() > 0.1


def test_unstable_run_is_not_fast_forwarded() -> None:
    # 1.05 times the margin, generic start: the disagreement grows, never fast-forwarded
    rng = np.random.default_rng(42)
    p = unstable_ring(1.05, rng.uniform(-1, 1, (4, 2)), rng.uniform(-0.5, 0.5, (4, 2)))
    res = simulate(p, duration=120.0, noise=ZETA2)
    ps, _ = res.spreads()
    assert res.fast_forward_from_s is None
    assert ps[0, -1] > 100.0 * ps[0, 0]
    assert not res.summary()["converged"]


def test_unstable_run_starting_in_consensus_is_not_fast_forwarded() -> None:
    # within the tolerance of consensus from the start, so only the stability check stops
    # the fast-forward: the unstable mode must grow out of the 1e-13 m perturbation
    x0 = np.ones((4, 2))
    x0[0, 0] += 1e-13
    on = simulate(unstable_ring(1.05, x0), duration=100.0, noise=ZETA2, n_out=101)
    ps, _ = on.spreads()
    assert on.fast_forward_from_s is None
    assert ps[0, -1] > 1e6 * ps[0, 0]
    # the stable side of the margin is fast-forwarded from about the start
    stable = simulate(unstable_ring(0.95, x0), duration=100.0, noise=ZETA2, n_out=101)
    assert stable.fast_forward_from_s is not None and stable.fast_forward_from_s < 2.0


def test_slow_convergence_near_the_margin_still_converges() -> None:
    rng = np.random.default_rng(42)
    p = unstable_ring(0.95, rng.uniform(-1, 1, (4, 2)), rng.uniform(-0.5, 0.5, (4, 2)))
    on = simulate(p, duration=150.0, noise=ZETA2, n_out=751)
    off = simulate(p, duration=150.0, noise=ZETA2, n_out=751, fast_forward=False)
    assert on.fast_forward_from_s is not None and on.fast_forward_from_s > 50.0
    assert on.summary()["converged"] and off.summary()["converged"]
    assert np.abs(on.x - off.x).max() <= 1e-9


@pytest.mark.parametrize(
    ("noise", "rate"),
    [
        (NoiseSpec(mode="uniform", zeta_min=1.0, zeta_max=2.0), None),
        (NoiseSpec(mode="gaussian", zeta_min=1.0, zeta_max=2.0), None),
        (NoiseSpec(mode="constant", constant=2.0, measurement_sigma=1e-6), None),
        (ZETA2, 50.0),
    ],
    ids=["uniform", "gaussian", "measurement", "sampled"],
)
def test_noise_and_sampling_never_fast_forward(noise: NoiseSpec, rate: float | None) -> None:
    # the same run with constant zeta is fast-forwarded from about 69 s
    res = simulate(paper4(), duration=80.0, noise=noise, sampled_rate_hz=rate, n_out=81)
    assert res.fast_forward_from_s is None
    assert res.summary()["fast_forward_from_s"] is None
    assert simulate(paper4(), duration=80.0, noise=ZETA2, n_out=81).fast_forward_from_s


# ----------------------------------------------------------------------------- noise


NOISY = [
    NoiseSpec(mode="uniform", zeta_min=1.0, zeta_max=2.0),
    NoiseSpec(mode="gaussian", zeta_min=1.0, zeta_max=2.0, measurement_sigma=0.01),
]


@pytest.mark.parametrize("self_delay", ["matched", "none"])
@pytest.mark.parametrize("noise", NOISY, ids=["uniform", "gaussian+meas"])
def test_noise_reproducible_and_seeded(noise: NoiseSpec, self_delay: str) -> None:
    p = paper4(self_delay=self_delay)
    a = simulate(p, duration=10.0, noise=noise, runs=3, seed=1, n_out=101)
    b = simulate(p, duration=10.0, noise=noise, runs=3, seed=1, n_out=101)
    c = simulate(p, duration=10.0, noise=noise, runs=3, seed=2, n_out=101)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.zeta, b.zeta)
    assert np.abs(a.x - c.x).max() > 1e-4
    assert np.abs(a.x[0] - a.x[1]).max() > 1e-4  # runs are independent realisations
    assert a.zeta.min() >= 1.0 and a.zeta.max() <= 2.0
    s = a.summary()
    assert s["runs"] == 3
    rs = s["runs_summary"]
    assert set(rs) >= {"converged_fraction", "position_spread", "velocity_spread"}
    assert set(rs["position_spread"]) == {"min", "median", "max"}
    json.dumps(s, allow_nan=False)


def test_gaussian_zeta_statistics() -> None:
    p = paper4()
    res = simulate(p, duration=5.0, noise=NOISY[1], runs=4, n_out=5001)
    z = res.zeta.ravel()
    assert z.mean() == pytest.approx(1.5, abs=0.02)
    assert z.std() == pytest.approx(0.5 / 3, rel=0.1)


def test_constant_zeta_differs_from_none() -> None:
    p = paper4()
    none = simulate(p, duration=5.0, n_out=51)
    two = simulate(p, duration=5.0, noise=ZETA2, n_out=51)
    assert np.all(none.zeta == 1.0) and np.all(two.zeta == 2.0)
    assert np.abs(none.x - two.x).max() > 0.1


def test_measurement_noise_converges_to_its_floor() -> None:
    x0 = np.array([[0.83, 2.20], [0.35, 1.74], [0.67, 0.88], [0.56, 0.48]])
    p = make_problem(ring(4), 0.06, x0, k2=1.4)
    res = simulate(p, duration=40.0, noise=NoiseSpec(measurement_sigma=0.001), runs=2)
    s = res.summary()
    assert 0 < s["position_spread"] < 0.01 * s["initial_position_spread"]
    assert s["converged"]


@pytest.mark.parametrize("self_delay", ["matched", "none"])
def test_sampled_controller(self_delay: str) -> None:
    x0 = np.array([[0.83, 2.20], [0.35, 1.74], [0.67, 0.88], [0.56, 0.48]])
    p = make_problem(ring(4), 0.06, x0, k2=1.4, self_delay=self_delay)
    cont = simulate(p, duration=20.0, n_out=201)
    at50 = simulate(p, duration=20.0, sampled_rate_hz=50.0, n_out=201)
    slow = simulate(p, duration=20.0, sampled_rate_hz=1.0, n_out=201)
    scale = cont.summary()["initial_position_spread"]
    assert np.abs(at50.x - cont.x).max() < 0.05 * scale
    assert np.abs(slow.x - cont.x).max() > 0.3 * scale
    assert at50.summary()["converged"] and at50.summary()["sampled_rate_hz"] == 50.0
    # the step divides the controller period
    assert (0.02 / at50.dt) == pytest.approx(round(0.02 / at50.dt), abs=1e-9)


# ----------------------------------------------------------------------------- API


DESIGN_KEYS = {
    "converged",
    "position_spread",
    "velocity_spread",
    "initial_position_spread",
    "max_abs_state",
    "final",
    "runs",
}


def test_summary_has_design_keys_and_is_json() -> None:
    res = simulate(paper4(), duration=30.0, noise=ZETA2)
    s = res.summary()
    assert set(s) >= DESIGN_KEYS
    assert "runs_summary" not in s
    assert set(s["final"]) == {"r1", "r2", "r3", "r4"}
    assert set(s["final"]["r1"]) == {"pos", "vel"} and len(s["final"]["r1"]["pos"]) == 2
    assert s["final"]["r2"]["pos"] == pytest.approx(list(res.x[0, -1, 1]))
    assert s["initial_position_spread"] == pytest.approx(1.5)
    assert isinstance(s["converged"], bool)
    json.loads(json.dumps(s, allow_nan=False))


def test_output_grid() -> None:
    p = paper4()
    res = simulate(p, duration=30.0, n_out=1501)
    np.testing.assert_allclose(res.t, np.linspace(0.0, 30.0, 1501), atol=1e-12)
    assert res.x.shape == (1, 1501, 4, 2) and res.zeta.shape == (1, 1501)
    res = simulate(p, duration=1.0, output_dt=0.1)
    np.testing.assert_allclose(res.t, np.arange(11) * 0.1, atol=1e-12)
    np.testing.assert_allclose(res.x[0, 0], p.x0)


def test_progress_callback() -> None:
    seen: list[float] = []
    simulate(paper4(), duration=5.0, progress=seen.append)
    assert seen and seen[-1] == 1.0 and seen == sorted(seen)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"duration": 0.0}, "duration"),
        ({"duration": -1.0}, "duration"),
        ({"duration": 1.0, "dt": 0.0}, "dt"),
        ({"duration": 1.0, "dt": 0.02}, "dt"),
        ({"duration": 1.0, "runs": 0}, "runs"),
        ({"duration": 1.0, "sampled_rate_hz": 0.0}, "sampled rate"),
        ({"duration": 1.0, "sampled_rate_hz": -5.0}, "sampled rate"),
        ({"duration": float("nan")}, "duration"),
    ],
)
def test_bad_arguments(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(SimulationError, match=match) as info:
        simulate(paper4(), **kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, FleetError) and "\n" not in str(info.value)


def test_bad_problem_and_noise() -> None:
    ok = paper4()
    with pytest.raises(SimulationError, match="shape"):
        make_problem(ok.adjacency, ok.delays, np.zeros((3, 2)))
    with pytest.raises(SimulationError, match="itself"):
        make_problem(np.eye(2), 0.1, np.zeros((2, 2)))
    with pytest.raises(SimulationError, match="delay"):
        make_problem(ring(3), -0.1, np.zeros((3, 2)))
    with pytest.raises(SimulationError, match="zeta_min"):
        NoiseSpec(mode="uniform", zeta_min=3.0, zeta_max=2.0)
    with pytest.raises(SimulationError, match="sigma"):
        NoiseSpec(measurement_sigma=-1.0)


FLEET_TOML = """
[fleet]
name = "lab"
noise_bound = 2.0
noise_floor = 1.0
self_delay = "matched"

[gains]
k1 = 1.0
k2 = 1.4

[[robots]]
id = "r1"
offset = [0.0, 0.0]
start = [0.83, 2.20]

[[robots]]
id = "r2"
offset = [1.0, 0.0]
start = [0.35, 1.74]
start_vel = [0.1, 0.0]

[[robots]]
id = "r3"
offset = [1.0, 1.0]
start = [0.67, 0.88]

[[links]]
from = "r1"
to = "r2"
weight = 2.0
delay = 0.077

[[links]]
from = "r2"
to = "r3"
delay = 0.063
both_ways = true

[[links]]
from = "r3"
to = "r1"
delay = 0.068
"""


def test_from_config() -> None:
    cfg = parse_config(FLEET_TOML)
    p = SimProblem.from_config(cfg)
    assert p.ids == ("r1", "r2", "r3")
    assert p.adjacency[1, 0] == 2.0 and p.delays[1, 0] == 0.077  # r2 uses r1
    assert p.adjacency[2, 1] == 1.0 and p.adjacency[1, 2] == 1.0  # both ways
    assert p.delays[1, 2] == 0.063 and p.adjacency[0, 2] == 1.0
    assert p.adjacency[0, 1] == 0.0
    assert (p.k1, p.k2, p.self_delay) == (1.0, 1.4, "matched")
    np.testing.assert_array_equal(p.x0[1], [0.35, 1.74])
    np.testing.assert_array_equal(p.v0[1], [0.1, 0.0])
    np.testing.assert_array_equal(p.offsets[2], [1.0, 1.0])
    assert SimProblem.from_config(cfg, self_delay="none").self_delay == "none"
    noise = noise_from_config(cfg, "uniform", 0.07)
    assert (noise.zeta_min, noise.zeta_max, noise.constant) == (1.0, 2.0, 2.0)
    assert noise.measurement_sigma == 0.07
    s = simulate(p, duration=30.0, noise=noise_from_config(cfg, "constant")).summary()
    assert s["converged"]


# ----------------------------------------------------------------------------- plotting


def _is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("runs", [1, 3])
def test_plot_run_writes_png(tmp_path: Path, runs: int) -> None:
    p = paper4()
    res: SimResult = simulate(
        p, duration=10.0, noise=NoiseSpec(mode="uniform"), runs=runs, n_out=201
    )
    out = tmp_path / f"run{runs}.png"
    plot_run(res, out, title="paper Experiment 2")
    assert out.exists() and _is_png(out)


def test_plot_run_two_axes_and_divergence(tmp_path: Path) -> None:
    x0 = np.array([[0.83, 2.20], [0.35, 1.74], [0.67, 0.88], [0.56, 0.48]])
    res = simulate(make_problem(ring(4), 0.3, x0, k2=1.4), duration=300.0, dt=1e-2, noise=ZETA2)
    assert res.summary()["diverged"]
    out = tmp_path / "both.png"
    plot_run(res, str(out))
    assert _is_png(out)
