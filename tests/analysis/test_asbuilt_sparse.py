"""fleet.analysis.asbuilt_sparse and its tick-domain parts against fleet.analysis.asbuilt.

The large-fleet verdict must say what the exact one says where the exact one finishes:
the same monodromy from the per-robot assembly, the same multipliers as roots of the
small characteristic matrix, a first-order step whose error is as small as the walk
assumes, and the same verdict (radius, margin, the draw and zeta that set them) on the
physical experiment, a ring and a digraph, with and without the estimator, with and
without the velocity damping, and with its second chain of draws in a child process.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis import asbuilt, asbuilt_sparse
from fleet.analysis.asbuilt import _quotient, plants_of, timing_draws, with_timing
from fleet.analysis.loop_model import (
    DelayScaledLoop,
    EstimatorModel,
    LoopModel,
    LoopPlant,
    LoopTiming,
    ntp_clock_errors,
)
from fleet.analysis.tick_model import (
    char_matrix,
    law_reads,
    lifted,
    pencil,
    robot_blocks,
    sparse_steps,
)
from fleet.analysis.tick_roots import first_order, predict, refine
from fleet.analysis.topology import Topology
from fleet.config import load_config

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "examples" / "paper_physical.toml"
DIGRAPH5 = ROOT / "tools" / "bench" / "configs" / "digraph5.toml"
KALMAN = LoopPlant(50.0, 0.05, 0.0, EstimatorModel(uwb_period_s=0.1))
EXACT = LoopPlant(50.0, 0.05, 0.0, None)


def _ring(n: int, delay: float = 0.05) -> Topology:
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = a[(i + 1) % n, i] = 1.0
    return Topology.from_matrices(a, delay)


def _physical() -> Topology:
    return Topology.from_config(load_config(PHYSICAL))


def _spectrum(phi: np.ndarray, e: np.ndarray) -> np.ndarray:
    eigs = np.linalg.eigvals(_quotient(phi, e))
    return eigs[np.argsort(-np.abs(eigs))]


@pytest.mark.parametrize(("plant", "self_delay", "k3"), [
    (KALMAN, "matched", 0.0), (KALMAN, "matched", 1.0), (EXACT, "matched", 0.0),
    (KALMAN, "none", 0.5), (LoopPlant(50.0, 0.03, 0.027, EstimatorModel()), "matched", 1.0),
])
def test_the_tick_domain_steps_multiply_to_the_monodromy(plant: LoopPlant, self_delay: str,
                                                         k3: float) -> None:
    topo = _physical()
    ce = ntp_clock_errors(topo)
    for draw in timing_draws(topo.n, plant.period_s, 3)[1:]:
        plants = with_timing((plant,) * topo.n, draw)
        loop = DelayScaledLoop(LoopModel(topo, 1.0, 1.4, 1.0, plants, LoopTiming(draw.phases),
                                         self_delay, clock_error=ce, k3=k3),  # type: ignore[arg-type]
                               s_max=3.7)
        blocks = robot_blocks(plants)
        for scale, zeta in ((0.7, 1.0), (2.3, 2.0), (3.6, 1.5)):
            phi0, e0 = loop.monodromy(scale, zeta)
            law = law_reads(topo, draw.phases, plant.period_s, ce, [scale], 1.0, 1.4, zeta,
                            self_delay, k3)
            st = sparse_steps(blocks, law)
            assert st.size == phi0.shape[0]
            phi = st.monodromy()
            assert np.abs(phi @ st.translation - st.translation).max() < 1e-12
            mine, theirs = _spectrum(phi, st.translation), _spectrum(phi0, e0)
            # the same slots in another order: the same spectrum
            assert np.abs(np.abs(mine[:12]) - np.abs(theirs[:12])).max() < 1e-10


def test_the_multipliers_are_the_roots_of_the_characteristic_matrix() -> None:
    topo = Topology.from_config(load_config(DIGRAPH5))
    draw = timing_draws(topo.n, 0.02, 3)[2]
    plants = with_timing((KALMAN,) * topo.n, draw)
    ce = ntp_clock_errors(topo)
    law = law_reads(topo, draw.phases, 0.02, ce, [2.1], 1.0, 1.4, 1.0, "matched", 0.0)
    st = sparse_steps(robot_blocks(plants), law)
    eigs = _spectrum(st.monodromy(), st.translation)
    cm = char_matrix(lifted(robot_blocks(plants)), law)
    pe = pencil(cm)
    poles = np.linalg.eigvals(cm.lift.Abar).ravel()
    checked = 0
    # the roots the walk follows (not the common velocity's double 1, not the members of
    # a cluster): from a start 1e-3 off Newton comes back to each, on F away from the
    # robots' own poles, on the pencil anywhere
    for mu, gap in asbuilt_sparse._select(eigs):
        for system in (cm, pe) if np.min(np.abs(poles - mu)) > 1e-2 else (pe,):
            root = refine(system, mu + 1e-3 * min(1.0, gap / abs(mu)) * mu)
            assert root is not None, mu
            assert abs(root.mu - mu) < 1e-9 * max(1.0, abs(mu)), (mu, root.mu)
            checked += 1
    assert checked >= 4


def test_the_first_order_step_is_as_accurate_as_the_walk_assumes() -> None:
    """Between pieces a root moves by d mu = v^H dW Y / D to first order; the walk takes
    the error to be at most min(reach, SECOND reach^2 / gap) (asbuilt_sparse's module
    doc). A ring has the hardest case: its modes come in near pairs (q and n - q)."""
    topo = _ring(8)
    draw = timing_draws(topo.n, 0.02, 3)[2]
    plants = with_timing((KALMAN,) * topo.n, draw)
    blocks = robot_blocks(plants)
    lift = lifted(blocks)
    scales = np.linspace(1.05, 1.25, 7)
    law = law_reads(topo, draw.phases, 0.02, None, scales, 1.0, 1.4, 2.0, "matched", 1.0)
    st = sparse_steps(blocks, law.row(0))
    eigs = _spectrum(st.monodromy(), st.translation)
    top = [m for m in eigs if m.imag > 1e-3][:3]
    cm = char_matrix(lift, law.row(0))
    roots = [refine(cm, m) for m in top]
    assert all(r is not None for r in roots)
    worst = 0.0
    for r, mu0 in zip(roots, top, strict=True):
        assert r is not None
        gap = float(np.sort(np.abs(eigs - mu0))[1])
        K = first_order(r, law, int(law.back.max()) + 2)
        dmu, reach = predict(K, law.back[0], law.weight[0], law.back, law.weight)
        for q in range(1, len(scales)):
            stq = sparse_steps(blocks, law.row(q))
            ev = np.linalg.eigvals(_quotient(stq.monodromy(), stq.translation))
            exact = ev[np.argmin(np.abs(ev - (r.mu + dmu[q])))]
            err = abs(exact - (r.mu + dmu[q]))
            allowed = min(reach[q], asbuilt_sparse.SECOND * reach[q] ** 2 / gap)
            assert err <= allowed + 1e-12, (q, err, reach[q], gap)
            worst = max(worst, err / allowed)
    # and the allowance is not loose by orders of magnitude (the step is worth taking)
    assert worst > 0.05


def _same(a: asbuilt.AsBuiltVerdict, b: asbuilt.AsBuiltVerdict) -> None:
    assert a.stable == b.stable
    assert a.radius == pytest.approx(b.radius, rel=1e-9)
    assert a.rightmost_real == pytest.approx(b.rightmost_real, rel=1e-6, abs=1e-9)
    assert a.frequency == pytest.approx(b.frequency, rel=1e-6, abs=1e-9)
    assert (a.zeta, a.timing) == (b.zeta, b.timing)
    assert a.delay_scale_margin == pytest.approx(b.delay_scale_margin, rel=1e-12)
    assert (a.margin_zeta, a.margin_timing, a.capped) == (b.margin_zeta, b.margin_timing,
                                                          b.capped)
    assert a.margin_spread == pytest.approx(b.margin_spread, rel=1e-12)
    assert a.margin_frequency == pytest.approx(b.margin_frequency, rel=1e-6)
    assert (a.draws, a.states) == (b.draws, b.states)


@pytest.mark.timeout(60)
def test_the_physical_experiment_gets_the_same_verdict() -> None:
    cfg = load_config(PHYSICAL)
    topo = Topology.from_config(cfg)
    # its continuous margin (fleet analyze's cap comes from it)
    _same(asbuilt_sparse.config_verdict(cfg, topo, 2.2219),
          asbuilt.config_verdict(cfg, topo, 2.2219))


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("plant", "self_delay", "k3"), [
    (KALMAN, "matched", 1.0), (EXACT, "matched", 0.0), (KALMAN, "none", 0.0)])
def test_a_ring_gets_the_same_verdict(plant: LoopPlant, self_delay: str, k3: float) -> None:
    topo = _ring(6, 0.1)
    args = (topo, 1.0, 1.4, (1.0, 2.0), (plant,) * topo.n, self_delay)
    kw = {"draws": 4, "scale_cap": 2.0, "k3": k3}
    new = asbuilt_sparse.asbuilt_verdict(*args, **kw)
    _same(new, asbuilt.asbuilt_verdict(*args, **kw))
    # the second chain of draws in a child process: the very same verdict
    assert asbuilt_sparse.asbuilt_verdict(*args, **kw, workers=2) == new


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("draw", "plant", "k3"), [(1, KALMAN, 0.0), (3, KALMAN, 1.0),
                                                   (4, EXACT, 1.0)])
def test_a_digraph_gets_the_same_verdict(draw: int, plant: LoopPlant, k3: float) -> None:
    cfg = load_config(DIGRAPH5)
    topo = Topology.from_config(cfg)
    timing = timing_draws(topo.n, plant.period_s, 6)[draw]
    plants = plants_of(cfg) if plant is KALMAN else (plant,) * topo.n
    args = (topo, cfg.gains.k1, cfg.gains.k2, (cfg.fleet.noise_floor, cfg.fleet.noise_bound),
            plants, "matched")
    kw = {"timing": timing, "scale_cap": 7.0, "k3": k3}
    _same(asbuilt_sparse.asbuilt_verdict(*args, **kw), asbuilt.asbuilt_verdict(*args, **kw))


@pytest.mark.timeout(60)
def test_a_fleet_unstable_at_its_delays_gets_the_same_verdict() -> None:
    """Gains that leave the physical experiment unstable at the configured delays: the
    margin lies below 1, found on the walk down from scale 1."""
    topo = _physical()
    plants = (replace(KALMAN, actuator_tau_s=0.12),) * topo.n
    args = (topo, 2.0, 1.0, (1.0, 2.0), plants, "matched")
    kw = {"draws": 3, "scale_cap": 3.0, "k3": 1.0}
    new = asbuilt_sparse.asbuilt_verdict(*args, **kw)
    _same(new, asbuilt.asbuilt_verdict(*args, **kw))
    assert not new.stable and new.delay_scale_margin < 1.0
    assert asbuilt_sparse.asbuilt_verdict(*args, **kw, workers=2) == new


@pytest.mark.timeout(60)
def test_an_error_in_the_child_walk_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    """The second chain's walk fails in its child process: the caller raises that
    error, after its own chain, and no child is left."""
    import multiprocessing as mp

    from fleet.errors import AnalysisError

    walk = asbuilt_sparse._walk_chain

    def failing(job, chain):  # type: ignore[no-untyped-def]
        if chain[0][0] == 1:  # the chain of the second draw: the child's
            raise AnalysisError("the child's walk failed")
        return walk(job, chain)

    monkeypatch.setattr(asbuilt_sparse, "_walk_chain", failing)  # the fork inherits it
    topo = _ring(6, 0.1)
    with pytest.raises(AnalysisError, match="the child's walk failed"):
        asbuilt_sparse.asbuilt_verdict(topo, 1.0, 1.4, (1.0, 2.0), (KALMAN,) * topo.n,
                                       draws=4, scale_cap=2.0, workers=2)
    assert mp.active_children() == []
