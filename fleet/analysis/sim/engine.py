"""The engine that runs a simulation plan, and :func:`simulate`: the paper's system (14),
the MATLAB/Simulink part, in numpy.

Per axis (x and y are independent and run together as a trailing axis of size 2)::

    x_i' = v_i,   v_i' = u_i
    matched (eq. 14):  u_i(t) = -zeta(t) sum_j a_ij [k1 (x_i - x_j - (F_i - F_j)) + k2 (v_i - v_j)]
                                 - k3 v_i(t)
                                 with every state in the sum taken at t - tau_ij
    none:              the same with the robot's own x_i(t), v_i(t) taken fresh

(``k3``: the law's absolute velocity damping, fresh, not scaled by zeta; 0 is the paper's
system (14). With k3 > 0 the ``matched`` law has a fresh own term, and takes the paths
of one: the scan, the sampled loop.)

with a constant history (x0, v0) for t <= 0.

Method. The law only needs ``s = k1 (x - F) + k2 v`` of each robot, so the history is a
sliding buffer of ``s`` and its slope ``s' = k1 v + k2 u`` on the step grid, and ``s``
between grid points is their cubic Hermite interpolant. A *tap* is one robot's ``s``
seen through one delay. With ``m = floor(tau_min / dt)``, a block of ``m`` steps only
reads history (the method of steps, blocks of length tau_min), so a block is a few array
operations over all robots, runs and steps at once, with no loop over steps:

* taps whose delay is a whole number of steps are slices of the buffer; off-grid taps
  are grouped by their fraction of a step (same Hermite weights) and also read as
  slices, or, beyond 16 distinct fractions, gathered with precomputed indices; a
  ``scipy.sparse`` csr product sums them per robot, then the weights are applied;
* ``matched``: u over a step *is* the delayed interpolant, so v and s follow from the
  exact integrals of that piecewise cubic over each step (closed-form weights) and two
  prefix sums. The only approximation is the history interpolation: 4th order for a
  smooth history; the kinks a DDE carries (the solution's slope jumps at t = 0, its
  derivatives at tau, 2 tau, ...) fall inside a step when delays are off the grid and
  make it about 3rd order there (measured: 8e-9, 8e-10, 1.3e-10 m at dt = 4, 2, 1 ms on
  the paper's 4 robots, 10 s; on-grid delays: 1e-13 m at 1 ms). The slope jump at
  t = 0 is exact: that grid point keeps both one-sided slopes;
* ``none``: per robot a 2x2 linear ODE driven by the delayed neighbour terms, advanced
  with its exact matrix exponential (closed form, per distinct degree and zeta) and a
  3-point Gauss rule on a cubic that matches the forcing's end values and its first two
  moments over the step; the block's linear recurrence is solved by a log-depth
  parallel scan, also with a random zeta(t) (then one exponential per step and robot);
* ``sampled_rate_hz``: the digital controller; u is computed at t_k = k/f from the
  (delayed) states and held, and x, v integrate exactly under the held u. The step is
  shrunk so that 1/f is a whole number of steps. The sampled ``none`` model needs the
  fresh own state at each sample: a Python loop over samples, vectorised over steps;
* wherever u jumps at grid points (held samples, random zeta, held measurement noise)
  the buffer also keeps the slope from the left, so the interpolant stays exact;
* delays below dt shrink the step to the smallest delay; delays below dt/16 are treated
  as zero (logged). Zero delays make part of the law instantaneous: such runs fall back
  to classical RK4 per step, a Python loop over steps, with the delayed part still
  read from the history;
* an axis on which the robots start in consensus (and at rest for ``none``), without
  measurement noise, stays in exact consensus motion and is filled in, not simulated.

Noise: zeta(t) is held over each step (or sample); the Gaussian position measurement
noise is drawn fresh for every step and held over it; a delayed state carries the noise
of the sample that was broadcast (the latest at or before t - tau); the history before
t = 0 is noise-free. ``runs`` independent realisations run at once along a run axis.
A run whose |state| passes 1e100 is stopped (NaN from there on) and reported diverged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from fleet.analysis.sim.blocks import Integrator
from fleet.analysis.sim.fast import FastExact
from fleet.analysis.sim.fast_forward import FastForward
from fleet.analysis.sim.law import TINY_DELAY_STEPS
from fleet.analysis.sim.plan import SimPlan, axes_to_integrate, build_plan
from fleet.analysis.sim.problem import (
    NO_NOISE,
    FloatArray,
    IntArray,
    NoiseSpec,
    SimProblem,
    sim_options,
)
from fleet.analysis.sim.result import SimResult
from fleet.analysis.sim.streams import MeasurementNoise, ZetaStream
from fleet.errors import SimulationError

_log = logging.getLogger(__name__)

_DIVERGED = 1e100  # |state| beyond this is divergence: stop before overflow
_MAX_BYTES = 4 << 30  # refuse runs whose arrays would exceed this


class Engine:
    """One simulation run of a plan: the block loop, the fast path, fast-forward and
    the divergence checks, into a :class:`SimResult`. Arrays are time-major: (time,
    robot, run, active axis)."""

    def __init__(self, plan: SimPlan, progress: Callable[[float], None] | None = None) -> None:
        problem, options = plan.problem, plan.options
        if plan.zeroed_delays:
            _log.warning(
                "%d link delay(s) below dt/16 = %.3g s are treated as zero (error of the "
                "order of the delay)",
                plan.zeroed_delays,
                options.dt * TINY_DELAY_STEPS,
            )
        if plan.memory_bytes > _MAX_BYTES:
            raise SimulationError(
                f"this run would need about {plan.memory_bytes / 2**30:.1f} GB of memory; "
                "use fewer runs, fewer output samples (n_out) or a shorter largest delay"
            )
        _log.debug("simulate: %s", plan.method)
        self.plan = plan
        self.progress = progress
        n, runs, ax = plan.n, plan.runs, plan.axes
        rng = np.random.default_rng(options.seed)
        zrng, erng = rng.spawn(2)
        self.zeta = ZetaStream(options.noise, runs, zrng)
        self.noise: MeasurementNoise | None = None
        if plan.noisy:
            self.noise = MeasurementNoise(plan.sigma_s, plan.noise_chunk, n, runs, ax, erng)
        y0_all = problem.x0 - problem.offsets
        y = np.repeat(y0_all[:, None, ax], runs, axis=1)  # (n, R, A)
        v = np.repeat(problem.v0[:, None, ax], runs, axis=1)
        self.integ = Integrator(plan, y, v)
        self.alive = np.ones(runs, dtype=bool)
        self.max_abs = np.zeros(runs)
        self.fast: FastExact | None = None
        if plan.fast is not None:
            fp = plan.fast
            self.fast = FastExact(
                n,
                plan.cols,
                plan.h,
                problem.k1,
                problem.k2,
                fp.z,
                plan.taps.taps,
                plan.hist,
                fp.block,
                fp.lifted,
            )
        self.ff: FastForward | None = None
        if plan.fast_forward is not None:
            ffp = plan.fast_forward
            self.ff = FastForward(problem, plan.h, ffp.tol, ffp.window, ffp.z)
        self._t_start = 0.0
        self._next_report = 0.01

    def run(self) -> SimResult:
        """Integrate the plan; outputs on its output grid."""
        t_start = time.perf_counter()
        plan, problem = self.plan, self.plan.problem
        n, R, T = plan.n, plan.runs, plan.out_idx.size
        x = np.empty((R, T, n, 2))
        v = np.empty((R, T, n, 2))
        zo = np.empty((T, R))
        zo[0] = self.zeta.take(0, 0)[0]
        x[:, 0] = problem.x0
        v[:, 0] = problem.v0
        self.max_abs = np.full(
            R, max(float(np.abs(problem.x0).max()), float(np.abs(problem.v0).max()))
        )
        self._t_start = t_start
        if plan.n_axes:
            self._next_report = 0.01
            with np.errstate(over="ignore", invalid="ignore"):
                filled = self._run_blocks(x, v, zo)
        else:
            filled = T
            zo[:] = zo[0]
        if self.progress is not None:
            self.progress(1.0)
        return self._result(x, v, zo, filled, t_start)

    def _run_blocks(self, x: FloatArray, v: FloatArray, zo: FloatArray) -> int:
        """The general path's block loop (handing over to the fast path when it can);
        returns the outputs filled."""
        plan, integ = self.plan, self.integ
        hist = integ.hist
        N, ax, idx = plan.steps, plan.axes, plan.out_idx
        F = plan.problem.offsets
        Fa = F[:, None, ax]  # (n, 1, A)
        ff = self.ff
        filled = 1
        k0 = 0
        blocks = 0
        while k0 < N:
            if self.fast is not None and plan.fast is not None and k0 >= plan.fast.start:
                return self._run_fast(k0, filled, x, v, zo, Fa)
            B = min(plan.block, N - k0)
            hist.ensure_capacity(k0, k0 + B)
            if self.noise is not None:
                hist.fill_noise(k0 + B, self.noise)
            Z = self.zeta.take(k0, k0 + B)
            lo = int(np.searchsorted(idx, k0 + 1))
            hi = int(np.searchsorted(idx, k0 + B, side="right"))
            rows_out = idx[lo:hi] - (k0 + 1)
            watching = ff is not None and ff.watching
            # while watching for fast-forward, every step's state is needed
            rows = np.arange(B) if watching else np.append(rows_out, B - 1)
            if plan.sampled:
                Yr, Vr, zstep = integ.block_sampled(k0, B, Z, rows)
            else:
                Yr, Vr = integ.block_continuous(k0, B, Z, rows)
                zstep = Z
            if hi > lo:
                Yo = Yr[rows_out] if watching else Yr[:-1]
                Vo = Vr[rows_out] if watching else Vr[:-1]
                for ia, a in enumerate(ax):
                    x[:, lo:hi, :, a] = (Yo[:, :, :, ia] + F[:, a, None]).transpose(2, 0, 1)
                    v[:, lo:hi, :, a] = Vo[:, :, :, ia].transpose(2, 0, 1)
                zo[lo:hi] = zstep[rows_out + 1]
                filled = hi
            integ.y = Yr[-1].copy()
            integ.v = Vr[-1].copy()
            k0 += B
            blocks += 1
            due = blocks % plan.check_every == 0 or k0 >= N
            if due and not self._check(Fa):
                break
            if ff is not None and ff.update(
                k0, integ.y, integ.v, Yr if watching else None, Vr, 1, due, self._left
            ):
                return self._fill_consensus(k0, filled, x, v, zo, integ.y, integ.v)
            self._report(k0)
        return filled

    def _result(
        self, x: FloatArray, v: FloatArray, zo: FloatArray, filled: int, t_start: float
    ) -> SimResult:
        """The outputs up to the last filled one, the frozen axes filled in, the samples
        after a divergence blanked."""
        plan, problem, options = self.plan, self.plan.problem, self.plan.options
        h, ax, T = plan.h, plan.axes, plan.out_idx.size
        keep = max(filled, 1)
        t = (plan.out_idx[:keep] * h).astype(np.float64)
        if keep < T:
            x, v, zo = x[:, :keep].copy(), v[:, :keep].copy(), zo[:keep]
        x0, v0 = problem.x0, problem.v0
        gone, left = consensus_motion(problem.k3, t)
        for a in range(2):
            if a not in ax:
                # an axis left out moves in exact consensus: x = x0 + v0 t (k3 = 0)
                x[..., a] = x0[None, None, :, a] + gone[None, :, None] * v0[None, None, :, a]
                v[..., a] = left[None, :, None] * v0[None, None, :, a]
                peak = float(np.abs(x[:, -1, :, a]).max()) if keep else 0.0
                self.max_abs = np.maximum(self.max_abs, peak)
        for r in np.flatnonzero(~self.alive):
            # samples after the divergence are not a state: blank them
            xr = x[r]
            ok = np.isfinite(xr).all(axis=(1, 2)) & (np.abs(xr).max(axis=(1, 2)) <= _DIVERGED)
            if not ok.all():
                first = int(np.argmin(ok))
                x[r, first:] = np.nan
                v[r, first:] = np.nan
        ff = self.ff
        ff_from = None if ff is None or ff.at is None else ff.at * h
        method = plan.method
        if ff_from is not None:
            method += f", fast-forward from t={ff_from:.6g} s"
        return SimResult(
            problem=problem,
            t=t,
            x=x,
            v=v,
            zeta=np.ascontiguousarray(zo.T),
            dt=h,
            duration=options.duration,
            noise=options.noise,
            seed=options.seed,
            sampled_rate_hz=options.sampled_rate_hz,
            diverged=~self.alive,
            max_abs_state=self.max_abs,
            method=method,
            wall_time_s=time.perf_counter() - t_start,
            fast_forward_from_s=ff_from,
        )

    def _report(self, k0: int) -> None:
        N = self.plan.steps
        if self.progress is not None and k0 / N >= self._next_report:
            self.progress(k0 / N)
            self._next_report = k0 / N + 0.01

    def _left(self, k_end: int) -> float:
        """Estimated seconds of integration left after grid index k_end."""
        spent = time.perf_counter() - self._t_start
        return spent * (self.plan.steps - k_end) / max(k_end, 1)

    def _run_fast(
        self,
        k0: int,
        filled: int,
        x: FloatArray,
        v: FloatArray,
        zo: FloatArray,
        Fa: FloatArray,
    ) -> int:
        """The rest of the run on the fast path (``FastExact``); returns outputs filled."""
        fast = self.fast
        assert fast is not None
        plan, integ = self.plan, self.integ
        hist = integ.hist
        n, R, A, N, B = plan.n, plan.runs, plan.n_axes, plan.steps, fast.B
        k1, k2 = plan.problem.k1, plan.problem.k2
        ff = self.ff
        fast.start(k0, hist.sbuf, hist.dbuf, hist.pos(k0), integ.v)
        idx = plan.out_idx
        lo0 = filled
        # output j (>= lo0) falls in the block starting at k_b = k0 + B q, at row rel
        q = (idx[lo0:] - k0 - 1) // B
        rel = (idx[lo0:] - k0 - 1 - B * q).astype(np.intp)
        ends = np.minimum(np.arange(k0 + B, N + B, B), N)
        his = (np.searchsorted(idx, ends, side="right") - lo0).tolist()
        so = np.empty((n, fast.CA, 2, idx.size - lo0))  # s and v at the output times
        lo = 0
        k_done = k0
        all_v = fast.all_v
        every = plan.check_every
        countdown = every
        report = self.progress is not None
        for hi in his:
            Bk = B if k0 + B <= N else N - k0
            watching = ff is not None and ff.watch_from is not None
            full = all_v or watching
            if full:
                vrows = None
            elif hi > lo:
                vrows = np.append(rel[lo:hi], Bk - 1)
            else:
                vrows = np.array([Bk - 1])
            blk, vr = fast.block(k0, Bk, vrows)
            if hi > lo:
                r_o = rel[lo:hi]
                so[:, :, 0, lo:hi] = blk[:, :, r_o, 0]
                so[:, :, 1, lo:hi] = (vr[:, r_o] if full else vr[:, :-1]).reshape(n, -1, hi - lo)
            lo = hi
            k0 += Bk
            k_done = k0
            countdown -= 1
            due = countdown == 0 or k0 >= N
            if not (due or watching):
                continue
            if due:
                countdown = every
            y_end = ((fast.s0 - k2 * fast.v0) / k1).reshape(n, R, A)
            v_end = fast.v0.reshape(n, R, A)
            if due:
                bad = self._check_state(y_end, v_end, Fa)
                if bad.size:
                    fast.kill(bad, R)
                    if not np.any(self.alive):
                        break
            if ff is not None:
                y_all: FloatArray | None = None
                v_all: FloatArray = v_end
                if watching:
                    v_all = vr.reshape(n, -1, Bk)
                    y_all = (blk[:, :, :, 0] - k2 * v_all) / k1
                if ff.update(k0, y_end, v_end, y_all, v_all, 0, due, self._left):
                    break
            if report:
                self._report(k0)
        m = lo
        s_o, v_o = so[:, :, 0, :m], so[:, :, 1, :m]
        y_o = ((s_o - k2 * v_o) / k1).reshape(n, R, A, m)
        v_o = v_o.reshape(n, R, A, m)
        F = plan.problem.offsets
        for ia, a in enumerate(plan.axes):
            x[:, lo0 : lo0 + m, :, a] = y_o[:, :, ia].transpose(1, 2, 0) + F[:, a]
            v[:, lo0 : lo0 + m, :, a] = v_o[:, :, ia].transpose(1, 2, 0)
        zo[lo0 : lo0 + m] = fast.z
        filled = lo0 + m
        integ.y = ((fast.s0 - k2 * fast.v0) / k1).reshape(n, R, A)
        integ.v = fast.v0.reshape(n, R, A).copy()
        if ff is not None and ff.at == k_done:
            filled = self._fill_consensus(k_done, filled, x, v, zo, integ.y, integ.v)
        return filled

    def _fill_consensus(
        self,
        k_ff: int,
        filled: int,
        x: FloatArray,
        v: FloatArray,
        zo: FloatArray,
        y_end: FloatArray,
        v_end: FloatArray,
    ) -> int:
        """Fast-forward: outputs after grid index k_ff follow the exact consensus motion
        x_i = F_i + c + w (t - t_ff), v_i = w (w = 0 for the "none" model; with k3 > 0
        the common velocity decays: :func:`consensus_motion`)."""
        plan = self.plan
        c = y_end.mean(axis=0)  # (R, A)
        w = v_end.mean(axis=0) if plan.problem.self_delay == "matched" else np.zeros_like(c)
        dt_rest = (plan.out_idx[filled:] - k_ff) * plan.h
        gone, left = consensus_motion(plan.problem.k3, dt_rest)
        F = plan.problem.offsets
        for ia, a in enumerate(plan.axes):
            ci, wi = c[:, ia, None, None], w[:, ia, None, None]
            x[:, filled:, :, a] = F[None, None, :, a] + (ci + wi * gone[None, :, None])
            v[:, filled:, :, a] = wi * left[None, :, None]
        zo[filled:] = zo[filled - 1]
        if filled < x.shape[1]:
            xa, va = x[:, filled:][..., plan.axes], v[:, filled:][..., plan.axes]
            peak = np.maximum(np.abs(xa).max(axis=(1, 2, 3)), np.abs(va).max(axis=(1, 2, 3)))
            self.max_abs = np.maximum(self.max_abs, peak)
        return int(x.shape[1])

    def _check_state(self, y: FloatArray, v: FloatArray, Fa: FloatArray) -> IntArray:
        """Track |state| at a block end; returns the runs that have just diverged."""
        if self.plan.runs == 1:
            mx = np.array([max(float(np.abs(y + Fa).max()), float(np.abs(v).max()))])
        else:
            mx = np.maximum(np.abs(y + Fa).max(axis=(0, 2)), np.abs(v).max(axis=(0, 2)))
        bad = ~np.isfinite(mx) | (mx > _DIVERGED)
        good = self.alive & ~bad
        self.max_abs[good] = np.maximum(self.max_abs[good], mx[good])
        newly = self.alive & bad
        runs: IntArray = np.flatnonzero(newly)
        if runs.size:
            _log.info("simulate: run(s) %s diverged", runs.tolist())
            self.alive[runs] = False
        return runs

    def _check(self, Fa: FloatArray) -> bool:
        """Track |state| at block ends; freeze diverged runs as NaN. False when none is left."""
        integ = self.integ
        runs = self._check_state(integ.y, integ.v, Fa)
        if runs.size:
            integ.y[:, runs] = np.nan
            integ.v[:, runs] = np.nan
            integ.hist.kill(runs)
        return bool(np.any(self.alive))


def consensus_motion(k3: float, t: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """A fleet in consensus with common velocity w at time 0 is, at times ``t`` later,
    ``gone * w`` further and moving at ``left * w``: ``(t, 1)`` without damping,
    ``((1 - exp(-k3 t)) / k3, exp(-k3 t))`` with (the law's ``-k3 v``)."""
    t = np.asarray(t, dtype=np.float64)
    if k3 == 0.0:
        return t, np.ones_like(t)
    return -np.expm1(-k3 * t) / k3, np.exp(-k3 * t)


def simulate(
    problem: SimProblem,
    *,
    duration: float,
    dt: float = 1e-3,
    noise: NoiseSpec = NO_NOISE,  # frozen, so one shared default is safe
    runs: int = 1,
    seed: int | None = 0,
    sampled_rate_hz: float | None = None,
    n_out: int = 2000,
    output_dt: float | None = None,
    progress: Callable[[float], None] | None = None,
    fast_forward: bool = True,
) -> SimResult:
    """Simulate ``problem`` for ``duration`` seconds (the method: this module's docstring).

    ``dt`` is the largest step (s, at most 0.01 for accuracy); the step actually used
    may be smaller (a delay below dt, a sampled rate). ``runs`` noise realisations run
    at once from the same initial state; ``seed`` seeds numpy's ``default_rng``.
    ``sampled_rate_hz``: simulate the digital controller (zero-order hold) instead of
    the continuous law. Outputs: ``n_out`` samples evenly spread over the run (or one
    every ``output_dt`` seconds). ``progress`` is called with the fraction done.
    Bad arguments raise :class:`~fleet.errors.SimulationError`.
    """
    if not isinstance(problem, SimProblem):
        raise SimulationError("problem must be a SimProblem")
    options = sim_options(
        duration=duration,
        dt=dt,
        noise=noise,
        runs=runs,
        seed=seed,
        sampled_rate_hz=sampled_rate_hz,
        n_out=n_out,
        output_dt=output_dt,
        fast_forward=fast_forward,
    )
    plan = build_plan(problem, options, axes_to_integrate(problem, options.noise))
    return Engine(plan, progress).run()
