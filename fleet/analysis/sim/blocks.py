"""The general path's blocks: advance the state a block of steps at once, reading the
delayed terms from the history and writing the new s and s' into it.

* ``matched`` without instantaneous links: u over a step *is* the delayed interpolant,
  so v and s follow from its exact step integrals and two prefix sums;
* ``none``: per robot a 2x2 linear ODE, advanced with its exact matrix exponential and a
  3-point Gauss rule on the forcing's cubic, solved over the block by a parallel scan;
* instantaneous links: classical RK4 per step;
* ``sampled_rate_hz``: u computed at each sample and held.

The law's damping ``-k3 v`` (k3 > 0) is a fresh own term: it joins the 2x2 ODE's
velocity coefficient (``v' = -p y - (q + k3) v + forcing``, ``matched`` with p = q = 0),
so ``matched`` then takes the scan as ``none`` does; RK4 and the sampled loop add it to
u at each evaluation.
"""

from __future__ import annotations

import numpy as np
import numpy.polynomial.polynomial as npoly

from fleet.analysis.sim.delayed import DelayedReader
from fleet.analysis.sim.history import History
from fleet.analysis.sim.kernels import GAUSS_W, GAUSS_X, H00, H01, H10, H11, expm2, prefix
from fleet.analysis.sim.plan import SimPlan
from fleet.analysis.sim.problem import FloatArray, IntArray


class Integrator:
    """The state of a run on the general path, its history and the blocks that
    advance them.

    ``y`` = x - F and ``v``, (n, R, A), at the current block start (the start state
    given); ``u_held`` and ``z_held``: the sampled controller's held u and zeta.
    """

    def __init__(self, plan: SimPlan, y: FloatArray, v: FloatArray) -> None:
        self.instant = plan.instant
        self.n, self.R, self.A = plan.n, plan.runs, plan.n_axes
        self.h, self.r = plan.h, plan.sample_every
        self.k1, self.k2 = plan.problem.k1, plan.problem.k2
        self.k3 = plan.problem.k3  # the fresh damping -k3 v, not scaled by zeta
        self.const_zeta = plan.const_zeta
        self.y = y
        self.v = v
        self.s0 = self.k1 * y + self.k2 * v  # at t = 0
        self.hist = History(plan, self.s0)
        self.reader = DelayedReader(plan, self.hist)
        self.u_held = np.zeros((self.n, self.R, self.A))
        self.z_held = np.ones(self.R)
        self._scan: tuple[FloatArray, ...] | None = None  # constant zeta: the exponentials

    def _zeta_scale(self, arr: FloatArray, Z: FloatArray) -> None:
        """arr *= -zeta, zeta per step (rows of Z) and run."""
        if self.const_zeta:
            arr *= -float(Z[0, 0])
        else:
            arr *= -Z[: arr.shape[0], None, :, None]

    def block_continuous(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Advance B steps; returns y, v at block rows ``rows`` (the last is B - 1)."""
        k1, k2, k3 = self.k1, self.k2, self.k3
        kind = self.instant.kind
        if kind == "zero" and not k3:
            return self._block_exact(k0, B, Z, rows)
        Q, (kj1, kj2), nt = self.reader.read(k0, B + 1, 1, [(1.0, 0.0), (0.0, 1.0)])
        qn = Q[1:] if nt is None else Q[1:] + nt[1:]
        nh = None if nt is None else nt[:B]
        if k0 == 0:
            q0 = Q[0] if nt is None else Q[0] + nt[0]
            q0 = q0 + self.instant.apply(self.s0)
            u0 = -Z[0][None, :, None] * q0
            if k3:
                u0 = u0 - k3 * self.v
            self.hist.set_d0(self.v, u0)
        if kind in ("zero", "diag"):
            Y, V = self._scan_block(B, Q, kj1, kj2, nh, Z)
        else:
            Y, V = self._rk4_block(B, Q, kj1, kj2, nh, Z)
        own = np.zeros_like(Y) if kind == "zero" else self.instant.apply(k1 * Y + k2 * V)
        U = own + qn
        self._zeta_scale_next(U, Z)
        if k3:
            U -= k3 * V
        UL = None
        if self.hist.dlbuf is not None:
            # u at the end of each step: that step's zeta and held noise
            UL = own + (Q[1:] if nh is None else Q[1:] + nh)
            self._zeta_scale(UL, Z)
            if k3:
                UL -= k3 * V
        self.hist.write(k0, Y, V, U, UL)
        return Y[rows], V[rows]

    def _block_exact(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Matched model, no instantaneous link: u on each step is the delayed history's
        interpolant, so v and s = k1 y + k2 v follow from its exact step integrals
        I1 = int u and G = k1 int (t_end - t) u + k2 int u, and two prefix sums."""
        h, k1, k2 = self.h, self.k1, self.k2
        const = self.const_zeta
        z = float(Z[0, 0]) if const else 1.0
        p = self.hist.pos(k0 + 1)
        s_dst = self.hist.sbuf[p : p + B]  # G is built in place, then summed into s
        d_dst = self.hist.dbuf[p : p + B]
        W = np.empty_like(s_dst)
        Q, _, nt = self.reader.read(k0, B + 1, 1, [(-z, 0.0), (-z * k2, -z * k1)], outs=[W, s_dst])
        if k0 == 0:
            q0 = Q[0] if nt is None else Q[0] + nt[0]
            self.hist.set_d0(self.v, -Z[0][None, :, None] * q0)
        if nt is not None:
            nh = nt[:B]
            W += (-z * h) * nh
            s_dst += (-z * (0.5 * k1 * h * h + k2 * h)) * nh
        if not const:
            # the combinations above carry -1; the random zeta of each step comes here
            zs = Z[:B, None, :, None]
            W *= zs
            s_dst *= zs
        v0 = self.v
        prefix(W)
        W += v0  # now v at k0 + 1 .. k0 + B
        tmp = np.multiply(W[:-1], k1 * h)
        s_dst[1:] += tmp
        s_dst[0] += self.hist.sbuf[p - 1] + (k1 * h) * v0
        prefix(s_dst)
        np.multiply(W, k1, out=d_dst)
        if self.hist.dlbuf is not None:
            # u at the end of each step: that step's zeta and held noise
            ul = Q[1:] if nt is None else Q[1:] + nt[:B]
            self.hist.write_left(p, W, ul * (-z if const else -Z[:B, None, :, None]))
        u = Q[1:] if nt is None else Q[1:] + nt[1:]
        if const:
            u *= -z * k2
        else:
            u *= -k2 * Z[1 : B + 1, None, :, None]
        d_dst += u
        Vr = W[rows]
        Yr = s_dst[rows] - k2 * Vr
        Yr /= k1
        return Yr, Vr

    def _zeta_scale_next(self, arr: FloatArray, Z: FloatArray) -> None:
        """arr *= -zeta of the step starting at each row's index (rows 1.. of Z)."""
        if self.const_zeta:
            arr *= -float(Z[0, 0])
        else:
            arr *= -Z[1 : arr.shape[0] + 1, None, :, None]

    @staticmethod
    def _moment_cubic(
        Q: FloatArray, kj1: FloatArray, kj2: FloatArray, h: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Per step, the cubic with the step's end values and exact first two moments.

        Returns (c0, c1, alpha, beta): end values and Hermite slopes (times h). Matching
        the moments rather than slopes keeps the step's integrals exact even when a
        kink of the delayed history falls inside the step.
        """
        c0, c1 = Q[:-1], Q[1:]
        a = kj1 / h - 0.5 * (c0 + c1)
        b = kj2 / (h * h) - 0.35 * c0 - 0.15 * c1
        beta = 60.0 * b - 36.0 * a
        alpha = 60.0 * b - 24.0 * a
        return c0, c1, alpha, beta

    def _own_coeffs(self, Z: FloatArray, B: int) -> tuple[FloatArray, FloatArray]:
        """(p, q) of the fresh own part ``v' = -p y - q v``: zeta times the
        instantaneous links' own gains, and the damping k3 (no zeta) in q."""
        d = self.instant.diag.reshape(self.n, 1, 1)
        if self.const_zeta:
            z = float(Z[0, 0])
            return z * self.k1 * d, z * self.k2 * d + self.k3
        zz = Z[:B, None, :, None]
        return d * zz * self.k1, d * zz * self.k2 + self.k3

    def _scan_block(
        self,
        B: int,
        Q: FloatArray,
        kj1: FloatArray,
        kj2: FloatArray,
        nh: FloatArray | None,
        Z: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """``none`` model: exact 2x2 exponential per robot, block solved by a parallel scan."""
        h = self.h
        cached = self._scan if self.const_zeta else None
        if cached is None:
            p, q = self._own_coeffs(Z, B)
            mats = list(expm2(p, q, h))
            for xg in GAUSS_X:
                _, e12, _, e22 = expm2(p, q, h * (1.0 - float(xg)))
                mats += [e12, e22]
            cached = tuple(mats)
            if self.const_zeta:
                self._scan = cached
        a11, a12, a21, a22 = cached[:4]
        kern = cached[4:]
        c0, c1, alpha, beta = self._moment_cubic(Q, kj1, kj2, h)
        b1 = np.zeros_like(c0)
        b2 = np.zeros_like(c0)
        for gi, xg in enumerate(GAUSS_X):
            t = float(xg)
            f = (
                float(npoly.polyval(t, H00)) * c0
                + float(npoly.polyval(t, H10)) * alpha
                + float(npoly.polyval(t, H01)) * c1
                + float(npoly.polyval(t, H11)) * beta
            )
            if nh is not None:
                f += nh
            wgt = h * float(GAUSS_W[gi])
            b1 += (wgt * kern[2 * gi]) * f
            b2 += (wgt * kern[2 * gi + 1]) * f
        self._zeta_scale(b1, Z)
        self._zeta_scale(b2, Z)
        y0, v0 = self.y, self.v
        mats4 = [a11, a12, a21, a22]
        varying = a11.ndim == 4
        m0 = [x[0] for x in mats4] if varying else mats4
        b1[0] += m0[0] * y0 + m0[1] * v0
        b2[0] += m0[2] * y0 + m0[3] * v0
        # log-depth scan of z_j+1 = A_j z_j + b_j (Hillis-Steele on affine maps)
        d = 1
        while d < B:
            hi = [x[d:] for x in mats4] if varying else mats4
            y_prev, v_prev = b1[:-d], b2[:-d]
            t1 = hi[0] * y_prev + hi[1] * v_prev
            t2 = hi[2] * y_prev + hi[3] * v_prev
            b1[d:] += t1
            b2[d:] += t2
            if varying:
                lo = [x[:-d] for x in mats4]
                new = [
                    hi[0] * lo[0] + hi[1] * lo[2],
                    hi[0] * lo[1] + hi[1] * lo[3],
                    hi[2] * lo[0] + hi[3] * lo[2],
                    hi[2] * lo[1] + hi[3] * lo[3],
                ]
                mats4 = [x.copy() for x in mats4]
                for x, nw in zip(mats4, new, strict=True):
                    x[d:] = nw
            else:
                e11, e12, e21, e22 = mats4
                mats4 = [
                    e11 * e11 + e12 * e21,
                    e11 * e12 + e12 * e22,
                    e21 * e11 + e22 * e21,
                    e21 * e12 + e22 * e22,
                ]
            d *= 2
        return b1, b2

    def _rk4_block(
        self,
        B: int,
        Q: FloatArray,
        kj1: FloatArray,
        kj2: FloatArray,
        nh: FloatArray | None,
        Z: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """Instantaneous links: classical RK4 per step (a Python loop over steps)."""
        h, k1, k2 = self.h, self.k1, self.k2
        c0, c1, alpha, beta = self._moment_cubic(Q, kj1, kj2, h)
        cm = 0.5 * (c0 + c1) + 0.125 * (alpha - beta)
        if nh is not None:
            c0 = c0 + nh
            c1 = c1 + nh
            cm = cm + nh
        Y = np.empty_like(c0)
        V = np.empty_like(c0)
        y, v = self.y.copy(), self.v.copy()
        for j in range(B):
            z = -Z[j][None, :, None]

            def acc(yy: FloatArray, vv: FloatArray, f: FloatArray, z: FloatArray = z) -> FloatArray:
                out = z * (self.instant.apply(k1 * yy + k2 * vv) + f)
                return out - self.k3 * vv if self.k3 else out

            a1y, a1v = v, acc(y, v, c0[j])
            a2y = v + 0.5 * h * a1v
            a2v = acc(y + 0.5 * h * a1y, a2y, cm[j])
            a3y = v + 0.5 * h * a2v
            a3v = acc(y + 0.5 * h * a2y, a3y, cm[j])
            a4y = v + h * a3v
            a4v = acc(y + h * a3y, a4y, c1[j])
            y = y + (h / 6.0) * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
            v = v + (h / 6.0) * (a1v + 2.0 * a2v + 2.0 * a3v + a4v)
            Y[j] = y
            V[j] = v
        return Y, V

    def block_sampled(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Digital controller: u from the (delayed) states at each sample, held. Returns
        y, v at block rows ``rows`` and zeta in effect on steps k0 .. k0 + B."""
        r = self.r
        n, R, A = self.n, self.R, self.A
        ks = -(-k0 // r) * r
        cnt = (k0 + B - ks) // r + 1 if ks <= k0 + B else 0
        if cnt:
            Q, _, nt = self.reader.read(ks, cnt, r, None)
            if nt is not None:
                Q = Q + nt
            zsamp = Z[(ks - k0) + r * np.arange(cnt)]
        else:
            Q = np.zeros((0, n, R, A))
            zsamp = np.zeros((0, R))
        gl = np.arange(k0, k0 + B + 1)
        slot = (gl // r) * r
        uidx = np.where(slot >= ks, (slot - ks) // r + 1, 0)  # 0 = held from before
        z_ext = np.concatenate([self.z_held[None, :], zsamp], axis=0)
        zstep = z_ext[uidx]  # zeta in effect on steps k0 .. k0 + B
        if self.instant.kind == "zero" and not self.k3:
            Y, V, U, UL = self._held_delayed(k0, B, Q, zsamp, uidx)
        else:
            Y, V, U, UL = self._held_loop(k0, B, ks, Q, zsamp)
        self.z_held = zstep[B].copy()
        self.hist.write(k0, Y, V, U, UL)
        return Y[rows], V[rows], zstep

    def _held_delayed(
        self, k0: int, B: int, Q: FloatArray, zsamp: FloatArray, uidx: IntArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Only delayed terms: every sample of the block at once, then x and v exactly
        under the held u by prefix sums. Returns y, v, u from and u up to each step."""
        h = self.h
        u_s = -zsamp[:, None, :, None] * Q
        u_ext = np.concatenate([self.u_held[None], u_s], axis=0)
        ustep = u_ext[uidx]  # u on steps k0 .. k0 + B
        if k0 == 0:
            self.hist.set_d0(self.v, ustep[0])
        ub = ustep[:B]
        W = h * ub
        prefix(W)
        i2 = (0.5 * h * h) * ub
        i2[1:] += h * W[:-1]
        prefix(i2)
        Y = i2
        Y += self.y
        Y += (h * np.arange(1, B + 1)).reshape(B, 1, 1, 1) * self.v
        V = W
        V += self.v
        self.u_held = ustep[B].copy()
        return Y, V, ustep[1:], ustep[:B]

    def _held_loop(
        self, k0: int, B: int, ks: int, Q: FloatArray, zsamp: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The law needs the fresh state at each sample (instantaneous links, or the
        damping k3): a loop over the samples, each period's steps at once. Returns y, v,
        u from and u up to each step."""
        h, r, k1, k2 = self.h, self.r, self.k1, self.k2
        n, R, A = self.n, self.R, self.A
        Y = np.empty((B, n, R, A))
        V = np.empty((B, n, R, A))
        U = np.empty((B, n, R, A))
        y, v, u = self.y, self.v, self.u_held
        k = k0
        end = k0 + B
        UL = np.empty((B, n, R, A))
        while True:
            if k % r == 0:
                i = (k - ks) // r
                u = -zsamp[i][None, :, None] * (self.instant.apply(k1 * y + k2 * v) + Q[i])
                if self.k3:
                    u = u - self.k3 * v  # the damping on the fresh velocity, held too
                if k == 0:
                    self.hist.set_d0(self.v, u)
            if k == end:
                U[B - 1] = u  # the step starting at k0 + B
                break
            e = min((k // r + 1) * r, end)
            # u holds on steps k .. e - 1; U's row j is the step starting at k0 + 1 + j
            U[max(k, k0 + 1) - k0 - 1 : e - k0 - 1] = u
            tt = (h * np.arange(1, e - k + 1)).reshape(-1, 1, 1, 1)
            Y[k - k0 : e - k0] = y + tt * v + (0.5 * tt * tt) * u
            V[k - k0 : e - k0] = v + tt * u
            UL[k - k0 : e - k0] = u  # the steps ending at k + 1 .. e
            y, v = Y[e - k0 - 1], V[e - k0 - 1]
            k = e
        self.u_held = u.copy()
        return Y, V, U, UL
