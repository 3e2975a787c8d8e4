"""The history a delayed law reads: ring buffers over the step grid of each robot's
s = k1 (x - F) + k2 v and its slope s' = k1 v + k2 u, and where needed the slope from
the left and the measurement noise broadcast with each state."""

from __future__ import annotations

import numpy as np

from fleet.analysis.sim.plan import SimPlan
from fleet.analysis.sim.problem import FloatArray, IntArray
from fleet.analysis.sim.streams import MeasurementNoise


class History:
    """Buffers of (step, robot, run, active axis); row ``pos(k)`` holds grid index k.

    ``sbuf``: s; ``dbuf``: s' as the left end of an interval (from the right);
    ``dlbuf``: s' as the right end (from the left), kept only where u jumps at grid
    points; ``ebuf``: the measurement noise on s, with measurement noise only. Before
    t = 0 the history is the constant start: s = s0, s' = 0, no noise.
    """

    def __init__(self, plan: SimPlan, s0: FloatArray) -> None:
        n, R, A = plan.n, plan.runs, plan.n_axes
        self.k1, self.k2 = plan.problem.k1, plan.problem.k2
        self.hist = plan.hist
        self.L = plan.buffer_len
        self.base = -(self.hist - 1)  # global step index of buffer position 0
        self.sbuf = np.empty((self.L, n, R, A))
        self.dbuf = np.empty((self.L, n, R, A))
        self.sbuf[: self.hist] = s0
        self.dbuf[: self.hist] = 0.0
        self.ebuf: FloatArray | None = None
        if plan.noisy:
            self.ebuf = np.zeros((self.L, n, R, A))
        # where u jumps at grid points (held samples, random zeta, held measurement
        # noise), a grid point read as the right end of an interval needs the slope from
        # the left: keep those too (0 before and at t = 0, the history's slope)
        self.dlbuf: FloatArray | None = None
        if plan.left_slopes:
            self.dlbuf = np.zeros((self.L, n, R, A))

    def pos(self, k: int) -> int:
        """Buffer row of grid index k."""
        return k - self.base

    def ensure_capacity(self, k0: int, k_end: int) -> None:
        """Room up to k_end: shift the last ``hist`` rows up to k0 to the front if not."""
        if k_end - self.base < self.L:
            return
        new_base = k0 - self.hist + 1
        a = new_base - self.base
        keep = self.hist
        self.sbuf[:keep] = self.sbuf[a : a + keep]
        self.dbuf[:keep] = self.dbuf[a : a + keep]
        if self.dlbuf is not None:
            self.dlbuf[:keep] = self.dlbuf[a : a + keep]
        if self.ebuf is not None:
            self.ebuf[:keep] = self.ebuf[a : a + keep]
        self.base = new_base

    def fill_noise(self, k_end: int, noise: MeasurementNoise) -> None:
        """Measurement noise of every step up to k_end."""
        assert self.ebuf is not None
        while noise.done < k_end:
            k, rows = noise.next_rows(k_end)
            p = self.pos(k)
            self.ebuf[p : p + rows.shape[0]] = rows

    def write(
        self, k0: int, Y: FloatArray, V: FloatArray, U: FloatArray, UL: FloatArray | None
    ) -> None:
        """s = k1 y + k2 v and s' = k1 v + k2 u for steps k0 + 1 .. k0 + B: u is the
        control starting at each grid point (``U``) and, where kept, ending there (``UL``)."""
        B = Y.shape[0]
        p = self.pos(k0 + 1)
        tmp = np.multiply(V, self.k2)
        s_dst = self.sbuf[p : p + B]
        np.multiply(Y, self.k1, out=s_dst)
        s_dst += tmp
        d_dst = self.dbuf[p : p + B]
        np.multiply(V, self.k1, out=d_dst)
        np.multiply(U, self.k2, out=tmp)
        d_dst += tmp
        self.write_left(p, V, UL)

    def write_left(self, p: int, V: FloatArray, UL: FloatArray | None) -> None:
        """The slopes from the left from buffer row p on, where they are kept."""
        if self.dlbuf is None or UL is None:
            return
        dl = self.dlbuf[p : p + V.shape[0]]
        np.multiply(V, self.k1, out=dl)
        dl += self.k2 * UL

    def set_d0(self, v: FloatArray, u0: FloatArray) -> None:
        """The solution's slope at t = 0 (the history's, from the left, stays 0)."""
        self.dbuf[self.pos(0)] = self.k1 * v + self.k2 * u0

    def kill(self, runs: IntArray) -> None:
        """Runs that diverged: NaN from here on."""
        self.sbuf[:, :, runs] = np.nan
        self.dbuf[:, :, runs] = np.nan
        if self.dlbuf is not None:
            self.dlbuf[:, :, runs] = np.nan
