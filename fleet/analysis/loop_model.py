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
  the damping ``-k3 v_i`` reads its own estimate at the tick (no delay, no zeta);
* the velocity command integrated, ``c_k = c_{k-1} + T u_k``, held until the next tick;
* the wheels following the command after a dead time ``theta`` with a first-order lag
  ``tau`` (``tau = 0``: at once), integrated exactly between ticks.

All of this is linear, and periodic with the hyperperiod of the ticks and the UWB fixes
(``P`` ticks), so the fleet's state at robot i's tick k (true position and velocity,
the commands still to act, the filter's mean, the samples taken since the last tick, the
published estimates a neighbour may still read) obeys ``z_{k+1} = M_{k mod P} z_k``. A
State published earlier in the same period (``m = 0``: the sender ticks first and the
link is quicker than the gap) is the sender's estimate at this step, read as the
runtime would. :func:`monodromy` returns ``Phi = M_{P-1} ... M_0``; the loop is stable
when every eigenvalue of ``Phi`` off the consensus subspace lies inside the unit circle
(:mod:`fleet.analysis.asbuilt`; with ``k3 > 0`` that subspace is the translation
only). The delays and zeta enter ``M`` only through the law, so
:class:`DelayScaledLoop` assembles the steps once and adds the law of each delay scale
and zeta to them: that is what makes the margin's walk over the scales cheap.

Left out: the speed and acceleration limits and the guards (they bound an unstable fleet,
they do not stabilise a linear one), the noise (zeta enters as the constant gain of the
paper's analysis), clock-sync error, the estimator's outlier gate, encoder quantisation.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from fleet.analysis.topology import Topology
from fleet.control.estimator import EstimatorParams, _predict_axis, _update_axis

if TYPE_CHECKING:
    # scipy.sparse costs 0.2 s to import: only fleets above DENSE_LIMIT states take it
    import scipy.sparse as sp

__all__ = [
    "DENSE_LIMIT",
    "DelayScaledLoop",
    "EstimatorModel",
    "LinkTiming",
    "LoopModel",
    "LoopPlant",
    "LoopTiming",
    "ages_at_use",
    "kalman_schedule",
    "monodromy",
    "ntp_clock_errors",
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
    k3: float = 0.0  # the absolute velocity damping: -k3 times the own estimate's velocity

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


def _ticks_back(delay: FloatArray, phase_to: FloatArray, phase_from: FloatArray,
                T: float) -> NDArray[np.int64]:
    """The sender's ticks back ``m`` of the newest State that has arrived at the
    receiver's tick: the newest tick l of j with phi_j + l T + d < phi_i + k T, as
    l = k - m. Strictly before: a State is stamped before it is put, so one due exactly
    at the tick is not there yet."""
    out: NDArray[np.int64] = np.floor((delay + phase_from - phase_to) / T + 1e-9).astype(
        np.int64) + 1
    return out


def ages_at_use(model: LoopModel) -> tuple[FloatArray, NDArray[np.int64]]:
    """Per link j -> i: the age at use ``a_ij`` (s) and the sender's ticks back ``m_ij``."""
    topo, T = model.topology, model.period_s
    phi = np.asarray(model.timing.phases, dtype=float)
    ii, jj = np.nonzero(topo.adjacency)
    back = np.zeros((topo.n, topo.n), dtype=np.int64)
    ages = np.zeros((topo.n, topo.n))
    back[ii, jj] = _ticks_back(topo.delays[ii, jj], phi[ii], phi[jj], T)
    ages[ii, jj] = phi[ii] - phi[jj] + back[ii, jj] * T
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


# One tick's measurements, timing only: (kind, prediction dt, a late fix's lag), and the
# prediction from the filter's time to the tick.
_Timeline = tuple[tuple[tuple[tuple[Literal["encoder", "uwb"], float, float], ...], float], ...]


def _timeline(plant: LoopPlant, hyperperiod: int) -> _Timeline:
    """The order and spacing of the filter's updates over one hyperperiod, in the
    agent's order (encoder first, then the fix: a fix stamped before the encoder report
    is late and is aligned as :meth:`PlanarEstimator._align` does). They depend on the
    measurement times only; the second hyperperiod is taken, the first one's opening
    prediction being from no earlier update."""
    est = plant.estimator
    assert est is not None
    T = plant.period_s
    uwb_every = _uwb_ticks(plant)
    t_filter = -T - est.encoder_lead_s
    ticks: list[tuple[tuple[tuple[Literal["encoder", "uwb"], float, float], ...], float]] = []
    for k in range(2 * hyperperiod):
        s = k % hyperperiod
        tick_t = k * T
        events: list[tuple[Literal["encoder", "uwb"], float, float]] = []
        t_enc = tick_t - est.encoder_lead_s
        dt = t_enc - t_filter
        if dt > _TIME_TOL:
            t_filter = t_enc
        else:
            dt = 0.0
        events.append(("encoder", dt, 0.0))
        if s % uwb_every == est.uwb_tick % uwb_every:
            t_fix = tick_t - est.uwb_lead_s
            if t_fix > t_filter + _TIME_TOL:
                events.append(("uwb", t_fix - t_filter, 0.0))
                t_filter = t_fix
            else:
                events.append(("uwb", 0.0, t_filter - t_fix))
        if k >= hyperperiod:
            ticks.append((tuple(events), tick_t - t_filter))
    return tuple(ticks)


def _riccati_start(timeline: _Timeline, q: float, r_enc: float, r_uwb: float,
                   p11: float) -> list[float] | None:
    """The periodic covariance at a hyperperiod's start, from the recursion's linear
    fractional form: with ``P = X Y^-1``, a prediction maps ``(X, Y)`` by
    ``[[F, Q F^-T], [0, F^-T]]`` and an update by ``[[I, 0], [H^T H / r, I]]``; iterating
    the hyperperiod's product converges on its dominant two-dimensional invariant
    subspace, so that subspace gives the limit at once. A late fix's extra variance is
    taken at ``p11``. A starting point only (None: no usable subspace)."""
    S = np.eye(4)
    for events, _ in timeline:
        for kind, dt, lag in events:
            if dt > 0.0:
                F_inv_T = np.array([[1.0, 0.0], [-dt, 1.0]])
                Qd = q * np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
                step = np.zeros((4, 4))
                step[:2, :2] = [[1.0, dt], [0.0, 1.0]]
                step[:2, 2:] = Qd @ F_inv_T
                step[2:, 2:] = F_inv_T
                S = step @ S
            h = np.array([1.0, 0.0]) if kind == "uwb" else np.array([0.0, 1.0])
            r = r_uwb + p11 * lag * lag if kind == "uwb" else r_enc
            step = np.eye(4)
            step[2:, :2] = np.outer(h, h) / r
            S = step @ S
    vals, vecs = np.linalg.eig(S)
    top = np.argsort(-np.abs(vals))[:2]
    V = vecs[:, top]
    try:
        P = np.real(V[:2] @ np.linalg.inv(V[2:]))
    except np.linalg.LinAlgError:
        return None
    P = 0.5 * (P + P.T)
    if not (np.all(np.isfinite(P)) and P[0, 0] > 0.0 and P[1, 1] > 0.0):
        return None
    return [0.0, 0.0, float(P[0, 0]), float(P[0, 1]), float(P[1, 0]), float(P[1, 1])]


@functools.lru_cache(maxsize=256)
def kalman_schedule(plant: LoopPlant, hyperperiod: int) -> tuple[_TickPlan, ...]:
    """The filter's steady-state periodic gains at each tick of the hyperperiod.

    The covariance recursion depends on the measurement times only, not on the data, so
    the agent's own covariance step is run over the periodic schedule (:func:`_timeline`)
    until its gains repeat. It starts from the recursion's limit worked out in closed
    form (:func:`_riccati_start`): the position's part converges slowly (a fix corrects
    1-2 % of it), so from an arbitrary start this takes about a thousand hyperperiods."""
    est = plant.estimator
    assert est is not None
    prm = est.params
    q, r_enc, r_uwb = prm.accel_psd, prm.sigma_encoder**2, prm.sigma_uwb**2
    timeline = _timeline(plant, hyperperiod)
    # one axis of the agent's own filter ([p, w, P00, P01, P10, P11]); its mean stays 0,
    # only the covariance recursion (the agent's own arithmetic) matters here
    axis = [0.0, 0.0, r_uwb, 0.0, 0.0, prm.init_sigma_v**2]
    for _ in range(2):  # the late fix's variance depends on the limit's own P11
        start = _riccati_start(timeline, q, r_enc, r_uwb, axis[5])
        if start is not None:
            axis = start
    plans: list[_TickPlan] = []
    previous: FloatArray | None = None
    for _ in range(5000):
        plans = []
        for events, to_tick in timeline:
            updates: list[_Update] = []
            for kind, dt, lag in events:
                if dt > 0.0:
                    _predict_axis(axis, dt, 0.0, q)
                if kind == "encoder":
                    S = axis[5] + r_enc
                    gain = (axis[3] / S, axis[5] / S)
                    _update_axis(axis, 1, 0.0, r_enc)
                else:
                    extra = axis[5] * lag * lag
                    S = axis[2] + r_uwb + extra
                    gain = (axis[2] / S, axis[4] / S)
                    _update_axis(axis, 0, 0.0, r_uwb + extra)
                updates.append(_Update(kind, dt, gain, lag))
            plans.append(_TickPlan(tuple(updates), to_tick))
        flat = np.array([g for p in plans for u in p.updates for g in u.gain])
        if previous is not None and np.max(np.abs(flat - previous)) < 1e-12:
            break
        previous = flat
    return tuple(plans)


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

# Up to this many states the loop's matrices are dense (numpy); above, sparse (scipy).
DENSE_LIMIT = 2500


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
        return self.hist_start(i) + 2 * back + which

    def hist_start(self, i: int) -> int:
        return self._after_cmd(i) + (5 if self.kalman[i] else 0)

    def positions(self, i: int) -> list[int]:
        """The slots that hold positions (a common translation shifts all of them)."""
        out = [self.start[i] + self.P]
        if self.kalman[i]:
            out += [self.est(i, 0), self.sample(i, 0), self.sample(i, 1), self.sample(i, 2)]
        out += [self.hist(i, b, 0) for b in range(self.depth[i])]
        return out


def _layout(model: LoopModel, depth: Sequence[int]) -> _Layout:
    n = model.topology.n
    commands = [math.floor(p.dead_time_s / p.period_s) + 2 for p in model.plants]
    kalman = [p.estimator is not None for p in model.plants]
    start, size = [], 0
    for i in range(n):
        start.append(size)
        size += 2 + commands[i] + (5 if kalman[i] else 0) + 2 * depth[i]
    return _Layout(tuple(start), tuple(depth), tuple(commands), tuple(kalman), size)


def _hermite(s: NDArray[np.float64], h: float) -> tuple[FloatArray, FloatArray, FloatArray,
                                                        FloatArray]:
    """Weights of (x_a, v_a, x_b, v_b) in the controller's Hermite x at fraction s."""
    s2, s3 = s * s, s * s * s
    return 2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h, -2 * s3 + 3 * s2, (s3 - s2) * h


# A matrix as (rows, cols, values, shape): made dense or sparse by its user.
_Triples = tuple[list[int], list[int], list[float], tuple[int, int]]


def _matrix(t: _Triples, dense: bool) -> FloatArray | sp.csr_matrix:
    rows, cols, vals, shape = t
    if dense:
        out = np.zeros(shape)
        np.add.at(out, (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)),
                  np.asarray(vals, dtype=float))
        return out
    import scipy.sparse as sp

    return sp.csr_matrix((vals, (rows, cols)), shape=shape)


def _triples(rows: Sequence[tuple[int, Expr]], shape: tuple[int, int]) -> _Triples:
    """The (row, expression) pairs as a matrix's nonzero triples."""
    out: _Triples = ([], [], [], shape)
    for r, expr in rows:
        for c, v in expr.items():
            if v != 0.0:
                out[0].append(r)
                out[1].append(c)
                out[2].append(v)
    return out


@dataclass(frozen=True)
class _StepParts:
    """One step of the hyperperiod with the law left open: the next state is
    ``free z + drive u``, ``u`` being every robot's law at the tick; ``estimate`` holds
    each robot's estimate at the tick (rows 2i: position, 2i + 1: velocity), all from
    the state before the step."""

    free: _Triples  # size x size
    drive: _Triples  # size x n
    estimate: _Triples  # 2n x size


class _Step:
    """One step of the hyperperiod, assembled robot by robot by substitution."""

    def __init__(self, model: LoopModel, lay: _Layout,
                 plans: Sequence[tuple[_TickPlan, ...] | None], step: int) -> None:
        self.m, self.lay = model, lay
        self.plans, self.step = plans, step
        self.cur: dict[int, Expr] = {}  # slots rewritten so far in this step
        self.estimates: dict[int, tuple[Expr, Expr]] = {}

    def get(self, slot: int) -> Expr:
        return self.cur.get(slot, {slot: 1.0})

    def run(self) -> _StepParts:
        n, size = self.m.topology.n, self.lay.size
        for i in range(n):
            self.robot(i)
        rows = [(r, self.get(r)) for r in range(size)]
        # the state's columns, then the law's u columns (one per robot) after them
        free = [(r, {c: v for c, v in e.items() if c < size}) for r, e in rows]
        drive = [(r, {c - size: v for c, v in e.items() if c >= size}) for r, e in rows]
        estimate = [(2 * i + which, expr) for i, pair in self.estimates.items()
                    for which, expr in enumerate(pair)]
        return _StepParts(_triples(free, (size, size)), _triples(drive, (size, n)),
                          _triples(estimate, (2 * n, size)))

    def robot(self, i: int) -> None:
        lay = self.lay
        plant = self.m.plants[i]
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
        self.estimates[i] = (xe, ve)
        # --- push the estimate: own history shifts by one
        own = [(xe, ve)] + [(self.get(lay.hist(i, b, 0)), self.get(lay.hist(i, b, 1)))
                            for b in range(lay.depth[i] - 1)]
        for b in range(lay.depth[i]):
            self.cur[lay.hist(i, b, 0)], self.cur[lay.hist(i, b, 1)] = own[b]
        # --- the law's u (DelayScaledLoop.law), as its own column; the velocity command
        # and the commands still to act
        u: Expr = {lay.size + i: 1.0}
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


@dataclass(frozen=True)
class LinkTiming:
    """Every link j -> i (columns) at some delay scales (rows): the sender's ticks back
    ``m`` (the age at use is ``phi_i - phi_j + m T``), and where the receiver reads its
    own history (``matched``): between its ticks ``k - lb - 1`` and ``k - lb``, at
    ``frac`` of the way (1: exactly at ``k - lb``)."""

    back: NDArray[np.int64]
    own_back: NDArray[np.int64]
    frac: FloatArray


@dataclass(frozen=True)
class _Reads:
    """The law at ``pieces`` delay scales as weighted reads: at scale ``piece``, robot
    ``recv``'s u takes ``weight`` times robot ``robot``'s published estimate of tick
    ``k - back`` (``which`` 0: position, 1: velocity)."""

    pieces: int
    piece: NDArray[np.int64]
    recv: NDArray[np.int64]
    robot: NDArray[np.int64]
    back: NDArray[np.int64]
    which: NDArray[np.int64]
    weight: FloatArray


class DelayScaledLoop:
    """The loop of ``model`` with every transport delay and clock error times a scale
    ``s`` in ``[0, s_max]``, for any zeta.

    The delays and zeta enter only through the law (which States a robot reads, where it
    reads its own history, the gain), and the law enters the step only through ``u``;
    so the steps are assembled once, with ``u`` left open (:class:`_StepParts`), and each
    scale and zeta adds its law (:meth:`_law`). The history is laid out deep enough for
    ``s_max``; the estimates no link reads at a given scale only feed deeper ones, so
    :meth:`monodromy` leaves them out (their eigenvalues are 0)."""

    def __init__(self, model: LoopModel, s_max: float = 1.0) -> None:
        _checked(model)
        self.model = model
        topo = model.topology
        self.n = topo.n
        self.period_s = model.period_s
        ii, jj = np.nonzero(topo.adjacency)
        self._i, self._j = ii, jj
        self._a = topo.adjacency[ii, jj]
        self._d = topo.delays[ii, jj]
        ce = model.clock_error
        self._ce = np.zeros(len(ii)) if ce is None else np.asarray(ce, dtype=float)[ii, jj]
        self._phi = np.asarray(model.timing.phases, dtype=float)
        self.s_max = s_max
        depth = self._depth_bound(s_max)
        self.layout = _layout(model, depth)
        hp = model.hyperperiod
        plans = [kalman_schedule(p, hp) if p.estimator is not None else None
                 for p in model.plants]
        parts = [_Step(model, self.layout, plans, s).run() for s in range(hp)]
        self.dense = self.layout.size <= DENSE_LIMIT
        self._free = [_matrix(p.free, self.dense) for p in parts]
        self._drive = [_matrix(p.drive, self.dense) for p in parts]
        self._estimate = [_matrix(p.estimate, self.dense) for p in parts]
        self._restricted: dict[bytes, list[tuple[FloatArray, FloatArray, FloatArray]]] = {}
        lay = self.layout
        self._hist0 = np.array([lay.hist_start(i) for i in range(self.n)], dtype=np.int64)
        translation = np.zeros(lay.size)
        for i in range(self.n):
            translation[lay.positions(i)] = 1.0
        self._translation = translation
        # every slot but the history's, which monodromy trims to what is read
        keep = np.ones(lay.size, dtype=bool)
        for i in range(self.n):
            keep[self._hist0[i]:self._hist0[i] + 2 * lay.depth[i]] = False
        self._fixed_slots = np.flatnonzero(keep)

    def _depth_bound(self, s_max: float) -> list[int]:
        T, phi = self.period_s, self._phi
        depth = [0] * self.n
        # m <= (s d + phi_j - phi_i) / T + 1 and the own age at most s (d - ce) + T
        backs = _ticks_back(s_max * self._d, phi[self._i], phi[self._j], T)
        for k in range(len(self._i)):
            i, j = int(self._i[k]), int(self._j[k])
            depth[j] = max(depth[j], int(backs[k]))
            if self.model.self_delay == "matched":
                own = max(0.0, s_max * (self._d[k] - self._ce[k])) + T
                depth[i] = max(depth[i], math.floor(own / T + 1e-9) + 2)
        return depth

    def links_at(self, scales: Sequence[float] | FloatArray) -> LinkTiming:
        """Which States every link uses at each delay scale (:class:`LinkTiming`, one row
        per scale)."""
        s = np.asarray(scales, dtype=float).reshape(-1, 1)
        if np.any(s < 0.0) or np.any(s > self.s_max * (1.0 + 1e-12)):
            raise ValueError(f"delay scales {s.ravel()!r} outside [0, {self.s_max:g}]")
        T, phi = self.period_s, self._phi
        pi, pj = phi[self._i], phi[self._j]
        back = _ticks_back(s * self._d, pi, pj, T)
        age = pi - pj + back * T
        own_age = np.maximum(0.0, age - s * self._ce)
        own_back = np.floor(own_age / T + 1e-9).astype(np.int64)
        frac = 1.0 - (own_age - own_back * T) / T
        return LinkTiming(back, own_back, frac)

    def _operands(self, timing: LinkTiming, zeta: float) -> _Reads:
        """The law at each scale of ``timing`` as weighted reads,
        ``u_i = -zeta sum_j a_ij (k1 (x_i - x_j) + k2 (v_i - v_j)) - k3 v_i``: per link
        the neighbour's State and the own state (history or current), then per robot
        the damping on its own estimate at this tick."""
        m, T = self.model, self.period_s
        shape = timing.back.shape
        c = np.broadcast_to(-zeta * self._a, shape)
        i = np.broadcast_to(self._i, shape)
        j = np.broadcast_to(self._j, shape)
        zero, one = np.zeros(shape, dtype=np.int64), np.ones(shape, dtype=np.int64)
        recv, robot, back, which = [i, i], [j, j], [timing.back, timing.back], [zero, one]
        weight = [-m.k1 * c, -m.k2 * c]
        if m.self_delay == "matched":
            lb, frac = timing.own_back, timing.frac
            exact = frac >= 1.0 - 1e-12
            c0, c1, c2, c3 = _hermite(frac, T)
            c0, c1 = np.where(exact, 0.0, c0), np.where(exact, 0.0, c1)
            c2, c3 = np.where(exact, 1.0, c2), np.where(exact, 0.0, c3)
            va, vb = np.where(exact, 0.0, 1.0 - frac), np.where(exact, 1.0, frac)
            # x_i = c0 x_a + c1 v_a + c2 x_b + c3 v_b, v_i = va v_a + vb v_b, with a the
            # older tick k - lb - 1 and b the newer k - lb
            for lbk, wx, wv in ((lb + 1, m.k1 * c0, m.k1 * c1 + m.k2 * va),
                                (lb, m.k1 * c2, m.k1 * c3 + m.k2 * vb)):
                recv += [i, i]
                robot += [i, i]
                back += [lbk, lbk]
                which += [zero, one]
                weight += [c * wx, c * wv]
        else:
            recv += [i, i]
            robot += [i, i]
            back += [zero, zero]
            which += [zero, one]
            weight += [m.k1 * c, m.k2 * c]
        piece = np.broadcast_to(np.arange(shape[0]).reshape(-1, 1), shape)
        pieces = [piece] * len(recv)
        if m.k3:
            # -k3 v_i: robot i's own velocity estimate of this tick (back 0), one read per
            # robot and scale, whatever the links
            own = np.broadcast_to(np.arange(self.n, dtype=np.int64), (shape[0], self.n))
            recv.append(own)
            robot.append(own)
            back.append(np.zeros_like(own))
            which.append(np.ones_like(own))
            weight.append(np.full(own.shape, -m.k3))
            pieces.append(np.broadcast_to(np.arange(shape[0]).reshape(-1, 1), own.shape))
        w = np.concatenate([x.ravel() for x in weight])
        used = w != 0.0

        def flat(parts: list[NDArray[np.int64]]) -> NDArray[np.int64]:
            out: NDArray[np.int64] = np.concatenate([x.ravel() for x in parts])[used]
            return out

        return _Reads(shape[0], flat(pieces), flat(recv), flat(robot),
                      flat(back), flat(which), w[used])

    def _law(self, r: _Reads) -> tuple[FloatArray | sp.csr_matrix, FloatArray]:
        """Every robot's ``u`` as rows over the state before a step (per scale, n x
        size): the part on published estimates, the same at every step, and the weights
        on the estimates being published at the tick (n x 2n, times the step's
        ``estimate``)."""
        n, size = self.n, self.layout.size
        # tick k - 0 is the estimate being published at this tick; k - b (b >= 1) the
        # published one of tick k - b, the history's slot b - 1
        now = r.back == 0
        if np.any(now & (self._phi[r.robot] >= self._phi[r.recv]) & (r.robot != r.recv)):
            raise AssertionError("a State of this period from a robot not yet ticked")
        hist = ~now
        cols = self._hist0[r.robot[hist]] + 2 * (r.back[hist] - 1) + r.which[hist]
        if np.any(r.back[hist] > np.asarray(self.layout.depth)[r.robot[hist]]):
            raise AssertionError("the history is not deep enough for this delay scale")
        on_estimate = np.zeros((r.pieces, n, 2 * n))
        np.add.at(on_estimate, (r.piece[now], r.recv[now], 2 * r.robot[now] + r.which[now]),
                  r.weight[now])
        if self.dense:
            u = np.zeros((r.pieces, n, size))
            np.add.at(u, (r.piece[hist], r.recv[hist], cols), r.weight[hist])
            return u, on_estimate
        if r.pieces != 1:
            raise ValueError("a sparse loop takes one delay scale at a time")
        return _matrix((r.recv[hist].tolist(), cols.tolist(), r.weight[hist].tolist(),
                        (n, size)), dense=False), on_estimate[0]

    def _live(self, r: _Reads) -> NDArray[np.int64]:
        """The slots the law at these scales depends on: all but the history no link
        reads."""
        need = np.zeros(self.n, dtype=np.int64)
        np.maximum.at(need, r.robot, r.back)
        hist = [self._hist0[i] + np.arange(2 * need[i]) for i in range(self.n) if need[i]]
        return np.sort(np.concatenate([self._fixed_slots, *hist]))

    def _on_live(self, live: NDArray[np.int64]) -> list[tuple[FloatArray, FloatArray,
                                                              FloatArray]]:
        """Each step's (free, drive, estimate) restricted to the live slots (dense),
        kept per live set: neighbouring pieces mostly share one."""
        key = live.tobytes()
        cached = self._restricted.get(key)
        if cached is None:
            cached = [(f[np.ix_(live, live)], d[live], e[:, live])
                      for f, d, e in zip(self._free, self._drive, self._estimate, strict=True)]
            self._restricted[key] = cached
        return cached

    def monodromies(self, scales: Sequence[float] | FloatArray, zeta: float
                    ) -> tuple[FloatArray, FloatArray]:
        """``Phi = M_{P-1} ... M_0`` at each scale (stacked, dense) on the slots the loop
        reads at any of them, and the common translation on those slots. A slot only
        some scales read is, at the others, a history no one reads: it adds an
        eigenvalue 0."""
        if not self.dense:
            raise ValueError(f"{self.layout.size} states: take one scale at a time "
                             "(monodromy)")
        reads = self._operands(self.links_at(scales), zeta)
        live = self._live(reads)
        u_hist, on_estimate = self._law(reads)
        assert isinstance(u_hist, np.ndarray)
        u_live = u_hist[:, :, live]
        phi: FloatArray | None = None
        for free, drive, estimate in self._on_live(live):
            M = free + drive @ (u_live + on_estimate @ estimate)
            phi = M if phi is None else M @ phi
        assert phi is not None
        return phi, self._translation[live]

    def monodromy(self, scale: float, zeta: float) -> tuple[FloatArray | sp.csr_matrix,
                                                            FloatArray]:
        """``Phi`` at one scale on the slots the loop reads (dense up to DENSE_LIMIT
        states, sparse above), and the common translation on them."""
        if self.dense:
            phis, e = self.monodromies([scale], zeta)
            return phis[0], e
        import scipy.sparse as sp

        reads = self._operands(self.links_at([scale]), zeta)
        live = self._live(reads)
        u_hist, on_estimate = self._law(reads)
        phi: sp.csr_matrix | None = None
        for free, drive, estimate in zip(self._free, self._drive, self._estimate, strict=True):
            u = u_hist + sp.csr_matrix(on_estimate) @ estimate
            M = (free + drive @ u).tocsr()[live][:, live]
            phi = M if phi is None else M @ phi
        assert phi is not None
        return sp.csr_matrix(phi), self._translation[live]


def monodromy(model: LoopModel) -> tuple[FloatArray | sp.csr_matrix, FloatArray]:
    """``Phi = M_{P-1} ... M_0`` over one hyperperiod (on the slots the loop reads), and
    the common translation: every position slot 1, every velocity slot 0, a fixed point
    of ``Phi`` (consensus does not fix the formation's place)."""
    return DelayScaledLoop(model).monodromy(1.0, model.zeta)
