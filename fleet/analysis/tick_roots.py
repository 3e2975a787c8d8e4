"""Roots of the tick-domain characteristic matrix: Newton, and their first-order motion.

A root ``mu`` of ``det F(mu)`` (:mod:`fleet.analysis.tick_model`) with right and left
null vectors ``u``, ``v`` moves, when the law's weights change by ``dW`` (a link's State
one tick older, its own-history read elsewhere), by

    d mu = v^H dW(mu) Y / (v^H F'(mu) u),    Y = H(mu) u  (the outputs of the mode),

since ``H`` (the robots) does not change. A read of weight ``c`` at ``back`` ticks
contributes ``c K[r, back]`` with ``K[r, b] = sum_s conj(v[recv, s]) G(robot, s - b,
which) / D``, ``G(j, t, w) = mu^floor(t / P) Y[j, 2 (t mod P) + w]``: one table per root
turns any law at any scale into a predicted root by a gather and a sum
(:func:`first_order`). The prediction is first order: :mod:`fleet.analysis.asbuilt_sparse`
uses it only where its error cannot change a verdict, and refines with :func:`refine`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from fleet.analysis.tick_model import CharMatrix, Law, Pencil

__all__ = ["Changes", "Root", "changes", "first_order", "predict", "predict_path", "refine"]

ComplexArray = NDArray[np.complex128]
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Above this many unknowns (robots x ticks of the period) F is factored sparse: it is a
# few per cent full (measured: 50 robots, 250 unknowns, 1.3 ms sparse against 5 dense).
DENSE_F = 120


@dataclass(frozen=True)
class Root:
    """A root with its right null vector, its left one's part on the law's rows (unit
    norm before that cut), the mode's outputs ``Y`` (n, 2P) and ``D = v^H F'(mu) u``."""

    mu: complex
    u: ComplexArray
    v: ComplexArray
    Y: ComplexArray
    D: complex


class _Factor:
    """``F(mu)`` (or the pencil ``T(mu)``) factored, with its derivative beside it."""

    def __init__(self, system: CharMatrix | Pencil, mu: complex) -> None:
        self.H: ComplexArray | None = None
        if isinstance(system, Pencil):
            T, dT = system.at(mu)
            self.dense = False
            self.slu = spla.splu(T)
            self.dF = dT
            return
        self.dense = system.dim <= DENSE_F
        if self.dense:
            F, dF, H = system.dense(mu)
            # lu_factor's own LAPACK call, without its warning: F is singular at a root,
            # to the last digit at times, which is no fault (the solves then give the
            # null vector Newton wants)
            getrf, = sla.get_lapack_funcs(("getrf",), (F,))
            lu, piv, info = getrf(F)
            if info < 0:
                raise ValueError(f"getrf: illegal argument {-info}")
            self.lu = (lu, piv)
            self.dF = dF
        else:
            Fs, dFs, H = system.sparse(mu)
            self.slu = spla.splu(Fs)
            self.dF = dFs
        self.H = H

    def solve(self, b: ComplexArray, adjoint: bool = False) -> ComplexArray:
        if self.dense:
            out: ComplexArray = sla.lu_solve(self.lu, b, trans=2 if adjoint else 0,
                                             check_finite=False)
            return out
        res: ComplexArray = self.slu.solve(b, trans="H" if adjoint else "N")
        return res


def refine(system: CharMatrix | Pencil, mu0: complex, u0: ComplexArray | None = None, *,
           reach: float = np.inf, tol: float = 1e-9, max_iter: int = 30) -> Root | None:
    """The root that Newton's method (nonlinear inverse iteration) reaches from ``mu0``
    (and the null vector guess ``u0``), with its left null vector: on ``F`` (small,
    regular away from the robots' own poles) or on the pencil ``T`` (regular
    everywhere). None when it does not converge or ends farther than ``reach`` from
    ``mu0`` (another root than the one meant)."""
    n_dim = system.dim
    rng = np.random.default_rng(12345)
    mu = complex(mu0)
    with np.errstate(all="ignore"):
        try:
            fac = _Factor(system, mu)
            u: ComplexArray
            if u0 is None:
                u = fac.solve(rng.standard_normal(n_dim).astype(complex))
                u = fac.solve(u / np.linalg.norm(u))
            else:
                u = np.asarray(u0, dtype=complex)
            if not np.all(np.isfinite(u)) or not np.any(u):
                return None
            c = u / np.vdot(u, u)
            for _ in range(max_iter):
                x = fac.solve(fac.dF @ u)
                denom = np.vdot(c, x)
                if not np.isfinite(denom) or denom == 0:
                    return None
                step = complex(1.0 / denom)
                mu -= step
                u = x * step
                if not np.isfinite(mu) or abs(mu - mu0) > reach:
                    return None
                if abs(step) <= tol * max(1.0, abs(mu)):
                    # converged (quadratically: the root is within ~tol^2 of here),
                    # and the factor at the last point serves for the left vector
                    break
                fac = _Factor(system, mu)
            else:
                return None
            v = fac.solve(rng.standard_normal(n_dim).astype(complex), adjoint=True)
            v = fac.solve(v / np.linalg.norm(v), adjoint=True)
        except (np.linalg.LinAlgError, RuntimeError, ValueError):
            return None
        u = u / np.linalg.norm(u)
        v = v / np.linalg.norm(v)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
            return None
        D = complex(np.vdot(v, fac.dF @ u))
        if isinstance(system, Pencil):
            Y = system.outputs(u)
            vl = system.law_part(v)
        else:
            lift = system.lift
            assert fac.H is not None
            Y = np.einsum("nop,np->no", fac.H, u.reshape(lift.n, lift.ticks))
            vl = v
    if D == 0 or not np.isfinite(D):
        return None
    return Root(mu, u, vl, Y, D)


def first_order(root: Root, law: Law, max_back: int) -> ComplexArray:
    """The table ``K[r, b]`` (module doc) for every read column of ``law`` and every
    ``back`` in ``0 .. max_back``."""
    n, twoP = root.Y.shape
    P = twoP // 2
    mu = root.mu
    t = np.arange(-max_back, P)
    q = np.floor_divide(t, P)
    tm = t - q * P
    # G[j, t, w] over t = -max_back .. P-1
    G = (mu ** q.astype(float))[None, :, None] * root.Y.reshape(n, P, 2)[:, tm, :]
    vc = np.conj(root.v.reshape(n, P))
    s = np.arange(P)
    b = np.arange(max_back + 1)
    # t = s - b, shifted into G's index
    idx = (s[None, :] - b[:, None]) + max_back  # (B, P)
    Gj = G[law.robot[:, None, None], idx[None, :, :], law.which[:, None, None]]  # (R, B, P)
    K: ComplexArray = np.einsum("rbp,rp->rb", Gj, vc[law.recv]) / root.D
    return K


def predict(K: ComplexArray, anchor_back: IntArray, anchor_weight: FloatArray,
            back: IntArray, weight: FloatArray) -> tuple[ComplexArray, FloatArray]:
    """First-order change of a root from the anchor's law to each row of ``back`` /
    ``weight`` (Q, R), and the sum of the contributions' moduli (a measure of how far
    the first-order step reaches)."""
    cols = np.arange(K.shape[0])
    base = anchor_weight * K[cols, anchor_back]
    now = weight * K[cols[None, :], back]
    diff = now - base[None, :]
    dmu: ComplexArray = diff.sum(axis=1)
    reach: FloatArray = np.abs(diff).sum(axis=1)
    return dmu, reach


@dataclass(frozen=True)
class Changes:
    """Where consecutive rows of a law block differ: row ``p + 1`` against row ``p``
    at column ``c`` (the few reads a piece moves: one link's State and its own reads)."""

    rows: IntArray
    cols: IntArray
    count: int  # rows in the block


def changes(back: IntArray, weight: FloatArray) -> Changes:
    """The changes along a block of laws (Q, R)."""
    moved = (back[1:] != back[:-1]) | (weight[1:] != weight[:-1])
    p, c = np.nonzero(moved)
    return Changes(p.astype(np.int64), c.astype(np.int64), int(back.shape[0]))


def predict_path(K: ComplexArray, anchor_back: IntArray, anchor_weight: FloatArray,
                 back: IntArray, weight: FloatArray, ch: Changes
                 ) -> tuple[ComplexArray, FloatArray]:
    """:func:`predict` along a block of consecutive pieces, each step from the one
    before (cost: the few reads each piece moves, not the whole law): the change from
    the anchor, and the reach summed along the way (at least :func:`predict`'s)."""
    cols = np.arange(K.shape[0])
    first = weight[0] * K[cols, back[0]] - anchor_weight * K[cols, anchor_back]
    p, c = ch.rows, ch.cols
    step = weight[p + 1, c] * K[c, back[p + 1, c]] - weight[p, c] * K[c, back[p, c]]
    Q = ch.count
    d_re = np.bincount(p, weights=step.real, minlength=Q - 1)
    d_im = np.bincount(p, weights=step.imag, minlength=Q - 1)
    d_abs = np.bincount(p, weights=np.abs(step), minlength=Q - 1)
    dmu: ComplexArray = first.sum() + np.concatenate([[0.0], np.cumsum(d_re + 1j * d_im)])
    reach: FloatArray = np.abs(first).sum() + np.concatenate([[0.0], np.cumsum(d_abs)])
    return dmu, reach
