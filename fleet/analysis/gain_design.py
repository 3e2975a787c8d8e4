"""Gain design: (k1, k2) with the largest delay margin that do not slow the fleet down.

Scaling time shows why the margin alone is no objective: gains (k1/a^2, k2/a) with
delays a*tau behave exactly like (k1, k2) with tau, so smaller gains always buy margin
by making the fleet slower. The design therefore maximises ``delay_scale_margin`` for
the configured delays under three constraints:

* Lemma 2 (digraphs): ``k1 < zeta_min k0 k2^2`` with a 10 % safety factor;
* convergence no slower than asked: the decay rate ``-Re(rightmost root)`` at the
  configured delays, worst over zeta, at least ``min_decay`` (default: the
  configured gains' own decay rate when they are stable);
* a speed limit: the peak speed of a simulated transient from the configured start
  states, at ``zeta = noise_bound``, at most ``max_speed`` (the CLI's default: the
  agents' own ``[safety] max_speed``).

The law's velocity damping ``[gains] k3`` is not searched: every candidate keeps the
configured one (it is a choice about the formation's place, not about the margin), and
every margin, decay rate and simulated transient here includes it. The decay rate is
the disagreement's (the reduced system's rightmost root): the common velocity's own
root ``-k3`` is the same for every candidate.

The search is a log grid around the configured gains. On the loop as built
(``plant="as_built"``, :mod:`fleet.analysis.asbuilt`) the grid is first ranked by the
continuous model's exact margin, which takes milliseconds, and the best ``SHORTLIST``
are ranked again by their as-built margin (a third of a second each); with
``plant="ideal"`` the exact margin alone ranks them. The best few are then checked by
simulation. The decay rate stays the continuous model's in both: it is the consensus's
own speed, while the slowest mode of the loop as built is the estimator's UWB
correction (about -0.15/s with the default filter), the same for any gains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from fleet.analysis.stability import char_system, delay_scale_margin, lemma2
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig

LEMMA2_SAFETY = 0.9
# Grid points whose as-built margin is worked out (ranked by the continuous margin).
SHORTLIST = 10


@dataclass(frozen=True)
class Candidate:
    k1: float
    k2: float
    margin: float  # delay_scale_margin of the model searched on, worst over zeta
    decay: float  # -rightmost real part at the configured delays, worst over zeta
    peak_speed: float | None = None
    ideal_margin: float | None = None  # the continuous model's, when ``margin`` is not


@dataclass(frozen=True)
class Suggestion:
    current: Candidate
    best: Candidate | None
    min_decay: float
    max_speed: float
    evaluated: int
    reason: str  # why best is None, or a one-line summary
    plant: Literal["as_built", "ideal"] = "ideal"

    @property
    def margin_gain(self) -> float | None:
        """How many times the margin grows (None when there is nothing to compare)."""
        if self.best is None or self.current.margin <= 0 or not math.isfinite(self.current.margin):
            return None
        return self.best.margin / self.current.margin


def _decay(topo: Topology, cfg: FleetConfig, k1: float, k2: float) -> float:
    worst = math.inf
    for zeta in {cfg.fleet.noise_floor, cfg.fleet.noise_bound}:
        r = char_system(topo, k1, k2, zeta, cfg.fleet.self_delay, k3=cfg.gains.k3).rightmost().real
        worst = min(worst, -r)
    return worst


def evaluate(topo: Topology, cfg: FleetConfig, k1: float, k2: float) -> Candidate:
    margin, _, _ = delay_scale_margin(
        topo, k1, k2, cfg.fleet.noise_floor, cfg.fleet.noise_bound, cfg.fleet.self_delay,
        k3=cfg.gains.k3,
    )
    return Candidate(k1, k2, margin, _decay(topo, cfg, k1, k2))


def _as_built(topo: Topology, cfg: FleetConfig, c: Candidate, workers: int) -> Candidate:
    """``c`` with its margin on the loop as built (the continuous one kept beside it)."""
    from fleet.analysis.asbuilt_sparse import fleet_config_verdict as config_verdict

    v = config_verdict(cfg.with_gains(c.k1, c.k2), topo, c.margin, workers=workers)
    margin = math.inf if v.capped else v.delay_scale_margin
    return replace(c, margin=margin, ideal_margin=c.margin)


def _rank(c: Candidate) -> tuple[float, float]:
    return (-c.margin if math.isfinite(c.margin) else -1e300, -c.decay)


def suggest_gains(
    cfg: FleetConfig,
    *,
    min_decay: float | None = None,
    max_speed: float = 1.2,
    peak_speed: Callable[[FleetConfig], float] | None = None,
    grid: int = 9,
    plant: Literal["as_built", "ideal"] = "as_built",
    workers: int = 1,
) -> Suggestion:
    """Search (k1, k2) as described in the module docstring (``workers``: processes each
    as-built verdict may use, as :func:`fleet.analysis.analyze.analyze` takes them).

    ``peak_speed(cfg)`` simulates a transient and returns the largest robot speed; the
    CLI passes one built on :mod:`fleet.analysis.sim`. Without it the speed limit is not
    checked (and the summary says so).
    """
    topo = Topology.from_config(cfg)
    k1c, k2c = cfg.gains.k1, cfg.gains.k2
    current = evaluate(topo, cfg, k1c, k2c)
    if min_decay is None:
        min_decay = current.decay if current.decay > 0 else 0.1
    eigs = topo.eigenvalues()
    z_lo = cfg.fleet.noise_floor
    ranked: list[Candidate] = []
    evaluated = 0
    for k2 in k2c * np.geomspace(0.25, 4.0, grid):
        for k1 in k1c * np.geomspace(0.1, 4.0, grid):
            lim = lemma2(eigs, float(k1), float(k2), z_lo).k1_limit
            if lim is not None and k1 >= LEMMA2_SAFETY * lim:
                continue
            decay = _decay(topo, cfg, float(k1), float(k2))
            evaluated += 1
            if decay < min_decay * (1 - 1e-9):
                continue
            margin, _, _ = delay_scale_margin(
                topo, float(k1), float(k2), z_lo, cfg.fleet.noise_bound, cfg.fleet.self_delay,
                k3=cfg.gains.k3,
            )
            ranked.append(Candidate(float(k1), float(k2), margin, decay))
    ranked.sort(key=_rank)
    if plant == "as_built":
        current = _as_built(topo, cfg, current, workers)
        ranked = sorted((_as_built(topo, cfg, c, workers) for c in ranked[:SHORTLIST]),
                        key=_rank)
    best: Candidate | None = None
    for cand in ranked[:8]:
        if peak_speed is None:
            best = cand
            break
        v = peak_speed(cfg.with_gains(cand.k1, cand.k2))
        if v <= max_speed:
            best = replace(cand, peak_speed=v)
            break
    if peak_speed is not None:
        current = replace(current, peak_speed=peak_speed(cfg))
    if best is None:
        reason = (
            f"no gains on the search grid keep a decay rate >= {min_decay:.3g} 1/s"
            + (f" and a peak speed <= {max_speed:g} m/s" if peak_speed else "")
            + "; relax --min-decay or shorten the delays"
        )
    elif best.margin <= current.margin:
        reason = "the configured gains already have the largest margin on the grid"
    else:
        reason = "larger margin at no loss of convergence speed"
    return Suggestion(current, best, min_decay, max_speed, evaluated, reason, plant)
