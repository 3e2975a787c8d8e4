"""The fleet's control loop as built, as one linear periodic system on the tick grid.

The paper's system (14) is continuous: ``x'' = u`` with ``u`` acting at once. The agent
instead runs, per robot i and per axis (the axes are identical and independent while no
limit acts, so one axis is analysed):

* a tick every ``T = 1 / rate_hz`` at its phase ``phi_i`` (``t_k = phi_i + k T``);
* at the tick, its estimate of its own position and velocity: the true ones
  (``estimator=None``), or the agent's Kalman filter (:class:`EstimatorModel`) fed by
  the encoder velocity averaged over the board's last report interval and by UWB fixes;
* the law of :mod:`fleet.control.controller` on the newest State of each in-neighbour j
  that has arrived before the tick: j's estimate at its tick ``k - m_ij``, where
  ``m_ij = floor((d_ij + phi_j - phi_i) / T) + 1`` for a transport delay ``d_ij``, so
  the State's age at use is ``a_ij = phi_i - phi_j + m_ij T`` (above ``d_ij``, at most
  ``d_ij + T``); ``matched`` reads its own state at the State's stamp from its history
  of estimates (the controller's cubic Hermite interpolant), ``none`` its current one;
* the velocity command integrated, ``c_k = c_{k-1} + T u_k``, held until the next tick;
* the wheels following the command after a dead time ``theta`` with a first-order lag
  ``tau`` (``tau = 0``: at once), integrated exactly between ticks.

All of this is linear, and periodic with the hyperperiod of the ticks and the UWB fixes
(``P`` ticks), so the fleet's state at robot i's tick k (true position and velocity,
the commands still to act, the filter's mean, the samples taken since the last tick, the
published estimates a neighbour may still read) obeys ``z_{k+1} = M_{k mod P} z_k``. The
robots of one step are taken in phase order, so a State published earlier in the same
period is read as the runtime would (a Gauss-Seidel sweep, built by substitution).
:func:`monodromy` returns ``Phi = M_{P-1} ... M_0``; the loop is stable when every
eigenvalue of ``Phi`` off the consensus subspace lies inside the unit circle
(:mod:`fleet.analysis.asbuilt`).

Left out: the speed and acceleration limits and the guards (they bound an unstable fleet,
they do not stabilise a linear one), the noise (zeta enters as the constant gain of the
paper's analysis), clock-sync error, the estimator's outlier gate, encoder quantisation.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from fleet.analysis.topology import Topology
from fleet.control.estimator import EstimatorParams, _predict_axis, _update_axis

__all__ = [
    "EstimatorModel",
    "LoopModel",
    "LoopPlant",
    "LoopTiming",
    "ages_at_use",
    "kalman_schedule",
    "monodromy",
    "ntp_clock_errors",
    "structural_vectors",
]

FloatArray = NDArray[np.float64]
SelfDelay = Literal["matched", "none"]

# Two event times closer than this are the same instant (a fix stamped at the tick).
_TIME_TOL = 1e-12


@dataclass(frozen=True)
class EstimatorModel:
    """The agent's constant-velocity Kalman filter (:mod:`fleet.control.estimator`) and
    the timing of what feeds it.

    ``uwb_period_s`` must be a whole number of control periods. Offsets are measured
    back from the tick that processes the measurement: ``encoder_lead_s`` is how long
    before that tick the newest encoder report was stamped (in ``[0, T)``), the velocity
    it carries being the average over the report interval (one control period) that
    ended ``encoder_latency_s`` before the stamp; ``uwb_lead_s`` is how long before its
    tick a fix was stamped, the position being ``uwb_latency_s`` older than the stamp;
    ``uwb_tick`` is which tick of the hyperperiod processes the fix.
    """

    params: EstimatorParams = field(default_factory=EstimatorParams)
    uwb_period_s: float = 0.1
    encoder_lead_s: float = 0.0
    encoder_latency_s: float = 0.0
    uwb_lead_s: float = 0.0
    uwb_latency_s: float = 0.0
    uwb_tick: int = 0


@dataclass(frozen=True)
class LoopPlant:
    """One robot's loop: rate, actuator lag and dead time, estimator (None: exact)."""

    rate_hz: float
    actuator_tau_s: float = 0.0
    dead_time_s: float = 0.0
    estimator: EstimatorModel | None = None

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LoopTiming:
    """Each robot's tick phase in ``[0, T)`` (seconds), in the topology's order."""

    phases: tuple[float, ...]


@dataclass(frozen=True)
class LoopModel:
    """Everything the lifted system depends on (delays in ``topology.delays`` are the
    links' transport delays, before the wait for the receiver's tick)."""

    topology: Topology
    k1: float
    k2: float
    zeta: float
    plants: tuple[LoopPlant, ...]
    timing: LoopTiming
    self_delay: SelfDelay = "matched"
    # clock_error[i, j]: how much later than its true stamp robot i takes a State of j to
    # be, once moved onto i's clock by the clock sync (None: no error; see
    # ntp_clock_errors for what the agents' NTP-style sync makes of asymmetric links)
    clock_error: FloatArray | None = None

    @property
    def period_s(self) -> float:
        return self.plants[0].period_s

    @property
    def hyperperiod(self) -> int:
        """Ticks in one period of the whole schedule."""
        ticks = 1
        for plant in self.plants:
            if plant.estimator is not None:
                ticks = math.lcm(ticks, _uwb_ticks(plant))
        return ticks


def _uwb_ticks(plant: LoopPlant) -> int:
    assert plant.estimator is not None
    ratio = plant.estimator.uwb_period_s * plant.rate_hz
    ticks = round(ratio)
    if ticks < 1 or abs(ratio - ticks) > 1e-9:
        raise ValueError(
            f"the UWB period {plant.estimator.uwb_period_s:g} s is not a whole number of "
            f"control periods (1/{plant.rate_hz:g} s)"
        )
    return ticks


def ntp_clock_errors(topo: Topology) -> FloatArray:
    """The clock error of the agents' NTP-style sync (fleet.net.clock_sync) when the
    link delays are the true one-way delays: it assumes a symmetric path, so on a pair
    linked both ways with delays ``d_ij`` (j -> i) and ``d_ji`` it puts j's stamps
    ``(d_ij - d_ji) / 2`` late on i's clock. A direction no link uses carries the other
    one's delay (as the demo's links do), so a pair linked one way has no error."""
    d = topo.delays
    both = (topo.adjacency > 0) & (topo.adjacency.T > 0)
    out: FloatArray = np.where(both, (d - d.T) / 2.0, 0.0)
    return out


def _own_ages(model: LoopModel, ages: FloatArray) -> FloatArray:
    """How far back robot i reads its own history for each link: the age at use less
    the clock error on that link's stamps."""
    if model.clock_error is None:
        return ages
    out: FloatArray = ages - model.clock_error
    return out


def ages_at_use(model: LoopModel) -> tuple[FloatArray, NDArray[np.int64]]:
    """Per link j -> i: the age at use ``a_ij`` (s) and the sender's ticks back ``m_ij``."""
    topo, T = model.topology, model.period_s
    phi = np.asarray(model.timing.phases, dtype=float)
    n = topo.n
    ages = np.zeros((n, n))
    back = np.zeros((n, n), dtype=np.int64)
    for i in range(n):
        for j in range(n):
            if topo.adjacency[i, j] == 0.0:
                continue
            # the newest tick l of j whose State arrives before i's tick k:
            # phi_j + l T + d < phi_i + k T, as l = k - m. Strictly before: a State is
            # stamped before it is put, so one due exactly at the tick is not there yet.
            m = math.floor((topo.delays[i, j] + phi[j] - phi[i]) / T + 1e-9) + 1
            back[i, j] = m
            ages[i, j] = phi[i] - phi[j] + m * T
    return ages, back


# --------------------------------------------------------------------------- the filter


@dataclass(frozen=True)
class _Update:
    """One measurement update of the filter's mean: predict ``dt`` then correct."""

    kind: Literal["encoder", "uwb"]
    dt: float  # prediction from the filter's time to the measurement's (0: none)
    gain: tuple[float, float]
    lag: float  # a late fix: shifted forward along the estimated velocity by this (s)


@dataclass(frozen=True)
class _TickPlan:
    updates: tuple[_Update, ...]
    to_tick: float  # from the filter's time after the updates to the tick (s)


@functools.lru_cache(maxsize=64)
def kalman_schedule(plant: LoopPlant, hyperperiod: int) -> tuple[_TickPlan, ...]:
    """The filter's steady-state periodic gains at each tick of the hyperperiod.

    The covariance recursion depends on the measurement times only, not on the data, so
    it is run over the periodic schedule until it repeats; the gains are those of the
    agent's filter in the same order (encoder first, then the fix: a fix stamped before
    the encoder report is late and is aligned as :meth:`PlanarEstimator._align` does)."""
    est = plant.estimator
    assert est is not None
    T = plant.period_s
    prm = est.params
    q, r_enc, r_uwb = prm.accel_psd, prm.sigma_encoder**2, prm.sigma_uwb**2
    uwb_every = _uwb_ticks(plant)
    # The position's part converges slowly (a fix corrects 1-2 % of it), so start from
    # the converged covariance of a filter on the same rates when one is known: only
    # the measurement phases differ, and the recursion runs to its own fixed point.
    warm_key = (prm, T, uwb_every, hyperperiod)
    # one axis of the agent's own filter ([p, w, P00, P01, P10, P11]); its mean stays 0,
    # only the covariance recursion (the agent's own arithmetic) matters here
    axis = list(_WARM_COVARIANCE.get(warm_key, (0.0, 0.0, r_uwb, 0.0, 0.0, prm.init_sigma_v**2)))
    t_filter = -T - est.encoder_lead_s  # the filter's own time, relative to tick 0
    plans: list[_TickPlan] = []
    previous: FloatArray | None = None
    for rep in range(5000):
        start = tuple(axis)
        plans = []
        for s in range(hyperperiod):
            tick_t = (rep * hyperperiod + s) * T
            updates: list[_Update] = []
            # encoder report stamped encoder_lead_s before the tick
            t_enc = tick_t - est.encoder_lead_s
            dt = t_enc - t_filter
            if dt > _TIME_TOL:
                _predict_axis(axis, dt, 0.0, q)
                t_filter = t_enc
            else:
                dt = 0.0
            S = axis[5] + r_enc
            gain = (axis[3] / S, axis[5] / S)
            _update_axis(axis, 1, 0.0, r_enc)
            updates.append(_Update("encoder", dt, gain, 0.0))
            if s % uwb_every == est.uwb_tick % uwb_every:
                t_fix = tick_t - est.uwb_lead_s
                if t_fix > t_filter + _TIME_TOL:
                    dt = t_fix - t_filter
                    _predict_axis(axis, dt, 0.0, q)
                    t_filter = t_fix
                    lag, extra = 0.0, 0.0
                else:
                    dt, lag = 0.0, t_filter - t_fix
                    extra = axis[5] * lag * lag
                S = axis[2] + r_uwb + extra
                gain = (axis[2] / S, axis[4] / S)
                _update_axis(axis, 0, 0.0, r_uwb + extra)
                updates.append(_Update("uwb", dt, gain, lag))
            plans.append(_TickPlan(tuple(updates), tick_t - t_filter))
        flat = np.array([g for p in plans for u in p.updates for g in u.gain])
        if previous is not None and np.max(np.abs(flat - previous)) < 1e-13:
            break
        previous = flat
    _WARM_COVARIANCE[warm_key] = start
    return tuple(plans)


# The converged covariance at a hyperperiod's start, per filter and rates: a starting
# point only (kalman_schedule iterates to its own fixed point from it), so it changes how
# long the schedule takes, never what it is.
_WARM_COVARIANCE: dict[tuple[EstimatorParams, float, int, int], tuple[float, ...]] = {}


# --------------------------------------------------------------------------- the plant


def _lag_step(tau: float, s: float) -> tuple[float, float, float, float]:
    """Exact response over ``s`` of ``p' = w, w' = (c - w) / tau`` with c held:
    ``p(s) = p + a w + b c``, ``w(s) = e w + (1 - e) c``; returns (a, b, e, 1 - e)."""
    if s <= 0.0:
        return 0.0, 0.0, 1.0, 0.0
    if tau <= 0.0:
        return 0.0, s, 0.0, 1.0
    e = math.exp(-s / tau)
    one_minus = -math.expm1(-s / tau)
    a = tau * one_minus
    return a, s - a, e, one_minus


# --------------------------------------------------------------------------- assembly

Expr = dict[int, float]


def _add(out: Expr, expr: Expr, scale: float) -> None:
    if scale == 0.0:
        return
    for key, value in expr.items():
        out[key] = out.get(key, 0.0) + scale * value


def _lin(*terms: tuple[Expr, float]) -> Expr:
    out: Expr = {}
    for expr, scale in terms:
        _add(out, expr, scale)
    return out


@dataclass(frozen=True)
class _Layout:
    """Where each robot's slots sit in the global state vector."""

    start: tuple[int, ...]
    depth: tuple[int, ...]  # published estimates kept per robot
    commands: tuple[int, ...]  # command slots per robot
    kalman: tuple[bool, ...]
    size: int

    # slot offsets inside a robot's block
    P, W = 0, 1

    def cmd(self, i: int, lag: int) -> int:
        return self.start[i] + 2 + lag

    def _after_cmd(self, i: int) -> int:
        return self.start[i] + 2 + self.commands[i]

    def est(self, i: int, which: int) -> int:
        """Filter mean (0: position, 1: velocity)."""
        return self._after_cmd(i) + which

    def sample(self, i: int, which: int) -> int:
        """0: position at the previous encoder report, 1: at the newest, 2: at the fix."""
        return self._after_cmd(i) + 2 + which

    def hist(self, i: int, back: int, which: int) -> int:
        """Published estimate of tick ``k - 1 - back`` (which 0: x, 1: v)."""
        base = self._after_cmd(i) + (5 if self.kalman[i] else 0)
        return base + 2 * back + which

    def positions(self, i: int) -> list[int]:
        """The slots that hold positions (a common translation shifts all of them)."""
        out = [self.start[i] + self.P]
        if self.kalman[i]:
            out += [self.est(i, 0), self.sample(i, 0), self.sample(i, 1), self.sample(i, 2)]
        out += [self.hist(i, b, 0) for b in range(self.depth[i])]
        return out

    def velocities(self, i: int) -> list[int]:
        out = [self.start[i] + self.W] + [self.cmd(i, c) for c in range(self.commands[i])]
        if self.kalman[i]:
            out.append(self.est(i, 1))
        out += [self.hist(i, b, 1) for b in range(self.depth[i])]
        return out


def _layout(model: LoopModel, back: NDArray[np.int64], ages: FloatArray) -> _Layout:
    topo, T = model.topology, model.period_s
    n = topo.n
    depth = [1] * n
    for i in range(n):
        for j in range(n):
            if topo.adjacency[i, j] == 0.0:
                continue
            depth[j] = max(depth[j], int(back[i, j]) + 1)  # i reads j's tick k - m
            if model.self_delay == "matched":
                # i reads its own estimates around k - age/T: ticks k - l and k - l - 1
                own_age = max(0.0, _own_ages(model, ages)[i, j])
                depth[i] = max(depth[i], math.floor(own_age / T + 1e-9) + 2)
    commands = [math.floor(p.dead_time_s / p.period_s) + 2 for p in model.plants]
    kalman = [p.estimator is not None for p in model.plants]
    start, size = [], 0
    for i in range(n):
        start.append(size)
        size += 2 + commands[i] + (5 if kalman[i] else 0) + 2 * depth[i]
    return _Layout(tuple(start), tuple(depth), tuple(commands), tuple(kalman), size)


def _hermite(s: float, h: float) -> tuple[float, float, float, float]:
    """Weights of (x_a, v_a, x_b, v_b) in the controller's Hermite x at fraction s."""
    s2, s3 = s * s, s * s * s
    return 2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h, -2 * s3 + 3 * s2, (s3 - s2) * h


class _Step:
    """One step of the hyperperiod, assembled by substitution in phase order."""

    def __init__(self, model: LoopModel, lay: _Layout, ages: FloatArray,
                 back: NDArray[np.int64], plans: Sequence[tuple[_TickPlan, ...] | None],
                 step: int) -> None:
        self.m, self.lay, self.ages, self.back = model, lay, ages, back
        self.own_ages = _own_ages(model, ages)
        self.plans, self.step = plans, step
        self.cur: dict[int, Expr] = {}  # slots rewritten so far in this step
        self.done: set[int] = set()

    def get(self, slot: int) -> Expr:
        return self.cur.get(slot, {slot: 1.0})

    def run(self) -> sp.csr_matrix:
        order = np.argsort(np.asarray(self.m.timing.phases), kind="stable")
        for i in order:
            self.robot(int(i))
            self.done.add(int(i))
        size = self.lay.size
        rows, cols, vals = [], [], []
        for r in range(size):
            for c, v in self.get(r).items():
                if v != 0.0:
                    rows.append(r)
                    cols.append(c)
                    vals.append(v)
        return sp.csr_matrix((vals, (rows, cols)), shape=(size, size))

    def neighbour_hist(self, j: int, ticks_back: int, which: int) -> Expr:
        """j's published estimate of tick k - ticks_back, as it stands now."""
        if j in self.done:
            # j has pushed this step's estimate: tick k - b sits at index b - 1 + 1
            return self.get(self.lay.hist(j, ticks_back, which)) if ticks_back >= 1 else \
                self.cur_new[j][which]
        assert ticks_back >= 1, "a State of this period from a robot not yet ticked"
        return self.get(self.lay.hist(j, ticks_back - 1, which))

    def robot(self, i: int) -> None:
        m, lay = self.m, self.lay
        plant = m.plants[i]
        T = plant.period_s
        p, w = self.get(lay.start[i] + lay.P), self.get(lay.start[i] + lay.W)
        # --- the estimate at the tick
        plan_seq = self.plans[i]
        if plan_seq is None:
            xe, ve = dict(p), dict(w)
        else:
            plan = plan_seq[self.step]
            ph, wh = self.get(lay.est(i, 0)), self.get(lay.est(i, 1))
            prev, new, fix = (self.get(lay.sample(i, k)) for k in range(3))
            for up in plan.updates:
                ph = _lin((ph, 1.0), (wh, up.dt))
                if up.kind == "encoder":
                    z = _lin((new, 1.0 / T), (prev, -1.0 / T))
                    innov = _lin((z, 1.0), (wh, -1.0))
                else:
                    z = _lin((fix, 1.0), (wh, up.lag))
                    innov = _lin((z, 1.0), (ph, -1.0))
                ph = _lin((ph, 1.0), (innov, up.gain[0]))
                wh = _lin((wh, 1.0), (innov, up.gain[1]))
            self.cur[lay.est(i, 0)], self.cur[lay.est(i, 1)] = ph, wh
            self.cur[lay.sample(i, 0)] = new
            xe, ve = _lin((ph, 1.0), (wh, plan.to_tick)), wh
        # --- push the estimate: own history shifts by one
        old_hist = [(self.get(lay.hist(i, b, 0)), self.get(lay.hist(i, b, 1)))
                    for b in range(lay.depth[i])]
        own = [(xe, ve), *old_hist]  # own[l] = estimate of tick k - l
        for b in range(lay.depth[i]):
            self.cur[lay.hist(i, b, 0)], self.cur[lay.hist(i, b, 1)] = own[b]
        self.cur_new = getattr(self, "cur_new", {})
        self.cur_new[i] = (xe, ve)
        # --- the law
        u: Expr = {}
        topo = m.topology
        for j in range(topo.n):
            a = topo.adjacency[i, j]
            if a == 0.0:
                continue
            mb = int(self.back[i, j])
            xj, vj = self.neighbour_hist(j, mb, 0), self.neighbour_hist(j, mb, 1)
            if m.self_delay == "matched":
                age = max(0.0, self.own_ages[i, j])
                lb = math.floor(age / T + 1e-9)  # own ticks k - lb (newer) and k - lb - 1
                frac = 1.0 - (age - lb * T) / T  # from tick k - lb - 1 towards k - lb
                if frac >= 1.0 - 1e-12:
                    xi, vi = own[lb]
                else:
                    (xa, va), (xb, vb) = own[lb + 1], own[lb]
                    c0, c1, c2, c3 = _hermite(frac, T)
                    xi = _lin((xa, c0), (va, c1), (xb, c2), (vb, c3))
                    vi = _lin((va, 1.0 - frac), (vb, frac))
            else:
                xi, vi = xe, ve
            _add(u, _lin((xi, m.k1), (xj, -m.k1), (vi, m.k2), (vj, -m.k2)), -m.zeta * a)
        # --- the velocity command, and the commands still to act
        cmds = [self.get(lay.cmd(i, c)) for c in range(lay.commands[i])]
        c_new = _lin((cmds[0], 1.0), (u, T))
        shifted = [c_new, *cmds[:-1]]
        for c in range(lay.commands[i]):
            self.cur[lay.cmd(i, c)] = shifted[c]
        # --- the plant to the next tick, with the samples the next tick will read
        self.propagate(i, p, w, shifted)

    def propagate(self, i: int, p: Expr, w: Expr, cmds: list[Expr]) -> None:
        lay, plant = self.lay, self.m.plants[i]
        T, tau = plant.period_s, plant.actuator_tau_s
        n_dead = math.floor(plant.dead_time_s / T + 1e-12)
        r_dead = plant.dead_time_s - n_dead * T
        # command acting on [0, r_dead): c_{k - n_dead - 1}; on [r_dead, T): c_{k - n_dead}
        segments = [(0.0, r_dead, cmds[n_dead + 1]), (r_dead, T, cmds[n_dead])]
        samples: dict[int, float] = {}
        nxt = (self.step + 1) % self.m.hyperperiod
        est = plant.estimator
        if est is not None:
            samples[1] = T - est.encoder_lead_s - est.encoder_latency_s
            uwb_every = _uwb_ticks(plant)
            if nxt % uwb_every == est.uwb_tick % uwb_every:
                samples[2] = T - est.uwb_lead_s - est.uwb_latency_s
        t_now, pp, ww = 0.0, p, w
        taken: dict[int, Expr] = {}
        marks = sorted(
            [(t, "sample", k) for k, t in samples.items()] +
            [(seg[1], "segment", idx) for idx, seg in enumerate(segments)]
        )
        seg_idx = 0
        for t_mark, kind, k in marks:
            while seg_idx < len(segments) and segments[seg_idx][1] <= t_now + _TIME_TOL \
                    and segments[seg_idx][1] < t_mark - _TIME_TOL:
                seg_idx += 1
            s = t_mark - t_now
            if s > _TIME_TOL:
                c = segments[min(seg_idx, 1)][2]
                a, b, e, one_minus = _lag_step(tau, s)
                pp = _lin((pp, 1.0), (ww, a), (c, b))
                ww = _lin((ww, e), (c, one_minus))
                t_now = t_mark
            if kind == "sample":
                taken[k] = pp
            elif k == 0:
                seg_idx = 1
        self.cur[lay.start[i] + lay.P], self.cur[lay.start[i] + lay.W] = pp, ww
        if est is not None:
            for k in (1, 2):
                if k in taken:
                    self.cur[lay.sample(i, k)] = taken[k]


def _checked(model: LoopModel) -> None:
    n = model.topology.n
    if len(model.plants) != n or len(model.timing.phases) != n:
        raise ValueError(f"LoopModel: {n} robots need {n} plants and {n} phases")
    T = model.period_s
    for plant in model.plants:
        if abs(plant.period_s - T) > 1e-12:
            raise ValueError("every robot of the loop model must run at the same rate")
        if plant.estimator is not None:
            est = plant.estimator
            if not 0.0 <= est.encoder_lead_s + est.encoder_latency_s < T:
                raise ValueError("encoder_lead_s + encoder_latency_s must lie in [0, T)")
            if not 0.0 <= est.uwb_lead_s + est.uwb_latency_s < T:
                raise ValueError("uwb_lead_s + uwb_latency_s must lie in [0, T)")
    for phase in model.timing.phases:
        if not 0.0 <= phase < T:
            raise ValueError(f"tick phase {phase!r} s must lie in [0, T = {T:g} s)")


def monodromy(model: LoopModel) -> tuple[sp.csr_matrix, _Layout]:
    """``Phi = M_{P-1} ... M_0`` over one hyperperiod, and the state layout."""
    _checked(model)
    ages, back = ages_at_use(model)
    lay = _layout(model, back, ages)
    hp = model.hyperperiod
    plans = [kalman_schedule(p, hp) if p.estimator is not None else None for p in model.plants]
    phi: sp.csr_matrix = sp.identity(lay.size, format="csr")
    for s in range(hp):
        phi = _Step(model, lay, ages, back, plans, s).run() @ phi
    return phi.tocsr(), lay


def structural_vectors(lay: _Layout, n: int) -> FloatArray:
    """The common translation: every position slot 1, every velocity slot 0. A fixed
    point of ``Phi`` (consensus does not fix the formation's place)."""
    v = np.zeros(lay.size)
    for i in range(n):
        v[lay.positions(i)] = 1.0
    return v
