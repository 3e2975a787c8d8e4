"""The stability module against closed forms, polynomial roots and its own refinements."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.analysis.stability import (
    char_system,
    crossing_frequency,
    delay_scale_margin,
    delay_verdict,
    eigen_delay_margin,
    exact_tau_max,
    lemma2,
    paper_tau_max,
)
from fleet.analysis.topology import Topology
from fleet.errors import AnalysisError


def ring(n: int, directed: bool) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n):
        a[(i + 1) % n, i] = 1.0  # robot i+1 uses robot i
        if not directed:
            a[i, (i + 1) % n] = 1.0
    return a


def random_digraph(rng: np.random.Generator, n: int, extra: int) -> np.ndarray:
    a = ring(n, directed=True) * rng.uniform(0.5, 2.0, size=(n, n))
    for _ in range(extra):
        i, j = rng.integers(0, n, 2)
        if i != j:
            a[i, j] = rng.uniform(0.5, 2.0)
    return a


def test_crossing_frequency_solves_modulus_equation() -> None:
    for c, k1, k2 in [(8.0, 1.0, 1.0), (2.0, 1.0, 1.4), (0.3, 2.0, 0.5)]:
        w = crossing_frequency(c, k1, k2)
        assert w**4 == pytest.approx(c * c * (k1 * k1 + k2 * k2 * w * w), rel=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_lemma2_bound_matches_polynomial_roots(seed: int) -> None:
    """k1 < zeta k0 k2^2 with k0 = |lam|^2 Re / Im^2 is exactly the Hurwitz condition."""
    rng = np.random.default_rng(seed)
    lam = complex(rng.uniform(0.2, 3.0), rng.uniform(0.2, 3.0))
    eigs = np.array([0.0, lam, lam.conjugate()], dtype=np.complex128)
    k2, zeta = rng.uniform(0.3, 2.0), rng.uniform(0.5, 2.0)
    limit = lemma2(eigs, 1.0, k2, zeta).k1_limit
    assert limit is not None
    for factor, stable in [(0.98, True), (1.02, False)]:
        k1 = factor * limit
        roots = np.roots([1.0, zeta * lam * k2, zeta * lam * k1])
        assert bool(roots.real.max() < 0) is stable
        assert lemma2(eigs, k1, k2, zeta).gains_ok is stable


def test_lemma2_paper_constant_differs_when_imag_is_not_one() -> None:
    lam = 1.0 + 2.0j
    eigs = np.array([0.0, lam, lam.conjugate()], dtype=np.complex128)
    res = lemma2(eigs, 1.0, 1.0, 1.0)
    assert res.k0 == pytest.approx(5.0 * 1.0 / 4.0)
    assert res.k0_paper == pytest.approx(5.0 * 1.0 / 2.0)
    # Between the two bounds the paper says "fine" and the roots say "unstable".
    k1 = 2.0
    assert np.roots([1.0, lam, lam * k1]).real.max() > 0
    assert not lemma2(eigs, k1, 1.0, 1.0).gains_ok


def test_lemma2_none_for_undirected_and_real_spectra() -> None:
    eigs = Topology.from_matrices(ring(4, directed=False), 0.1).eigenvalues()
    res = lemma2(eigs, 1.0, 1.0, 1.0)
    assert res.k0 is None and res.k1_limit is None and res.gains_ok


def test_paper_theorems_equal_exact_uniform_margin_at_constant_zeta() -> None:
    """With lam^2 read as |lam|^2 both theorems are exact for one delay and one zeta."""
    und = Topology.from_matrices(ring(4, directed=False), 0.1)
    eigs = und.eigenvalues()
    assert paper_tau_max(eigs, False, 1.0, 1.0, 2.0) == pytest.approx(
        exact_tau_max(eigs, 1.0, 1.0, 2.0, 2.0).tau, rel=1e-12
    )
    dig = Topology.from_matrices(ring(4, directed=True), 0.1)
    eigs = dig.eigenvalues()
    assert paper_tau_max(eigs, True, 1.0, 1.0, 2.0) == pytest.approx(
        exact_tau_max(eigs, 1.0, 1.0, 2.0, 2.0).tau, rel=1e-12
    )


def test_worst_zeta_is_small_for_some_digraphs() -> None:
    """Near Lemma 2's limit a small coupling gain is the dangerous one."""
    eigs = Topology.from_matrices(ring(4, directed=True), 0.1).eigenvalues()
    m = exact_tau_max(eigs, 1.9, 1.0, 1.0, 2.0)
    assert m.zeta == 1.0
    assert m.tau == pytest.approx(eigen_delay_margin(1 - 1j, 1.0, 1.9, 1.0))
    # Past the limit at zeta = 1 the margin is zero: unstable without any delay.
    assert exact_tau_max(eigs, 2.1, 1.0, 1.0, 2.0).tau == 0.0


@pytest.mark.parametrize(
    ("name", "adjacency", "k1", "k2", "zeta"),
    [
        ("undirected ring", ring(4, directed=False), 1.0, 1.0, 2.0),
        ("undirected ring k2=1.4", ring(4, directed=False), 1.0, 1.4, 1.0),
        ("directed ring", ring(4, directed=True), 1.0, 1.0, 2.0),
        ("directed ring near lemma 2", ring(4, directed=True), 1.9, 1.0, 1.0),
        ("directed ring 7", ring(7, directed=True), 0.5, 1.2, 1.5),
    ],
)
def test_spectral_method_agrees_with_closed_form(
    name: str, adjacency: np.ndarray, k1: float, k2: float, zeta: float
) -> None:
    eigs = Topology.from_matrices(adjacency, 0.0).eigenvalues()
    tau = exact_tau_max(eigs, k1, k2, zeta, zeta).tau
    topo = Topology.from_matrices(adjacency, tau)
    s, _, w = delay_scale_margin(topo, k1, k2, zeta, zeta)
    assert s == pytest.approx(1.0, abs=1e-6), name
    # At the margin the rightmost root sits on the axis at the crossing frequency.
    root = char_system(topo, k1, k2, zeta).rightmost()
    assert abs(root.real) < 1e-6
    assert w == pytest.approx(exact_tau_max(eigs, k1, k2, zeta, zeta).frequency, rel=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_spectral_method_on_random_weighted_digraphs(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    a = random_digraph(rng, 5, extra=3)
    eigs = Topology.from_matrices(a, 0.0).eigenvalues()
    k2 = rng.uniform(0.8, 1.6)
    lim = lemma2(eigs, 1.0, k2, 1.0).k1_limit
    k1 = 0.5 * (lim if lim is not None else 2.0)
    um = exact_tau_max(eigs, k1, k2, 1.0, 2.0)
    s, zeta, _ = delay_scale_margin(Topology.from_matrices(a, um.tau), k1, k2, 1.0, 2.0)
    assert s == pytest.approx(1.0, abs=1e-6)
    assert zeta == pytest.approx(um.zeta, abs=1e-3)


def test_rightmost_root_is_refined_to_a_root() -> None:
    rng = np.random.default_rng(7)
    a = random_digraph(rng, 6, extra=4)
    delays = rng.choice([0.02, 0.05, 0.09], size=(6, 6))
    cs = char_system(Topology.from_matrices(a, delays), 1.0, 1.4, 1.5)
    root = cs.rightmost()
    t = cs.matrix(root.value)
    sv = np.linalg.svd(t, compute_uv=False)
    assert sv[-1] < 1e-10 * sv[0]
    # More collocation nodes change nothing: the estimate was already resolved.
    assert cs.rightmost(nodes=40).real == pytest.approx(root.real, abs=1e-10)


def test_matched_and_none_models_differ_and_none_keeps_translation_root() -> None:
    topo = Topology.from_matrices(ring(4, directed=True), 0.1)
    m = char_system(topo, 1.0, 1.4, 1.0, "matched")
    n = char_system(topo, 1.0, 1.4, 1.0, "none")
    assert m.m == 3 and n.m == 4
    raw = n.generator_roots()
    assert np.min(np.abs(raw)) < 1e-8  # the translation mode x = c 1
    assert n.rightmost().real < 0  # ... which is not reported as marginal stability
    assert abs(n.rightmost().real - m.rightmost().real) > 1e-3


def test_heterogeneous_verdict_both_sides_and_scale_margin() -> None:
    rng = np.random.default_rng(3)
    delays = rng.uniform(0.05, 0.15, size=(4, 4))
    a = ring(4, directed=False)
    topo = Topology.from_matrices(a, delays)
    v = delay_verdict(topo, 1.0, 1.0, 1.0, 2.0)
    s = v.delay_scale_margin
    assert 0 < s < math.inf
    below = delay_verdict(topo.with_delays(topo.delays * s * 0.99), 1.0, 1.0, 1.0, 2.0)
    above = delay_verdict(topo.with_delays(topo.delays * s * 1.01), 1.0, 1.0, 1.0, 2.0)
    assert below.stable and not above.stable
    assert v.stable == (s > 1.0)
    # Undirected: Theorem 1's argument holds for several delays (beta_d >= 0), so
    # every delay below the uniform margin is safe; the max delay bounds the margin.
    um = exact_tau_max(topo.eigenvalues(), 1.0, 1.0, 1.0, 2.0).tau
    assert s * float(topo.delays[a > 0].max()) >= um * (1 - 1e-9)


def test_no_spanning_tree_is_an_analysis_error() -> None:
    a = np.zeros((4, 4))
    a[1, 0] = a[0, 1] = a[3, 2] = a[2, 3] = 1.0
    topo = Topology.from_matrices(a, 0.1)
    assert not topo.has_spanning_tree()
    with pytest.raises(AnalysisError, match="spanning tree"):
        delay_verdict(topo, 1.0, 1.0, 1.0, 2.0)


def test_unstable_at_zero_delay_gives_zero_margin() -> None:
    topo = Topology.from_matrices(ring(4, directed=True), 0.05)
    s, _, _ = delay_scale_margin(topo, 2.5, 1.0, 1.0, 2.0)  # k1 > zeta k0 k2^2 at zeta=1
    assert s == 0.0
    assert not delay_verdict(topo, 2.5, 1.0, 1.0, 2.0).stable


def test_uniform_delay_never_restabilises_past_the_margin() -> None:
    """All crossings are destabilising: past the margin every larger delay is unstable."""
    for adjacency, k1, k2, zeta in [
        (ring(4, directed=True), 1.0, 1.0, 1.0),
        (ring(5, directed=True), 0.7, 1.3, 2.0),
        (ring(4, directed=False), 1.0, 1.4, 2.0),
    ]:
        eigs = Topology.from_matrices(adjacency, 0.0).eigenvalues()
        tau = exact_tau_max(eigs, k1, k2, zeta, zeta).tau
        for factor in (0.5, 0.95):
            topo = Topology.from_matrices(adjacency, factor * tau)
            assert char_system(topo, k1, k2, zeta).rightmost().real < 0
        for factor in (1.05, 1.5, 2.0, 3.0, 5.0):
            topo = Topology.from_matrices(adjacency, factor * tau)
            assert char_system(topo, k1, k2, zeta).rightmost().real > 0


def test_newton_gives_up_far_left_without_overflow() -> None:
    """A start far in the left half-plane (a spurious generator eigenvalue) made
    exp(-s tau) overflow, with a RuntimeWarning in one CI run; it is given up instead,
    and a start near the rightmost root still converges to it."""
    a = ring(4, directed=False)
    cs = char_system(Topology.from_matrices(a, np.where(a > 0, 0.5, 0.0)), 1.0, 1.4, 1.0)
    with np.errstate(over="raise", invalid="raise"):
        s, converged = cs.newton(complex(-3000.0, 50.0))
        assert not converged and s.real < -1000
        right = cs.rightmost().value
        root, ok = cs.newton(right + complex(1e-3, 1e-3))
    assert ok and abs(root - right) < 1e-8
