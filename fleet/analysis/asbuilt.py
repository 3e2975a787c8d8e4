"""The stability verdict for the loop as built (:mod:`fleet.analysis.loop_model`).

The loop is stable when the monodromy ``Phi`` of one hyperperiod (``P`` ticks of
``T``) has every eigenvalue inside the unit circle, once the consensus subspace is set
aside: a common translation is a fixed point of ``Phi`` (the formation's place is not
fixed by consensus), and with ``matched`` own states and no damping (``k3 = 0``) a
common constant velocity is one too, up to the translation it accumulates (a Jordan
block at 1). The translation is quotiented out exactly (``Phi`` maps it to itself); the
velocity mode is then the one eigenvalue at 1 left, and is dropped. With ``k3 > 0`` the
common velocity decays (the law's ``-k3 v_i``): its eigenvalue is no longer neutral and
is kept, like every other, whatever its distance from 1 (:func:`velocity_neutral`).
``spectral_radius`` is the largest modulus of the rest; the equivalent continuous
rightmost root is ``ln(radius) / (P T)``.

Delay-scale margin. A link's delay ``d`` enters only through which State the receiver
finds at its tick (``m = floor((s d + phi_j - phi_i) / T) + 1``), so the spectrum is constant
between the scales where some ``m`` steps, and changes only there. The margin is found
by walking those scales upward and evaluating each piece until the first unstable one:
no monotonicity is assumed (a fleet may be unstable at one scale and stable at a larger
one; the margin is the first loss of stability). Most pieces lie well inside the margin,
and a norm of a power of the monodromy proves them stable without the eigenvalues
(:func:`_certainly_stable`); the eigenvalues are taken where it cannot.

Tick phases. The agents' tick phases (and the boards' encoder-report phases) are set by
when each process started, so unless they are given the verdict is the worst over a
fixed set of phase draws (synchronous, evenly staggered, and seeded random draws); the
spread over the draws is reported beside it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from fleet.analysis.loop_model import (
    DelayScaledLoop,
    EstimatorModel,
    LoopModel,
    LoopPlant,
    LoopTiming,
    monodromy,
    ntp_clock_errors,
)
from fleet.analysis.stability import SCALE_CAP, one_blas_thread
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = [
    "LoopRadius",
    "MarginResult",
    "TimingDraw",
    "asbuilt_verdict",
    "config_verdict",
    "delay_scale_margin",
    "loop_radius",
    "plants_of",
    "spectral_radius",
    "timing_draws",
    "velocity_neutral",
    "with_timing",
]

FloatArray = NDArray[np.float64]

# The velocity mode's eigenvalue at 1 is dropped when it is this close to 1.
UNIT_TOL = 1e-7


@dataclass(frozen=True)
class LoopRadius:
    """The spectrum's verdict for one model: radius, its eigenvalue, the continuous
    equivalent ``ln(radius) / (P T)`` and its frequency."""

    radius: float
    eigenvalue: complex
    rightmost_real: float
    frequency: float
    states: int

    @property
    def stable(self) -> bool:
        return self.radius < 1.0


def _quotient(phi: FloatArray, e: FloatArray) -> FloatArray:
    """``phi`` on the quotient by its fixed vector ``e``: in coordinates where ``e`` is
    the k-th axis (``e_k = 1``), ``phi`` is block triangular and the quotient map is
    ``phi`` without row and column k, less ``e`` times row k."""
    k = int(np.argmax(np.abs(e)))
    keep = np.arange(len(e)) != k
    ek = e / e[k]
    out: FloatArray = phi[np.ix_(keep, keep)] - np.outer(ek[keep], phi[k, keep])
    return out


def _sparse_eigs(phi: sp.csr_matrix, e: FloatArray, count: int) -> NDArray[np.complex128]:
    """The largest-modulus eigenvalues of ``phi`` with the fixed vector ``e`` deflated
    (Wielandt: ``phi - e g^T`` with ``g^T e = 1`` sends e's eigenvalue 1 to 0)."""
    import scipy.sparse.linalg as spla  # 0.2 s to import: large fleets only

    g = e / float(e @ e)
    op = spla.LinearOperator(
        phi.shape, matvec=lambda x: phi @ x - e * float(g @ (phi @ x)), dtype=np.float64
    )
    vals: NDArray[np.complex128] = spla.eigs(op, k=count, which="LM", return_eigenvectors=False,
                                             tol=1e-10, maxiter=5000)
    return vals


def velocity_neutral(model: LoopModel) -> bool:
    """Whether a common constant velocity is a fixed point of the loop up to the
    translation it accumulates, so that its eigenvalue 1 is set aside with the
    translation (module doc): ``matched`` own states and no damping."""
    return model.self_delay == "matched" and model.k3 == 0.0


def _radius(phi: FloatArray | sp.csr_matrix, e: FloatArray, matched: bool,
            span: float) -> LoopRadius:
    """The spectrum's verdict on a monodromy ``phi`` of ``span`` seconds with the common
    translation ``e`` (module doc); ``matched``: the common velocity is neutral
    (:func:`velocity_neutral`), its eigenvalue at 1 is dropped."""
    if isinstance(phi, np.ndarray):
        eigs = np.linalg.eigvals(_quotient(phi, e))
    else:
        eigs = _sparse_eigs(phi, e, count=min(12, phi.shape[0] - 2))
    if matched and eigs.size:
        k = int(np.argmin(np.abs(eigs - 1.0)))
        if abs(eigs[k] - 1.0) < UNIT_TOL:
            eigs = np.delete(eigs, k)
    if not eigs.size:
        return LoopRadius(0.0, 0j, -math.inf, 0.0, phi.shape[0])
    k = int(np.argmax(np.abs(eigs)))
    lam = complex(eigs[k])
    radius = abs(lam)
    real = math.log(radius) / span if radius > 0 else -math.inf
    return LoopRadius(radius, lam, real, abs(math.atan2(lam.imag, lam.real)) / span,
                      phi.shape[0])


def _certainly_stable(phis: FloatArray, e: FloatArray, matched: bool) -> NDArray[np.bool_]:
    """For each of the stacked monodromies, True when its spectrum off the consensus
    subspace lies inside the unit circle for sure, without an eigendecomposition: with
    the velocity mode at 1 deflated (Wielandt), ``rho(D)^N <= ||D^N||``, and ``D^N``
    takes a few squarings. False proves nothing (a slowly decaying or non-normal loop):
    take the eigenvalues then."""
    k = int(np.argmax(np.abs(e)))
    keep = np.arange(len(e)) != k
    ek = (e / e[k])[keep]
    C = phis[:, keep][:, :, keep] - ek[None, :, None] * phis[:, k, keep][:, None, :]
    ok = np.ones(len(C), dtype=bool)
    if matched:
        # the velocity mode's eigenvector, by one step of inverse iteration near 1
        size = C.shape[1]
        try:
            x = np.linalg.solve(C - (1.0 + 1e-10) * np.eye(size), np.ones((len(C), size, 1)))
        except np.linalg.LinAlgError:
            return np.zeros(len(C), dtype=bool)
        x = x[:, :, 0]
        col = np.argmax(np.abs(x), axis=1)
        x = x / x[np.arange(len(C)), col][:, None]
        residual = np.linalg.norm(np.einsum("bij,bj->bi", C, x) - x, axis=1)
        ok &= residual <= 1e-9 * np.linalg.norm(x, axis=1)
        C = C.copy()
        C[np.arange(len(C)), :, col] -= x
    done = np.zeros(len(C), dtype=bool)
    A = C
    for _ in range(8):
        A = A @ A
        norms = np.linalg.norm(A, axis=(1, 2))
        done |= norms < 1.0
        if np.all(done | ~ok | ~(norms < 1e12)):
            break
    out: NDArray[np.bool_] = done & ok
    return out


def spectral_radius(model: LoopModel) -> LoopRadius:
    """The loop's spectral radius off the consensus subspace (module doc)."""
    phi, e = monodromy(model)
    return _radius(phi, e, velocity_neutral(model), model.hyperperiod * model.period_s)


def loop_radius(loop: DelayScaledLoop, scale: float, zeta: float) -> LoopRadius:
    """:func:`spectral_radius` of ``loop`` at one delay scale and zeta."""
    phi, e = loop.monodromy(scale, zeta)
    m = loop.model
    return _radius(phi, e, velocity_neutral(m), m.hyperperiod * m.period_s)


# --------------------------------------------------------------------------- timings


@dataclass(frozen=True)
class TimingDraw:
    """One draw of the phases the runtime does not fix: every robot's tick phase and
    its board's encoder-report lead, in seconds."""

    name: str
    phases: tuple[float, ...]
    encoder_leads: tuple[float, ...]


def timing_draws(n: int, period_s: float, count: int, seed: int = 0) -> list[TimingDraw]:
    """Synchronous ticks, evenly staggered ticks, then ``count - 2`` seeded random draws
    (phases and encoder leads uniform over a period)."""
    T = period_s
    draws = [TimingDraw("synchronous", (0.0,) * n, (0.5 * T,) * n)]
    if count >= 2:
        draws.append(TimingDraw("staggered", tuple(i * T / n for i in range(n)),
                                (0.5 * T,) * n))
    rng = np.random.default_rng(seed)
    for k in range(max(0, count - 2)):
        ph = rng.uniform(0.0, T, n)
        lead = rng.uniform(0.0, 0.95 * T, n)
        draws.append(TimingDraw(f"random {k + 1}", tuple(float(x) for x in ph),
                                tuple(float(x) for x in lead)))
    return draws


def with_timing(plants: Sequence[LoopPlant], draw: TimingDraw) -> tuple[LoopPlant, ...]:
    """The plants with this draw's encoder leads (plants without an estimator as they are)."""
    out = []
    for plant, lead in zip(plants, draw.encoder_leads, strict=True):
        est = plant.estimator
        if est is not None:
            latency = est.encoder_latency_s
            lead = min(lead, plant.period_s - latency - 1e-9)
            est = replace(est, encoder_lead_s=lead)
            plant = replace(plant, estimator=est)
        out.append(plant)
    return tuple(out)


# --------------------------------------------------------------------------- margin


@dataclass(frozen=True)
class MarginResult:
    """The first delay scale at which the loop is not stable (inf: none up to the
    search's end), and the radius just below it and at it."""

    scale: float
    below: LoopRadius | None
    at: LoopRadius | None
    pieces: int


def _breakpoints(topo: Topology, phases: Sequence[float], T: float, s_max: float) -> FloatArray:
    """The scales in (0, s_max] where some link's State index steps."""
    ii, jj = np.nonzero((topo.adjacency != 0.0) & (topo.delays > 0.0))
    phi = np.asarray(phases, dtype=float)
    points = []
    for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
        d = float(topo.delays[i, j])
        # s d + phi_j - phi_i = n T  ->  s = (n T + phi_i - phi_j) / d
        off = phi[i] - phi[j]
        m_lo = math.ceil(-off / T - 1e-12)
        m_hi = math.floor((s_max * d - off) / T + 1e-12) + 1
        s = (np.arange(m_lo, m_hi + 1) * T + off) / d
        points.append(s[(s > 0.0) & (s <= s_max)])
    if not points:
        return np.zeros(0)
    out: FloatArray = np.unique(np.concatenate(points))
    return out


# Pieces taken together by the margin walk: fewer numpy calls per piece, against the
# pieces past the margin a batch works out for nothing (the physical experiment's
# verdict: 0.34 s at 4, 0.43 at 8, 0.50 at 16, 0.75 at 32).
WALK_BATCH = 4


def delay_scale_margin(loop: DelayScaledLoop, zeta: float, s_max: float | None = None,
                       *, below: bool = True) -> MarginResult:
    """Walk the pieces of constant spectrum upward from scale 0 (module doc) to
    ``s_max`` (default: the loop's own).

    At a breakpoint the State index has already stepped (a State due exactly at the tick
    is not used), so a piece starts at its breakpoint, and is evaluated a hair inside.
    Most pieces are far inside the margin and are passed on a norm bound
    (:func:`_certainly_stable`), a batch of them at a time; the rest take the
    eigenvalues, in order, up to the first unstable one. ``below=False`` leaves out the
    radius of the last stable piece (one more spectrum)."""
    s_max = loop.s_max if s_max is None else min(s_max, loop.s_max)
    m = loop.model
    matched = velocity_neutral(m)
    span = m.hyperperiod * m.period_s
    points = _breakpoints(m.topology, m.timing.phases, loop.period_s, s_max)
    # A breakpoint at the cap itself starts a piece of no length, whose probe a hair
    # inside would lie past the cap (a delay times the cap falling on a tick).
    points = points[points < s_max]
    starts = np.concatenate([[0.0], points])
    ends = np.concatenate([points, [s_max]])
    probes = np.where(np.arange(len(starts)) > 0,
                      starts + 1e-9 * np.maximum(1.0, ends - starts),
                      np.minimum(1e-6, 0.5 * ends))
    probes = np.minimum(probes, s_max)
    last_probe: float | None = None
    batch = WALK_BATCH if loop.dense else 1
    for b0 in range(0, len(starts), batch):
        chunk = probes[b0:b0 + batch]
        if loop.dense:
            phis, e = loop.monodromies(chunk, zeta)
            sure = _certainly_stable(phis, e, matched)
        else:
            sure = np.zeros(len(chunk), dtype=bool)
        for k in range(len(chunk)):
            if not sure[k]:
                if loop.dense:
                    r = _radius(phis[k], e, matched, span)
                else:
                    r = loop_radius(loop, float(chunk[k]), zeta)
                if not r.stable:
                    return MarginResult(float(starts[b0 + k]),
                                        _below(loop, last_probe, zeta, below), r, b0 + k + 1)
            last_probe = float(chunk[k])
    return MarginResult(math.inf, _below(loop, last_probe, zeta, below), None, len(starts))


def _below(loop: DelayScaledLoop, probe: float | None, zeta: float, wanted: bool
           ) -> LoopRadius | None:
    return loop_radius(loop, probe, zeta) if wanted and probe is not None else None


# --------------------------------------------------------------------------- the verdict


@dataclass(frozen=True)
class AsBuiltVerdict:
    """The as-built loop at the configured delays and its delay-scale margin, each the
    worst over the zeta samples and the timing draws (or the given timing)."""

    stable: bool
    radius: float
    rightmost_real: float
    frequency: float
    zeta: float
    timing: str
    delay_scale_margin: float  # math.inf: still stable at ``scale_cap``
    margin_zeta: float
    margin_timing: str
    margin_spread: tuple[float, float]  # the least and largest margin over the draws
    margin_frequency: float  # rad/s of the mode that goes unstable at the margin
    capped: bool  # no instability up to the walk's end: the margin is a lower bound
    draws: int
    states: int


def _zetas(lo: float, hi: float) -> list[float]:
    return [lo] if hi - lo <= 1e-12 * max(1.0, hi) else [lo, 0.5 * (lo + hi), hi]


def asbuilt_verdict(
    topo: Topology,
    k1: float,
    k2: float,
    zeta_range: tuple[float, float],
    plants: Sequence[LoopPlant],
    self_delay: str = "matched",
    *,
    timing: TimingDraw | None = None,
    draws: int = 6,
    scale_cap: float = 20.0,
    k3: float = 0.0,
) -> AsBuiltVerdict:
    """Worst over zeta in ``zeta_range`` and over the timing draws (``timing`` given:
    that one alone) of the spectral radius at the configured delays and of the margin;
    ``k3``: the law's velocity damping (0: the paper's law).

    The margin walk of each draw stops at the least margin found so far: pieces past it
    cannot lower the worst case. It ends at ``scale_cap``: stable up to there, the margin
    is reported as ``scale_cap`` with ``capped`` (a lower bound)."""
    with one_blas_thread():
        return _asbuilt_verdict(topo, k1, k2, zeta_range, plants, self_delay, timing,
                                draws, scale_cap, k3)


def _asbuilt_verdict(
    topo: Topology,
    k1: float,
    k2: float,
    zeta_range: tuple[float, float],
    plants: Sequence[LoopPlant],
    self_delay: str,
    timing: TimingDraw | None,
    draws: int,
    scale_cap: float,
    k3: float,
) -> AsBuiltVerdict:
    T = plants[0].period_s
    candidates = [timing] if timing is not None else timing_draws(topo.n, T, draws)
    worst_now: tuple[LoopRadius, float, str] | None = None
    margin_best: tuple[float, float, str] = (math.inf, zeta_range[0], candidates[0].name)
    frequency = 0.0
    per_draw: list[float] = []
    for draw in candidates:
        pl = with_timing(plants, draw)
        draw_margin = math.inf
        loop = DelayScaledLoop(
            LoopModel(topo, k1, k2, zeta_range[0], pl, LoopTiming(draw.phases),
                      self_delay,  # type: ignore[arg-type]
                      clock_error=ntp_clock_errors(topo), k3=k3),
            s_max=max(1.0, scale_cap),
        )
        for zeta in _zetas(*zeta_range):
            now = loop_radius(loop, 1.0, zeta)
            if worst_now is None or now.radius > worst_now[0].radius:
                worst_now = (now, zeta, draw.name)
            cap = min(scale_cap, margin_best[0]) if timing is None else scale_cap
            res = delay_scale_margin(loop, zeta, s_max=cap, below=False)
            draw_margin = min(draw_margin, res.scale)
            if res.scale < margin_best[0]:
                margin_best = (res.scale, zeta, draw.name)
                frequency = res.at.frequency if res.at is not None else 0.0
        per_draw.append(draw_margin)
    return verdict_of(worst_now, per_draw, margin_best, frequency, scale_cap, len(candidates))


def verdict_of(worst_now: tuple[LoopRadius, float, str] | None, per_draw: list[float],
               margin_best: tuple[float, float, str], frequency: float, scale_cap: float,
               draws: int) -> AsBuiltVerdict:
    """The verdict of a walk over the timing draws and zetas: the worst radius at the
    configured delays (``worst_now``: it, its zeta, its draw), each draw's margin, the
    least margin (with its zeta and draw) and the frequency of the mode lost there."""
    assert worst_now is not None
    r, zeta_w, name_w = worst_now
    finite = [m for m in per_draw if math.isfinite(m)]
    capped = not math.isfinite(margin_best[0])
    return AsBuiltVerdict(
        stable=r.stable,
        radius=r.radius,
        rightmost_real=r.rightmost_real,
        frequency=r.frequency,
        zeta=zeta_w,
        timing=name_w,
        delay_scale_margin=scale_cap if capped else margin_best[0],
        margin_zeta=margin_best[1],
        margin_timing=margin_best[2],
        # a draw's walk stops at the least margin so far, so its own margin is only
        # known to lie above that: the spread's top is a lower bound of the best draw
        margin_spread=(min(per_draw), max(finite) if finite else math.inf),
        margin_frequency=frequency,
        capped=capped,
        draws=draws,
        states=r.states,
    )


def scale_cap_for(ideal_margin: float) -> float:
    """Where the walk over the delay scale stops, given the ideal model's margin: a
    quarter past it (the loop as built only adds lag to it); past the cap the margin is a
    lower bound."""
    return min(SCALE_CAP, 1.25 * ideal_margin + 0.5) if math.isfinite(ideal_margin) else 20.0


def _cap(ideal_margin: float, margin_cap: float | None) -> float:
    cap = scale_cap_for(ideal_margin)
    return cap if margin_cap is None else min(cap, max(1.0, margin_cap))


def config_verdict(cfg: FleetConfig, topo: Topology | None = None,
                   ideal_margin: float = math.inf,
                   margin_cap: float | None = None) -> AsBuiltVerdict:
    """The as-built verdict of a fleet file: its gains (k3 included), zeta range, self
    delay and ``[plant]``; the walk stops at :func:`scale_cap_for` the ideal model's
    margin, or at ``margin_cap`` (at least 1) when that is lower: the margin is then
    reported as ``margin_cap``, ``capped``."""
    topo = topo or Topology.from_config(cfg)
    cap = _cap(ideal_margin, margin_cap)
    return asbuilt_verdict(
        topo, cfg.gains.k1, cfg.gains.k2, (cfg.fleet.noise_floor, cfg.fleet.noise_bound),
        plants_of(cfg), cfg.fleet.self_delay, scale_cap=cap, k3=cfg.gains.k3,
    )


def plants_of(cfg: FleetConfig) -> tuple[LoopPlant, ...]:
    """Every robot's loop from ``[fleet] rate_hz`` and its ``[plant]`` (module doc of
    :mod:`fleet.analysis.loop_model`), in config order."""
    rate = cfg.fleet.rate_hz
    out = []
    for robot in cfg.robots:
        pl = cfg.plant_of(robot.id)
        # the fixes arrive on the tag's own clock; the model takes them every whole
        # number of ticks, the nearest to the tag's period (their gain is small)
        uwb_ticks = max(1, round(pl.uwb_period_s * rate))
        est = None if pl.estimator == "exact" else EstimatorModel(uwb_period_s=uwb_ticks / rate)
        out.append(LoopPlant(rate, pl.actuator_tau_s, pl.dead_time_s, est))
    return tuple(out)
