"""The law's velocity damping k3 (``[gains] k3``) in the continuous verdict, the gain
search and the paper's numbers.

The as-built side (the loop model against the continuous one, and against the
production controller run in time) is in tests/analysis/test_loop_model.py, the
simulator against an independent solver in tests/analysis/test_simulate.py, the
controller in tests/control/.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.analyze import analyze
from fleet.analysis.gain_design import suggest_gains
from fleet.analysis.sim import NoiseSpec, SimProblem, simulate
from fleet.analysis.stability import (
    char_system,
    common_velocity_root,
    delay_scale_margin,
    delay_verdict,
    eigen_delay_margin,
    exact_tau_max,
)
from fleet.analysis.topology import Topology
from fleet.config import load_config

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PHYSICAL = EXAMPLES / "paper_physical.toml"
DEFAULT = Path(__file__).resolve().parents[2] / "fleet" / "examples" / "paper_physical.toml"


def test_k3_zero_reproduces_the_papers_verdicts() -> None:
    """examples/paper_physical.toml sets k3 = 0: fleet analyze's numbers are those the
    project gave before the damping existed (measured then, to every printed digit)."""
    cfg = load_config(PHYSICAL)
    assert cfg.gains.k3 == 0.0
    r = analyze(cfg)
    assert r["gains"] == {"k1": 1.0, "k2": 1.4, "k3": 0.0}
    assert r["exact_tau_max"] == pytest.approx(0.15779357983306425, rel=1e-12)
    ideal = r["ideal"]
    assert ideal["rightmost_real"] == pytest.approx(-0.7828404951147762, rel=1e-9)
    assert ideal["delay_scale_margin"] == pytest.approx(2.221919161959804, rel=1e-9)
    built = r["delays"]
    assert built["delay_scale_margin"] == pytest.approx(1.1471531369928025, rel=1e-9)
    # the radius 3e-11 and ln(radius) / T 2e-9 apart with OpenBLAS's Haswell kernels
    # (OPENBLAS_CORETYPE=Haswell, as on CI)
    assert built["spectral_radius"] == pytest.approx(0.9849355244934068, rel=1e-9)
    assert built["rightmost_real"] == pytest.approx(-0.15179097319574789, rel=1e-6)
    assert built["margin_spread"] == pytest.approx([1.1471531369928025, 1.2195121951219512])


def test_the_default_demo_holds_its_place_and_keeps_its_margin() -> None:
    """What ``fleet demo`` runs: the same fleet with the default damping, whose as-built
    margin is at least the paper's law's."""
    cfg = load_config(DEFAULT)
    paper = load_config(PHYSICAL)
    assert cfg.gains.k3 > 0.0
    assert cfg.model_copy(update={"gains": paper.gains}) == paper
    damped = analyze(cfg)
    assert damped["delays"]["stable"] and damped["ideal"]["stable"]
    assert damped["delays"]["delay_scale_margin"] >= 1.1471531369928025
    assert damped["ideal"]["delay_scale_margin"] > 2.221919161959804
    assert damped["exact_tau_max"] > 0.15779357983306425


def _exp2() -> Topology:
    return Topology.from_config(load_config(EXAMPLES / "paper_exp2.toml"))


@pytest.mark.parametrize("k3", [0.3, 2.0])
def test_the_uniform_margin_with_damping_is_the_spectral_one(k3: float) -> None:
    """Experiment 2's digraph (eigenvalues 2 +- j, 3): the closed form of one uniform
    delay (crossing frequency and phase, with the damping's lead atan(k3 / w)) against
    the collocated spectrum followed along the delay scale, two unrelated methods."""
    topo = _exp2()
    eigs = topo.eigenvalues()
    zeta = 1.5
    closed = exact_tau_max(eigs, 1.0, 1.0, zeta, zeta, k3)
    spectral, _, w = delay_scale_margin(topo.with_delays(1.0), 1.0, 1.0, zeta, zeta, k3=k3)
    assert closed.tau == pytest.approx(spectral, rel=1e-7)
    assert closed.frequency == pytest.approx(w, rel=1e-6)
    assert closed.tau > exact_tau_max(eigs, 1.0, 1.0, zeta, zeta).tau  # the lead buys delay
    # over a range of zeta: the sampled-and-polished worst is no worse than a fine grid
    worst = exact_tau_max(eigs, 1.0, 1.0, 1.0, 2.0, k3)
    grid = min(exact_tau_max(eigs, 1.0, 1.0, z, z, k3).tau for z in np.linspace(1, 2, 401))
    assert worst.tau <= grid * (1 + 1e-9)
    assert worst.tau == pytest.approx(grid, rel=1e-5)


def test_a_gain_unstable_at_zero_delay_has_no_margin_with_damping_either() -> None:
    # s^2 + k3 s + lam (k1 + k2 s) with lam = 2 + 2j, k1 = 10, k2 = 0.2: Lemma 2 fails
    # without damping; k3 = 0.05 does not save it, k3 = 5 does
    lam = complex(2.0, 2.0)
    for k3, stable in ((0.0, False), (0.05, False), (5.0, True)):
        roots = np.roots([1.0, k3 + lam * 0.2, lam * 10.0])
        assert (float(roots.real.max()) < 0) == stable
        tau = eigen_delay_margin(lam, 1.0, 10.0, 0.2, k3)
        assert (tau > 0) == stable, (k3, tau)


def _rate(t: np.ndarray, y: np.ndarray, t0: float, t1: float) -> float:
    """The exponential rate (1/s) of |y| over [t0, t1], by a log-linear fit."""
    keep = (t >= t0) & (t <= t1)
    slope, _ = np.polyfit(t[keep], np.log(np.abs(y[keep])), 1)
    return float(slope)


# A leader r1 and its follower r2 (100 ms): real, well separated roots. k3 = 0.1: the
# common velocity (-0.1) is the slowest mode, the disagreement's is -0.364; k3 = 3: the
# disagreement's (-0.173), slowed down by the damping, the common velocity's -3 fast.
@pytest.mark.parametrize(("k3", "slowest"), [(0.1, -0.1), (3.0, -0.17306)])
def test_the_damped_verdict_is_the_simulated_decay(k3: float, slowest: float) -> None:
    """The simulator's disagreement decays at the rightmost root of the reduced system,
    its mean velocity at the verdict's rightmost root, which counts the common
    velocity's -k3 (on a digraph the mean velocity carries every mode)."""
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    d = np.where(a > 0, 0.1, 0.0)
    topo = Topology.from_matrices(a, d)
    k1, k2 = 1.0, 3.0
    verdict = delay_verdict(topo, k1, k2, 1.0, 1.0, k3=k3)
    reduced = char_system(topo, k1, k2, 1.0, k3=k3).rightmost().real
    assert verdict.rightmost_real == max(reduced, -k3) == pytest.approx(slowest, abs=1e-5)
    assert common_velocity_root("matched", k3) == -k3
    assert common_velocity_root("none", k3) is None and common_velocity_root("matched", 0) is None
    problem = SimProblem(("r1", "r2"), a, d, k1, k2, x0=np.array([[0.0, 0.0], [1.0, 0.0]]),
                         v0=np.array([[0.2, 0.0], [0.0, 0.0]]), offsets=np.zeros((2, 2)),
                         k3=k3)
    res = simulate(problem, duration=50.0, dt=1e-3, output_dt=0.01, fast_forward=False)
    x, v = res.x[0, :, :, 0], res.v[0, :, :, 0]
    # late enough that the faster of the two slow modes is gone (e^-5 of it at 20 s)
    assert _rate(res.t, x[:, 1] - x[:, 0], 20.0, 48.0) == pytest.approx(reduced, abs=2e-3)
    assert _rate(res.t, v.mean(axis=1), 20.0, 48.0) == pytest.approx(verdict.rightmost_real,
                                                                      abs=2e-3)


def test_without_damping_the_common_velocity_stays() -> None:
    # the same run at k3 = 0: the disagreement decays, the drift does not (neutral)
    cfg = load_config(PHYSICAL)
    res = simulate(SimProblem.from_config(cfg), duration=26.0, noise=NoiseSpec(mode="none"),
                   output_dt=0.01)
    w = res.v[0, :, :, :].mean(axis=1)
    assert np.linalg.norm(w[-1]) > 5e-3
    np.testing.assert_allclose(w[-1], w[len(w) // 2], rtol=1e-3)


def test_the_gain_search_keeps_the_damping() -> None:
    cfg = load_config(DEFAULT)
    k3 = cfg.gains.k3
    assert cfg.with_gains(0.5, 2.0).gains.k3 == k3
    s = suggest_gains(cfg, plant="ideal", grid=3)
    topo = Topology.from_config(cfg)
    margin, _, _ = delay_scale_margin(topo, 1.0, 1.4, 1.0, 2.0, k3=k3)
    assert s.current.margin == pytest.approx(margin, rel=1e-9)
    assert s.current.margin > delay_scale_margin(topo, 1.0, 1.4, 1.0, 2.0)[0]
    assert s.best is not None
    best, _, _ = delay_scale_margin(topo, s.best.k1, s.best.k2, 1.0, 2.0, k3=k3)
    assert s.best.margin == pytest.approx(best, rel=1e-9)
    assert not math.isclose(s.best.margin, delay_scale_margin(topo, s.best.k1, s.best.k2,
                                                              1.0, 2.0)[0], rel_tol=1e-6)
