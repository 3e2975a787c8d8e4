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
  states, at ``zeta = noise_bound``, at most ``max_speed`` (the paper's robot: 1.2 m/s).

The search is a log grid around the configured gains, ranked by the exact
margin, the best few refined and checked by simulation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleet.analysis.stability import char_system, delay_scale_margin, lemma2
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig

LEMMA2_SAFETY = 0.9


@dataclass(frozen=True)
class Candidate:
    k1: float
    k2: float
    margin: float  # delay_scale_margin, worst over zeta
    decay: float  # -rightmost real part at the configured delays, worst over zeta
    peak_speed: float | None = None


@dataclass(frozen=True)
class Suggestion:
    current: Candidate
    best: Candidate | None
    min_decay: float
    max_speed: float
    evaluated: int
    reason: str  # why best is None, or a one-line summary

    @property
    def margin_gain(self) -> float | None:
        """How many times the margin grows (None when there is nothing to compare)."""
        if self.best is None or self.current.margin <= 0 or not math.isfinite(self.current.margin):
            return None
        return self.best.margin / self.current.margin


def _decay(topo: Topology, cfg: FleetConfig, k1: float, k2: float) -> float:
    worst = math.inf
    for zeta in {cfg.fleet.noise_floor, cfg.fleet.noise_bound}:
        r = char_system(topo, k1, k2, zeta, cfg.fleet.self_delay).rightmost().real
        worst = min(worst, -r)
    return worst


def evaluate(topo: Topology, cfg: FleetConfig, k1: float, k2: float) -> Candidate:
    margin, _, _ = delay_scale_margin(
        topo, k1, k2, cfg.fleet.noise_floor, cfg.fleet.noise_bound, cfg.fleet.self_delay
    )
    return Candidate(k1, k2, margin, _decay(topo, cfg, k1, k2))


def suggest_gains(
    cfg: FleetConfig,
    *,
    min_decay: float | None = None,
    max_speed: float = 1.2,
    peak_speed: Callable[[FleetConfig], float] | None = None,
    grid: int = 9,
) -> Suggestion:
    """Search (k1, k2) as described in the module docstring.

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
                topo, float(k1), float(k2), z_lo, cfg.fleet.noise_bound, cfg.fleet.self_delay
            )
            ranked.append(Candidate(float(k1), float(k2), margin, decay))
    ranked.sort(key=lambda c: (-c.margin if math.isfinite(c.margin) else -1e300, -c.decay))
    best: Candidate | None = None
    for cand in ranked[:8]:
        if peak_speed is None:
            best = cand
            break
        v = peak_speed(cfg.with_gains(cand.k1, cand.k2))
        if v <= max_speed:
            best = Candidate(cand.k1, cand.k2, cand.margin, cand.decay, v)
            break
    if peak_speed is not None:
        current = Candidate(k1c, k2c, current.margin, current.decay, peak_speed(cfg))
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
    return Suggestion(current, best, min_decay, max_speed, evaluated, reason)
