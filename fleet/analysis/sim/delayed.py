"""The delayed terms of a block, read from the history: per robot the sum over its taps
of K s_tap(t - tau) at the block's query points, the exact step integrals of that
piecewise cubic, and the measurement noise the taps carry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.analysis.sim.history import History
from fleet.analysis.sim.kernels import lincomb
from fleet.analysis.sim.law import FracClass, GridClass
from fleet.analysis.sim.plan import SimPlan
from fleet.analysis.sim.problem import FloatArray

Combos = list[tuple[float, float]]
"""(a, b) per wanted combination a KJ1 + b KJ2 of the step integrals."""


@dataclass
class _Sums:
    """What a read adds up over the tap groups: Q, the combinations, the noise."""

    Q: FloatArray | None = None
    mom: list[FloatArray] = field(default_factory=list)
    nt: FloatArray | None = None


class DelayedReader:
    """Reads the delayed terms of ``plan``'s taps from ``hist``."""

    def __init__(self, plan: SimPlan, hist: History) -> None:
        self.hist = hist
        self.taps = plan.taps
        self.instant = plan.instant
        self.n, self.R, self.A, self.CA = plan.n, plan.runs, plan.n_axes, plan.cols
        self.h = plan.h

    def read(
        self,
        ks: int,
        cnt: int,
        r: int,
        combos: Combos | None,
        outs: list[FloatArray] | None = None,
    ) -> tuple[FloatArray, list[FloatArray], FloatArray | None]:
        """Delayed terms at query indices ks + r i (i < cnt), summed per robot.

        Returns Q (cnt, n, R, A) = sum over taps of K s_tap(t - tau); for r = 1, per
        (a, b) in ``combos``, a KJ1 + b KJ2 with the exact step integrals KJ1 = int Q dt
        and KJ2 = int (t_end - t) Q dt (cnt - 1, n, R, A); and the measurement noise
        of the taps plus the fresh own/instantaneous part (cnt, n, R, A) or None.
        ``outs`` optionally gives the arrays to write the combinations into.
        """
        n, R, A = self.n, self.R, self.A
        hist = self.hist
        acc = _Sums()
        if self.taps.grid:
            self._grid(acc, ks, cnt, r, combos, outs)
        for fc in self.taps.frac_classes:
            self._frac_class(acc, fc, ks, cnt, r, combos, outs)
        if self.taps.frac is not None:
            self._gathered(acc, ks, cnt, r, combos, outs)
        if acc.Q is None:
            acc.Q = np.zeros((cnt, n, R, A))
            if combos is not None:
                acc.mom = [np.zeros((cnt - 1, n, R, A)) for _ in combos]
                if outs is not None:
                    for o in outs:
                        o[...] = 0.0
                    acc.mom = list(outs)
        if hist.ebuf is not None and self.instant.kind != "zero":
            p = hist.pos(ks)
            last = r * (cnt - 1) + 1
            own = self.instant.apply(hist.ebuf[p : p + last : r])
            acc.nt = own if acc.nt is None else acc.nt + own
        return acc.Q, acc.mom, acc.nt

    def _to_time_major(self, out: Any, parts: int, cnt: int) -> FloatArray:
        """(n, parts * cnt * CA) from a sparse product -> (parts, cnt, n, R, A)."""
        arr = np.asarray(out, dtype=np.float64).reshape(self.n, parts, cnt, self.CA)
        tm = np.ascontiguousarray(arr.transpose(1, 2, 0, 3))
        return tm.reshape(parts, cnt, self.n, self.R, self.A)

    def _slope_at_zero(self, c: GridClass) -> FloatArray:
        """The taps of class ``c`` applied to the solution's slope at t = 0, (rows, CA)."""
        d0 = self.hist.dbuf[self.hist.pos(0)].reshape(self.n, self.CA)
        if c.rows is not None:
            d0 = d0[c.rows]
        return np.asarray(c.k_cols @ np.ascontiguousarray(d0), dtype=np.float64)

    # ------------------------------------------------------------------ on the grid

    def _grid(
        self,
        acc: _Sums,
        ks: int,
        cnt: int,
        r: int,
        combos: Combos | None,
        outs: list[FloatArray] | None,
    ) -> None:
        """On-grid taps: slices of the buffers, one sparse product."""
        n, R, A, CA, h = self.n, self.R, self.A, self.CA, self.h
        hist, taps = self.hist, self.taps
        last = r * (cnt - 1) + 1
        bufs = [hist.sbuf]
        if combos is not None:
            bufs.append(hist.dbuf)
            if hist.dlbuf is not None:
                bufs.append(hist.dlbuf)
        if hist.ebuf is not None:
            bufs.append(hist.ebuf)
        comps = len(bufs)
        X = np.empty((taps.n_grid, comps, cnt, CA))
        for c in taps.grid:
            p = hist.pos(ks - c.m)
            sl = slice(p, p + last, r)
            dst = X[c.off : c.off + c.size]
            for ci, buf in enumerate(bufs):
                src = buf[sl].reshape(cnt, n, CA)
                if c.rows is not None:
                    src = src[:, c.rows]
                dst[:, ci] = src.transpose(1, 0, 2)
        tm = self._to_time_major(taps.k_grid @ X.reshape(taps.n_grid, -1), comps, cnt)
        acc.Q = tm[0]
        if hist.ebuf is not None:
            acc.nt = tm[comps - 1]
        if combos is None:
            return
        left = tm[2] if hist.dlbuf is not None else tm[1]
        acc.mom = self._grid_moments(acc.Q, tm[1], left, combos, outs)
        for c in taps.grid if hist.dlbuf is None else []:
            # the step ending where t - tau = 0 must see the history's slope (0)
            i0 = c.m - ks
            if 1 <= i0 <= cnt - 1:
                corr = self._slope_at_zero(c).reshape(n, R, A)
                for mk, (ca, cb) in zip(acc.mom, combos, strict=True):
                    mk[i0 - 1] += (ca * h * h / 12.0 + cb * h**3 / 30.0) * corr

    def _grid_moments(
        self,
        Q: FloatArray,
        QD: FloatArray,
        QDL: FloatArray,
        combos: Combos,
        outs: list[FloatArray] | None = None,
    ) -> list[FloatArray]:
        """a KJ1 + b KJ2 per (a, b): step integrals of the Hermite cubic (values Q, slopes
        QD at each step's start, QDL at its end).

        KJ1 = h/2 (q0 + q1) + h^2/12 (d0 - d1), KJ2 = h^2 (7 q0 + 3 q1)/20 + h^3 (d0/20 - d1/30).
        """
        h = self.h
        qa, qb, da, db = Q[:-1], Q[1:], QD[:-1], QDL[1:]
        res = []
        tmp = np.empty_like(qa)
        for i, (a, b) in enumerate(combos):
            m = np.empty_like(qa) if outs is None else outs[i]
            if b == 0.0:
                np.add(qa, qb, out=m)
                m *= 0.5 * h * a
                np.subtract(da, db, out=tmp)
                tmp *= h * h * a / 12.0
            else:
                np.multiply(qa, 0.5 * h * a + 0.35 * h * h * b, out=m)
                np.multiply(qb, 0.5 * h * a + 0.15 * h * h * b, out=tmp)
                m += tmp
                np.multiply(da, h * h * a / 12.0 + h**3 * b / 20.0, out=tmp)
                m += tmp
                np.multiply(db, -(h * h * a / 12.0 + h**3 * b / 30.0), out=tmp)
            m += tmp
            res.append(m)
        return res

    # ------------------------------------------------------------------ one fraction

    def _frac_class(
        self,
        acc: _Sums,
        fc: FracClass,
        ks: int,
        cnt: int,
        r: int,
        combos: Combos | None,
        outs: list[FloatArray] | None,
    ) -> None:
        """Off-grid taps sharing one fraction: K applied to the raw history rows, then
        the Hermite weights (the same for all of them) on the robots it reaches."""
        tm = self._frac_rows(fc, ks, cnt, r, combos)
        ws = fc.ws
        if combos is not None:
            ps, pd = tm[0], tm[1]
            if self.hist.dlbuf is not None:
                pdl = tm[2]
            else:
                hits = [(-(ks - sb.m - 1), sb) for sb in fc.subs if 0 <= -(ks - sb.m - 1) <= cnt]
                pdl = self._left_slopes(pd, hits)
            sq = lincomb([ps[:-1], pd[:-1], ps[1:], pdl[1:]], ws)
            steps = cnt - 1
            terms = [
                ps[:steps],
                ps[1 : steps + 1],
                ps[2:],
                pd[:steps],
                pdl[1 : steps + 1],
                pd[1 : steps + 1],
                pdl[2:],
            ]
            mixes = [
                lincomb(terms, [a * w1 + b * w2 for w1, w2 in zip(fc.w1, fc.w2, strict=True)])
                for a, b in combos
            ]
        else:
            s_l, s_r, d_l, d_r = tm[0], tm[1], tm[2], tm[3]
            hits = []
            for sb in fc.subs if self.hist.dlbuf is None else []:
                i = -(ks - sb.m - 1) - 1  # query whose interval ends at t = 0
                if i >= 0 and i % r == 0 and i // r < cnt:
                    hits.append((i // r, sb))
            d_r = self._left_slopes(d_r, hits)
            sq = lincomb([s_l, d_l, s_r, d_r], ws)
            mixes = []
        en = tm[tm.shape[0] - 1][:cnt] if self.hist.ebuf is not None else None
        self._add_on_targets(acc, fc, cnt, combos, outs, sq, mixes, en)

    def _frac_rows(
        self, fc: FracClass, ks: int, cnt: int, r: int, combos: Combos | None
    ) -> FloatArray:
        """K times the history rows the class reads, (components, rows, targets, R, A):
        s and s' (and s' from the left) on the intervals read for the integrals, or s and
        s' at both ends of each query's interval; then the noise."""
        n, R, A, CA = self.n, self.R, self.A, self.CA
        hist = self.hist
        noisy = hist.ebuf is not None
        nrows = cnt + 1 if combos is not None else cnt
        ncomp = (2 + int(hist.dlbuf is not None) if combos is not None else 4) + int(noisy)
        X = np.empty((fc.size, ncomp, nrows, CA))
        if noisy and nrows > cnt:
            X[:, -1, cnt:] = 0.0  # the noise has one row fewer
        for sub in fc.subs:
            p = hist.pos(ks - sub.m - 1)  # history interval of the first query
            last = r * (cnt - 1) + 1
            dl = hist.dbuf if hist.dlbuf is None else hist.dlbuf
            if combos is not None:
                comps = [(hist.sbuf, slice(p, p + nrows)), (hist.dbuf, slice(p, p + nrows))]
                if hist.dlbuf is not None:
                    comps.append((hist.dlbuf, slice(p, p + nrows)))
            else:
                left, right = slice(p, p + last, r), slice(p + 1, p + last + 1, r)
                comps = [(hist.sbuf, left), (hist.sbuf, right), (hist.dbuf, left), (dl, right)]
            if hist.ebuf is not None:
                comps.append((hist.ebuf, slice(p, p + last, r)))  # ZOH: interval g's left end
            dst = X[sub.off : sub.off + sub.size]
            for ci, (buf, sl) in enumerate(comps):
                src = buf[sl].reshape(-1, n, CA)
                if sub.rows is not None:
                    src = src[:, sub.rows]
                dst[:, ci, : src.shape[0]] = src.transpose(1, 0, 2)
        nt_rows = fc.k.shape[0]
        out = np.asarray(fc.k @ X.reshape(fc.size, -1), dtype=np.float64)
        tm = np.ascontiguousarray(out.reshape(nt_rows, ncomp, nrows, CA).transpose(1, 2, 0, 3))
        return tm.reshape(ncomp, nrows, nt_rows, R, A)

    def _left_slopes(self, pd: FloatArray, rows_of_zero: list[tuple[int, GridClass]]) -> FloatArray:
        """The slopes from the left: a grid point read as the right end of an interval
        has the left slope, which differs only at t = 0 (history slope 0): take that tap
        class's d_0 out again on the rows that read it."""
        if not rows_of_zero:
            return pd
        pdl = pd.copy()
        nt_rows = pd.shape[1]
        for row, sub in rows_of_zero:
            pdl[row] -= self._slope_at_zero(sub).reshape(nt_rows, self.R, self.A)
        return pdl

    def _add_on_targets(
        self,
        acc: _Sums,
        fc: FracClass,
        cnt: int,
        combos: Combos | None,
        outs: list[FloatArray] | None,
        sq: FloatArray,
        mixes: list[FloatArray],
        en: FloatArray | None,
    ) -> None:
        """Add one class's terms on the robots it reaches."""
        n, R, A = self.n, self.R, self.A
        if acc.Q is None:
            acc.Q = np.zeros((cnt, n, R, A))
            if combos is not None:
                acc.mom = (
                    list(outs)
                    if outs is not None
                    else [np.zeros((cnt - 1, n, R, A)) for _ in combos]
                )
                for mk in acc.mom:
                    mk[...] = 0.0
        if en is not None and acc.nt is None:
            acc.nt = np.zeros((cnt, n, R, A))
        tg = fc.targets
        if tg is None:
            acc.Q += sq
            for mk, mix in zip(acc.mom, mixes, strict=False):
                mk += mix
            if en is not None and acc.nt is not None:
                acc.nt += en
        else:
            acc.Q[:, tg] += sq
            for mk, mix in zip(acc.mom, mixes, strict=False):
                mk[:, tg] += mix
            if en is not None and acc.nt is not None:
                acc.nt[:, tg] += en

    # ------------------------------------------------------------------ gathered

    def _gathered(
        self,
        acc: _Sums,
        ks: int,
        cnt: int,
        r: int,
        combos: Combos | None,
        outs: list[FloatArray] | None,
    ) -> None:
        """Off-grid taps of many fractions: gathered with per-tap indices."""
        fr = self.taps.frac
        assert fr is not None
        parts = self._gathered_rows(ks, cnt, r, combos is not None)
        rows = sum(part.shape[1] for part in parts)
        X2 = np.concatenate(parts, axis=1).reshape(fr.node.size, -1)
        tm2 = self._to_time_major(fr.k @ X2, 1, rows)[0]
        acc.Q = tm2[:cnt] if acc.Q is None else acc.Q + tm2[:cnt]
        pos = cnt
        if combos is not None:
            j1, j2 = tm2[pos : pos + cnt - 1], tm2[pos + cnt - 1 : pos + 2 * cnt - 2]
            for i, (ca, cb) in enumerate(combos):
                mix = ca * j1 + cb * j2
                if i < len(acc.mom):
                    acc.mom[i] += mix
                elif outs is not None:
                    outs[i][...] = mix
                    acc.mom.append(outs[i])
                else:
                    acc.mom.append(mix)
            pos += 2 * cnt - 2
        if self.hist.ebuf is not None:
            e2 = tm2[pos : pos + cnt]
            acc.nt = e2 if acc.nt is None else acc.nt + e2

    def _gathered_rows(self, ks: int, cnt: int, r: int, need_j: bool) -> list[FloatArray]:
        """Per tap, the interpolant at each query (and its two step integrals with
        ``need_j``), then the noise it carries: a list of (taps, rows, CA)."""
        fr = self.taps.frac
        assert fr is not None
        n, CA, hist = self.n, self.CA, self.hist
        g0 = ks - fr.m - 1  # history interval of each tap's first query
        flat_s = hist.sbuf.reshape(hist.L * n, CA)
        flat_d = hist.dbuf.reshape(hist.L * n, CA)
        start = (g0 - hist.base) * n + fr.node
        parts: list[FloatArray] = []
        if need_j:
            steps = cnt - 1
            idx = start[:, None] + n * np.arange(cnt + 1)[None, :]
            sb = np.take(flat_s, idx, axis=0)
            db = np.take(flat_d, idx, axis=0)
            o0 = -g0
            hit = (o0 >= 0) & (o0 <= cnt)
            dlft = db
            if hist.dlbuf is not None:
                dlft = np.take(hist.dlbuf.reshape(hist.L * n, CA), idx, axis=0)
            elif np.any(hit):
                dlft = db.copy()
                dlft[np.flatnonzero(hit), o0[hit]] = 0.0
            ws, w1, w2 = fr.ws, fr.w1, fr.w2
            parts.append(
                ws[0] * sb[:, :-1] + ws[1] * db[:, :-1] + ws[2] * sb[:, 1:] + ws[3] * dlft[:, 1:]
            )
            for wk in (w1, w2):
                parts.append(
                    wk[0] * sb[:, :steps]
                    + wk[1] * sb[:, 1 : steps + 1]
                    + wk[2] * sb[:, 2:]
                    + wk[3] * db[:, :steps]
                    + wk[4] * dlft[:, 1 : steps + 1]
                    + wk[5] * db[:, 1 : steps + 1]
                    + wk[6] * dlft[:, 2:]
                )
        else:
            il = start[:, None] + (n * r) * np.arange(cnt)[None, :]
            s_l = np.take(flat_s, il, axis=0)
            s_r = np.take(flat_s, il + n, axis=0)
            d_l = np.take(flat_d, il, axis=0)
            if hist.dlbuf is not None:
                d_r = np.take(hist.dlbuf.reshape(hist.L * n, CA), il + n, axis=0)
            else:
                d_r = np.take(flat_d, il + n, axis=0)
            right0 = (g0[:, None] + r * np.arange(cnt)[None, :] + 1) == 0
            if hist.dlbuf is None and np.any(right0):
                d_r = np.where(right0[:, :, None], 0.0, d_r)
            ws = fr.ws
            parts.append(ws[0] * s_l + ws[1] * d_l + ws[2] * s_r + ws[3] * d_r)
        if hist.ebuf is not None:
            flat_e = hist.ebuf.reshape(hist.L * n, CA)
            # zero-order hold: the latest sample at or before t - tau, interval g's left end
            ie = start[:, None] + (n * r) * np.arange(cnt)[None, :]
            parts.append(np.take(flat_e, ie, axis=0))
        return parts
