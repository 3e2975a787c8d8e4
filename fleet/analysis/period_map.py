"""The loop from one period's start to the next on the smallest state the law needs: the
robots' period-start states and the part of each input still owed by earlier periods.

The whole spectrum of the as-built loop was taken on the monodromy of
:func:`fleet.analysis.tick_model.sparse_steps`: every robot's state plus its delay line,
two slots (position, velocity) for every tick a neighbour may read back. Most of those
slots only add eigenvalues 0 (385 of 825 on the 50-robot bench fleet), yet the dense
eigenvalue routine pays for all of them, cubically.

The same loop at period boundaries. With the lifted robots of :class:`Lifted` (``X' =
Abar X + Bbar U``, ``Y = Cbar X + Dbar U``) and the law ``U[p] = sum_q W_q Y[p - q]``
(``W_q``: the reads ``q`` periods back, :func:`char_matrix`'s entries with ``power =
-q``), the reads of earlier periods are carried as their sums ``V_q[p] = sum over q' >=
q of W_q' Y[p - q' + q - 1]``, one number per input they reach:

    U     = G (W_0 Cbar X + V_1),            G = (I - W_0 Dbar)^-1 (the sender first)
    X'    = Abar X + Bbar U
    V_q'  = W_q Y + V_{q+1}                  (V_{Q+1} = 0)

on ``(X, V_1, ..., V_Q)``, each ``V_q`` only on the inputs some read of ``q`` or more
periods back reaches: at most ``n P`` numbers however many neighbours and history reads
feed them, against two a tick of history a robot for the delay lines.

Why it is exact. Let ``T`` take the monodromy's state (robots, delay lines) to ``(X,
V)``; then ``T phi = M T``. A state in ``ker T`` has ``X = 0`` and nothing owed, so it
drives no input and its lines empty: ``phi`` is nilpotent there. And ``M``'s image lies
in ``T``'s range after ``Q`` periods. So the non-zero eigenvalues of ``M`` and ``phi``
are the same, with their multiplicities; only the count of zeros differs
(``tests/analysis/test_period_map.py`` compares both spectra on fleets and draws).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from fleet.analysis.tick_model import CharMatrix

__all__ = ["PeriodMap", "period_map"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class PeriodMap:
    """``M`` on ``(X, V_1, ..., V_Q)`` and the translation's fixed vector ``e`` (``M e =
    e``: every position moved by one, nothing else)."""

    matrix: FloatArray
    translation: FloatArray

    @property
    def size(self) -> int:
        return int(self.translation.size)


def period_map(cm: CharMatrix, positions: FloatArray) -> PeriodMap:
    """The period map of ``cm``'s law (module doc). ``positions`` (n, r) marks each
    robot's position slots (:class:`~fleet.analysis.tick_model.RobotBlocks`'s ``pos``)."""
    lift = cm.lift
    n, r, P = lift.n, lift.Abar.shape[1], lift.ticks
    nx, nu, ny = n * r, n * P, 2 * n * P
    Q = int(-cm.power.min(initial=0))
    # the reads q periods back, W[q] (n P x 2 n P), a few per cent full
    cols = cm.src * 2 * P + cm.out
    W = [sp.csr_matrix((cm.weight[cm.power == -q], (cm.row[cm.power == -q],
                                                    cols[cm.power == -q])), shape=(nu, ny))
         for q in range(Q + 1)]
    # the inputs each V_q reaches: those with a read q or more periods back
    reads = np.zeros((Q + 2, nu), dtype=bool)
    for q in range(Q, 0, -1):
        reads[q] = reads[q + 1] | (np.diff(W[q].indptr) > 0)
    rows = [np.flatnonzero(reads[q]) for q in range(1, Q + 1)]
    sizes = [len(x) for x in rows]
    off = np.concatenate([[nx], nx + np.cumsum(sizes)]).astype(np.int64)
    N = int(off[-1])
    v1 = slice(nx, nx + (sizes[0] if Q else 0))
    # U = Kx X + Kv V_1 = (I - W_0 Dbar)^-1 [W_0 Cbar | the inputs of V_1]
    rhs = np.zeros((nu, nx + (sizes[0] if Q else 0)))
    rhs[:, :nx] = W[0] @ _blockdiag(lift.Cbar)
    if Q:
        rhs[rows[0], nx + np.arange(sizes[0])] = 1.0
    K = np.linalg.solve(np.eye(nu) - W[0] @ _blockdiag(lift.Dbar), rhs)  # [Kx | Kv]
    # Y = Cbar X + Dbar U (n 2P x (X, V_1))
    Y = _blocks_times(lift.Dbar, K)
    Y[:, :nx] += _blockdiag(lift.Cbar)
    M = np.zeros((N, N))
    M[:nx, :v1.stop] = _blocks_times(lift.Bbar, K)
    M[:nx, :nx] += _blockdiag(lift.Abar)
    for q in range(1, Q + 1):
        rq = rows[q - 1]
        here = slice(int(off[q - 1]), int(off[q]))
        M[here, :v1.stop] = W[q][rq] @ Y
        if q < Q:
            # V_{q+1} adds into V_q' on its own inputs (a subset of V_q's)
            nxt = rows[q]
            at = np.searchsorted(rq, nxt)
            M[off[q - 1] + at, off[q] + np.arange(len(nxt))] += 1.0
    # the translation: every position (and every published position) moved by one
    eY = np.tile(np.array([1.0, 0.0]), n * P)
    e = np.zeros(N)
    e[:nx] = np.asarray(positions, dtype=float).reshape(nx)
    for q in range(1, Q + 1):
        e[off[q - 1]:off[q]] = _owed(W, q, rows[q - 1], eY)
    return PeriodMap(M, e)


def _owed(W: list[sp.csr_matrix], q: int, rows: IntArray, eY: FloatArray) -> FloatArray:
    """What a constant output ``eY`` leaves owed in ``V_q``: sum over q' >= q of
    ``W_q' eY``."""
    out: FloatArray = sum((W[k] @ eY for k in range(q, len(W))), np.zeros(W[0].shape[0]))
    return out[rows]


def _blocks_times(blocks: FloatArray, X: FloatArray) -> FloatArray:
    """The block-diagonal matrix of ``blocks`` (n, a, b) times ``X``: (n b, m) -> (n a, m)."""
    n, a, b = blocks.shape
    out: FloatArray = np.matmul(blocks, X.reshape(n, b, X.shape[1])).reshape(n * a, X.shape[1])
    return out


def _blockdiag(blocks: FloatArray) -> FloatArray:
    """The (n a) x (n b) block-diagonal matrix of n blocks (n, a, b)."""
    n, a, b = blocks.shape
    out = np.zeros((n, a, n, b))
    idx = np.arange(n)
    out[idx, :, idx, :] = blocks
    return out.reshape(n * a, n * b)
