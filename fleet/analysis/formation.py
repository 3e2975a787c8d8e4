"""How far a fleet is from its formation, from trajectories; and the demo's ring fleet.

Formation error at time t: the RMS over robots of the distance of ``x_i - F_i`` from the
fleet's mean of ``x - F`` (0 exactly in formation, whatever the formation's place, which
consensus does not fix). Velocity spread: the largest distance of a robot's velocity
from the fleet's mean velocity. A run converged when, averaged over its last second,
the error is under :data:`FORMATION_TOL_M` and the spread under :data:`VELOCITY_TOL_MPS`
(the issue's 5 cm and 2 cm/s); it converged at the first time after which both stay
under those bounds to the end.

The formation's place: its centre is the robots' mean position. It formed up at the
first time both bounds hold (it may leave them again: that is not undone here). The
centre's drift is the distance it moved over the last :data:`DRIFT_WINDOW_S` of the run
divided by that time; its travel the farthest it got, after forming up, from where it
was then. Consensus alone leaves a common velocity free (the drift); the law's ``[gains]
k3`` damps it (:mod:`fleet.control.controller`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fleet.config import FleetConfig, config_from_dict

__all__ = [
    "DRIFT_WINDOW_S",
    "FORMATION_TOL_M",
    "VELOCITY_TOL_MPS",
    "FormationSummary",
    "Trajectories",
    "centre_motion",
    "formation_error",
    "read_truth",
    "ring_config",
    "summarize",
    "velocity_spread",
]

FloatArray = NDArray[np.float64]

FORMATION_TOL_M = 0.05
VELOCITY_TOL_MPS = 0.02
FINAL_WINDOW_S = 1.0
DRIFT_WINDOW_S = 20.0  # the centre's drift is judged over the run's last 20 s
MOVED_M = 0.005  # a robot "has started" once it is this far from its start


@dataclass(frozen=True)
class Trajectories:
    """Samples of every robot: ``t`` (s, wall clock), ``pos``/``vel`` ``(T, n, 2)``."""

    ids: tuple[str, ...]
    t: FloatArray
    pos: FloatArray
    vel: FloatArray

    def __len__(self) -> int:
        return int(self.t.size)

    def until(self, t_end: float) -> Trajectories:
        """The samples up to (and at) wall-clock time ``t_end``."""
        keep = self.t <= t_end
        return Trajectories(self.ids, self.t[keep], self.pos[keep], self.vel[keep])

    def start_time(self) -> float | None:
        """When the first robot started moving (None if none did)."""
        if len(self) == 0:
            return None
        moved = np.linalg.norm(self.pos - self.pos[0], axis=2).max(axis=1) > MOVED_M
        hits = np.flatnonzero(moved)
        return None if hits.size == 0 else float(self.t[hits[0]])


def read_truth(path: str | Path, ids: Sequence[str] | None = None) -> Trajectories:
    """The emulator's truth log (``fleet emulate --truth``); a torn last line is skipped."""
    rows: list[tuple[float, dict[str, list[float]]]] = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                obj = json.loads(line)
            except ValueError:
                continue  # the writer's current line
            rows.append((obj["t_ns"] / 1e9, obj["robots"]))
    names = tuple(ids) if ids is not None else (tuple(rows[0][1]) if rows else ())
    t = np.array([r[0] for r in rows], dtype=float)
    data = np.array([[r[1][i] for i in names] for r in rows], dtype=float).reshape(
        len(rows), len(names), 5
    )
    return Trajectories(names, t, data[..., 0:2], data[..., 3:5])


def formation_error(pos: FloatArray, offsets: FloatArray) -> FloatArray:
    """Per sample (``pos`` ``(T, n, 2)``, ``offsets`` ``(n, 2)``): see the module doc."""
    rel = pos - offsets
    dev = rel - rel.mean(axis=1, keepdims=True)
    out: FloatArray = np.sqrt((dev**2).sum(axis=2).mean(axis=1))
    return out


def velocity_spread(vel: FloatArray) -> FloatArray:
    dev = vel - vel.mean(axis=1, keepdims=True)
    out: FloatArray = np.linalg.norm(dev, axis=2).max(axis=1)
    return out


@dataclass(frozen=True)
class FormationSummary:
    converged: bool
    formation_error_m: float | None
    velocity_spread_mps: float | None
    time_to_converge_s: float | None  # from the first motion
    initial_error_m: float | None
    started_at: float | None  # wall-clock s of the first motion
    centre_drift_mps: float | None = None  # over the last DRIFT_WINDOW_S (module doc)
    centre_travel_m: float | None = None  # after forming up (None: it never formed up)
    formed_at: float | None = None  # wall-clock s when it first formed up


def centre_motion(
    traj: Trajectories, formed: NDArray[np.bool_], window_s: float = DRIFT_WINDOW_S
) -> tuple[float | None, float | None, float | None]:
    """``(drift m/s, travel m, formed-up time)`` of the formation's centre (module doc);
    ``formed`` marks the samples where the formation is within both bounds. The drift is
    None with fewer than two samples, the travel and time None if it never formed up."""
    if len(traj) < 2:
        return None, None, None
    c = traj.pos.mean(axis=1)
    t = traj.t
    k0 = int(np.searchsorted(t, t[-1] - window_s))
    k0 = min(k0, len(traj) - 2)
    span = float(t[-1] - t[k0])
    drift = float(np.linalg.norm(c[-1] - c[k0])) / span if span > 0 else None
    hits = np.flatnonzero(formed)
    if hits.size == 0:
        return drift, None, None
    k = int(hits[0])
    travel = float(np.linalg.norm(c[k:] - c[k], axis=1).max())
    return drift, travel, float(t[k])


def summarize(traj: Trajectories, offsets: FloatArray) -> FormationSummary:
    if len(traj) == 0:
        return FormationSummary(False, None, None, None, None, None)
    err = formation_error(traj.pos, offsets)
    spread = velocity_spread(traj.vel)
    final = traj.t >= traj.t[-1] - FINAL_WINDOW_S
    e_final = float(err[final].mean())
    s_final = float(spread[final].mean())
    converged = e_final < FORMATION_TOL_M and s_final < VELOCITY_TOL_MPS
    start = traj.start_time()
    t_conv = None
    if converged and start is not None:
        bad = np.flatnonzero((err >= FORMATION_TOL_M) | (spread >= VELOCITY_TOL_MPS))
        first_ok = 0 if bad.size == 0 else int(bad[-1]) + 1
        if first_ok < len(traj):
            t_conv = max(0.0, float(traj.t[first_ok]) - start)
    drift, travel, formed_at = centre_motion(
        traj, (err < FORMATION_TOL_M) & (spread < VELOCITY_TOL_MPS))
    return FormationSummary(
        converged, e_final, s_final, t_conv, float(err[0]), start, drift, travel, formed_at
    )


@dataclass(frozen=True)
class Settling:
    """Whether the fleet's oscillation dies out, from the velocity disagreement
    ``|v_i - mean v|`` (RMS over robots) in two windows at the end of a run."""

    decays: bool
    early_rms_mps: float
    late_rms_mps: float
    rate_per_s: float  # ln(late / early) / window: the envelope's growth rate


SETTLED_MPS = 0.01  # below this the disagreement is the estimates' noise, not a mode
# A slower fall is a limit cycle's wobble, not a decay: above the margin the oscillation
# grows into the speed limit and stays there, its envelope wobbling by some 0.006/s over
# 12 s windows (0.379 -> 0.353 m/s RMS at x1.15 of the margin), where a decay below the
# margin falls at about 0.1/s.
DECAYING_PER_S = -0.02


def settling(traj: Trajectories, window_s: float) -> Settling:
    """Judge the last ``2 window_s`` seconds of ``traj``: the oscillation decays when the
    later window's RMS is under :data:`SETTLED_MPS` (only noise is left), or when it
    falls from the earlier window's faster than :data:`DECAYING_PER_S`; one that keeps
    its size, grows, or rides the speed limit does not."""
    dev = traj.vel - traj.vel.mean(axis=1, keepdims=True)
    spread = np.sqrt((dev**2).sum(axis=2).mean(axis=1))
    t_end = float(traj.t[-1])
    late = traj.t > t_end - window_s
    early = (traj.t > t_end - 2 * window_s) & ~late
    if not (late.any() and early.any()):
        raise ValueError(f"the run is shorter than two windows of {window_s:g} s")
    a1 = float(np.sqrt(np.mean(spread[early] ** 2)))
    a2 = float(np.sqrt(np.mean(spread[late] ** 2)))
    rate = math.log(max(a2, 1e-9) / max(a1, 1e-9)) / window_s
    return Settling(a2 < SETTLED_MPS or rate < DECAYING_PER_S, a1, a2, rate)


# -- the demo's --robots N fleet ------------------------------------------------------------

ROOM = (4.0, 5.0)
_MIN_SPACING_M = 0.45  # neighbours on the circle, and starts, at least this far apart
_MAX_RADIUS_M = 1.5


def ring_config(
    n: int,
    *,
    seed: int = 0,
    delay_s: float = 0.05,
    rate_hz: float = 50.0,
    name: str = "demo-ring",
) -> FleetConfig:
    """``n`` robots on a bidirectional ring (weights 1, ``delay_s`` on every link), offsets
    evenly on a circle around the origin, starts scattered over the room (seeded)."""
    if n < 2:
        raise ValueError(f"a ring needs at least 2 robots, got {n}")
    # + 1 mm: the offsets are rounded to 0.1 mm below, which must not bring them closer.
    radius = max(0.6, _MIN_SPACING_M / (2.0 * math.sin(math.pi / n)) + 1e-3)
    if radius > _MAX_RADIUS_M:
        n_max = int(math.pi / math.asin(_MIN_SPACING_M / (2.0 * _MAX_RADIUS_M)))
        raise ValueError(
            f"{n} robots on a circle {_MIN_SPACING_M} m apart do not fit the "
            f"{ROOM[0]:g} m x {ROOM[1]:g} m room; use at most {n_max}"
        )
    rng = np.random.default_rng(seed)
    starts: list[tuple[float, float]] = []
    margin = 0.45
    tries = 0
    while len(starts) < n:
        tries += 1
        if tries > 100_000:
            raise ValueError(f"could not scatter {n} starts {_MIN_SPACING_M} m apart")
        p = (
            round(float(rng.uniform(margin, ROOM[0] - margin)), 3),
            round(float(rng.uniform(margin, ROOM[1] - margin)), 3),
        )
        if all(math.dist(p, q) >= _MIN_SPACING_M for q in starts):
            starts.append(p)
    offsets = [
        (round(radius * math.cos(2.0 * math.pi * k / n), 4),
         round(radius * math.sin(2.0 * math.pi * k / n), 4))
        for k in range(n)
    ]
    # Robot k (offset k on the circle) takes the start that minimises the total squared
    # distance to the formation around the starts' centroid: such an assignment has no
    # two straight paths crossing, so robots seldom meet on the way and the separation
    # guard (which the consensus model does not have) seldom acts.
    from scipy.optimize import linear_sum_assignment

    centre = np.mean(np.array(starts), axis=0)
    goals = np.array(offsets) + centre
    cost = ((goals[:, None, :] - np.array(starts)[None, :, :]) ** 2).sum(axis=2)
    _rows, cols = linear_sum_assignment(cost)
    robots = [
        {"id": f"r{k + 1}", "offset": list(offsets[k]), "start": list(starts[int(cols[k])])}
        for k in range(n)
    ]
    links = [
        {"from": f"r{k + 1}", "to": f"r{(k + 1) % n + 1}", "delay": delay_s, "both_ways": True}
        for k in range(n if n > 2 else 1)
    ]
    data = {
        "fleet": {"name": name, "rate_hz": rate_hz},
        "gains": {"k1": 1.0, "k2": 1.4},  # k3: the default
        "robots": robots,
        "links": links,
    }
    return config_from_dict(data, f"--robots {n}")
