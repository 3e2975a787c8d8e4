"""The control law as coefficient tables: the instantaneous part P (links whose delay
counts as zero, and the fresh own state of the ``none`` model) and the delayed taps, a
tap being one robot's s = k1 (x - F) + k2 v seen through one delay, grouped so that a
block reads them as slices of the history."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp

from fleet.analysis.sim.kernels import equal_runs, hermite_weights
from fleet.analysis.sim.problem import BoolArray, FloatArray, IntArray

TINY_DELAY_STEPS = 1.0 / 16.0  # delays below dt/16 are treated as instantaneous
_GRID_TOL = 1e-9  # a delay within this many steps of the grid counts as on the grid
_MAX_FRAC_CLASSES = 16  # more distinct fractions: one vectorised gather instead

TapList = tuple[IntArray, IntArray, FloatArray, IntArray, FloatArray]
"""Per tap: robot read, robot whose law it enters, coefficient, whole steps m, fraction
theta; the delay is (m + 1 - theta) steps (theta = 1: on the grid)."""


@dataclass(frozen=True, eq=False)
class InstantPart:
    """P of u / (-zeta) = P s(t) + delayed taps, with the cheapest way to apply it."""

    csr: Any  # scipy csr (n x n)
    kind: Literal["zero", "diag", "sparse"]
    diag: FloatArray
    dense: FloatArray | None  # small fleets: scipy's per-call overhead dominates

    @property
    def n(self) -> int:
        return int(self.diag.size)

    def apply(self, s: FloatArray) -> FloatArray:
        """P s for s (..., n, R, A) (time-major) or (n, R, A)."""
        n = self.n
        if self.kind == "diag":
            shape = (n, 1, 1)
            out: FloatArray = self.diag.reshape(shape) * s
            return out
        if s.ndim == 3:
            if self.dense is not None:
                dense: FloatArray = (self.dense @ s.reshape(n, -1)).reshape(s.shape)
                return dense
            res = self.csr @ s.reshape(n, -1)
            return np.asarray(res, dtype=np.float64).reshape(s.shape)
        t = s.shape[0]
        xt = np.ascontiguousarray(s.reshape(t, n, -1).transpose(1, 0, 2)).reshape(n, -1)
        res = np.asarray(self.csr @ xt, dtype=np.float64).reshape(n, t, -1)
        return np.ascontiguousarray(res.transpose(1, 0, 2)).reshape(s.shape)


def instant_part(
    n: int,
    matched: bool,
    edges: tuple[IntArray, IntArray, FloatArray],
    tiny: BoolArray,
) -> InstantPart:
    """P from every link (targets, sources, weights) and the mask of the tiny ones."""
    tg, src, w = edges
    p_rows: list[IntArray] = []
    p_cols: list[IntArray] = []
    p_vals: list[FloatArray] = []
    ti, ts, tw = tg[tiny], src[tiny], w[tiny]
    if matched:
        p_rows += [ti, ti]
        p_cols += [ti, ts]
        p_vals += [tw, -tw]
    else:
        p_rows += [ti, tg]
        p_cols += [ts, tg]
        p_vals += [-tw, w]  # the own term of every link is fresh
    pm = sp.coo_array(
        (np.concatenate(p_vals), (np.concatenate(p_rows), np.concatenate(p_cols))),
        shape=(n, n),
    ).tocsr()
    pm.sum_duplicates()
    pm.eliminate_zeros()
    coo = pm.tocoo()
    kind: Literal["zero", "diag", "sparse"]
    if pm.nnz == 0:
        kind = "zero"
    elif bool(np.all(coo.row == coo.col)):
        kind = "diag"
    else:
        kind = "sparse"
    return InstantPart(
        csr=pm,
        kind=kind,
        diag=np.asarray(pm.diagonal(), dtype=np.float64),
        dense=pm.toarray() if kind == "sparse" and n <= 128 else None,
    )


@dataclass(frozen=True, eq=False)
class GridClass:
    """Taps on the step grid sharing one delay of m steps: slices of the buffer."""

    m: int
    rows: IntArray | None  # the tap robots, None = all robots in order
    off: int
    size: int
    k_cols: Any  # csr (n x size): this class's columns of the grid tap matrix


@dataclass(frozen=True, eq=False)
class FracClass:
    """Taps between grid points sharing one fraction theta of a step: their delays are
    (m + 1 - theta) dt for a few m (``subs``, slices of the buffer), and they share
    Hermite weights, applied once after the sparse product on the robots it reaches."""

    subs: list[GridClass]  # per m: tap robots, offset, size, columns for t = 0
    targets: IntArray | None  # robots with a nonzero coefficient, None = all
    size: int
    k: Any  # csr (targets x size)
    ws: list[float]
    w1: list[float]
    w2: list[float]


@dataclass(frozen=True, eq=False)
class FracTaps:
    """Taps between grid points: gathered with per-tap indices and Hermite weights."""

    node: IntArray
    m: IntArray
    ws: list[FloatArray]
    w1: list[FloatArray]
    w2: list[FloatArray]
    k: Any  # csr (n x taps)


@dataclass(frozen=True, eq=False)
class DelayedTaps:
    """Every delayed tap, as read by a block: on-grid classes (``grid``, with their
    matrix ``k_grid`` of ``n_grid`` columns), then either off-grid classes sharing a
    fraction or, beyond 16 fractions, one gathered set (``frac``)."""

    taps: TapList  # every tap, one per (link, end) (the fast path's input)
    m_min: int
    m_max: int
    grid: tuple[GridClass, ...]
    k_grid: Any  # csr (n x n_grid), None without on-grid taps
    n_grid: int
    frac_classes: tuple[FracClass, ...]
    frac: FracTaps | None
    n_taps: int  # distinct (delay, robot) taps


def tap_list(
    matched: bool, delayed: tuple[IntArray, IntArray, FloatArray, FloatArray], h: float
) -> TapList:
    """The taps of the delayed links (targets, sources, weights, delays) at step h."""
    dtg, dsrc, dw, dtau = delayed
    ratio = dtau / h
    m = np.floor(ratio + _GRID_TOL).astype(np.intp)
    phi = ratio - m
    phi[np.abs(phi) < _GRID_TOL] = 0.0
    theta = np.round(1.0 - phi, 12)
    if matched:
        return (
            np.concatenate([dtg, dsrc]),
            np.concatenate([dtg, dtg]),
            np.concatenate([dw, -dw]),
            np.concatenate([m, m]),
            np.concatenate([theta, theta]),
        )
    return dsrc, dtg, -dw, m, theta


def delayed_taps(n: int, taps: TapList, h: float) -> DelayedTaps:
    """Group the taps: column c of K holds tap c's coefficients in every robot's
    u / (-zeta); taps of one delay are adjacent columns."""
    t_node, t_row, t_val, t_m, t_th = taps
    m_min = int(t_m.min()) if t_m.size else 0
    m_max = int(t_m.max()) if t_m.size else 0
    if not t_node.size:
        return DelayedTaps(taps, m_min, m_max, (), None, 0, (), None, 0)
    keys = np.stack(
        [
            (t_th < 1.0).astype(np.float64),
            t_m.astype(np.float64),
            t_th,
            t_node.astype(np.float64),
        ],
        axis=1,
    )
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    kall = sp.coo_array((t_val, (t_row, inv.reshape(-1))), shape=(n, uniq.shape[0])).tocsc()
    n_grid = int(np.sum(uniq[:, 0] == 0))
    u_m = uniq[:, 1].astype(np.intp)
    u_node = uniq[:, 3].astype(np.intp)
    grid: list[GridClass] = []
    for a, b in equal_runs(u_m[:n_grid]) if n_grid else []:
        nodes = u_node[a:b]
        grid.append(
            GridClass(
                m=int(u_m[a]),
                rows=None if nodes.size == n else nodes,
                off=int(a),
                size=int(b - a),
                k_cols=kall[:, a:b].tocsr(),
            )
        )
    thetas: FloatArray = np.unique(uniq[n_grid:, 2]) if n_grid < uniq.shape[0] else uniq[:0, 2]
    frac_classes: tuple[FracClass, ...] = ()
    frac = None
    if 0 < len(thetas) <= _MAX_FRAC_CLASSES:
        frac_classes = tuple(
            _frac_class(kall, uniq, u_m, u_node, float(th_c), h) for th_c in thetas
        )
    elif n_grid < uniq.shape[0]:
        ws, w1, w2 = hermite_weights(uniq[n_grid:, 2], h)
        shape = (-1, 1, 1)
        frac = FracTaps(
            node=u_node[n_grid:],
            m=u_m[n_grid:],
            ws=[np.asarray(x, dtype=np.float64).reshape(shape) for x in ws],
            w1=[np.asarray(x, dtype=np.float64).reshape(shape) for x in w1],
            w2=[np.asarray(x, dtype=np.float64).reshape(shape) for x in w2],
            k=kall[:, n_grid:].tocsr(),
        )
    return DelayedTaps(
        taps=taps,
        m_min=m_min,
        m_max=m_max,
        grid=tuple(grid),
        k_grid=kall[:, :n_grid].tocsr() if n_grid else None,
        n_grid=n_grid,
        frac_classes=frac_classes,
        frac=frac,
        n_taps=int(uniq.shape[0]),
    )


def _frac_class(
    kall: Any, uniq: FloatArray, u_m: IntArray, u_node: IntArray, theta: float, h: float
) -> FracClass:
    """The off-grid taps of fraction ``theta`` (columns of ``kall``, keys ``uniq``)."""
    n = kall.shape[0]
    sel = np.flatnonzero((uniq[:, 0] > 0) & (uniq[:, 2] == theta))
    kc = kall[:, sel].tocsr()
    hit = np.flatnonzero(np.diff(kc.indptr) > 0)
    sm = u_m[sel]
    subs = []
    for a, b in equal_runs(sm):
        nodes = u_node[sel[a:b]]
        cols = kall[:, sel[a:b]].tocsr()
        subs.append(
            GridClass(
                m=int(sm[a]),
                rows=None if nodes.size == n else nodes,
                off=int(a),
                size=int(b - a),
                k_cols=cols if hit.size == n else cols[hit],
            )
        )
    ws, w1, w2 = hermite_weights(np.array([theta]), h)
    return FracClass(
        subs=subs,
        targets=None if hit.size == n else hit,
        size=int(sel.size),
        k=kc if hit.size == n else kc[hit],
        ws=[float(x[0]) for x in ws],
        w1=[float(x[0]) for x in w1],
        w2=[float(x[0]) for x in w2],
    )
