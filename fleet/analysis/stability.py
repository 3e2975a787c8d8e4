"""Stability of the delayed consensus (paper eq. 14): the paper's bounds and exact ones.

Per axis the fleet is ``x_i' = v_i``, ``v_i' = u_i`` with (DESIGN.md, the sign of
``Psi = I(x)A - L(x)B``; the paper's eq. 5 prints the opposite, destabilising sign)::

    matched:  u_i = -zeta sum_j a_ij [k1 (x_i - x_j) + k2 (v_i - v_j)](t - tau_ij) - k3 v_i(t)
    none:     u_i = -zeta sum_j a_ij [k1 (x_i(t) - x_j(t - tau_ij)) + k2 (...)] - k3 v_i(t)

(``k3``: the absolute velocity damping of :mod:`fleet.control.controller`, own state,
undelayed, not scaled by zeta; 0 is the paper's law). Both have the characteristic matrix

    T(s) = (s^2 + k3 s) I + (k1 + k2 s) (G0 + sum_d G_d exp(-s tau_d))

on the disagreement space: ``matched`` (reduced by the consensus direction, see
``char_system``): ``G_d = zeta Q^T L_d Q``; ``none``: ``G0 = zeta D``, ``G_d = -zeta A_d``
(the translation ``x = c 1`` stays a root at s = 0 and is excluded).

What is neutral. The translation of positions always is (consensus does not fix the
formation's place). With ``k3 = 0`` a common velocity is too (``matched``: a double
root at 0, the consensus direction). With ``k3 > 0`` it is not: the full ``matched``
system is block triangular over ``1`` and ``1-perp``, so its roots are those of the
reduced ``T`` and those of ``s^2 + k3 s``; the root ``-k3`` (the common velocity's
decay) is a root of the fleet like any other, and the verdicts count it
(:func:`delay_verdict`); only the translation's 0 is set aside.

What the paper gets right and wrong is in docs/paper-reproduction.md. In short:

* Uniform delay, constant zeta: T splits per Laplacian eigenvalue into
  ``s^2 + zeta lam (k1 + k2 s) e^{-s tau}``. Its only crossing frequency solves
  ``w^4 = zeta^2 |lam|^2 (k1^2 + k2^2 w^2)`` (the paper's w_max with lam^2 read as
  |lam|^2), every crossing is destabilising, so the exact margin of one eigenvalue is
  ``(atan(k2 w / k1) - |arg lam|) / w``, or 0 when that is not positive (unstable at
  zero delay). Over an interval of zeta the margin is quasi-concave in w, so the
  worst zeta is an end point. With ``k3 > 0``: ``s^2 + k3 s + zeta lam (k1 + k2 s)
  e^{-s tau}``, crossing at ``w^2 (w^2 + k3^2) = zeta^2 |lam|^2 (k1^2 + k2^2 w^2)``
  (still one frequency, still destabilising), margin ``(atan(k2 w / k1) + atan(k3 / w)
  - |arg lam|) / w`` (the damping's phase lead); zero-delay stability is checked on the
  quadratic itself and the zeta interval is sampled (:func:`exact_tau_max`).
* Lemma 2's constant is ``k0 = min |lam|^2 Re(lam) / Im(lam)^2`` and the bound is
  ``k1 < zeta k0 k2^2``: the paper prints Im(lam) unsquared and drops zeta.
* Several different delays on a digraph are *not* covered by Theorem 2; here they
  are answered exactly (up to discretisation) by the spectrum of the DDE: a
  Chebyshev collocation of its infinitesimal generator (Breda, Maset, Vermiglio)
  gives every root in the region of interest, and Newton on ``det T(s)`` refines
  the rightmost ones to machine precision.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from fleet.analysis.topology import ComplexArray, FloatArray, Topology
from fleet.errors import AnalysisError

SelfDelay = Literal["matched", "none"]

# An eigenvalue counts as complex when its imaginary part exceeds this share of the
# largest modulus: below it Lemma 2's bound is astronomically large anyway.
COMPLEX_TOL = 1e-9


# --------------------------------------------------------------------------- uniform


def crossing_frequency(gain_modulus: float, k1: float, k2: float, k3: float = 0.0) -> float:
    """The w > 0 with ``w^2 (w^2 + k3^2) = c^2 (k1^2 + k2^2 w^2)`` where ``c = zeta |lam|``."""
    c = gain_modulus
    b = c * c * k2 * k2 - k3 * k3
    return math.sqrt((b + math.sqrt(b * b + 4.0 * c * c * k1 * k1)) / 2.0)


def eigen_delay_margin(lam: complex, zeta: float, k1: float, k2: float,
                       k3: float = 0.0) -> float:
    """Exact largest uniform delay keeping ``s^2 + k3 s + zeta lam (k1 + k2 s) e^{-s tau}``
    stable.

    0 when the root set is not in the open left half-plane already at zero delay
    (Lemma 2 violated, or Re lam <= 0).
    """
    if lam.real <= 0.0:
        return 0.0
    w = crossing_frequency(zeta * abs(lam), k1, k2, k3)
    arg = abs(math.atan2(lam.imag, lam.real))
    phase = math.atan2(k2 * w, k1) - arg
    if k3 == 0.0:
        return max(0.0, phase / w)
    # With the damping's phase lead the phase may pass pi/2, so "positive phase" no
    # longer says "stable at zero delay": ask the quadratic, then take the first
    # crossing of either sign of arg lam.
    lead = math.atan2(k3, w)
    c = zeta * lam
    if float(np.roots([1.0, k3 + c * k2, c * k1]).real.max()) >= 0.0:
        return 0.0
    first = min((phase + lead) % (2.0 * math.pi), (phase + lead + 2.0 * arg) % (2.0 * math.pi))
    return first / w


def nonzero_eigenvalues(eigs: ComplexArray) -> ComplexArray:
    """Drop the one eigenvalue 0 that every Laplacian has (the consensus direction)."""
    if eigs.size == 0:
        return eigs
    k = int(np.argmin(np.abs(eigs)))
    return np.asarray(np.delete(eigs, k), dtype=np.complex128)


def _is_complex(lam: complex, scale: float) -> bool:
    return abs(lam.imag) > COMPLEX_TOL * scale


@dataclass(frozen=True)
class Lemma2:
    """Lemma 2 (digraphs): ``k1 < zeta k0 k2^2`` for every zeta considered."""

    k0: float | None  # correct constant, None if no eigenvalue is complex
    k0_paper: float | None  # as printed: |lam|^2 Re / |Im| (unsquared Im)
    k1_limit: float | None  # zeta_min k0 k2^2: the bound on k1 for the whole zeta range
    k1_limit_paper: float | None  # the paper's k0_paper k2^2 (no zeta)
    gains_ok: bool


def lemma2(eigs: ComplexArray, k1: float, k2: float, zeta_min: float) -> Lemma2:
    lam = nonzero_eigenvalues(eigs)
    if lam.size == 0:
        return Lemma2(None, None, None, None, k1 > 0 and k2 > 0)
    scale = max(1.0, float(np.abs(lam).max()))
    if np.any(lam.real <= 0.0):
        return Lemma2(None, None, None, None, False)
    cplx = [complex(x) for x in lam if _is_complex(complex(x), scale)]
    if not cplx:
        return Lemma2(None, None, None, None, k1 > 0 and k2 > 0)
    k0 = min(abs(x) ** 2 * x.real / x.imag**2 for x in cplx)
    k0_paper = min(abs(x) ** 2 * x.real / abs(x.imag) for x in cplx)
    k1_limit = zeta_min * k0 * k2 * k2
    return Lemma2(
        k0=k0,
        k0_paper=k0_paper,
        k1_limit=k1_limit,
        k1_limit_paper=k0_paper * k2 * k2,
        gains_ok=bool(0.0 < k1 < k1_limit and k2 > 0.0),
    )


def paper_tau_max(eigs: ComplexArray, directed: bool, k1: float, k2: float, zeta: float) -> float:
    """Theorem 1 (undirected, eq. 15) or Theorem 2 (directed, eq. 26) as printed.

    lam^2 is read as |lam|^2 and arg z in (-pi/2, pi/2); the minimum of Theorem 2 runs
    over every non-zero eigenvalue, so a conjugate pair contributes ``-|arg lam|``.
    The value may be negative (the formula does not notice instability at zero delay).
    """
    lam = nonzero_eigenvalues(eigs)
    if lam.size == 0:
        return math.inf
    if not directed:
        lam_max = float(np.max(lam.real))
        w = crossing_frequency(zeta * lam_max, k1, k2)
        return math.atan(k2 * w / k1) / w
    best = math.inf
    for x in lam:
        w = crossing_frequency(zeta * abs(complex(x)), k1, k2)
        arg = math.atan(x.imag / x.real) if x.real != 0 else math.copysign(math.pi / 2, x.imag)
        best = min(best, (math.atan(k2 * w / k1) - arg) / w)
    return best


@dataclass(frozen=True)
class UniformMargin:
    """Exact margin if every link had the same delay, worst over the zeta range."""

    tau: float
    zeta: float  # the zeta at which it is attained
    eigenvalue: complex  # the critical Laplacian eigenvalue
    frequency: float  # crossing frequency w (rad/s) of the critical mode


# zetas sampled for the uniform margin with k3 > 0, before the golden-section polish
_K3_ZETA_SAMPLES = 33


def exact_tau_max(
    eigs: ComplexArray, k1: float, k2: float, zeta_min: float, zeta_max: float,
    k3: float = 0.0,
) -> UniformMargin:
    lam = nonzero_eigenvalues(eigs)
    if lam.size == 0:
        return UniformMargin(math.inf, zeta_max, 0j, 0.0)

    def at(zeta: float) -> UniformMargin:
        out: UniformMargin | None = None
        for x in lam:
            lam_c = complex(x)
            tau = eigen_delay_margin(lam_c, zeta, k1, k2, k3)
            if out is None or tau < out.tau:
                w = crossing_frequency(zeta * abs(lam_c), k1, k2, k3)
                out = UniformMargin(tau, zeta, lam_c, w)
        assert out is not None
        return out

    # tau(w) = (atan(a w) - phi) / w is quasi-concave in w and w grows with zeta, so
    # the worst zeta of a closed interval is one of its two ends. The damping's
    # atan(k3 / w) falls with w and that argument no longer holds: sample, then polish.
    if k3 == 0.0:
        zetas = list({zeta_min, zeta_max})
    else:
        zetas = [float(z) for z in np.linspace(zeta_min, zeta_max, _K3_ZETA_SAMPLES)]
    found = [at(z) for z in zetas]
    k = min(range(len(found)), key=lambda i: found[i].tau)
    best = found[k]
    if k3 != 0.0 and 0 < k < len(zetas) - 1:
        z = _golden_min(lambda zz: at(zz).tau, zetas[k - 1], zetas[k + 1], iters=40)
        polished = at(z)
        if polished.tau < best.tau:
            best = polished
    return best


# ---------------------------------------------------------------------- several delays


_EXP_LIMIT = 700.0  # exp(x) overflows a double from x ~ 709.8


@dataclass(frozen=True)
class CharSystem:
    """``T(s) = (s^2 + k3 s) I + (k1 + k2 s)(G0 + sum_d G_d e^{-s tau_d})`` of size m."""

    k1: float
    k2: float
    g0: FloatArray
    taus: tuple[float, ...]
    gs: tuple[FloatArray, ...]
    # Roots that are there by construction and say nothing about stability
    # (the translation mode of the "none" model at s = 0).
    structural_zeros: int = 0
    k3: float = 0.0  # the absolute velocity damping (own velocity, undelayed)

    @property
    def m(self) -> int:
        return int(self.g0.shape[0])

    def k_of(self, s: complex) -> NDArray[np.complex128]:
        k = self.g0.astype(np.complex128)
        for tau, g in zip(self.taus, self.gs, strict=True):
            k = k + g * np.exp(-s * tau)
        return k

    def matrix(self, s: complex) -> NDArray[np.complex128]:
        return (s * s + self.k3 * s) * np.eye(self.m) + (self.k1 + self.k2 * s) * self.k_of(s)

    def derivative(self, s: complex) -> NDArray[np.complex128]:
        dk = np.zeros((self.m, self.m), dtype=np.complex128)
        for tau, g in zip(self.taus, self.gs, strict=True):
            dk = dk - tau * g * np.exp(-s * tau)
        return np.asarray(
            (2.0 * s + self.k3) * np.eye(self.m) + self.k2 * self.k_of(s)
            + (self.k1 + self.k2 * s) * dk,
            dtype=np.complex128,
        )

    def root_radius(self) -> float:
        """Every root with Re s >= 0 has ``|s| <= radius`` (from ``|s|^2 <= S |k1 + k2 s|``).

        ``S = || |G0| + sum |G_d| ||_2`` (entrywise moduli) bounds ``||K(s)||_2`` on the
        closed right half-plane, where every ``|exp(-s tau)| <= 1``; there too
        ``|s^2 + k3 s| >= |s|^2`` (k3 >= 0), so the damping changes nothing.
        """
        big_s = float(np.linalg.norm(np.abs(self.g0) + sum(np.abs(g) for g in self.gs), 2))
        b = big_s * self.k2
        return (b + math.sqrt(b * b + 4.0 * big_s * self.k1)) / 2.0

    def newton(self, s0: complex, max_iter: int = 60) -> tuple[complex, bool]:
        """Newton on det T: ``s -= 1 / tr(T^{-1} T')``. Returns (root, converged)."""
        s = complex(s0)
        tau_max = max(self.taus, default=0.0)
        for _ in range(max_iter):
            # Far in the left half-plane exp(-s tau) overflows (a spurious generator
            # eigenvalue is a start there): such a point is no root that decides
            # stability, so give it up rather than compute with inf.
            if -s.real * tau_max > _EXP_LIMIT:
                return s, False
            t = self.matrix(s)
            try:
                x = np.linalg.solve(t, self.derivative(s))
            except np.linalg.LinAlgError:
                return s, True  # exactly singular: s is a root
            tr = complex(np.trace(x))
            if tr == 0 or not np.isfinite(tr):
                return s, bool(np.isfinite(tr))
            step = 1.0 / tr
            s -= step
            if abs(step) <= 1e-13 * max(1.0, abs(s)):
                return s, True
        return s, False

    def zero_delay_roots(self) -> ComplexArray:
        k = self.g0 + sum(self.gs, np.zeros_like(self.g0))
        m = self.m
        top = np.hstack([np.zeros((m, m)), np.eye(m)])
        bottom = np.hstack([-self.k1 * k, -self.k2 * k - self.k3 * np.eye(m)])
        return np.asarray(np.linalg.eigvals(np.vstack([top, bottom])), dtype=np.complex128)

    def generator_roots(self, nodes: int | None = None) -> ComplexArray:
        """Eigenvalues of a Chebyshev collocation of the DDE's infinitesimal generator.

        The state is ``z = (e, e')`` now plus the history of ``y = k1 e + k2 e'`` (the
        only delayed quantity) on ``nodes`` Chebyshev points of ``[-tau_max, 0]``; so
        the matrix is ``(nodes + 2) m`` square rather than ``2 m (nodes + 1)``.
        """
        m = self.m
        if not self.taus or max(self.taus) == 0.0:
            return self.zero_delay_roots()
        tau_max = max(self.taus)
        if nodes is None:
            nodes = self.default_nodes()
        n = nodes
        x, dx = _cheb(n)
        theta = tau_max * (x - 1.0) / 2.0
        d_theta = dx * (2.0 / tau_max)
        h = np.zeros((n + 1, m, m))
        zero_delay = self.g0.copy()
        for tau, g in zip(self.taus, self.gs, strict=True):
            if tau == 0.0:
                zero_delay = zero_delay + g
                continue
            h += _lagrange_row(x, theta, -tau)[:, None, None] * g[None, :, :]
        size = 2 * m + n * m
        big = np.zeros((size, size))
        eye = np.eye(m)
        c = np.hstack([self.k1 * eye, self.k2 * eye])  # y = C z
        big[:m, m : 2 * m] = eye
        big[m : 2 * m, : 2 * m] = -(zero_delay + h[0]) @ c
        if self.k3:
            big[m : 2 * m, m : 2 * m] -= self.k3 * eye  # the own velocity, undelayed
        for j in range(1, n + 1):
            big[m : 2 * m, 2 * m + (j - 1) * m : 2 * m + j * m] = -h[j]
        for k in range(1, n + 1):
            r = slice(2 * m + (k - 1) * m, 2 * m + k * m)
            big[r, : 2 * m] = d_theta[k, 0] * c
            for j in range(1, n + 1):
                if d_theta[k, j] != 0.0:
                    big[r, 2 * m + (j - 1) * m : 2 * m + j * m] = d_theta[k, j] * eye
        # One BLAS thread: the nonsymmetric eigensolver gains little from two cores
        # and loses badly (3x measured) when the other core is busy, e.g. a fleet.
        with _blas().limit(limits=1, user_api="blas"):
            roots = np.linalg.eigvals(big)
        return np.asarray(roots, dtype=np.complex128)

    def default_nodes(self, tau_max: float | None = None) -> int:
        tau = max(self.taus) if tau_max is None else tau_max
        # Chebyshev interpolation of exp(s theta) on [-tau, 0] for |s| <= radius:
        # about radius * tau / 2 + a safety of 10 nodes gives ~1e-8 before Newton.
        return int(min(80, max(10, math.ceil(0.75 * self.root_radius() * tau) + 10)))

    def leading_roots(self, nodes: int | None = None, count: int = 8) -> list[complex]:
        """The ``count`` rightmost roots with Im >= 0, Newton-refined, rightmost first.

        Structural zeros are excluded. A refined root is kept only if Newton converged
        near its collocation estimate; otherwise the estimate itself is kept.
        """
        roots = _drop_structural(self.generator_roots(nodes), self.structural_zeros)
        scale = max(1.0, float(np.abs(roots).max(initial=1.0)))
        roots = roots[roots.imag >= -1e-9 * scale]
        order = np.argsort(-roots.real)
        out: list[complex] = []
        for s0 in roots[order[:count]]:
            s, ok = self.newton(complex(s0))
            if not ok or abs(s - s0) > 0.05 * max(1.0, abs(s0)) or self._is_structural(s):
                s = complex(s0)
            out.append(complex(s.real, abs(s.imag)))
        out.sort(key=lambda r: -r.real)
        return out

    def rightmost(self, nodes: int | None = None) -> Root:
        """The rightmost root, refined by Newton (structural zeros excluded)."""
        roots = self.leading_roots(nodes, count=8)
        if not roots:
            return Root(-math.inf, 0.0)
        return Root(roots[0].real, roots[0].imag)

    def _is_structural(self, s: complex) -> bool:
        return self.structural_zeros > 0 and abs(s) < 1e-7


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


def one_blas_thread() -> contextlib.AbstractContextManager[object]:
    """BLAS on one thread: the nonsymmetric eigensolver gains little from two cores and
    loses badly (3x measured, 7x under load) when the other core is busy."""
    return _blas().limit(limits=1, user_api="blas")  # type: ignore[no-any-return]


@dataclass(frozen=True)
class Root:
    real: float
    imag: float

    @property
    def value(self) -> complex:
        return complex(self.real, self.imag)


def _drop_structural(roots: ComplexArray, count: int) -> ComplexArray:
    out = roots
    for _ in range(count):
        if out.size:
            out = np.delete(out, int(np.argmin(np.abs(out))))
    return np.asarray(out, dtype=np.complex128)


def _cheb(n: int) -> tuple[FloatArray, FloatArray]:
    """Chebyshev extreme points ``cos(k pi / n)`` (1 first) and differentiation matrix."""
    k = np.arange(n + 1)
    x = np.cos(np.pi * k / n)
    c = np.where((k == 0) | (k == n), 2.0, 1.0) * (-1.0) ** k
    dxm = x[:, None] - x[None, :]
    d = np.outer(c, 1.0 / c) / (dxm + np.eye(n + 1))
    d = d - np.diag(d.sum(axis=1))
    return x, d


def _lagrange_row(x: FloatArray, theta: FloatArray, at: float) -> FloatArray:
    """Values at ``at`` of the Lagrange basis on the Chebyshev points (barycentric)."""
    n = x.size - 1
    hit = np.isclose(theta, at, rtol=0.0, atol=1e-14 * max(1.0, abs(at)))
    if hit.any():
        return np.asarray(hit.astype(float) / hit.sum(), dtype=float)
    w = (-1.0) ** np.arange(n + 1)
    w[0] *= 0.5
    w[-1] *= 0.5
    t = w / (at - theta)
    return np.asarray(t / t.sum(), dtype=float)


def _orthonormal_complement_of_ones(n: int) -> FloatArray:
    """Q (n x n-1) with orthonormal columns spanning 1-perp."""
    ones = np.ones((n, 1)) / math.sqrt(n)
    q, _ = np.linalg.qr(np.hstack([ones, np.eye(n)[:, : n - 1]]))
    return np.asarray(q[:, 1:n], dtype=float)


def char_system(
    topo: Topology,
    k1: float,
    k2: float,
    zeta: float,
    self_delay: SelfDelay = "matched",
    scale: float = 1.0,
    k3: float = 0.0,
) -> CharSystem:
    """The characteristic matrix of the disagreement dynamics for these delays (with
    ``k3 > 0``, ``matched``: the common velocity's root ``-k3`` is not in it, see the
    module doc and :func:`common_velocity_root`)."""
    classes = topo.delay_classes(scale)
    n = topo.n
    if self_delay == "matched":
        # Every L_d has zero row sums, so 1-perp coordinates e = Q^T x close up:
        # Q^T L_d x = (Q^T L_d Q) e. The consensus roots (double zero) are gone.
        q = _orthonormal_complement_of_ones(n)
        g0 = np.zeros((n - 1, n - 1))
        taus: list[float] = []
        gs: list[FloatArray] = []
        for c in classes:
            g = zeta * (q.T @ c.laplacian @ q)
            if c.delay == 0.0:
                g0 = g0 + g
            else:
                taus.append(c.delay)
                gs.append(g)
        return CharSystem(k1, k2, g0, tuple(taus), tuple(gs), k3=k3)
    if self_delay == "none":
        g0 = zeta * np.diag(topo.in_degrees)
        taus = []
        gs = []
        for c in classes:
            if c.delay == 0.0:
                g0 = g0 - zeta * c.adjacency
            else:
                taus.append(c.delay)
                gs.append(-zeta * c.adjacency)
        return CharSystem(k1, k2, g0, tuple(taus), tuple(gs), structural_zeros=1, k3=k3)
    raise AnalysisError(f"self_delay must be 'matched' or 'none', not {self_delay!r}")


def common_velocity_root(self_delay: SelfDelay, k3: float) -> float | None:
    """The root the reduced ``matched`` system leaves out and that is not neutral: the
    common velocity's decay ``-k3`` (module doc). None when there is none to add: k3 = 0
    (a common velocity is neutral, like the translation), or ``none``, whose
    characteristic matrix is the whole fleet's and has that mode in it already."""
    if self_delay == "matched" and k3 > 0.0:
        return -k3
    return None


@dataclass(frozen=True)
class DelayVerdict:
    """Verdict for the configured per-link delays over the whole zeta range."""

    stable: bool
    rightmost_real: float  # worst (largest) over zeta
    rightmost_imag: float
    zeta: float  # where the worst rightmost root sits
    delay_scale_margin: float  # first s > 0 along delays * s that loses stability
    margin_zeta: float
    margin_frequency: float  # crossing frequency (rad/s) at the margin
    self_delay: SelfDelay
    samples: tuple[tuple[float, float], ...] = field(default=())  # (zeta, rightmost_real)


def _zeta_samples(zeta_min: float, zeta_max: float, count: int) -> list[float]:
    if zeta_max - zeta_min <= 1e-12 * zeta_max:
        return [zeta_max]
    return [float(z) for z in np.linspace(zeta_min, zeta_max, count)]


def _golden_min(f: Callable[[float], float], lo: float, hi: float, iters: int = 30) -> float:
    """Minimiser of a unimodal f on [lo, hi] (golden section)."""
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iters):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return c if fc < fd else d


# The ray search stops here: a fleet whose delays may grow 16-fold has margin to
# spare, and resolving roots at larger delays needs collocations too large to be cheap
# for big fleets. A margin at the cap is a lower bound, reported as such.
SCALE_CAP = 16.0

SystemAt = Callable[[float], CharSystem]


class _Ray:
    """The system along the ray ``delays * s`` for one zeta, with Newton continuation."""

    def __init__(
        self,
        topo: Topology,
        k1: float,
        k2: float,
        zeta: float,
        mode: SelfDelay,
        cache: dict[tuple[float, float], list[complex]] | None = None,
        k3: float = 0.0,
    ):
        self.topo, self.k1, self.k2, self.zeta, self.mode = topo, k1, k2, zeta, mode
        self.k3 = k3
        self.spectra = 0  # full collocation spectra computed (the expensive step)
        # Leading roots by (zeta, scale), shared with the verdict at scale 1.
        self.cache = cache if cache is not None else {}
        self.base = char_system(topo, k1, k2, zeta, mode, k3=k3)

    def system(self, s: float) -> CharSystem:
        b = self.base
        return replace(b, taus=tuple(t * s for t in b.taus))

    def leading(self, s: float) -> list[complex]:
        key = (self.zeta, s)
        if key not in self.cache:
            self.spectra += 1
            self.cache[key] = self.system(s).leading_roots()
        return self.cache[key]

    def follow(
        self, roots: list[complex], s_from: float, s_to: float, upward_crossing: bool
    ) -> list[tuple[float, complex]] | None:
        """Continue all roots together from s_from towards s_to.

        Stops at the first step where some root changes side of the imaginary axis
        in the direction asked (``upward_crossing``: to Re >= 0 going up; otherwise,
        going down, the crossings of every root are collected until all are left).
        Returns the crossings found as (s, root), or None if continuation was lost.
        """
        s = s_from
        cur = list(roots)
        prev: list[complex] | None = None
        prev_s = s
        h = 0.05  # relative step in s
        sign = 1.0 if s_to > s_from else -1.0
        crossings: list[tuple[float, complex]] = []
        alive = [True] * len(cur)
        while (s_to - s) * sign > 1e-12 * max(1.0, abs(s_to)) and any(alive):
            s_next = s * (1.0 + sign * h)
            if (s_to - s_next) * sign < 0:
                s_next = s_to
            system = self.system(s_next)
            nxt: list[complex] = []
            failed: list[int] = []
            for k, r in enumerate(cur):
                guess = r
                if prev is not None and s != prev_s:
                    guess = r + (r - prev[k]) * (s_next - s) / (s - prev_s)
                if not alive[k]:
                    nxt.append(r)
                    continue
                r_next, ok = system.newton(guess, max_iter=25)
                if not ok or abs(r_next - guess) > 0.05 * (1.0 + abs(r)):
                    failed.append(k)
                nxt.append(r_next)
            if failed:
                h *= 0.5
                if h < 1e-4:
                    # A branch that cannot be followed (fast, far-left roots) is
                    # dropped; the full-spectrum check at the crossing covers it.
                    for k in failed:
                        alive[k] = False
                    if not any(alive):
                        return None
                    h = 0.05
                continue
            for k in range(len(cur)):
                if not alive[k]:
                    continue
                before, after = cur[k].real >= 0.0, nxt[k].real >= 0.0
                if upward_crossing and after and not before:
                    crossings.append(self.crossing((s, cur[k]), (s_next, nxt[k])))
                elif not upward_crossing and before and not after:
                    crossings.append(self.crossing((s_next, nxt[k]), (s, cur[k])))
                    alive[k] = False
            if upward_crossing and crossings:
                return crossings
            prev, prev_s = cur, s
            cur, s = nxt, s_next
            h = min(h * 1.5, 0.25)
        return crossings

    def crossing(self, a: tuple[float, complex], b: tuple[float, complex]) -> tuple[float, complex]:
        """Scale between a and b where the branch has Re = 0 (regula falsi with tracking)."""
        (sa, ra), (sb, rb) = a, b
        for _ in range(80):
            fa, fb = ra.real, rb.real
            m = sb - fb * (sb - sa) / (fb - fa) if fb != fa else 0.5 * (sa + sb)
            lo, hi = min(sa, sb), max(sa, sb)
            if not (lo < m < hi):
                m = 0.5 * (sa + sb)
            guess = ra + (rb - ra) * (m - sa) / (sb - sa) if sb != sa else rb
            rm, ok = self.system(m).newton(guess)
            if not ok:
                rm = guess
            if (rm.real >= 0.0) == (rb.real >= 0.0):
                sb, rb = m, rm
            else:
                sa, ra = m, rm
            if abs(rm.real) < 1e-12 or abs(sb - sa) <= 1e-13 * max(sa, sb):
                return m, rm
        return (sb, rb) if rb.real >= 0 else (sa, ra)

    def crossing_near(self, s0: float, r0: complex) -> tuple[float, complex] | None:
        """The crossing of the branch through (s0, r0) nearest s0, by continuation."""
        r, ok = self.system(s0).newton(r0)
        if not ok:
            return None
        direction = -1.0 if r.real >= 0.0 else 1.0
        prev = (s0, r)
        for k in range(1, 200):
            s = s0 * (1.0 + direction * 0.01 * k)
            if s <= 0:
                return None
            rk, ok = self.system(s).newton(prev[1])
            if not ok:
                return None
            if (rk.real >= 0.0) != (prev[1].real >= 0.0):
                return self.crossing(prev, (s, rk))
            prev = (s, rk)
        return None

    def first_instability(self) -> tuple[float, float]:
        """(s*, crossing frequency): the first scale along the ray that is not stable."""
        # At zero delay "none" and "matched" are the same system (matched is reduced).
        r0 = char_system(self.topo, self.k1, self.k2, self.zeta, "matched", 0.0, self.k3)
        zero = r0.zero_delay_roots()
        if zero.size and float(zero.real.max()) >= 0.0:
            return 0.0, 0.0
        if not np.any(self.topo.delays[self.topo.adjacency > 0] > 0):
            return math.inf, 0.0
        # Full spectra on a doubling grid of scales bracket the first instability
        # (roots far left at one scale can be the first to cross at the next, so
        # continuation alone is not trusted to find it); continuation then pins the
        # crossing inside the bracket and a last spectrum confirms it.
        s_lo, s = 0.0, 1.0
        while True:
            roots = self.leading(s)
            if roots[0].real >= 0.0:
                return self._down_from(s, [r for r in roots if r.real >= 0.0], s_lo)
            if s >= SCALE_CAP:
                return math.inf, 0.0
            s_lo, s = s, min(2.0 * s, SCALE_CAP)

    def _down_from(
        self, s_hi: float, unstable: list[complex], s_lo: float = 0.0
    ) -> tuple[float, float]:
        """Unstable at s_hi (roots given), stable at s_lo: find the first crossing."""
        floor = max(s_lo, 1e-6 * s_hi)
        found = self.follow(unstable, s_hi, floor, upward_crossing=False)
        if not found:
            return self._bisect(s_lo, s_hi)
        s_c, r_c = min(found, key=lambda c: c[0])
        return self._confirm(s_c, r_c, s_lo)

    def _confirm(
        self, s_c: float, r_c: complex, s_lo: float, depth: int = 0
    ) -> tuple[float, float]:
        """Check with a full spectrum that nothing is unstable just below s_c."""
        below = self.leading(s_c * (1.0 - 1e-7))
        if below[0].real < 0.0:
            return s_c, abs(r_c.imag)
        if depth >= 6:
            return self._bisect(s_lo, s_c)
        # Another branch crossed first: follow it down from here.
        unstable = [r for r in below if r.real >= 0.0]
        found = self.follow(unstable, s_c * (1.0 - 1e-7), max(s_lo, 1e-6 * s_c), False)
        if not found:
            return self._bisect(s_lo, s_c)
        s2, r2 = min(found, key=lambda c: c[0])
        return self._confirm(s2, r2, s_lo, depth + 1)

    def _bisect(self, lo: float, hi: float) -> tuple[float, float]:
        """Last resort: bisection with the full spectrum at every step."""
        freq = 0.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            top = self.leading(mid)
            if top[0].real >= 0.0:
                hi, freq = mid, abs(top[0].imag)
            else:
                lo = mid
            if hi - lo <= 1e-10 * hi:
                break
        return hi, freq


def delay_scale_margin(
    topo: Topology,
    k1: float,
    k2: float,
    zeta_min: float,
    zeta_max: float,
    self_delay: SelfDelay = "matched",
    zeta_count: int = 3,
    cache: dict[tuple[float, float], list[complex]] | None = None,
    k3: float = 0.0,
) -> tuple[float, float, float]:
    """First s > 0 at which the delays times s lose stability, worst over zeta.

    Returns (s, zeta, crossing frequency). s = 0 when unstable at zero delay;
    ``math.inf`` when still stable at ``SCALE_CAP`` times the delays. (The common
    velocity's root ``-k3`` does not depend on the delays: it never crosses.)
    """
    if cache is None:
        cache = {}
    results: list[tuple[float, float, float, complex]] = []
    for zeta in _zeta_samples(zeta_min, zeta_max, zeta_count):
        s, w = _Ray(topo, k1, k2, zeta, self_delay, cache, k3).first_instability()
        results.append((s, zeta, w, complex(0.0, w)))
    best = min(results, key=lambda r: r[0])
    if len(results) > 1 and math.isfinite(best[0]) and best[0] > 0:
        # Polish between the neighbouring samples by following the critical root
        # (Newton only); the polished zeta is then checked with full spectra.
        zs = [r[1] for r in results]
        i = zs.index(best[1])
        lo, hi = zs[max(0, i - 1)], zs[min(len(zs) - 1, i + 1)]
        last: list[tuple[float, complex]] = [(best[0], best[3])]

        def s_of(z: float) -> float:
            ray = _Ray(topo, k1, k2, z, self_delay, k3=k3)
            found = ray.crossing_near(*last[-1])
            if found is None:
                return math.inf
            last.append(found)
            return found[0]

        z_best = _golden_min(s_of, lo, hi, iters=20)
        s_best = s_of(z_best)
        if s_best < best[0]:
            # Confirm with one spectrum that nothing crosses earlier at that zeta.
            ray = _Ray(topo, k1, k2, z_best, self_delay, k3=k3)
            if ray.leading(s_best * (1.0 - 1e-7))[0].real < 0.0:
                best = (s_best, z_best, abs(last[-1][1].imag), last[-1][1])
            else:
                s_chk, w_chk = ray.first_instability()
                if s_chk < best[0]:
                    best = (s_chk, z_best, w_chk, complex(0.0, w_chk))
    return best[0], best[1], best[2]


def delay_verdict(
    topo: Topology,
    k1: float,
    k2: float,
    zeta_min: float,
    zeta_max: float,
    self_delay: SelfDelay = "matched",
    zeta_count: int | None = None,
    k3: float = 0.0,
) -> DelayVerdict:
    """Exact verdict for the topology's per-link delays, worst over [zeta_min, zeta_max].

    The rightmost root is the fleet's off the neutral subspace (module doc): with
    ``k3 > 0`` and ``matched`` the common velocity's ``-k3`` counts beside the
    disagreement's roots."""
    if not topo.has_spanning_tree():
        raise AnalysisError("the graph has no spanning tree: the fleet cannot reach consensus")
    if topo.n < 2:
        return DelayVerdict(True, -math.inf, 0.0, zeta_max, math.inf, zeta_max, 0.0, self_delay)
    if zeta_count is None:
        zeta_count = 5 if topo.n <= 20 else 3
    samples: list[tuple[float, Root]] = []
    cache: dict[tuple[float, float], list[complex]] = {}
    for zeta in _zeta_samples(zeta_min, zeta_max, zeta_count):
        lead = _Ray(topo, k1, k2, zeta, self_delay, cache, k3).leading(1.0)
        top = lead[0] if lead else complex(-math.inf, 0.0)
        samples.append((zeta, Root(top.real, top.imag)))
    zeta_w, root_w = max(samples, key=lambda p: p[1].real)
    zs = [z for z, _ in samples]
    if len(zs) > 1:
        # Between samples the rightmost branch is smooth: polish the worst zeta by
        # following that root with Newton (no further spectra needed).
        i = zs.index(zeta_w)
        lo, hi = zs[max(0, i - 1)], zs[min(len(zs) - 1, i + 1)]
        last = {"s": root_w.value}

        def minus_real(z: float) -> float:
            s, ok = char_system(topo, k1, k2, z, self_delay, k3=k3).newton(last["s"])
            if not ok or abs(s - root_w.value) > 0.5:
                return -root_w.real
            last["s"] = s
            return -s.real

        z_best = _golden_min(minus_real, lo, hi, iters=25)
        s_best, ok = char_system(topo, k1, k2, z_best, self_delay, k3=k3).newton(root_w.value)
        if ok and s_best.real > root_w.real and abs(s_best - root_w.value) < 0.5:
            zeta_w, root_w = z_best, Root(s_best.real, abs(s_best.imag))
    common = common_velocity_root(self_delay, k3)
    if common is not None:
        # the common velocity's root, the same at every zeta, where it is the rightmost
        samples = [(z, r if r.real >= common else Root(common, 0.0)) for z, r in samples]
        if common > root_w.real:
            root_w = Root(common, 0.0)
    margin, margin_zeta, freq = delay_scale_margin(
        topo, k1, k2, zeta_min, zeta_max, self_delay, zeta_count=min(zeta_count, 3), cache=cache,
        k3=k3,
    )
    return DelayVerdict(
        stable=bool(root_w.real < 0.0),
        rightmost_real=root_w.real,
        rightmost_imag=abs(root_w.imag),
        zeta=zeta_w,
        delay_scale_margin=margin,
        margin_zeta=margin_zeta,
        margin_frequency=freq,
        self_delay=self_delay,
        samples=tuple((z, r.real) for z, r in samples),
    )
