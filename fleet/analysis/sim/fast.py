"""The fast exact path: the matched law without instantaneous links, with constant zeta,
no noise and continuous control, one block as a sparse product and a few dense products
with a precomputed block map (or, for small fleets, one product with the lifted map)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fleet.analysis.sim.kernels import hermite_weights
from fleet.analysis.sim.law import TapList
from fleet.analysis.sim.plan import BUFFER_ELEMS
from fleet.analysis.sim.problem import FloatArray, IntArray

try:  # scipy's csr x dense kernel, called directly: scipy's wrapper costs ~10 us per call
    from scipy.sparse._sparsetools import csr_matvecs
except ImportError:  # pragma: no cover
    csr_matvecs = None


def fast_matrix(
    theta: float, Bk: int, h: float, k1: float, k2: float, z: float
) -> tuple[FloatArray, FloatArray]:
    """Block map of one delay class on the fast path.

    Input rows (per robot, after the taps are summed with the link weights): v and s at
    the block start k0 (first class only; s0 itself and v0 in v are added afterwards),
    then, interleaved, the delayed
    s and s' on the Bk + 2 history rows the block reads (row r is grid index
    k0 - m - 1 + r for a tap of delay (m + 1 - theta) dt). Returns ``(msd, mv)``:
    ``msd`` (2 + 2 (Bk + 2), 2 Bk) gives s and s' (interleaved) at k0 + 1 .. k0 + Bk,
    ``mv`` (2 + 2 (Bk + 2), Bk) gives v there. This is the general path's exact block
    arithmetic (``Integrator._block_exact``) folded into matrices: the exact step
    integrals of the delayed Hermite interpolant, the two prefix sums, s' = k1 v + k2 u;
    with the constant zeta folded in.
    """
    ws_a, w1_a, w2_a = hermite_weights(np.array([theta]), h)
    ws = [float(x[0]) for x in ws_a]
    rows = 2 + 2 * (Bk + 2)
    j = np.arange(Bk)
    c1 = np.zeros((rows, Bk))
    c2 = np.zeros((rows, Bk))
    cq = np.zeros((rows, Bk))

    def s_(r: IntArray) -> IntArray:
        out: IntArray = 2 + 2 * r
        return out

    def d_(r: IntArray) -> IntArray:
        out: IntArray = 3 + 2 * r
        return out

    for c, wk_a in ((c1, w1_a), (c2, w2_a)):
        wk = [float(x[0]) for x in wk_a]
        c[s_(j), j] += wk[0]
        c[s_(j + 1), j] += wk[1]
        c[s_(j + 2), j] += wk[2]
        c[d_(j), j] += wk[3]
        c[d_(j + 1), j] += wk[4] + wk[5]  # dL = dR away from t = 0
        c[d_(j + 2), j] += wk[6]
    # the delayed term at the step's end k0 + j + 1 (interval g + 1 = row j + 1)
    cq[s_(j + 1), j] += ws[0]
    cq[d_(j + 1), j] += ws[1]
    cq[s_(j + 2), j] += ws[2]
    cq[d_(j + 2), j] += ws[3]
    wm = -z * c1  # v increment of each step
    gm = -z * (k2 * c1 + k1 * c2)  # s increment of each step, without k1 h v_prev
    upper = np.triu(np.ones((Bk, Bk)))  # [l, j] = 1 for l <= j: prefix sum
    lag = j[None, :] - j[:, None]
    t2 = np.where(lag > 0, lag, 0).astype(np.float64)  # [l, j] = j - l for l < j
    mv = wm @ upper
    ms = gm @ upper + (k1 * h) * (wm @ t2)
    ms[0] += k1 * h * (j + 1.0)
    md = k1 * mv - (z * k2) * cq
    md[0] += k1
    # v0 and s0 themselves are added after the product (FastExact.block): summed inside
    # it, each small increment would be rounded against them (an s' error of that order
    # is harmless: it enters the interpolant multiplied by a step)
    msd = np.empty((rows, 2 * Bk))
    msd[:, 0::2] = ms
    msd[:, 1::2] = md
    return msd, mv


@dataclass
class FastSub:
    """Taps of one fast-path class sharing one delay of (m + 1 - theta) steps."""

    m: int
    nodes: IntArray | None  # None = all robots in order
    off: int
    size: int


@dataclass
class FastLayout:
    """The fast path's work arrays for one block length Bk."""

    Bk: int
    X: FloatArray  # (taps + n, CA, 2 + 2 (Bk + 2)): v0, s0, then history windows
    wins: list[FloatArray]  # per sub: its rows of X as (size, CA, Bk + 2, 2)
    ident: FloatArray  # X's last n rows (v and s at the block start in the first 2 cols)
    res: FloatArray  # (classes * n, CA * (2 + 2 (Bk + 2))): the tap sums
    msd: list[FloatArray]  # per class: s, s' map (see fast_matrix)
    mv: list[FloatArray]  # per class: v map
    pieces: list[tuple[int, int, int]]  # (first output, end output, input columns used)
    mv_rows: dict[tuple[int, ...], list[FloatArray]]  # v map at chosen steps, per class


@dataclass
class Lift:
    """One fast-path block as a single matrix on the state (small fleets)."""

    Bk: int
    m: FloatArray  # (3 n Bk, n (2 hist + 1)): new s, s' rows, then v rows
    z: FloatArray  # (n (2 hist + 1), CA) work: the state
    out: FloatArray  # (3 n Bk, CA) work: the product


class FastExact:
    """The matched law without instantaneous links, constant zeta, no noise, continuous
    control: a block is one sparse product (taps summed per robot with the link weights,
    on copies of the history windows) and a few dense products with a precomputed block
    map (``fast_matrix``) that write s and s' straight into the history. The history is
    robot-major, (n, CA, time, [s, s']), so the windows are contiguous slices and
    nothing is transposed. The map is lower triangular in time (a step reads only the
    rows before it), so it is applied in a few pieces that skip the zero part. With
    ``lift`` (the plan's choice for small fleets) a block is one product instead.

    Grid point 0 keeps two slopes (the history's 0 from the left, the solution's from
    the right); blocks reading it run on the general path, so this one starts at the
    first block start >= m_max + 2.
    """

    def __init__(
        self,
        n: int,
        CA: int,
        h: float,
        k1: float,
        k2: float,
        z: float,
        taps: TapList,
        hist: int,
        B: int,
        lift: bool,
    ) -> None:
        t_node, t_row, t_val, t_m, t_th = taps
        self.n, self.CA, self.h, self.k1, self.k2, self.z = n, CA, h, k1, k2, z
        self.hist = hist
        self.B = B
        self.thetas = [float(t) for t in np.unique(t_th)]
        self.subs: list[FastSub] = []
        rows: list[IntArray] = []
        cols: list[IntArray] = []
        vals: list[FloatArray] = []
        off = 0
        for ci, th in enumerate(self.thetas):
            in_c = t_th == th
            for mm in np.unique(t_m[in_c]):
                sel = in_c & (t_m == mm)
                nodes = np.unique(t_node[sel])
                full = n <= 64 or 2 * nodes.size >= n
                size = n if full else int(nodes.size)
                pos = t_node[sel] if full else np.searchsorted(nodes, t_node[sel])
                self.subs.append(FastSub(int(mm), None if full else nodes, off, size))
                rows.append(ci * n + t_row[sel])
                cols.append(off + pos)
                vals.append(t_val[sel])
                off += size
        self.ntaps = off
        # identity block: v and s at the block start pass through to the first class
        rows.append(np.arange(n))
        cols.append(off + np.arange(n))
        vals.append(np.ones(n))
        k = sp.coo_array(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(len(self.thetas) * n, off + n),
        ).tocsr()
        k.sum_duplicates()
        self.k = k
        chunk = max(4 * B, min(4096, 4 * BUFFER_ELEMS // max(1, 2 * n * CA)))
        self.L = hist + chunk + 1
        self.hr = np.empty((n, CA, self.L, 2))
        self.base = 0  # global step index of hr's time column 0
        self.v0 = np.empty((n, CA))  # v and s at the current block start
        self.s0 = np.empty((n, CA))
        self._layouts: dict[int, FastLayout] = {}
        # pieces skip the zero half of the triangular map; on short blocks or few rows
        # the extra products cost more than they skip (measured: 100-ring, dt 0.01)
        self._pieces = 1 if n * CA < 16 or B < 16 else (2 if n * CA < 64 else 4)
        # v at every step costs less than choosing the steps (few rows, or short blocks)
        self.all_v = n * CA < 64 or B < 16
        self._args = (h, k1, k2, z, taps)
        # small fleets (``lift``): one dense product per block; it always gives every v
        self.lift: Lift | None = None
        if lift:
            self.lift = self._build_lift(B)
            self.all_v = True

    def start(self, k0: int, sbuf: FloatArray, dbuf: FloatArray, pos0: int, v: FloatArray) -> None:
        """Take over the general path's history up to grid index k0 (at ``pos0``)."""
        n, CA, hist = self.n, self.CA, self.hist
        a = pos0 - hist + 1
        self.hr[:, :, :hist, 0] = sbuf[a : pos0 + 1].reshape(hist, n, CA).transpose(1, 2, 0)
        self.hr[:, :, :hist, 1] = dbuf[a : pos0 + 1].reshape(hist, n, CA).transpose(1, 2, 0)
        self.base = k0 - hist + 1
        self.v0[...] = v.reshape(n, CA)
        self.s0[...] = self.hr[:, :, hist - 1, 0]

    def layout(self, Bk: int) -> FastLayout:
        lay = self._layouts.get(Bk)
        if lay is not None:
            return lay
        n, CA = self.n, self.CA
        wd = 2 + 2 * (Bk + 2)
        X = np.zeros((self.ntaps + n, CA, wd))
        xw = X[:, :, 2:].reshape(self.ntaps + n, CA, Bk + 2, 2)
        assert np.shares_memory(xw, X)
        msd: list[FloatArray] = []
        mv: list[FloatArray] = []
        for ci, th in enumerate(self.thetas):
            a, b = fast_matrix(th, Bk, self.h, self.k1, self.k2, self.z)
            if ci:
                a[:2] = 0.0  # v0 and s0 enter once, through the first class
                b[:2] = 0.0
            msd.append(a)
            mv.append(b)
        # pieces of the output steps, each reading only the input rows it needs
        cuts = np.unique(np.linspace(0, Bk, min(self._pieces, Bk) + 1).round().astype(int))
        used = np.any(np.stack(msd) != 0.0, axis=0)  # (wd, 2 Bk)
        pieces = []
        for j0, j1 in itertools.pairwise(cuts):
            nz = np.flatnonzero(used[:, 2 * j0 : 2 * j1].any(axis=1))
            pieces.append((int(j0), int(j1), int(nz[-1]) + 1 if nz.size else 1))
        lay = FastLayout(
            Bk=Bk,
            X=X,
            wins=[xw[sb.off : sb.off + sb.size] for sb in self.subs],
            ident=X[self.ntaps :],
            res=np.zeros((len(self.thetas) * n, CA * wd)),
            msd=msd,
            mv=mv,
            pieces=pieces,
            mv_rows={},
        )
        self._layouts[Bk] = lay
        return lay

    def block(self, k0: int, Bk: int, vrows: IntArray | None) -> tuple[FloatArray, FloatArray]:
        """Advance Bk steps from k0, writing s and s' at k0 + 1 .. k0 + Bk into the history.

        Returns that block of the history, (n, CA, Bk, 2), and v at the block steps
        ``vrows`` (0 = k0 + 1; the last must be Bk - 1; None = all), (n CA, len(vrows)).
        """
        n, CA, hr = self.n, self.CA, self.hr
        p0 = k0 - self.base
        if p0 + Bk >= self.L:
            a = p0 - (self.hist - 1)
            hr[:, :, : self.hist] = hr[:, :, a : a + self.hist]
            self.base += a
            p0 -= a
        if self.lift is not None and Bk == self.lift.Bk:
            return self._block_lifted(p0)
        lay = self._layouts.get(Bk) or self.layout(Bk)
        w = Bk + 2
        for sb, win in zip(self.subs, lay.wins, strict=True):
            q = p0 - sb.m - 1
            if sb.nodes is None:
                win[...] = hr[:, :, q : q + w]
            else:
                win[...] = hr[sb.nodes, :, q : q + w]
        lay.ident[:, :, 0] = self.v0
        res = lay.res
        k = self.k
        if csr_matvecs is not None:
            res.fill(0.0)
            csr_matvecs(
                k.shape[0],
                k.shape[1],
                res.shape[1],
                k.indptr,
                k.indices,
                k.data,
                lay.X.reshape(-1),
                res.reshape(-1),
            )
        else:  # pragma: no cover - scipy without the private kernel
            res[...] = k @ lay.X.reshape(lay.X.shape[0], -1)
        nca = n * CA
        wd = lay.msd[0].shape[0]
        r3 = res.reshape(-1, nca, wd)
        blk = hr[:, :, p0 + 1 : p0 + 1 + Bk]
        dst = blk.reshape(nca, 2 * Bk)
        for ci, m_sd in enumerate(lay.msd):
            rc = r3[ci]
            for j0, j1, c in lay.pieces:
                part = dst[:, 2 * j0 : 2 * j1]
                if ci == 0:
                    np.matmul(rc[:, :c], m_sd[:c, 2 * j0 : 2 * j1], out=part)
                else:
                    part += rc[:, :c] @ m_sd[:c, 2 * j0 : 2 * j1]
        if vrows is None:
            mvr = lay.mv
        else:
            key = tuple(vrows.tolist())
            mvr = lay.mv_rows.get(key)  # type: ignore[assignment]
            if mvr is None:
                mvr = [np.ascontiguousarray(mt[:, vrows]) for mt in lay.mv]
                if len(lay.mv_rows) < 256:
                    lay.mv_rows[key] = mvr
        vr = r3[0] @ mvr[0]
        for ci in range(1, len(mvr)):
            vr += r3[ci] @ mvr[ci]
        s_new = dst[:, 0::2]
        s_new += self.s0.reshape(nca, 1)
        vr += self.v0.reshape(nca, 1)
        self.s0[...] = blk[:, :, -1, 0]
        self.v0[...] = vr[:, -1].reshape(n, CA)
        return blk, vr

    def _build_lift(self, Bk: int) -> Lift:
        """The block as one matrix: run it once on every unit vector of the state.

        The state of one column is the last ``hist`` rows of s, s' of every robot and v
        at the block start (s at the block start is the last row); the block is linear
        in it, so probing a copy of this path with one column per unit vector gives
        the exact matrix of this path's own arithmetic (up to summation order).
        """
        n, hist = self.n, self.hist
        d = n * (2 * hist + 1)
        probe = FastExact(n, d, *self._args, hist, Bk, lift=False)
        eye = np.eye(d)
        w = eye[: 2 * n * hist].reshape(n, hist, 2, d)  # state index (i, r, j) -> column
        probe.hr.fill(0.0)  # a read past the state would show as a wrong map, not garbage
        probe.hr[:, :, :hist, :] = w.transpose(0, 3, 1, 2)
        probe.base = 0
        probe.v0[...] = eye[2 * n * hist :]
        probe.s0[...] = probe.hr[:, :, hist - 1, 0]
        blk, vr = probe.block(hist - 1, Bk, None)
        # rows: s, s' of every (robot, step) in hr order, then v of every (robot, step)
        m_sd = blk.transpose(0, 2, 3, 1).reshape(2 * n * Bk, d)
        m_v = vr.reshape(n, d, Bk).transpose(0, 2, 1).reshape(n * Bk, d)
        CA = self.CA
        return Lift(
            Bk=Bk,
            m=np.ascontiguousarray(np.vstack([m_sd, m_v])),
            z=np.empty((d, CA)),
            out=np.empty((3 * n * Bk, CA)),
        )

    def _block_lifted(self, p0: int) -> tuple[FloatArray, FloatArray]:
        lift = self.lift
        assert lift is not None
        n, CA, hist, Bk, hr = self.n, self.CA, self.hist, lift.Bk, self.hr
        z = lift.z
        win = hr[:, :, p0 - hist + 1 : p0 + 1, :]  # (n, CA, hist, 2)
        z[: 2 * n * hist].reshape(n, hist, 2, CA)[...] = win.transpose(0, 2, 3, 1)
        z[2 * n * hist :] = self.v0
        out = lift.out
        np.matmul(lift.m, z, out=out)
        blk = hr[:, :, p0 + 1 : p0 + 1 + Bk]
        blk[...] = out[: 2 * n * Bk].reshape(n, Bk, 2, CA).transpose(0, 3, 1, 2)
        vr = out[2 * n * Bk :].reshape(n, Bk, CA).transpose(0, 2, 1).reshape(n * CA, Bk)
        self.s0[...] = blk[:, :, -1, 0]
        self.v0[...] = vr[:, -1].reshape(n, CA)
        return blk, vr

    def kill(self, runs: IntArray, R: int) -> None:
        """Runs that diverged: NaN from here on."""
        A = self.CA // R
        self.hr.reshape(self.n, R, A, self.L, 2)[:, runs] = np.nan
        self.v0.reshape(self.n, R, A)[:, runs] = np.nan
        self.s0.reshape(self.n, R, A)[:, runs] = np.nan
