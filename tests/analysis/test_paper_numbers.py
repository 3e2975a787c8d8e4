"""The numbers of docs/paper-reproduction.md: each claim about the paper, recomputed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.analysis import paper_check as pc
from fleet.analysis.sim import NoiseSpec, SimProblem, simulate
from fleet.analysis.stability import exact_tau_max, lemma2, paper_tau_max


def test_eq5_printed_sign_is_unstable_and_psi_sign_is_not() -> None:
    printed, psi = pc.eq5_rightmost(pc.example("paper_exp1").laplacian, 1.0, 1.0)
    assert printed == pytest.approx(4.828427, abs=1e-6)  # 2 + 2 sqrt 2
    assert psi <= 1e-9


def test_lemma2_needs_im_squared_and_zeta() -> None:
    lam = 1 + 2j
    l2 = lemma2(np.array([0, lam, lam.conjugate()]), 1.0, 1.0, 1.0)
    assert l2.k0 == pytest.approx(1.25)
    assert l2.k0_paper == pytest.approx(2.5)
    # the Hurwitz boundary found by root-finding is the corrected constant, not the printed
    assert pc.lemma2_boundary(lam, 1.0) == pytest.approx(1.25, rel=1e-9)
    assert pc.polynomial_rightmost(lam, 2.0, 1.0) > 0.3  # allowed by the printed lemma
    # with a coupling gain zeta the bound is zeta k0 k2^2
    assert pc.lemma2_boundary(lam, 1.0, 0.5) == pytest.approx(0.625, rel=1e-9)
    assert lemma2(np.array([0, lam, lam.conjugate()]), 1.0, 1.0, 0.5).k1_limit == (
        pytest.approx(0.625)
    )


def test_exp1_published_tau_max_is_not_reproduced() -> None:
    eig = pc.example("paper_exp1").eigenvalues()
    assert paper_tau_max(eig, False, 1.0, 1.0, 2.0) == pytest.approx(0.179546, abs=1e-6)
    assert paper_tau_max(eig, False, 1.0, 1.0, 1.0) == pytest.approx(0.323705, abs=1e-6)
    assert paper_tau_max(eig, False, 1.0, 1.4, 2.0) == pytest.approx(0.134303, abs=1e-6)
    (z,) = pc.zetas_for_tau(eig, False, 1.0, 1.0, 0.226)
    assert z == pytest.approx(1.5424, abs=1e-4)


def test_exp1_groups_split_only_between_the_two_critical_zetas() -> None:
    (z1,) = pc.stable_zeta_interval(pc.example("paper_exp1"), 1.0, 1.0)
    e1 = pc.example("paper_exp1")
    g2 = e1.with_delays(np.where(e1.delays == 0.21, 0.23, np.where(e1.delays == 0.22, 0.24, 0)))
    (z2,) = pc.stable_zeta_interval(g2, 1.0, 1.0)
    assert z1 == pytest.approx(1.6341, abs=1e-4)
    assert z2 == pytest.approx(1.4749, abs=1e-4)
    assert z2 < 1.5424 < z1  # the zeta that gives the published 0.226
    assert pc.rightmost(e1, 1.0, 1.0, 2.0).real == pytest.approx(0.6431, abs=1e-4)


def test_exp2_reconstruction_gives_k0_10_but_not_tau_0_137() -> None:
    rows, eig34 = pc.printed_eq34()
    assert rows.tolist() == [1.0, -1.0, 1.0, -1.0]  # eq. (34) is not a Laplacian
    assert np.allclose(np.abs(eig34.imag), 0.0)  # and has no complex eigenvalue
    eig = pc.example("paper_exp2").eigenvalues()
    np.testing.assert_allclose(sorted(eig, key=lambda x: (x.real, x.imag)), [0, 2 - 1j, 2 + 1j, 3])
    l2 = lemma2(eig, 1.0, 1.0, 1.0)
    assert l2.k0 == pytest.approx(10.0) and l2.k0_paper == pytest.approx(10.0)
    assert paper_tau_max(eig, True, 1.0, 1.0, 2.0) == pytest.approx(0.194878, abs=1e-6)
    zs = pc.zetas_for_tau(eig, True, 1.0, 1.0, 0.137)
    assert zs == pytest.approx([0.1417, 3.1231], abs=1e-4)


def test_digraph_worst_zeta_is_the_smallest() -> None:
    eig = pc.directed_cycle().eigenvalues()
    assert paper_tau_max(eig, True, 1.0, 1.0, 2.0) == pytest.approx(0.154855, abs=1e-6)
    um = exact_tau_max(eig, 1.0, 1.0, 1.0, 2.0)
    assert um.zeta == 1.0 and um.tau == pytest.approx(0.145993, abs=1e-6)


def test_theorem2_several_delays_counterexample() -> None:
    ce = pc.theorem2_counterexample()
    assert ce.lemma2_ok
    assert ce.paper_tau_max == pytest.approx(0.323705, abs=1e-6)
    delays = ce.topology.delays[ce.topology.adjacency > 0]
    assert delays.max() < ce.paper_tau_max  # every delay under Theorem 2's bound
    assert ce.root.real == pytest.approx(1.0966, abs=1e-4)  # yet unstable
    assert ce.uniform_root.real < 0.0  # while one common delay is fine
    assert pc.theorem2_counterexample(small=0.02).root.real > 1.0
    assert math.degrees(pc.numerical_range_max_arg(ce.topology.laplacian)) == pytest.approx(
        30.0, abs=0.1
    )
    # and the simulation diverges, from a generic start
    topo = ce.topology
    rng = np.random.default_rng(3)
    x0 = np.zeros((4, 2))
    x0[:, 0] = rng.uniform(-1, 1, 4)
    p = SimProblem(
        ids=topo.ids,
        adjacency=topo.adjacency,
        delays=topo.delays,
        k1=1.0,
        k2=1.0,
        x0=x0,
        v0=np.zeros((4, 2)),
        offsets=np.zeros((4, 2)),
        self_delay="matched",
    )
    res = simulate(p, duration=15.0, dt=2e-3, noise=NoiseSpec(mode="constant", constant=2.0))
    spread, _ = res.spreads()
    assert spread[0, -1] > 1e3 * spread[0, 0]
    assert not res.summary()["converged"]


def test_theorem1_several_delays_holds_on_random_undirected_graphs() -> None:
    trials, worst = pc.undirected_random_check(60, seed=5)
    assert trials == 60 and worst < 0.0


def test_physical_delays_sum_and_are_stable() -> None:
    ph = pc.example("paper_physical")
    d = sorted(ph.delays[ph.adjacency > 0])
    assert {round(x, 3) for x in d} == {0.077, 0.063, 0.068, 0.082}
    assert pc.rightmost(ph, 1.0, 1.4, 2.0).real == pytest.approx(-0.7828, abs=1e-4)
