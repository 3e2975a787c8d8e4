"""The loop as built in the tick-index domain: per-robot blocks, the law as reads, and
the small characteristic matrix whose roots are the loop's Floquet multipliers.

:mod:`fleet.analysis.loop_model` steps the whole fleet one tick at a time, every robot
at its own phase: ``z_{k+1} = M_{k mod P} z_k``. Written per robot, that step is

    x_i[k+1] = A_{i,s} x_i[k] + b_{i,s} u_i[k],   y_i[k] = E_{i,s} x_i[k],   s = k mod P

(``x_i``: the wheels' position and velocity, the commands still to act, the filter's
mean and the samples it has taken; ``y_i``: the estimate robot i publishes at its tick
k) and the law, the only coupling,

    u_i[k] = sum over reads r of weight_r * y_{robot_r}[k - back_r]_{which_r}

(a neighbour's State ``m`` ticks old, its own history at the neighbour's stamp through
the controller's Hermite interpolant, ``-k3 v_i`` on its own current estimate). A read
with ``back = 0`` is robot j's estimate of this very tick: it depends on ``x_j[k]``
only, so the order in which the robots tick within a period (the sender first, for a
State that is ``m = 0`` ticks old) appears as nothing more than that direct term. The
published estimates ``y_j[k-1], ..., y_j[k-D_j]`` are delay lines; with them the fleet
is the sparse system of :func:`sparse_steps`, whose product over the hyperperiod is
exactly ``loop_model``'s monodromy (the same slots, in another order).

The characteristic matrix. A Floquet solution with multiplier ``mu`` (``z[k + P] = mu
z[k]``) has, per robot, the period-start state ``X_i = (mu - Abar_i)^-1 Bbar_i U_i``
for the period's inputs ``U_i = (u_i[0], ..., u_i[P-1])``, and outputs ``Y_i = H_i(mu)
U_i`` with the robot's lifted transfer ``H_i(mu) = Cbar_i (mu - Abar_i)^-1 Bbar_i +
Dbar_i`` (2P x P). A State of tick ``t = s - back`` of the period (``t`` may be
negative: an earlier period) is ``mu^floor(t / P)`` times the period's output at ``t
mod P``, so the law is ``U = W(mu) Y`` with ``W(mu) = sum_q mu^q W_q`` (q <= 0), and
the multipliers are the roots of ``det F(mu)``,

    F(mu) = I - W(mu) H(mu)        (n P x n P: five unknowns a robot at 50 Hz / 10 Hz),

apart from the robots' own open-loop poles (the integrators at 1, the lag, the filter's
error modes), where ``H`` has its poles. The delay lines are gone from ``F``: its size
does not grow with the delays, and each robot's part is a small dense block.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from fleet.analysis.loop_model import (
    LoopModel,
    LoopPlant,
    LoopTiming,
    _hermite,
    _layout,
    _Step,
    _ticks_back,
    _Triples,
    kalman_schedule,
)
from fleet.analysis.topology import Topology

__all__ = [
    "Law",
    "Lifted",
    "RobotBlocks",
    "SteppedLoop",
    "law_reads",
    "lifted",
    "robot_blocks",
    "sparse_steps",
]

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- the robots


@dataclass(frozen=True)
class RobotBlocks:
    """Every robot's step over the hyperperiod, padded to a common size ``r``:
    ``x' = A[i, s] x + b[i, s] u``, estimate ``E[i, s] x`` (position, velocity).
    ``pos[i]`` marks the slots that hold positions (a common translation shifts them)."""

    A: FloatArray  # (n, P, r, r)
    b: FloatArray  # (n, P, r)
    E: FloatArray  # (n, P, 2, r)
    pos: FloatArray  # (n, r)
    size: NDArray[np.int64]  # (n,) each robot's own slot count (the rest is padding)
    period_s: float

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def ticks(self) -> int:
        return int(self.A.shape[1])

    @property
    def r(self) -> int:
        return int(self.A.shape[2])


def _dense(t: _Triples) -> FloatArray:
    rows, cols, vals, shape = t
    out = np.zeros(shape)
    np.add.at(out, (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)),
              np.asarray(vals, dtype=float))
    return out


def _one_robot(plant: LoopPlant) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One robot's step over its own hyperperiod, from loop_model's assembly with no
    history (its slots are the robot's own; the law enters as the drive column)."""
    topo = Topology.from_matrices(np.zeros((1, 1)), 0.0)
    model = LoopModel(topo, 1.0, 1.0, 1.0, (plant,), LoopTiming((0.0,)))
    hp = model.hyperperiod
    lay = _layout(model, [0])
    plans = [kalman_schedule(plant, hp) if plant.estimator is not None else None]
    A, b, E = [], [], []
    for s in range(hp):
        parts = _Step(model, lay, plans, s).run()
        A.append(_dense(parts.free))
        b.append(_dense(parts.drive)[:, 0])
        E.append(_dense(parts.estimate))
    pos = np.zeros(lay.size)
    pos[lay.positions(0)] = 1.0
    return np.array(A), np.array(b), np.array(E), pos


def hyperperiod_of(plants: Sequence[LoopPlant]) -> int:
    """Ticks in one period of the whole schedule (loop_model's rule)."""
    topo = Topology.from_matrices(np.zeros((len(plants), len(plants))), 0.0)
    return LoopModel(topo, 1.0, 1.0, 1.0, tuple(plants),
                     LoopTiming((0.0,) * len(plants))).hyperperiod


def robot_blocks(plants: Sequence[LoopPlant]) -> RobotBlocks:
    """Every robot's blocks, each distinct plant assembled once."""
    P = hyperperiod_of(plants)
    cache: dict[LoopPlant, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
    parts = []
    for plant in plants:
        if plant not in cache:
            cache[plant] = _one_robot(plant)
        parts.append(cache[plant])
    n = len(plants)
    r = max(p[0].shape[1] for p in parts)
    A = np.zeros((n, P, r, r))
    b = np.zeros((n, P, r))
    E = np.zeros((n, P, 2, r))
    pos = np.zeros((n, r))
    size = np.zeros(n, dtype=np.int64)
    for i, (Ai, bi, Ei, pi) in enumerate(parts):
        ri, Pi = Ai.shape[1], Ai.shape[0]
        reps = P // Pi
        A[i, :, :ri, :ri] = np.tile(Ai, (reps, 1, 1))
        b[i, :, :ri] = np.tile(bi, (reps, 1))
        E[i, :, :, :ri] = np.tile(Ei, (reps, 1, 1))
        pos[i, :ri] = pi
        size[i] = ri
    return RobotBlocks(A, b, E, pos, size, plants[0].period_s)


# --------------------------------------------------------------------------- the law


@dataclass(frozen=True)
class Law:
    """The law at ``S`` delay scales as reads: at scale row ``k``, robot ``recv[c]``'s u
    takes ``weight[k, c]`` times robot ``robot[c]``'s estimate of tick ``t - back[k, c]``
    (``which[c]``: 0 position, 1 velocity). The columns are the same at every scale (a
    link's State, its two own-history reads, the damping), so scales compare column by
    column; a weight may be 0."""

    recv: IntArray  # (R,)
    robot: IntArray  # (R,)
    which: IntArray  # (R,)
    back: IntArray  # (S, R)
    weight: FloatArray  # (S, R)
    link: IntArray  # (R,) the link a column belongs to (-1: the damping)

    def row(self, k: int) -> Law:
        return Law(self.recv, self.robot, self.which, self.back[k:k + 1],
                   self.weight[k:k + 1], self.link)


def law_reads(topo: Topology, phases: Sequence[float], period_s: float,
              clock_error: FloatArray | None, scales: Sequence[float] | FloatArray,
              k1: float, k2: float, zeta: float, self_delay: str = "matched",
              k3: float = 0.0) -> Law:
    """The reads of ``u_i = -zeta sum_j a_ij (k1 (x_i - x_j) + k2 (v_i - v_j)) - k3 v_i``
    at each scale, with ``loop_model``'s rules for which State a link uses and where the
    receiver reads its own history (``DelayScaledLoop.links_at`` and ``_operands``)."""
    T = period_s
    ii, jj = np.nonzero(topo.adjacency)
    a = topo.adjacency[ii, jj]
    d = topo.delays[ii, jj]
    ce = np.zeros(len(ii)) if clock_error is None else np.asarray(clock_error, float)[ii, jj]
    phi = np.asarray(phases, dtype=float)
    s = np.asarray(scales, dtype=float).reshape(-1, 1)
    S, L = s.shape[0], len(ii)
    back = _ticks_back(s * d, phi[ii], phi[jj], T)
    age = phi[ii] - phi[jj] + back * T
    own_age = np.maximum(0.0, age - s * ce)
    lb = np.floor(own_age / T + 1e-9).astype(np.int64)
    frac = 1.0 - (own_age - lb * T) / T
    c = np.broadcast_to(-zeta * a, (S, L))
    zero = np.zeros(L, dtype=np.int64)
    one = np.ones(L, dtype=np.int64)
    links = np.arange(L, dtype=np.int64)
    recv, robot, which, link = [ii, ii], [jj, jj], [zero, one], [links, links]
    backs: list[IntArray] = [back, back]
    weights: list[FloatArray] = [-k1 * c, -k2 * c]
    if self_delay == "matched":
        exact = frac >= 1.0 - 1e-12
        c0, c1, c2, c3 = _hermite(frac, T)
        c0, c1 = np.where(exact, 0.0, c0), np.where(exact, 0.0, c1)
        c2, c3 = np.where(exact, 1.0, c2), np.where(exact, 0.0, c3)
        va, vb = np.where(exact, 0.0, 1.0 - frac), np.where(exact, 1.0, frac)
        # the older tick k - lb - 1 and the newer k - lb
        for lbk, wx, wv in ((lb + 1, k1 * c0, k1 * c1 + k2 * va),
                            (lb, k1 * c2, k1 * c3 + k2 * vb)):
            recv += [ii, ii]
            robot += [ii, ii]
            which += [zero, one]
            link += [links, links]
            backs += [lbk, lbk]
            weights += [c * wx, c * wv]
    elif self_delay == "none":
        recv += [ii, ii]
        robot += [ii, ii]
        which += [zero, one]
        link += [links, links]
        backs += [np.zeros((S, L), dtype=np.int64)] * 2
        weights += [k1 * c, k2 * c]
    else:
        raise ValueError(f"self_delay {self_delay!r}: use 'matched' or 'none'")
    if k3 < 0.0:
        raise ValueError(f"k3 = {k3!r}: the damping gain must be >= 0")
    if k3 > 0.0:
        n = topo.n
        every = np.arange(n, dtype=np.int64)
        recv.append(every)
        robot.append(every)
        which.append(np.ones(n, dtype=np.int64))
        link.append(np.full(n, -1, dtype=np.int64))
        backs.append(np.zeros((S, n), dtype=np.int64))
        weights.append(np.full((S, n), -k3))
    return Law(np.concatenate(recv), np.concatenate(robot), np.concatenate(which),
               np.concatenate(backs, axis=1), np.concatenate(weights, axis=1),
               np.concatenate(link))


def _check_order(law: Law, phases: Sequence[float]) -> None:
    phi = np.asarray(phases, dtype=float)
    now = law.back == 0
    bad = now & (law.weight != 0.0) & (law.robot != law.recv) & (
        phi[law.robot] >= phi[law.recv])
    if np.any(bad):
        raise AssertionError("a State of this period from a robot not yet ticked")


# --------------------------------------------------------------------------- the steps


@dataclass(frozen=True)
class SteppedLoop:
    """The fleet's one-tick steps ``M_s`` (sparse) with the delay lines, and the common
    translation ``e`` (a fixed point of their product)."""

    steps: tuple[sp.csr_matrix, ...]
    translation: FloatArray
    depth: IntArray  # published estimates kept per robot

    @property
    def size(self) -> int:
        return int(self.translation.size)

    def monodromy(self) -> FloatArray:
        """The product over the hyperperiod, dense."""
        phi = self.steps[0].toarray()
        for M in self.steps[1:]:
            phi = M @ phi
        out: FloatArray = np.asarray(phi)
        return out


def sparse_steps(blocks: RobotBlocks, law: Law, depth: IntArray | None = None) -> SteppedLoop:
    """The steps for the law's first scale. State: every robot's padded block, then
    each robot's delay line (estimate of tick k - 1 - b at slots 2b, 2b + 1). ``depth``
    (per robot, at least what the law reads) lays out deeper lines: a line no one reads
    only adds eigenvalues 0."""
    n, P, r = blocks.n, blocks.ticks, blocks.r
    back, weight = law.back[0], law.weight[0]
    need = np.zeros(n, dtype=np.int64)
    np.maximum.at(need, law.robot, np.where(weight != 0.0, back, 0))
    depth = need if depth is None else np.maximum(np.asarray(depth, dtype=np.int64), need)
    loc = n * r
    hoff = loc + 2 * np.concatenate([[0], np.cumsum(depth)[:-1]]).astype(np.int64)
    N = loc + 2 * int(depth.sum())
    used = weight != 0.0
    now = used & (back == 0)
    hist = used & (back > 0)
    # reads of this tick's estimates (n x 2n) and of the delay lines (n x N)
    R0 = sp.csr_matrix((weight[now], (law.recv[now], 2 * law.robot[now] + law.which[now])),
                       shape=(n, 2 * n))
    Rh = sp.csr_matrix((weight[hist], (law.recv[hist],
                                       hoff[law.robot[hist]] + 2 * (back[hist] - 1)
                                       + law.which[hist])), shape=(n, N))
    # the lines shift by one; slot 0 takes the estimate of the tick
    j_of = np.repeat(np.arange(n), 2 * depth)
    k_of = np.concatenate([np.arange(2 * dj) for dj in depth]) if loc < N else np.zeros(0, int)
    line = hoff[j_of] + k_of
    deep = k_of >= 2
    shift = sp.csr_matrix((np.ones(int(deep.sum())), (line[deep], line[deep] - 2)),
                          shape=(N, N))
    head = ~deep
    push = sp.csr_matrix((np.ones(int(head.sum())), (line[head], 2 * j_of[head] + k_of[head])),
                         shape=(N, 2 * n))
    rows_r = np.arange(n)[:, None, None] * r + np.arange(r)[None, :, None]
    cols_r = np.arange(n)[:, None, None] * r + np.arange(r)[None, None, :]
    steps = []
    for s in range(P):
        A = sp.csr_matrix((blocks.A[:, s].ravel(),
                           (np.broadcast_to(rows_r, (n, r, r)).ravel(),
                            np.broadcast_to(cols_r, (n, r, r)).ravel())), shape=(N, N))
        Bm = sp.csr_matrix((blocks.b[:, s].ravel(),
                            (np.arange(loc), np.repeat(np.arange(n), r))), shape=(N, n))
        Ex = sp.csr_matrix((blocks.E[:, s].ravel(),
                            (np.repeat(np.arange(2 * n), r),
                             np.tile(np.arange(r), 2 * n) + np.repeat(np.arange(n), 2 * r) * r)),
                           shape=(2 * n, N))
        U = R0 @ Ex + Rh
        M = (A + Bm @ U + push @ Ex + shift).tocsr()
        M.eliminate_zeros()
        steps.append(M)
    e = np.concatenate([blocks.pos.ravel(), np.tile([1.0, 0.0], int(depth.sum()))])
    return SteppedLoop(tuple(steps), e, depth)


# --------------------------------------------------------------------------- lifted


@dataclass(frozen=True)
class Lifted:
    """Every robot over one hyperperiod from its period-start state ``X`` and the
    period's inputs ``U`` (P): ``X' = Abar X + Bbar U``, outputs ``Y = Cbar X + Dbar U``
    (2P: position and velocity estimate at each tick)."""

    Abar: FloatArray  # (n, r, r)
    Bbar: FloatArray  # (n, r, P)
    Cbar: FloatArray  # (n, 2P, r)
    Dbar: FloatArray  # (n, 2P, P)

    @property
    def n(self) -> int:
        return int(self.Abar.shape[0])

    @property
    def ticks(self) -> int:
        return int(self.Bbar.shape[2])

    def transfer(self, mu: complex) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
        """``H(mu)`` (n, 2P, P), ``H'(mu)`` and ``(mu - Abar)^-1 Bbar`` (n, r, P)."""
        r = self.Abar.shape[1]
        M = mu * np.eye(r)[None] - self.Abar
        G: ComplexArray = np.linalg.solve(M, self.Bbar.astype(complex))
        G2: ComplexArray = np.linalg.solve(M, G).astype(complex)
        H: ComplexArray = self.Cbar @ G + self.Dbar
        dH: ComplexArray = -(self.Cbar @ G2)
        return H, dH, G


def lifted(blocks: RobotBlocks) -> Lifted:
    """The robots' lifted maps (module doc)."""
    n, P, r = blocks.n, blocks.ticks, blocks.r
    X = np.broadcast_to(np.eye(r), (n, r, r)).copy()  # d x_s / d X
    Gam = np.zeros((n, r, P))  # d x_s / d u_t
    Cbar = np.zeros((n, 2 * P, r))
    Dbar = np.zeros((n, 2 * P, P))
    for s in range(P):
        Es = blocks.E[:, s]
        Cbar[:, 2 * s:2 * s + 2] = Es @ X
        Dbar[:, 2 * s:2 * s + 2] = Es @ Gam
        As = blocks.A[:, s]
        X = As @ X
        Gam = As @ Gam
        Gam[:, :, s] += blocks.b[:, s]
    return Lifted(X, Gam, Cbar, Dbar)


class _Pattern:
    """A sparse matrix of fixed pattern whose values change: the (row, col) pairs are
    sorted into CSC order once, and each new set of values is summed into place."""

    def __init__(self, rows: IntArray, cols: IntArray, shape: tuple[int, int]) -> None:
        key = np.asarray(cols, dtype=np.int64) * shape[0] + np.asarray(rows, dtype=np.int64)
        uniq, self.slot = np.unique(key, return_inverse=True)
        self.indices = (uniq % shape[0]).astype(np.int32)
        col_of = uniq // shape[0]
        self.indptr = np.searchsorted(col_of, np.arange(shape[1] + 1)).astype(np.int32)
        self.shape = shape
        self.nnz = int(uniq.size)

    def matrix(self, vals: ComplexArray) -> sp.csc_matrix:
        data = _scatter(self.slot, vals, self.nnz)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)


@dataclass(frozen=True)
class CharMatrix:
    """``F(mu) = I - W(mu) H(mu)`` of one law (module doc), by its entries: entry e of
    ``W`` puts ``weight[e] mu^power[e]`` at row ``row[e]`` (robot ``row // P``, tick
    ``row % P``) on output ``out[e]`` (0 .. 2P-1) of robot ``src[e]``. ``flat`` is
    where entry e's P values land in the flattened matrix."""

    lift: Lifted
    row: IntArray
    src: IntArray
    out: IntArray
    power: IntArray
    weight: FloatArray
    flat: IntArray  # (E, P)
    # the distinct positions of ``flat`` (sorted) and where each of its entries goes
    spots: IntArray
    slot: IntArray

    @property
    def dim(self) -> int:
        return self.lift.n * self.lift.ticks

    def values(self, mu: complex) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
        """Entry values of ``W H`` and of its derivative (E, P), and ``H`` (n, 2P, P)."""
        H, dH, _ = self.lift.transfer(mu)
        mq = mu ** self.power.astype(float)
        c = self.weight * mq
        dc = self.weight * self.power * mq / mu
        Hs = H[self.src, self.out]
        dHs = dH[self.src, self.out]
        return c[:, None] * Hs, dc[:, None] * Hs + c[:, None] * dHs, H

    def dense(self, mu: complex) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
        """``F(mu)``, ``F'(mu)`` (dense) and ``H(mu)``."""
        N = self.dim
        v, dv, H = self.values(mu)
        m = self.spots.size
        F = np.zeros(N * N, dtype=complex)
        dF = np.zeros(N * N, dtype=complex)
        F[self.spots] = _scatter(self.slot, -v.ravel(), m)
        dF[self.spots] = _scatter(self.slot, -dv.ravel(), m)
        F[::N + 1] += 1.0
        return F.reshape(N, N), dF.reshape(N, N), H

    def sparse(self, mu: complex) -> tuple[sp.csc_matrix, sp.csc_matrix, ComplexArray]:
        """The same as sparse matrices: each row holds one robot's reads, a few of the
        others' P columns, so ``F`` is a few per cent full."""
        N = self.dim
        v, dv, H = self.values(mu)
        pat = self._pattern()
        ones = np.ones(N, dtype=complex)
        F = pat.matrix(np.concatenate([-v.ravel(), ones]))
        dF = pat.matrix(np.concatenate([-dv.ravel(), 0.0 * ones]))
        return F, dF, H

    def _pattern(self) -> _Pattern:
        cached = _PATTERNS.get(id(self))
        if cached is not None and cached[0] is self:
            return cached[1]
        N = self.dim
        rows = np.concatenate([self.flat.ravel() // N, np.arange(N)])
        cols = np.concatenate([self.flat.ravel() % N, np.arange(N)])
        pat = _Pattern(rows, cols, (N, N))
        _PATTERNS.clear()  # one law at a time: keep the last
        _PATTERNS[id(self)] = (self, pat)
        return pat


_PATTERNS: dict[int, tuple[CharMatrix, _Pattern]] = {}


def _scatter(idx: IntArray, vals: ComplexArray, size: int) -> ComplexArray:
    out: ComplexArray = np.bincount(idx, weights=vals.real, minlength=size) + 1j * np.bincount(
        idx, weights=vals.imag, minlength=size)
    return out


def char_matrix(lift: Lifted, law: Law) -> CharMatrix:
    """The characteristic matrix of the law's first scale."""
    P = lift.ticks
    N = lift.n * P
    back, weight = law.back[0], law.weight[0]
    used = np.flatnonzero(weight != 0.0)
    s = np.arange(P)[:, None]
    t = s - back[None, used]
    q = np.floor_divide(t, P)
    tm = t - q * P
    row = (law.recv[used][None, :] * P + s).ravel()
    src = np.broadcast_to(law.robot[used][None, :], t.shape).ravel().copy()
    out = (2 * tm + law.which[used][None, :]).ravel()
    w = np.broadcast_to(weight[used][None, :], t.shape).ravel().copy()
    flat = row[:, None] * N + src[:, None] * P + np.arange(P)[None, :]
    spots, slot = np.unique(flat.ravel(), return_inverse=True)
    return CharMatrix(lift, row, src, out, q.ravel(), w, flat, spots, slot.ravel())


@dataclass(frozen=True)
class Pencil:
    """The same roots as :class:`CharMatrix` without eliminating the robots' states:

        T(mu) = [[mu - Abar, -Bbar], [-W(mu) Cbar, I - W(mu) Dbar]]   on (X, U),

    ``det T = det(mu - Abar) det F``. No poles: a root at one of a robot's own poles (the
    integrators' 1, where the common velocity and a long ring's slow modes sit, or the
    filter's error modes) is as regular as any other. ``cm`` gives W's entries."""

    cm: CharMatrix
    pattern: _Pattern
    fixed: ComplexArray  # the values that do not depend on mu (-Bbar, I), in pattern order
    n_fixed: int

    @property
    def dim(self) -> int:
        lift = self.cm.lift
        return int(lift.n * (lift.Abar.shape[1] + lift.ticks))

    def at(self, mu: complex) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """``T(mu)`` and ``T'(mu)``."""
        lift, cm = self.cm.lift, self.cm
        n, r = lift.n, lift.Abar.shape[1]
        mq = mu ** cm.power.astype(float)
        c = cm.weight * mq
        dc = cm.weight * cm.power * mq / mu
        Ce = lift.Cbar[cm.src, cm.out]  # (E, r)
        De = lift.Dbar[cm.src, cm.out]  # (E, P)
        diag_a = (mu * np.eye(r)[None] - lift.Abar).ravel()
        vals = np.concatenate([diag_a, self.fixed, (-c[:, None] * Ce).ravel(),
                               (-c[:, None] * De).ravel()])
        dvals = np.concatenate([np.broadcast_to(np.eye(r), (n, r, r)).ravel().astype(complex),
                                np.zeros(self.n_fixed, dtype=complex),
                                (-dc[:, None] * Ce).ravel(), (-dc[:, None] * De).ravel()])
        return self.pattern.matrix(vals), self.pattern.matrix(dvals)

    def outputs(self, x: ComplexArray) -> ComplexArray:
        """The mode's outputs ``Y = Cbar X + Dbar U`` (n, 2P) of a null vector."""
        lift = self.cm.lift
        n, r, P = lift.n, lift.Abar.shape[1], lift.ticks
        X = x[:n * r].reshape(n, r)
        U = x[n * r:].reshape(n, P)
        out: ComplexArray = np.einsum("nor,nr->no", lift.Cbar, X) + np.einsum(
            "nop,np->no", lift.Dbar, U)
        return out

    def law_part(self, v: ComplexArray) -> ComplexArray:
        lift = self.cm.lift
        return v[lift.n * lift.Abar.shape[1]:]


def pencil(cm: CharMatrix) -> Pencil:
    """The pencil of a characteristic matrix (its W entries, the robots' lifted maps)."""
    lift = cm.lift
    n, r, P = lift.n, lift.Abar.shape[1], lift.ticks
    X0 = 0
    U0 = n * r
    robots = np.arange(n)
    # mu - Abar blocks
    ra = (robots[:, None, None] * r + np.arange(r)[None, :, None])
    ca = (robots[:, None, None] * r + np.arange(r)[None, None, :])
    rows = [np.broadcast_to(ra, (n, r, r)).ravel(), ]
    cols = [np.broadcast_to(ca, (n, r, r)).ravel(), ]
    # -Bbar blocks (X rows, U cols) and the identity on U
    rb = np.broadcast_to(robots[:, None, None] * r + np.arange(r)[None, :, None], (n, r, P))
    cb = np.broadcast_to(U0 + robots[:, None, None] * P + np.arange(P)[None, None, :], (n, r, P))
    rows += [rb.ravel(), U0 + np.arange(n * P)]
    cols += [cb.ravel(), U0 + np.arange(n * P)]
    fixed = np.concatenate([(-lift.Bbar).ravel().astype(complex), np.ones(n * P, dtype=complex)])
    # -W Cbar (U rows, X cols) and -W Dbar (U rows, U cols), per entry of W
    E = cm.row.size
    rows += [np.repeat(U0 + cm.row, r), np.repeat(U0 + cm.row, P)]
    cols += [(X0 + cm.src[:, None] * r + np.arange(r)[None, :]).ravel(),
             (U0 + cm.src[:, None] * P + np.arange(P)[None, :]).ravel()]
    del E
    N = n * (r + P)
    pat = _Pattern(np.concatenate(rows), np.concatenate(cols), (N, N))
    return Pencil(cm, pat, fixed, int(fixed.size))
