"""fleet.runtime.arming.MarginWatch: the online verdict on the fleet's measured delays, fed with
diag maps as the bus delivers them (its worker process is real)."""

from __future__ import annotations

import logging
import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet.config import parse_config
from fleet.runtime.arming import GRID_RATIO, MarginWatch, quantize_up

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
# exact uniform margin of this ring with k1 = 1, k2 = 1.4, zeta in [1, 2]: 0.158 s


@given(st.floats(min_value=1e-6, max_value=100.0))
def test_quantize_up_is_the_top_of_a_five_percent_cell(tau: float) -> None:
    q = quantize_up(tau)
    assert tau <= q * (1 + 1e-9) and q < tau * GRID_RATIO * (1 + 1e-9)
    assert quantize_up(q) == pytest.approx(q)


def _feed(watch: MarginWatch, tau_ms: float) -> None:
    for i in range(1, 5):
        me, left, right = f"r{i}", f"r{(i - 2) % 4 + 1}", f"r{i % 4 + 1}"
        watch.on_diag(me, {"id": me, "neighbours": {left: {"tau_ms": tau_ms},
                                                    right: {"tau_ms": tau_ms}}})


def _wait(
    watch: MarginWatch, pred: object, tau_ms: float | None = None, timeout_s: float = 30.0
) -> None:
    """Until the verdict satisfies ``pred``, re-sending every robot's diag with ``tau_ms``
    twice a second as the agents do once a second (older than 5 s, a delay is unknown)."""
    deadline = time.monotonic() + timeout_s
    next_feed = 0.0
    while time.monotonic() < deadline:
        if tau_ms is not None and time.monotonic() >= next_feed:
            _feed(watch, tau_ms)
            next_feed = time.monotonic() + 0.5
        v = watch.verdict()
        if v is not None and pred(v):  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"no such verdict in {timeout_s} s: {watch.verdict()}")


@pytest.mark.timeout(90)
def test_warn_mode_judges_the_measured_delays_and_logs_the_loss(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = parse_config(RING, "ring.toml")
    watch = MarginWatch(cfg, "warn").start()
    try:
        # one link unmeasured: no verdict yet, and the reason says which
        watch.on_diag("r2", {"id": "r2", "neighbours": {"r1": {"tau_ms": 60.0}}})
        _wait(watch, lambda v: v.stable is None)
        assert watch.verdict().explain("r2").startswith("margin:unmeasured")  # type: ignore[union-attr]
        # hostile values are ignored, never used
        watch.on_diag("r3", {"id": "r3", "neighbours": {"r2": {"tau_ms": math.nan}}})
        watch.on_diag("r3", {"id": "r3", "neighbours": "not a map"})
        _wait(watch, lambda v: v.stable is True, 60.0)
        v = watch.verdict()
        assert v is not None and v.delay_scale_margin is not None
        assert 2.0 < v.delay_scale_margin < 3.0  # 0.158 s / 0.063 s (60 ms rounded up)
        assert v.explain("r2") == ""
        with caplog.at_level(logging.WARNING, logger="fleet.runtime.arming"):
            _wait(watch, lambda v: v.stable is False, 400.0)  # x2.5 over the margin
        v = watch.verdict()
        assert v is not None and v.delay_scale_margin is not None and v.delay_scale_margin < 1
        why = v.explain("r2")
        assert why.startswith("margin:lost r") and "->r2" in why and "over the margin" in why
        assert any("delay margin lost" in r.getMessage() and "warning only" in r.getMessage()
                   for r in caplog.records)
    finally:
        watch.stop()


def test_off_mode_computes_nothing() -> None:
    cfg = parse_config(RING, "ring.toml")
    watch = MarginWatch(cfg, "off").start()
    _feed(watch, 60.0)
    time.sleep(0.3)
    assert watch.verdict() is None and watch.computed == 0
    watch.stop()
