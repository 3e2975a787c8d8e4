"""Gain design: a better margin under the stated constraints, or a clear no."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.analysis.asbuilt import config_verdict
from fleet.analysis.gain_design import LEMMA2_SAFETY, suggest_gains
from fleet.analysis.stability import delay_scale_margin, lemma2
from fleet.analysis.topology import Topology
from fleet.cli.analysis import peak_speed_sim
from fleet.config import load_config

PHYSICAL = Path(__file__).resolve().parents[2] / "examples" / "paper_physical.toml"


@pytest.mark.parametrize("plant", ["as_built", "ideal"])
def test_suggestion_beats_configured_margin_within_constraints(plant: str) -> None:
    cfg = load_config(PHYSICAL)
    s = suggest_gains(cfg, peak_speed=peak_speed_sim, plant=plant)  # type: ignore[arg-type]
    assert s.plant == plant
    assert s.best is not None
    assert s.best.margin > s.current.margin
    assert s.margin_gain == pytest.approx(s.best.margin / s.current.margin)
    # The constraints it claims hold, checked independently.
    assert s.best.decay >= s.min_decay * (1 - 1e-9)
    assert s.best.peak_speed is not None and s.best.peak_speed <= s.max_speed
    topo = Topology.from_config(cfg)
    lim = lemma2(topo.eigenvalues(), s.best.k1, s.best.k2, cfg.fleet.noise_floor).k1_limit
    assert lim is None or s.best.k1 < LEMMA2_SAFETY * lim
    continuous, _, _ = delay_scale_margin(topo, s.best.k1, s.best.k2, 1.0, 2.0)
    if plant == "ideal":
        assert continuous == pytest.approx(s.best.margin, rel=1e-6)
        return
    # on the loop as built: the margin is the as-built verdict's for those gains, and
    # the continuous one is reported beside it
    assert s.best.ideal_margin == pytest.approx(continuous, rel=1e-6)
    v = config_verdict(cfg.with_gains(s.best.k1, s.best.k2), topo, continuous)
    assert s.best.margin == pytest.approx(v.delay_scale_margin, rel=1e-9)
    assert s.current.margin == pytest.approx(config_verdict(cfg, topo).delay_scale_margin)


def test_impossible_speed_limit_gives_no_suggestion() -> None:
    cfg = load_config(PHYSICAL)
    s = suggest_gains(cfg, max_speed=0.01, peak_speed=peak_speed_sim, grid=4)
    assert s.best is None
    assert "peak speed" in s.reason
