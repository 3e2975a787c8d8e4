"""The paper's printed formulas and published numbers, recomputed.

Every number of ``docs/paper-reproduction.md`` comes from here
(``python tools/paper_numbers.py`` prints them; ``tests/analysis/test_paper_numbers.py`` pins
them). The exact answers come from :mod:`fleet.analysis.stability`; this module only sets up
the paper's examples and asks the questions the document answers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from fleet.analysis.stability import char_system, lemma2, paper_tau_max
from fleet.analysis.topology import Topology
from fleet.config import load_config

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

# eq. (34) exactly as printed (blank entries are 0): not a Laplacian
EQ34_PRINTED = np.array([[2, -1, 0, 0], [-1, 1, -1, 0], [0, -1, 2, 0], [-1, 0, -1, 1]], dtype=float)


def example(name: str) -> Topology:
    """Topology of ``examples/<name>.toml``."""
    return Topology.from_config(load_config(EXAMPLES / f"{name}.toml"))


def directed_cycle(delays: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)) -> Topology:
    """Only the four links the text of Experiment 2 names: 1->2, 2->3, 3->4, 4->1."""
    n = len(delays)
    a = np.zeros((n, n))
    d = np.zeros((n, n))
    for k, tau in enumerate(delays):
        a[(k + 1) % n, k] = 1.0  # robot k+2 uses robot k+1
        d[(k + 1) % n, k] = tau
    return Topology.from_matrices(a, d)


def rightmost(topo: Topology, k1: float, k2: float, zeta: float) -> complex:
    """Rightmost characteristic root for a constant zeta (matched self-delay)."""
    r = char_system(topo, k1, k2, zeta).rightmost()
    return complex(r.real, r.imag)


def _crossings(f: Callable[[float], float], lo: float, hi: float, count: int) -> list[float]:
    """Every sign change of f on a grid of ``count`` points of [lo, hi], refined."""
    grid = np.linspace(lo, hi, count)
    vals = [f(float(x)) for x in grid]
    out = []
    for k in range(count - 1):
        if (vals[k] < 0.0) != (vals[k + 1] < 0.0):
            out.append(float(brentq(f, float(grid[k]), float(grid[k + 1]))))
    return out


def stable_zeta_interval(
    topo: Topology, k1: float, k2: float, lo: float = 0.02, hi: float = 8.0
) -> list[float]:
    """The constant zetas in [lo, hi] where the stability of these delays changes.

    A digraph is unstable at small zeta (Lemma 2) and every fleet at large zeta, so
    two values ``[zeta_low, zeta_high]`` bound the stable range.
    """
    return _crossings(lambda z: rightmost(topo, k1, k2, z).real, lo, hi, 100)


def zetas_for_tau(
    eigs: ComplexArray, directed: bool, k1: float, k2: float, tau: float
) -> list[float]:
    """The constant zetas at which the printed Theorem 1/2 formula gives ``tau``."""
    return _crossings(lambda z: paper_tau_max(eigs, directed, k1, k2, z) - tau, 0.02, 20.0, 2000)


# ------------------------------------------------------------------ eq. (5), Lemma 2


def eq5_rightmost(laplacian: FloatArray, k1: float, k2: float) -> tuple[float, float]:
    """Rightmost non-zero eigenvalue real part of Psi with u as printed (+) and as
    Psi = I (x) A - L (x) B implies (-): the printed sign is unstable."""
    n = laplacian.shape[0]
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0, 0.0], [k1, k2]])
    out = []
    for sign in (1.0, -1.0):
        psi = np.kron(np.eye(n), a) + sign * np.kron(laplacian, b)
        ev = np.linalg.eigvals(psi)
        # The double root at 0 (consensus) is a Jordan block: round-off of eps moves its
        # two computed roots by about sqrt(eps |psi|), not eps (1.3e-8 with OpenBLAS's
        # Haswell kernels), so that is the scale below which a root is that pair.
        defective = 10.0 * np.sqrt(np.finfo(float).eps * np.linalg.norm(psi, 2))
        ev = ev[np.abs(ev) > defective]
        out.append(float(ev.real.max()))
    return out[0], out[1]


def polynomial_rightmost(lam: complex, k1: float, k2: float, zeta: float = 1.0) -> float:
    """Real part of the rightmost root of s^2 + zeta lam (k2 s + k1) (no delay)."""
    return float(np.roots([1.0, zeta * lam * k2, zeta * lam * k1]).real.max())


def lemma2_boundary(lam: complex, k2: float, zeta: float = 1.0) -> float:
    """The k1 at which s^2 + zeta lam (k2 s + k1) reaches the imaginary axis."""
    return float(brentq(lambda k1: polynomial_rightmost(lam, k1, k2, zeta), 1e-9, 1e3))


# ------------------------------------------------------------------ Theorem 2, several delays


@dataclass(frozen=True)
class Counterexample:
    """Delays all below Theorem 2's tau_max, yet unstable."""

    topology: Topology
    eigenvalues: ComplexArray
    k1: float
    k2: float
    zeta: float
    paper_tau_max: float
    lemma2_ok: bool
    root: complex  # rightmost characteristic root with these delays
    uniform_root: complex  # the same graph with every delay at the largest one


def theorem2_counterexample(fraction: float = 0.99, small: float = 0.0) -> Counterexample:
    """A 4-robot digraph where Theorem 2's several-delay claim fails.

    Robot i uses robot j (a_ij = 1) for (i, j) in r1<-r2, r1<-r4, r2<-r1, r2<-r3,
    r3<-r1, r4<-r2 (L has eigenvalues 0, 2, 2, 2, one Jordan block, so Theorem 2's
    tau_max equals Theorem 1's for lambda = 2). Links into r3 and r4 get ``small``,
    the others ``fraction * tau_max``: every delay is below tau_max, yet the roots
    cross. Found by enumerating 4-robot digraphs with 0 / 0.99 tau_max delays.
    """
    k1 = k2 = 1.0
    zeta = 2.0
    n = 4
    a = np.zeros((n, n))
    for i, j in ((0, 1), (0, 3), (1, 0), (1, 2), (2, 0), (3, 1)):
        a[i, j] = 1.0
    topo0 = Topology.from_matrices(a, 0.0)
    eigs = topo0.eigenvalues()
    tau = paper_tau_max(eigs, True, k1, k2, zeta)
    d = np.where(a > 0, fraction * tau, 0.0)
    d[2, 0] = small
    d[3, 1] = small
    topo = topo0.with_delays(d)
    return Counterexample(
        topology=topo,
        eigenvalues=eigs,
        k1=k1,
        k2=k2,
        zeta=zeta,
        paper_tau_max=tau,
        lemma2_ok=lemma2(eigs, k1, k2, zeta).gains_ok,
        root=rightmost(topo, k1, k2, zeta),
        uniform_root=rightmost(topo0.with_delays(fraction * tau), k1, k2, zeta),
    )


def numerical_range_max_arg(laplacian: FloatArray, samples: int = 3600) -> float:
    """Largest |arg| of the numerical range of L on the complement of the ones vector.

    Theorem 2's proof sets alpha^H L alpha / alpha^H alpha (a point of this range) equal
    to an eigenvalue of L. With several delays alpha is no eigenvector of L, and the
    range reaches angles far beyond every eigenvalue's.
    """
    n = laplacian.shape[0]
    q, _ = np.linalg.qr(np.hstack([np.ones((n, 1)), np.eye(n)[:, : n - 1]]))
    m = q[:, 1:].T @ laplacian @ q[:, 1:]
    best = 0.0
    # boundary of W(M): for each direction, the top eigenvector of the Hermitian part
    for t in np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False):
        h = (np.exp(1j * t) * m + np.exp(-1j * t) * m.conj().T) / 2.0
        _, vecs = np.linalg.eigh(h)
        v = vecs[:, -1]
        z = complex(v.conj() @ m @ v)
        best = max(best, abs(math.atan2(z.imag, z.real)))
    return best


def undirected_random_check(trials: int, seed: int = 1) -> tuple[int, float]:
    """Theorem 1 with several delays on random undirected graphs: every delay drawn
    below its tau_max. Returns (trials, largest rightmost real part found)."""
    rng = np.random.default_rng(seed)
    worst = -math.inf
    done = 0
    while done < trials:
        n = int(rng.integers(3, 7))
        upper = np.triu(rng.random((n, n)) < 0.6, 1) * rng.uniform(0.3, 2.0, (n, n))
        a = upper + upper.T
        topo = Topology.from_matrices(a, 0.0)
        if not topo.is_connected():
            continue
        k1, k2, zeta = float(rng.uniform(0.3, 2)), float(rng.uniform(0.3, 2)), 2.0
        tau = paper_tau_max(topo.eigenvalues(), False, k1, k2, zeta)
        frac = rng.choice([0.0, 0.5, 0.99], size=(n, n))
        frac = np.triu(frac, 1) + np.triu(frac, 1).T
        topo = topo.with_delays(np.where(a > 0, frac * tau, 0.0))
        worst = max(worst, rightmost(topo, k1, k2, zeta).real)
        done += 1
    return done, worst


def printed_eq34() -> tuple[FloatArray, ComplexArray]:
    """Row sums and eigenvalues of eq. (34) as printed."""
    return EQ34_PRINTED.sum(axis=1), np.linalg.eigvals(EQ34_PRINTED).astype(np.complex128)
