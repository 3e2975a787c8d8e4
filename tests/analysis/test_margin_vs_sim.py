"""The analysis and the simulator agree on both sides of the stability boundary.

Every case starts from a generic (random, seeded) initial state: a symmetric start can
leave the unstable mode unexcited and make a divergent system look convergent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.analysis.sim import NoiseSpec, SimProblem, simulate
from fleet.analysis.stability import char_system, delay_scale_margin, exact_tau_max
from fleet.analysis.topology import Topology


def ring(n: int, directed: bool) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n):
        a[(i + 1) % n, i] = 1.0
        if not directed:
            a[i, (i + 1) % n] = 1.0
    return a


def sim_converges(
    topo: Topology, k1: float, k2: float, zeta: float, mode: str, seed: int
) -> tuple[bool, float]:
    """Simulate long enough for the rightmost mode to grow or decay ~e^8 times."""
    rate = abs(char_system(topo, k1, k2, zeta, mode).rightmost().real)  # type: ignore[arg-type]
    duration = float(min(600.0, max(60.0, 8.0 / max(rate, 1e-9))))
    rng = np.random.default_rng(seed)
    n = topo.n
    problem = SimProblem(
        ids=topo.ids,
        adjacency=topo.adjacency,
        delays=topo.delays,
        k1=k1,
        k2=k2,
        x0=rng.uniform(0.0, 4.0, size=(n, 2)),
        v0=rng.uniform(-0.2, 0.2, size=(n, 2)),
        offsets=np.zeros((n, 2)),
        self_delay=mode,  # type: ignore[arg-type]
    )
    noise = NoiseSpec(mode="constant", constant=zeta)
    res = simulate(problem, duration=duration, dt=2e-3, noise=noise, n_out=400)
    return bool(res.summary()["converged"]), duration


CASES = [
    # name, adjacency, k1, k2, zeta range, mode, delay pattern (None = uniform)
    ("undirected ring, uniform", ring(4, False), 1.0, 1.0, (1.0, 2.0), "matched", None),
    ("directed ring, worst at small zeta", ring(4, True), 1.0, 1.0, (1.0, 2.0), "matched", None),
    ("directed ring, mixed delays", ring(4, True), 1.0, 1.4, (1.0, 2.0), "matched", "mixed"),
    ("directed ring 5, mixed delays, none", ring(5, True), 1.0, 1.4, (1.0, 1.0), "none", "mixed"),
]


@pytest.mark.parametrize(
    ("name", "adjacency", "k1", "k2", "zetas", "mode", "pattern"),
    CASES,
    ids=[c[0] for c in CASES],
)
def test_simulation_agrees_with_margin(
    name: str,
    adjacency: np.ndarray,
    k1: float,
    k2: float,
    zetas: tuple[float, float],
    mode: str,
    pattern: str | None,
) -> None:
    n = adjacency.shape[0]
    if pattern is None:
        eigs = Topology.from_matrices(adjacency, 0.0).eigenvalues()
        um = exact_tau_max(eigs, k1, k2, *zetas)
        base = Topology.from_matrices(adjacency, um.tau)
        s_star, zeta = 1.0, um.zeta
    else:
        rng = np.random.default_rng(11)
        base = Topology.from_matrices(adjacency, rng.uniform(0.02, 0.2, size=(n, n)))
        s_star, zeta, _ = delay_scale_margin(base, k1, k2, *zetas, mode)  # type: ignore[arg-type]
    assert 0 < s_star < math.inf
    below = base.with_delays(base.delays * 0.9 * s_star)
    above = base.with_delays(base.delays * 1.1 * s_star)
    ok_below, t_below = sim_converges(below, k1, k2, zeta, mode, seed=1)
    ok_above, t_above = sim_converges(above, k1, k2, zeta, mode, seed=2)
    assert ok_below, f"{name}: 0.9x margin did not converge in {t_below:.0f} s"
    assert not ok_above, f"{name}: 1.1x margin converged in {t_above:.0f} s"
