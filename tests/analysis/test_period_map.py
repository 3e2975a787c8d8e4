"""fleet.analysis.period_map against the monodromy of the tick-domain steps.

The period map must have the monodromy's non-zero eigenvalues, every one, on fewer
states, and the same fixed vector for the common translation: on the physical experiment
and a digraph, at scales whose reads reach one, two and three periods back, with and
without the estimator, both self-delay models, with and without the damping.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.asbuilt import _quotient, timing_draws, with_timing
from fleet.analysis.loop_model import EstimatorModel, LoopPlant, ntp_clock_errors
from fleet.analysis.period_map import period_map
from fleet.analysis.tick_model import char_matrix, law_reads, lifted, robot_blocks, sparse_steps
from fleet.analysis.topology import Topology
from fleet.config import load_config

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "examples" / "paper_physical.toml"
DIGRAPH5 = ROOT / "tools" / "bench" / "configs" / "digraph5.toml"
KALMAN = LoopPlant(50.0, 0.05, 0.0, EstimatorModel(uwb_period_s=0.1))
EXACT = LoopPlant(50.0, 0.05, 0.0, None)
DEAD = LoopPlant(50.0, 0.03, 0.027, EstimatorModel())
# Eigenvalues below this modulus are not compared: the monodromy's nilpotent part (its
# delay lines) comes out of the dense routine as a ring of spurious roots of modulus
# about eps^(1/k) for a chain of k slots (measured: 0.18 for the 22 ticks of the
# physical experiment at scale 5.5 without the estimator).
FLOOR = 0.3


def _nonzero(phi: np.ndarray, e: np.ndarray) -> np.ndarray:
    eigs = np.linalg.eigvals(_quotient(phi, e))
    eigs = eigs[np.abs(eigs) > FLOOR]
    return eigs[np.lexsort((eigs.imag, eigs.real))]


@pytest.mark.parametrize("config", [PHYSICAL, DIGRAPH5])
@pytest.mark.parametrize(("plant", "self_delay", "k3"), [
    (KALMAN, "matched", 0.0), (KALMAN, "matched", 1.0), (EXACT, "matched", 0.0),
    (KALMAN, "none", 0.5), (DEAD, "matched", 1.0),
])
def test_the_period_map_has_every_nonzero_multiplier_of_the_monodromy(
        config: Path, plant: LoopPlant, self_delay: str, k3: float) -> None:
    topo = Topology.from_config(load_config(config))
    ce = ntp_clock_errors(topo)
    periods_back = set()
    for draw in timing_draws(topo.n, plant.period_s, 3):
        plants = with_timing((plant,) * topo.n, draw)
        blocks = robot_blocks(plants)
        lift = lifted(blocks)
        for scale, zeta in ((0.7, 1.0), (2.3, 2.0), (5.5, 1.5)):
            law = law_reads(topo, draw.phases, plant.period_s, ce, [scale], 1.0, 1.4, zeta,
                            self_delay, k3)
            cm = char_matrix(lift, law)
            periods_back.add(int(-cm.power.min()))
            st = sparse_steps(blocks, law)
            pm = period_map(cm, blocks.pos)
            assert pm.size < st.size
            assert np.abs(pm.matrix @ pm.translation - pm.translation).max() < 1e-12
            mine = _nonzero(pm.matrix, pm.translation)
            theirs = _nonzero(st.monodromy(), st.translation)
            assert mine.size == theirs.size, (draw.name, scale, mine.size, theirs.size)
            # each root of one has its match in the other (and the counts agree)
            gap = np.abs(mine[:, None] - theirs[None, :]).min(axis=1)
            assert gap.max() < 1e-8, (draw.name, scale, gap.max())
    # the scales reach one, two and more periods back (5 ticks a period)
    assert len(periods_back) >= 3, periods_back
