"""fleet.runtime.arming.MarginWatch: the online verdict on the fleet's ages at use, fed with
diag maps as the bus delivers them (its worker process is real)."""

from __future__ import annotations

import logging
import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet.config import parse_config
from fleet.runtime.arming import CELL_FLOOR_S, GRID_RATIO, MARGIN_CAP, MarginWatch, quantize_up

RING = """
[fleet]
name = "armtest"
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"
[[robots]]
id = "r4"
[[links]]
from = "r1"
to = "r2"
delay = 0.05
both_ways = true
[[links]]
from = "r2"
to = "r3"
delay = 0.05
both_ways = true
[[links]]
from = "r3"
to = "r4"
delay = 0.05
both_ways = true
[[links]]
from = "r4"
to = "r1"
delay = 0.05
both_ways = true
"""


@given(st.floats(min_value=1e-6, max_value=100.0))
def test_quantize_up_is_the_top_of_a_five_percent_cell(tau: float) -> None:
    q = quantize_up(tau)
    assert tau <= q * (1 + 1e-9) and q < tau * GRID_RATIO * (1 + 1e-9)
    assert quantize_up(q) == pytest.approx(q)


def _feed(watch: MarginWatch, age_ms: float) -> None:
    for i in range(1, 5):
        me, left, right = f"r{i}", f"r{(i - 2) % 4 + 1}", f"r{i % 4 + 1}"
        watch.on_diag(me, {"id": me, "neighbours": {left: {"age_ms": age_ms},
                                                    right: {"age_ms": age_ms}}})


def _wait(
    watch: MarginWatch, pred: object, age_ms: float | None = None, timeout_s: float = 60.0
) -> None:
    """Until the verdict satisfies ``pred``, re-sending every robot's diag with ``age_ms``
    twice a second as the agents do once a second (older than 5 s, an age is unknown)."""
    deadline = time.monotonic() + timeout_s
    next_feed = 0.0
    while time.monotonic() < deadline:
        if age_ms is not None and time.monotonic() >= next_feed:
            _feed(watch, age_ms)
            next_feed = time.monotonic() + 0.5
        v = watch.verdict()
        if v is not None and pred(v):  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"no such verdict in {timeout_s} s: {watch.verdict()}")


@pytest.mark.timeout(120)
def test_warn_mode_judges_the_configured_then_the_measured_delays_and_logs_the_loss(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Without a robot id the watch computes every verdict itself (the election is
    tests/runtime/test_arming_election.py's): the configured delays' verdict until every
    link has its ages, then fleet monitor's verdict on the ages at use (as built)."""
    from fleet.analysis.margin import analyze_measured

    cfg = parse_config(RING, "ring.toml")
    watch = MarginWatch(cfg, "warn").start()
    try:
        # one link measured: the configured delays are judged meanwhile
        watch.on_diag("r2", {"id": "r2", "neighbours": {"r1": {"age_ms": 60.0}}})
        _wait(watch, lambda v: v.basis == "configured" and v.stable is True)
        assert watch.reason() == ""
        # hostile values are ignored, never used
        watch.on_diag("r3", {"id": "r3", "neighbours": {"r2": {"age_ms": math.nan}}})
        watch.on_diag("r3", {"id": "r3", "neighbours": {"r2": {"age_ms": True}}})
        watch.on_diag("r3", {"id": "r3", "neighbours": "not a map"})
        _wait(watch, lambda v: v.basis == "measured" and v.stable is True, 60.0)
        v = watch.verdict()
        assert v is not None and v.delay_scale_margin is not None
        cell = quantize_up(0.060 + CELL_FLOOR_S) - CELL_FLOOR_S  # 60 ms, rounded up
        # fleet monitor's verdict, its margin searched as far as the arming's
        want = analyze_measured(cfg, dict.fromkeys(watch.links, cell), "age_at_use",
                                margin_cap=MARGIN_CAP)["delays"]["delay_scale_margin"]
        assert v.delay_scale_margin == pytest.approx(want)
        assert v.explain("r2") == ""
        with caplog.at_level(logging.WARNING, logger="fleet.runtime.arming"):
            _wait(watch, lambda v: v.stable is False, 400.0)  # far over the margin
        v = watch.verdict()
        assert v is not None and v.delay_scale_margin is not None and v.delay_scale_margin < 1
        why = v.explain("r2")
        assert why.startswith("margin:lost r") and "->r2" in why and "over the margin" in why
        assert "(measured)" in why
        assert any("delay margin lost" in r.getMessage() and "warning only" in r.getMessage()
                   for r in caplog.records)
        # a link that stops being measured makes the verdict unknown again
        _wait(watch, lambda v: v.stable is None and bool(v.missing), timeout_s=30.0)
        assert watch.reason().startswith("margin:unmeasured r")
    finally:
        watch.stop()


def test_off_mode_computes_nothing() -> None:
    cfg = parse_config(RING, "ring.toml")
    watch = MarginWatch(cfg, "off").start()
    _feed(watch, 60.0)
    time.sleep(0.3)
    assert watch.verdict() is None and watch.computed == 0
    assert watch.diag()["reason"] == "" and watch.diag()["elected"] is None
    watch.stop()


def test_strict_is_the_default() -> None:
    assert parse_config(RING, "ring.toml").safety.arming == "strict"
