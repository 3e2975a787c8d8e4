"""The robots' tick phases that explain the ages at use a running fleet measured.

On the tick grid a State of j used by i at i's tick is ``a_ij = phi_i - phi_j + m_ij T``
old, ``m_ij`` the sender's ticks back for the transport delay ``d_ij``
(:func:`fleet.analysis.loop_model.ages_at_use`): given the delays, the ages fix the
phase differences (each age less its delay is the wait for i's tick, in ``[0, T)``).
Agents in separate processes tick at phases set by when each started, which nothing
records; their diags do record every link's mean age. :func:`phases_for_ages` finds
the phases whose ages come nearest the measured ones (least squares), so that a model
run of a fleet (``fleet demo``'s check) waits at each link as the fleet did.

The cost is piecewise smooth in each phase and cheap to evaluate, so the search is by
coordinate on a grid of the period (``steps`` points), several sweeps, from a few
starts (all together, evenly staggered, seeded draws); the best is kept.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.analysis.sim.problem import FloatArray

__all__ = ["ages_for_phases", "measured_timing", "phases_for_ages"]


def ages_for_phases(phases: FloatArray, pairs: np.ndarray, delays: FloatArray,
                    period_s: float) -> FloatArray:
    """The ages at use of the links ``pairs`` (rows ``(i, j)``: j -> i) with transport
    ``delays`` (per row) at these phases (loop_model's rule: a State due exactly at a
    tick is not used)."""
    T = period_s
    off = phases[..., pairs[:, 0]] - phases[..., pairs[:, 1]]
    m = np.floor((delays - off) / T + 1e-9) + 1.0
    out: FloatArray = off + m * T
    return out


def phases_for_ages(n: int, ages: Mapping[tuple[int, int], float],
                    delays: Mapping[tuple[int, int], float], period_s: float, *,
                    steps: int = 80, sweeps: int = 6, starts: int = 6,
                    seed: int = 0) -> tuple[FloatArray, float]:
    """Phases in ``[0, T)`` (robot 0 at 0) whose ages at use, for the transport
    ``delays[(i, j)]`` of link j -> i, are nearest the measured ``ages[(i, j)]`` (s),
    and the RMS of what is left (s). Links without a delay are left out."""
    T = period_s
    keys = [k for k in ages if k in delays]
    phases0 = np.zeros(n)
    if not keys or n < 2:
        return phases0, 0.0
    pairs = np.array(keys, dtype=np.int64)
    a = np.array([ages[k] for k in keys])
    d = np.array([delays[k] for k in keys])
    grid = np.arange(steps) * (T / steps)
    rng = np.random.default_rng(seed)
    inits = [np.zeros(n), np.arange(n) * T / n]
    inits += [np.concatenate([[0.0], rng.uniform(0.0, T, n - 1)])
              for _ in range(max(0, starts - 2))]

    def cost(ph: FloatArray) -> FloatArray:
        out: FloatArray = ((ages_for_phases(ph, pairs, d, T) - a) ** 2).sum(axis=-1)
        return out

    best, best_cost = phases0, float(cost(phases0))
    for init in inits:
        ph = init.copy()
        for _ in range(sweeps):
            moved = False
            for i in range(1, n):
                trial = np.repeat(ph[None, :], steps, axis=0)
                trial[:, i] = grid
                trial_cost = cost(trial)
                k = int(np.argmin(trial_cost))
                if grid[k] != ph[i] and trial_cost[k] < float(cost(ph)):
                    ph[i] = grid[k]
                    moved = True
            if not moved:
                break
        final = float(cost(ph))
        if final < best_cost:
            best, best_cost = ph, final
    return best, float(np.sqrt(best_cost / len(keys)))


def measured_timing(
    n: int,
    period_s: float,
    ages: Mapping[tuple[int, int], float],
    latencies: Mapping[tuple[int, int], float],
    offsets: Mapping[tuple[int, int], float],
) -> tuple[dict[tuple[int, int], float], FloatArray, FloatArray, float]:
    """What a fleet's diags say of its loop, per link j -> i (keys ``(i, j)``, seconds):
    the mean age at use and the median latency, both on the receiver's clock, and the
    receiver's estimate of the sender's clock offset (the true offset being 0: one
    host's clock). A State stamped ``t`` on j's clock is taken to be ``t - offset`` on
    i's, so its true transport delay is the latency less the offset, the clock error
    (``clock_error[i, j]``, how much later than its true stamp i takes it) is
    ``-offset``, and its true age the age less the offset. Returns the transport
    delays, the clock errors, the phases that best explain the ages
    (:func:`phases_for_ages`) and the fit's RMS residual (s). A link without a latency
    keeps no delay here (the caller's, then)."""
    delays: dict[tuple[int, int], float] = {}
    true_ages: dict[tuple[int, int], float] = {}
    ce = np.zeros((n, n))
    for key, age in ages.items():
        off = offsets.get(key, 0.0)
        if key in latencies:
            delays[key] = max(0.0, latencies[key] - off)
            ce[key] = -off
        true_ages[key] = age - off
    phases, residual = phases_for_ages(n, true_ages, delays, period_s)
    return delays, ce, phases, residual
