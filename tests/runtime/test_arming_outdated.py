"""A stable verdict that the fleet's ages have outgrown, with no newer one computed, stops
counting after OUTDATED_S (fleet.runtime.arming): the robots of a fleet whose elected
agent cannot keep up hold instead of driving on delays no verdict judged.

A standby agent's MarginWatch, fed diags and the elected agent's verdict messages on a
clock of the test's own (no worker, no thread: the checking thread's step is called)."""

from __future__ import annotations

import pytest

from fleet.config import parse_config
from fleet.control.holds import describe
from fleet.net.verdict import FleetVerdict
from fleet.runtime import arming
from fleet.runtime.arming import OUTDATED_S, MarginWatch

RING = """
[fleet]
name = "outdated"
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"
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
to = "r1"
delay = 0.05
both_ways = true
"""


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return round(self.t * 1e9)


class _Fleet:
    """The standby r2's watch, and what the fleet around it sends it each second."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.clock = _Clock()
        monkeypatch.setattr(arming, "time", self.clock)
        self.cfg = parse_config(RING, "ring3")
        self.watch = MarginWatch(self.cfg, "strict", "r2", alive=lambda rid: True)
        self.watch._leader = self.watch._elect(self.clock.t)  # r1, alive
        self.ages_ms = {(d.source, d.target): 60.0 for d in self.cfg.directed_links()}
        self.judged: dict[tuple[str, str], float] = {}
        self.computed_at = self.clock.t
        self.seq = 0

    def judge_now(self) -> None:
        """r1 computes a stable verdict on the ages as they are (as r2 hears them)."""
        ages, missing = self.watch.current_delays()
        assert not missing
        half = 0.5 / self.cfg.fleet.rate_hz
        self.judged = {k: a - half for k, a in ages.items()}
        self.computed_at = self.clock.t

    def second(self) -> None:
        self.clock.t += 1.0
        for robot in self.cfg.robot_ids:
            mine = {j: {"age_ms": a} for (j, r), a in self.ages_ms.items() if r == robot}
            self.watch.on_diag(robot, {"neighbours": mine})
        if self.judged:
            self.seq += 1
            self.watch.on_verdict(FleetVerdict(
                id="r1", seq=self.seq, t_ns=self.clock.time_ns(), basis="measured",
                stable=True, delay_scale_margin=1.6, rightmost_real=-0.5, computed_by="r1",
                age_s=self.clock.t - self.computed_at, verdicts=self.seq,
                delays=tuple((a, b, d) for (a, b), d in self.judged.items()), missing=()))
        self.watch._watch_outgrown(self.clock.t, self.watch.current_delays()[0])

    def reason(self) -> str:
        return self.watch.reason()


def test_a_verdict_outgrown_for_a_minute_with_none_newer_holds(
        monkeypatch: pytest.MonkeyPatch) -> None:
    f = _Fleet(monkeypatch)
    for _ in range(8):
        f.second()
    f.judge_now()
    for _ in range(5):
        f.second()
    assert f.reason() == ""  # stable, and it covers every age
    f.ages_ms[("r2", "r3")] = 100.0  # a link degrades; the elected agent does not keep up
    verdict = f.watch.verdict()
    assert verdict is not None
    waited = 0
    while f.watch._outgrowing(verdict, f.watch.current_delays()[0]) is None and waited < 5:
        f.second()
        waited += 1
    assert waited <= 2  # the median of three per-second ages counts it
    outgrown_at = f.clock.t
    while f.clock.t < outgrown_at + OUTDATED_S - 2.0:
        f.second()
        assert f.reason() == "", f.clock.t - outgrown_at
    for _ in range(3):
        f.second()
    why = f.reason()
    assert why.startswith("margin:outdated r2->r3 age "), why
    judged_ms = round((f.judged[("r2", "r3")] + 0.5 / f.cfg.fleet.rate_hz) * 1e3)
    assert judged_ms == 63 and f"judged at {judged_ms} ms" in why, why  # 60 ms's cell
    assert "held by the delay margin (arming = strict): the verdict is outdated" in describe(why)
    # a verdict on the new ages, and the robot may go again at once
    f.judge_now()
    f.second()
    assert f.reason() == ""


def test_a_newer_verdict_that_still_lags_restarts_the_wait(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The elected agent's ages may sit a cell below another agent's: its refreshes (every
    REFRESH_S) keep the fleet going, they are verdicts computed after the ages moved."""
    f = _Fleet(monkeypatch)
    for _ in range(8):
        f.second()
    f.judge_now()
    old = dict(f.judged)
    f.ages_ms[("r2", "r3")] = 100.0
    for _ in range(int(OUTDATED_S) - 20):
        f.second()
    refreshed_at = f.clock.t
    f.judged, f.computed_at = old, f.clock.t  # refreshed, on the elected's lower ages
    while f.clock.t < refreshed_at + OUTDATED_S - 2.0:
        f.second()
        assert f.reason() == "", f.clock.t - refreshed_at
    for _ in range(3):
        f.second()
    assert f.reason().startswith("margin:outdated r2->r3"), f.reason()


def test_ages_that_fall_or_stay_never_outdate_a_verdict(monkeypatch: pytest.MonkeyPatch) -> None:
    f = _Fleet(monkeypatch)
    for _ in range(8):
        f.second()
    f.judge_now()
    f.ages_ms = {k: 30.0 for k in f.ages_ms}
    for _ in range(int(2 * OUTDATED_S)):
        f.second()
        assert f.reason() == ""
