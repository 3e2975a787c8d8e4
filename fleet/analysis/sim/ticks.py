"""The loop as built, in the time domain: :func:`simulate_ticks`.

The verdict (:mod:`fleet.analysis.loop_model`, :mod:`fleet.analysis.asbuilt`) judges the
loop the agents run; this simulates the same loop, event by event, with what the linear
analysis leaves out (the limits, the noise, any start):

* every robot ticks every ``T = 1 / rate_hz`` at its own phase (:class:`RobotTiming`:
  evenly staggered as the agents of one process run, all together, or seeded random
  draws as separate processes start them);
* at a tick the robot feeds its filter what has arrived since the last one, in the
  agent's order (:meth:`fleet.runtime.loop.ControlLoop.sense`): the newest encoder
  report (stamped ``encoder_lead_s`` before the tick, its velocity the true average over
  the report interval, plus optional noise), then the newest UWB fix (the true position
  ``uwb_latency_s`` before its stamp, plus ``uwb_sigma`` noise per axis; one every
  ``[plant] uwb_period_s``, stamped ``uwb_lead_s`` before the tick of the period
  ``uwb_tick``); the robot's own estimate at the tick is that filter's
  (:class:`~fleet.control.estimator.PlanarEstimator`, the agent's own class), or the true
  state (``estimator="exact"``, and any robot whose ``[plant] estimator`` is ``"exact"``);
* the law is the agent's own :class:`~fleet.control.controller.ConsensusController`
  object, one per robot with the parameters of :class:`~fleet.control.robot_view.RobotView`
  (gains, offsets, ``[safety] max_speed``/``max_accel``, the stale limit, the history),
  stepped with the tick's time, its estimate and, per in-neighbour, the newest State
  that has arrived strictly before the tick (a State is its sender's estimate at its
  tick, delivered ``delays[i, j]`` later) with its stamp moved onto the receiver's clock
  as the NTP-style sync leaves it (:func:`fleet.analysis.loop_model.ntp_clock_errors`,
  or a given matrix, or none); zeta (``NoiseSpec``) multiplies the coupling as the
  controller's ``zeta`` does, one draw per control period;
* the velocity command it returns becomes the wheels' setpoint ``dead_time_s`` later, and
  the wheels follow it with the first-order lag ``actuator_tau_s``, integrated exactly
  between events (position and velocity are closed-form under a held setpoint).

Before ``t = 0`` the robots hold for ``warmup_s`` (the agents wait for one another with
their filters running): each publishes its State every tick and the controller is
reset, as :class:`~fleet.control.control_step.ControlCore` does while holding; the true
state is the start ``x0 + v0 t``. At ``t = 0`` every robot drives from its next tick
(the agents' agreed start). Left out: the guard (fence, separation, keep-right), the
holds (a State older than the stale limit drops out of the law, as the controller does,
but the robot is not stopped), the heading loop and wheel-speed limits, UWB outliers
and encoder quantisation.

Everything runs as one sorted list of events (samples, ticks, outputs), a Python loop over
about 5 x 4 x 50 events per simulated second for four robots at 50 Hz; the default
physical experiment (30 s) takes well under a second.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from fleet.analysis.loop_model import LoopPlant
from fleet.analysis.sim.problem import NO_NOISE, FloatArray, NoiseSpec, SimProblem, fixed_zeta
from fleet.analysis.sim.result import SimResult
from fleet.control.controller import ConsensusController, ControllerParams, Link, TimedState
from fleet.control.estimator import EstimatorParams, PlanarEstimator
from fleet.errors import SimulationError

if TYPE_CHECKING:
    from fleet.config import FleetConfig

__all__ = [
    "PHASE_MODES",
    "LoopSpec",
    "PhaseMode",
    "RobotTiming",
    "TickLog",
    "robot_timings",
    "simulate_ticks",
]

PhaseMode = Literal["staggered", "synchronous", "random"]
PHASE_MODES: tuple[PhaseMode, ...] = ("staggered", "synchronous", "random")
EstimatorChoice = Literal["config", "exact"]

# A State due exactly at a tick is not there yet (it is stamped before it is put): the
# same rule, and the same tolerance in periods, as loop_model's _ticks_back.
_DUE_TOL = 1e-9
_DIVERGED = 1e100


@dataclass(frozen=True)
class RobotTiming:
    """When one robot's events fall, in seconds: its tick phase in ``[0, T)``; how long
    before a tick its newest encoder report was stamped (``[0, T)``); which tick of the
    UWB period takes a fix, how long before that tick the fix was stamped, and how much
    older than its stamp the position is (the tag measures, the poller reads it later).
    The names are :class:`fleet.analysis.loop_model.EstimatorModel`'s."""

    phase_s: float
    encoder_lead_s: float = 0.0
    uwb_tick: int = 0
    uwb_lead_s: float = 0.0
    uwb_latency_s: float = 0.0


def robot_timings(n: int, rate_hz: float, mode: PhaseMode = "staggered",
                  seed: int | None = 0) -> tuple[RobotTiming, ...]:
    """Every robot's timing: the draws of :func:`fleet.analysis.asbuilt.timing_draws`
    (``synchronous``: every phase 0; ``staggered``: robot i at ``i T / n``, as
    :func:`fleet.runtime.together.run_together` slots the agents of one process; both with
    the encoder reports half a period before the tick), or ``random``: phases and
    encoder leads uniform over a period from ``seed`` (separate processes start at
    arbitrary instants). A fix is stamped a quarter period before the tick that takes it."""
    T = 1.0 / rate_hz
    if mode == "synchronous":
        phases, leads = [0.0] * n, [0.5 * T] * n
    elif mode == "staggered":
        phases, leads = [i * T / n for i in range(n)], [0.5 * T] * n
    elif mode == "random":
        rng = np.random.default_rng(seed)
        phases = [float(x) for x in rng.uniform(0.0, T, n)]
        leads = [float(x) for x in rng.uniform(0.0, 0.95 * T, n)]
    else:
        raise SimulationError(f"phases must be one of {', '.join(PHASE_MODES)}, got {mode!r}")
    return tuple(RobotTiming(p, lead, 0, 0.25 * T, 0.0) for p, lead in zip(phases, leads,
                                                                           strict=True))


@dataclass(frozen=True)
class LoopSpec:
    """The loop around the law: the control rate, each robot's plant (lag, dead time,
    estimator or exact), and the controller's limits (``None``: none) and memory."""

    rate_hz: float
    plants: tuple[LoopPlant, ...]
    max_speed: float | None = None
    max_accel: float | None = None
    max_age_s: float | None = None
    history_s: float = 1.0
    estimator_params: EstimatorParams = dataclasses.field(default_factory=EstimatorParams)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @classmethod
    def from_config(cls, cfg: FleetConfig) -> LoopSpec:
        """The loop of a fleet file: ``[fleet] rate_hz``, each robot's ``[plant]``
        (:func:`fleet.analysis.asbuilt.plants_of`) and the controller's limits as the
        agent sets them (:meth:`fleet.control.robot_view.RobotView.of`)."""
        from fleet.analysis.asbuilt import plants_of
        from fleet.control.robot_view import RobotView

        params = RobotView.of(cfg, cfg.robot_ids[0]).params
        return cls(float(cfg.fleet.rate_hz), plants_of(cfg), params.max_speed,
                   params.max_accel, params.max_age_s, params.history_s)

    @classmethod
    def ideal(cls, n: int, rate_hz: float) -> LoopSpec:
        """A loop that tends to the paper's system as the rate grows: no lag, no dead
        time, exact estimates, no limits."""
        return cls(float(rate_hz), tuple(LoopPlant(float(rate_hz)) for _ in range(n)))


@dataclass
class TickLog:
    """One robot's ticks as the controller saw them (``record=`` of
    :func:`simulate_ticks`): per driving tick its time, its estimate ``(x0, x1, v0, v1)``,
    the neighbours' States on its clock ``{j: (t, x0, x1, v0, v1)}``, zeta and the
    velocity command it returned."""

    t: list[float] = dataclasses.field(default_factory=list)
    est: list[tuple[float, float, float, float]] = dataclasses.field(default_factory=list)
    neighbours: list[dict[str, tuple[float, float, float, float, float]]] = \
        dataclasses.field(default_factory=list)
    zeta: list[float] = dataclasses.field(default_factory=list)
    v_cmd: list[tuple[float, float]] = dataclasses.field(default_factory=list)


class _Body:
    """One robot's true motion: position ``p``, velocity ``w`` (the wheels'), the held
    setpoint ``c`` and the setpoints still to come (dead time), stepped exactly."""

    __slots__ = ("c0", "c1", "p0", "p1", "pending", "t", "tau", "w0", "w1")

    def __init__(self, t: float, p: tuple[float, float], w: tuple[float, float],
                 tau: float) -> None:
        self.t, self.tau = t, tau
        self.p0, self.p1 = p
        self.w0, self.w1 = w
        self.c0, self.c1 = w
        self.pending: deque[tuple[float, float, float]] = deque()

    def _drift(self, s: float) -> None:
        if s <= 0.0:
            return
        tau = self.tau
        if tau > 0.0:
            one_minus = -math.expm1(-s / tau)
            e, a = 1.0 - one_minus, tau * one_minus
            self.p0 += a * self.w0 + (s - a) * self.c0
            self.p1 += a * self.w1 + (s - a) * self.c1
            self.w0 = e * self.w0 + one_minus * self.c0
            self.w1 = e * self.w1 + one_minus * self.c1
        else:
            self.p0 += s * self.c0
            self.p1 += s * self.c1
        self.t += s

    def advance(self, t: float) -> None:
        pending = self.pending
        while pending and pending[0][0] <= t:
            t_on, c0, c1 = pending.popleft()
            self._drift(t_on - self.t)
            self.c0, self.c1 = c0, c1
            if self.tau <= 0.0:
                self.w0, self.w1 = c0, c1
        self._drift(t - self.t)


# event kinds, in the order they are taken at one instant: a sample stamped at a tick is
# there for it (lead 0), an output sees the tick's command acting
_ENCODER, _UWB, _TICK, _OUTPUT = 0, 1, 2, 3


def simulate_ticks(
    problem: SimProblem,
    loop: LoopSpec,
    *,
    duration: float,
    timing: Sequence[RobotTiming] | None = None,
    estimator: EstimatorChoice = "config",
    clock_error: FloatArray | Literal["ntp", "none"] = "ntp",
    noise: NoiseSpec = NO_NOISE,
    uwb_sigma: float = 0.0,
    encoder_sigma: float = 0.0,
    runs: int = 1,
    seed: int | None = 0,
    output_dt: float = 0.01,
    warmup_s: float = 5.0,
    record: str | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[SimResult, TickLog | None]:
    """Simulate ``problem`` (graph, transport delays, gains, start, formation) on the loop
    ``loop`` for ``duration`` seconds (module doc); outputs every ``output_dt``.

    ``timing``: per robot (default :func:`robot_timings` ``staggered``). ``estimator``:
    ``"config"`` runs the agent's filter for the robots whose plant has one,
    ``"exact"`` gives every robot its true state. ``clock_error[i, j]``: how much later
    than its true stamp robot i takes j's States (``"ntp"``: what the agents' clock
    sync makes of asymmetric delays; ``"none"``). ``uwb_sigma``, ``encoder_sigma``:
    Gaussian noise (m, m/s per axis) on the fixes and the encoder velocity; zeta from
    ``noise`` (its ``measurement_sigma`` is ignored here: the sensors' noise is the
    two above). Returns the result and, with ``record`` (a robot id), that robot's
    driving ticks of the first run (:class:`TickLog`; else None). Bad arguments raise
    :class:`~fleet.errors.SimulationError`.
    """
    n = problem.n
    if len(loop.plants) != n:
        raise SimulationError(f"the loop has {len(loop.plants)} plants for {n} robots")
    if not (math.isfinite(duration) and duration > 0):
        raise SimulationError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not (math.isfinite(output_dt) and output_dt > 0):
        raise SimulationError(f"output_dt must be a number > 0 s, got {output_dt!r}")
    if runs < 1:
        raise SimulationError(f"runs must be >= 1, got {runs!r}")
    if uwb_sigma < 0 or encoder_sigma < 0 or warmup_s < 0:
        raise SimulationError("uwb_sigma, encoder_sigma and warmup_s must be >= 0")
    T = loop.period_s
    for plant in loop.plants:
        if abs(plant.period_s - T) > 1e-12:
            raise SimulationError("every robot of the loop must run at the loop's rate")
    timings = tuple(timing) if timing is not None else robot_timings(n, loop.rate_hz)
    if len(timings) != n:
        raise SimulationError(f"{len(timings)} robot timings for {n} robots")
    for tm in timings:
        if not (0.0 <= tm.phase_s < T and 0.0 <= tm.encoder_lead_s < T
                and tm.uwb_lead_s >= 0.0 and tm.uwb_latency_s >= 0.0):
            raise SimulationError(
                f"robot timing {tm}: the phase and encoder lead must lie in [0, T = {T:g} s), "
                "the UWB lead and latency be >= 0"
            )
    if isinstance(clock_error, str):
        if clock_error not in ("ntp", "none"):
            raise SimulationError(f"clock_error must be 'ntp', 'none' or a matrix, got "
                                  f"{clock_error!r}")
        ce = _ntp_errors(problem) if clock_error == "ntp" else np.zeros((n, n))
    else:
        ce = np.asarray(clock_error, dtype=float)
        if ce.shape != (n, n) or not np.all(np.isfinite(ce)):
            raise SimulationError(f"clock_error must be a finite ({n}, {n}) matrix")
    if record is not None and record not in problem.ids:
        raise SimulationError(f"record: no robot {record!r}; robots: {', '.join(problem.ids)}")
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    steps = round(duration / output_dt)
    t_out: FloatArray = np.arange(steps + 1, dtype=np.float64) * output_dt
    if t_out[-1] < duration - 1e-9:
        t_out = np.append(t_out, duration)
    x = np.empty((runs, t_out.size, n, 2))
    v = np.empty_like(x)
    zeta = np.empty((runs, t_out.size))
    logs: TickLog | None = None
    for r in range(runs):
        run = _Run(problem, loop, timings, estimator, ce, noise, uwb_sigma, encoder_sigma,
                   rng.spawn(1)[0], warmup_s, record)
        run.go(duration, t_out, x[r], v[r], zeta[r], _part(progress, r, runs))
        if r == 0:
            logs = run.log
    finite = np.isfinite(x).all(axis=(1, 2, 3)) & np.isfinite(v).all(axis=(1, 2, 3))
    peak = np.where(finite, np.maximum(np.abs(x).max(axis=(1, 2, 3)),
                                       np.abs(v).max(axis=(1, 2, 3))), np.inf)
    diverged = ~finite | (peak > _DIVERGED)
    if progress is not None:
        progress(1.0)
    result = SimResult(
        problem=problem,
        t=t_out,
        x=x,
        v=v,
        zeta=zeta,
        dt=T,
        duration=float(duration),
        noise=noise,
        seed=seed,
        sampled_rate_hz=loop.rate_hz,
        diverged=diverged,
        max_abs_state=np.where(np.isfinite(peak), peak, np.finfo(np.float64).max),
        method=_method(loop, timings, estimator),
        wall_time_s=time.perf_counter() - started,
    )
    return result, logs


def _part(progress: Callable[[float], None] | None, run: int, runs: int
          ) -> Callable[[float], None] | None:
    """``progress`` of the whole for one of ``runs`` runs."""
    if progress is None:
        return None
    whole = progress
    return lambda f: whole((run + f) / runs)


def _method(loop: LoopSpec, timings: Sequence[RobotTiming], estimator: EstimatorChoice) -> str:
    kinds = {"exact" if estimator == "exact" or p.estimator is None else "kalman"
             for p in loop.plants}
    taus = sorted({p.actuator_tau_s for p in loop.plants})
    deads = sorted({p.dead_time_s for p in loop.plants})
    phases = ", ".join(f"{t.phase_s * 1e3:.1f}" for t in timings)
    return (f"ticks at {loop.rate_hz:g} Hz (phases {phases} ms), "
            f"estimates {'/'.join(sorted(kinds))}, lag {'/'.join(f'{x:g}' for x in taus)} s, "
            f"dead time {'/'.join(f'{x:g}' for x in deads)} s")


def _ntp_errors(problem: SimProblem) -> FloatArray:
    from fleet.analysis.loop_model import ntp_clock_errors
    from fleet.analysis.topology import Topology

    topo = Topology.from_matrices(problem.adjacency, problem.delays, problem.ids)
    return ntp_clock_errors(topo)


class _Run:
    """One realisation: the robots' bodies, filters, controllers and States."""

    def __init__(self, problem: SimProblem, loop: LoopSpec, timings: tuple[RobotTiming, ...],
                 estimator: EstimatorChoice, ce: FloatArray, noise: NoiseSpec,
                 uwb_sigma: float, encoder_sigma: float, rng: np.random.Generator,
                 warmup_s: float, record: str | None) -> None:
        self.problem, self.loop, self.timings = problem, loop, timings
        self.noise = noise
        self.rng = rng
        self.uwb_sigma, self.encoder_sigma = uwb_sigma, encoder_sigma
        self.warmup_s = warmup_s
        n, T = problem.n, loop.period_s
        self.T = T
        self.exact = [estimator == "exact" or p.estimator is None for p in loop.plants]
        ids = problem.ids
        self.record = None if record is None else ids.index(record)
        self.log: TickLog | None = TickLog() if record is not None else None
        # the controllers, as the agent builds them (RobotView.of) with this problem's
        # gains, graph and formation
        self.base: list[ControllerParams] = []
        self.ctl: list[ConsensusController] = []
        self.inlinks: list[list[tuple[int, str, float, float]]] = []
        for i in range(n):
            params = ControllerParams(
                k1=problem.k1, k2=problem.k2, k3=problem.k3, offset=problem.offsets[i],
                period_s=T, zeta=1.0, self_delay=problem.self_delay,
                max_speed=loop.max_speed, max_accel=loop.max_accel,
                max_age_s=loop.max_age_s, history_s=max(loop.history_s,
                                                        float(problem.delays.max()) + 4 * T),
            )
            links = {ids[j]: Link(float(problem.adjacency[i, j]), problem.offsets[j])
                     for j in np.flatnonzero(problem.adjacency[i] > 0)}
            self.base.append(params)
            self.ctl.append(ConsensusController(params, links))
            self.inlinks.append([(int(j), ids[j], float(problem.delays[i, j]), float(ce[i, j]))
                                 for j in np.flatnonzero(problem.adjacency[i] > 0)])
        self.zeta_const = fixed_zeta(noise)

    def go(self, duration: float, t_out: FloatArray, x: FloatArray, v: FloatArray,
           zeta_out: FloatArray, progress: Callable[[float], None] | None) -> None:
        problem, loop, T = self.problem, self.loop, self.T
        n = problem.n
        delays = problem.delays
        t0 = -max(self.warmup_s, float(delays.max()) + 3.0 * T)
        x0, v0 = problem.x0, problem.v0
        bodies = [
            _Body(t0, (float(x0[i, 0] + v0[i, 0] * t0), float(x0[i, 1] + v0[i, 1] * t0)),
                  (float(v0[i, 0]), float(v0[i, 1])), loop.plants[i].actuator_tau_s)
            for i in range(n)
        ]
        filters = [PlanarEstimator(loop.estimator_params) for _ in range(n)]
        # --- the events: (time, kind, robot, index)
        k_lo = math.floor(t0 / T) - 1
        k_hi = math.ceil(duration / T) + 1
        times: list[np.ndarray] = []
        kinds: list[np.ndarray] = []
        robots: list[np.ndarray] = []
        index: list[np.ndarray] = []
        for i, tm in enumerate(self.timings):
            k = np.arange(k_lo, k_hi + 1)
            ticks = tm.phase_s + k * T
            keep = (ticks >= t0) & (ticks <= duration)
            times.append(ticks[keep])
            kinds.append(np.full(int(keep.sum()), _TICK))
            robots.append(np.full(int(keep.sum()), i))
            index.append(k[keep])
            if not self.exact[i]:
                reports = ticks - tm.encoder_lead_s
                keep = (reports >= t0) & (reports <= duration)
                times.append(reports[keep])
                kinds.append(np.full(int(keep.sum()), _ENCODER))
                robots.append(np.full(int(keep.sum()), i))
                index.append(k[keep])
                model = loop.plants[i].estimator
                assert model is not None
                every = max(1, round(model.uwb_period_s / T))
                kf = np.arange(math.floor(k_lo / every) - 1, math.ceil(k_hi / every) + 2)
                stamps = tm.phase_s + (kf * every + tm.uwb_tick) * T - tm.uwb_lead_s
                measured = stamps - tm.uwb_latency_s
                keep = (measured >= t0) & (measured <= duration)
                times.append(measured[keep])
                kinds.append(np.full(int(keep.sum()), _UWB))
                robots.append(np.full(int(keep.sum()), i))
                index.append(kf[keep])
        times.append(t_out)
        kinds.append(np.full(t_out.size, _OUTPUT))
        robots.append(np.full(t_out.size, -1))
        index.append(np.arange(t_out.size))
        all_t = np.concatenate(times)
        all_k = np.concatenate(kinds).astype(np.int64)
        order = np.lexsort((all_k, all_t))
        ev_t = all_t[order].tolist()
        ev_k = all_k[order].tolist()
        ev_r = np.concatenate(robots).astype(np.int64)[order].tolist()
        ev_i = np.concatenate(index).astype(np.int64)[order].tolist()
        # --- per robot: the newest encoder report and the fixes not yet read, its States
        last_report: list[tuple[float, float, float] | None] = [None] * n
        new_velocity: list[tuple[float, float, float] | None] = [None] * n
        fixes: list[deque[tuple[float, float, float]]] = [deque() for _ in range(n)]
        states_t: list[list[float]] = [[] for _ in range(n)]
        states_v: list[list[tuple[float, float, float, float]]] = [[] for _ in range(n)]
        cursor = [[0] * len(self.inlinks[i]) for i in range(n)]
        uwb_sigma, enc_sigma = self.uwb_sigma, self.encoder_sigma
        rng = self.rng
        tol = _DUE_TOL * T
        zeta_now = [1.0] * n
        zeta_draws: dict[int, float] = {}
        out_k = 0
        total = len(ev_t)
        report_every = max(1, total // 100)
        for e in range(total):
            t, kind, i = ev_t[e], ev_k[e], ev_r[e]
            if kind == _OUTPUT:
                big = 0.0
                for j, b in enumerate(bodies):
                    b.advance(t)
                    x[out_k, j, 0], x[out_k, j, 1] = b.p0, b.p1
                    v[out_k, j, 0], v[out_k, j, 1] = b.w0, b.w1
                    big = max(big, abs(b.p0), abs(b.p1))
                zeta_out[out_k] = zeta_now[0]
                if not big < _DIVERGED:  # NaN too: stop, the rest is not a state
                    x[out_k + 1:] = np.nan
                    v[out_k + 1:] = np.nan
                    zeta_out[out_k + 1:] = zeta_now[0]
                    return
                out_k += 1
                if progress is not None and e % report_every == 0:
                    progress(e / total)
                continue
            body = bodies[i]
            body.advance(t)
            if kind == _ENCODER:
                prev = last_report[i]
                last_report[i] = (t, body.p0, body.p1)
                if prev is not None and t > prev[0]:
                    dt = t - prev[0]
                    vx, vy = (body.p0 - prev[1]) / dt, (body.p1 - prev[2]) / dt
                    if enc_sigma > 0.0:
                        nx, ny = rng.standard_normal(2)
                        vx, vy = vx + enc_sigma * nx, vy + enc_sigma * ny
                    new_velocity[i] = (t, vx, vy)
                continue
            if kind == _UWB:
                px, py = body.p0, body.p1
                if uwb_sigma > 0.0:
                    nx, ny = rng.standard_normal(2)
                    px, py = px + uwb_sigma * nx, py + uwb_sigma * ny
                fixes[i].append((t + self.timings[i].uwb_latency_s, px, py))
                continue
            # --- a tick of robot i at t: sense, estimate, law, command, publish
            filt = filters[i]
            est: tuple[float, float, float, float]
            if self.exact[i]:
                est = (body.p0, body.p1, body.w0, body.w1)
            else:
                got = new_velocity[i]
                if got is not None:
                    new_velocity[i] = None
                    if filt.initialized:
                        filt.update_velocity(got[0], (got[1], got[2]))
                queue = fixes[i]
                fix = None
                while queue and queue[0][0] <= t + tol:
                    fix = queue.popleft()  # the poller keeps the newest only
                if fix is not None:
                    filt.update_uwb(fix[0], (fix[1], fix[2]))
                if not filt.initialized:
                    continue  # no fix yet: no estimate, no State
                est = filt.estimate_xy(t)
            ctl = self.ctl[i]
            if t < 0.0:
                ctl.reset()  # holding: ControlCore's reset, the wheels as they were
            else:
                neighbours: dict[str, TimedState] = {}
                for slot, (j, jid, d, err) in enumerate(self.inlinks[i]):
                    st, k = states_t[j], cursor[i][slot]
                    while k + 1 < len(st) and st[k + 1] + d < t - tol:
                        k += 1
                    cursor[i][slot] = k
                    if st and st[k] + d < t - tol:
                        s = states_v[j][k]
                        neighbours[jid] = TimedState.of_floats(st[k] + err, *s)
                z = self._zeta(ev_i[e], zeta_draws)
                if z != zeta_now[i]:
                    ctl.params = dataclasses.replace(self.base[i], zeta=z)
                    zeta_now[i] = z
                out = ctl.step(t, (est[0], est[1]), (est[2], est[3]), neighbours)
                c0, c1 = float(out.v_cmd[0]), float(out.v_cmd[1])
                body.pending.append((t + loop.plants[i].dead_time_s, c0, c1))
                if self.record == i and self.log is not None:
                    self.log.t.append(t)
                    self.log.est.append(est)
                    self.log.neighbours.append(
                        {j: (s.t, *s.xy) for j, s in neighbours.items()})
                    self.log.zeta.append(z)
                    self.log.v_cmd.append((c0, c1))
            states_t[i].append(t)
            states_v[i].append(est)
        if out_k < t_out.size:  # not reached: every output time is an event
            x[out_k:] = np.nan
            v[out_k:] = np.nan

    def _zeta(self, k: int, draws: dict[int, float]) -> float:
        """zeta of control period k (one draw per period, shared by the robots)."""
        if self.zeta_const is not None:
            return self.zeta_const
        z = draws.get(k)
        if z is None:
            nz = self.noise
            if nz.mode == "uniform":
                z = float(self.rng.uniform(nz.zeta_min, nz.zeta_max))
            else:
                z = float(np.clip(self.rng.normal(0.5 * (nz.zeta_min + nz.zeta_max),
                                                  (nz.zeta_max - nz.zeta_min) / 6.0),
                                  nz.zeta_min, nz.zeta_max))
            draws[k] = z
            draws.pop(k - 4, None)
        return z


