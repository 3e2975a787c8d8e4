"""On the emulator: without the law's damping a fleet keeps the common velocity its
forming-up left it with; with ``[gains] k3`` the formation stops where it formed.

The drift here is made on purpose, and is deterministic: three robots on a directed
cycle whose links differ (300 ms into r2, 20 ms into the others) start at rest at twice
their formation's size around its centre. Until each delayed State shows the motion, a
robot pulls on where its neighbour was; on a digraph with different delays those pulls
do not cancel, and the matched law of the paper leaves the formation the common velocity
``-k1 sum_ij p_i a_ij tau_ij (y_i - y_j)(0)`` (``p`` the left null vector of L,
``y = x - F``): 5.6 cm/s here, and 5.3-6.3 cm/s measured on the emulator. The transient
stays inside the agents' speed and acceleration limits (0.33 m/s, 0.6 m/s² modelled),
whose clipping would make the drift depend on the run. Both fleets run at once, each
with its own emulator, netem proxies and agents; the test judges the emulator's ground
truth.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.formation import Trajectories, read_truth
from fleet.config import FleetConfig, parse_config
from fleet.ops.launch import LocalFleet

DRIFT = """
[fleet]
name = "drift-k3-{tag}"
noise_floor = 1.0
noise_bound = 1.0

[gains]
k1 = 1.0
k2 = 1.4
k3 = {k3}

[[robots]]
id = "r1"
offset = [0.0, 0.35]
start = [2.0, 3.2]

[[robots]]
id = "r2"
offset = [-0.3, -0.175]
start = [1.4, 2.15]

[[robots]]
id = "r3"
offset = [0.3, -0.175]
start = [2.6, 2.15]

[[links]]
from = "r1"
to = "r2"
delay = 0.3

[[links]]
from = "r2"
to = "r3"
delay = 0.02

[[links]]
from = "r3"
to = "r1"
delay = 0.02

# the test is about the law, not the arming check (it was written for arming off, the
# default then)
[safety]
arming = "off"
"""

# After the first motion: the transient is over by WINDOW[0] (the damped drift down to
# e^-6 of itself); the centre's velocity is judged over the window.
WINDOW = (5.0, 8.0)
STOPPED_MPS = 0.003  # k3 = 1: what is left of the drift and the noise (0.01-0.03 cm/s)


def _config(k3: float) -> FleetConfig:
    tag = str(k3).replace(".", "-")
    return parse_config(DRIFT.format(k3=k3, tag=tag), f"drift k3={k3}")


def _first_order_drift(cfg: FleetConfig) -> np.ndarray:
    """The matched law's drift from rest: ``-k1 sum_ij p_i a_ij tau_ij (y_i - y_j)(0)``."""
    index = cfg.index
    n = len(cfg.robots)
    lap = np.zeros((n, n))
    g = np.zeros(2)
    y = np.array([np.subtract(r.start, r.offset) for r in cfg.robots])
    for d in cfg.directed_links():
        i, j = index[d.target], index[d.source]
        lap[i, i] += d.weight
        lap[i, j] -= d.weight
    w, vecs = np.linalg.eig(lap.T)
    p = np.real(vecs[:, np.argmin(np.abs(w))])
    p /= p.sum()
    for d in cfg.directed_links():
        i, j = index[d.target], index[d.source]
        g += p[i] * d.weight * d.delay * (y[i] - y[j])
    out: np.ndarray = -cfg.gains.k1 * g
    return out


def _centre_velocity(traj: Trajectories) -> np.ndarray | None:
    """The centre's mean velocity over WINDOW after the first motion, None before."""
    start = traj.start_time()
    if start is None or traj.t[-1] < start + WINDOW[1]:
        return None
    a, b = np.searchsorted(traj.t, [start + WINDOW[0], start + WINDOW[1]])
    c = traj.pos.mean(axis=1)
    out: np.ndarray = (c[b] - c[a]) / (traj.t[b] - traj.t[a])
    return out


@pytest.mark.timeout(150)
def test_the_damping_stops_the_drift_the_paper_law_keeps(tmp_path: Path) -> None:
    fleets = {k3: LocalFleet(_config(k3), tmp_path / f"k3-{k3}") for k3 in (0.0, 1.0)}
    found: dict[float, np.ndarray] = {}
    try:
        for fleet in fleets.values():
            fleet.start()
        deadline = time.monotonic() + 90.0
        while len(found) < len(fleets) and time.monotonic() < deadline:
            for k3, fleet in fleets.items():
                dead = [n for n in fleet.dead() if n.startswith("agent-")]
                assert not dead, f"k3 = {k3}: {dead[0]} exited: {fleet.tail(dead[0], 3)}"
                if k3 not in found and fleet.truth_path.exists():
                    v = _centre_velocity(read_truth(fleet.truth_path, fleet.cfg.robot_ids))
                    if v is not None:
                        found[k3] = v
            time.sleep(0.5)
    finally:
        for fleet in fleets.values():
            fleet.stop()
    assert set(found) == set(fleets), f"the fleets did not run {WINDOW[1]:g} s: {found}"
    model = _first_order_drift(fleets[0.0].cfg)
    drift, damped = (float(np.linalg.norm(found[k])) for k in (0.0, 1.0))
    print(f"centre speed {WINDOW[0]:g}-{WINDOW[1]:g} s after the start: k3 = 0 "
          f"{drift * 100:.2f} cm/s {found[0.0]} (first order {model}), k3 = 1 "
          f"{damped * 100:.2f} cm/s {found[1.0]}")
    # the paper's law keeps the drift its start gave it (5.6 cm/s), the damped one stops
    assert float(np.linalg.norm(found[0.0] - model)) < 0.3 * float(np.linalg.norm(model))
    assert damped < STOPPED_MPS
