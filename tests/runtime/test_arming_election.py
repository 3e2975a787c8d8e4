"""The fleet's one delay-margin verdict over real Zenoh sessions on loopback: who
computes it, who takes over when that agent goes, and what an agent does without a
fresh one (fleet.runtime.arming, fleet.net.verdict).

Three robots, each a real :class:`~fleet.net.bus.Bus` (its own session, free ports, a
full mesh), a :class:`~fleet.runtime.arming.MarginWatch` fed by the bus as an agent's
is (diags, verdicts, liveliness) and a thread publishing each robot's diag twice a
second with the ages at use the test chooses. No wall-clock speed is assumed: every
wait is a bounded poll.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest

from fleet.config import parse_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.diag import encode_diag
from fleet.net.verdict import FleetVerdict, decode_verdict, encode_verdict
from fleet.ops.launch import free_port
from fleet.runtime.arming import (
    CELL_FLOOR_S,
    VERDICT_STALE_S,
    MarginWatch,
    elect,
    quantize_up,
)

TRIANGLE = """
[fleet]
name = "electtest"
rate_hz = 50
[safety]
arming = "strict"
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"
[[links]]
from = "r1"
to = "r2"
delay = 0.04
both_ways = true
[[links]]
from = "r2"
to = "r3"
delay = 0.04
both_ways = true
[[links]]
from = "r3"
to = "r1"
delay = 0.04
both_ways = true
"""
IDS = ("r1", "r2", "r3")


@dataclass
class Robot:
    rid: str
    bus: Bus
    watch: MarginWatch
    alive: dict[str, bool] = field(default_factory=dict)


class Fleet:
    """Three buses and watches; :attr:`age_ms` is what every diag says of every link."""

    def __init__(self) -> None:
        self.cfg = parse_config(TRIANGLE, "triangle.toml")
        ports = [free_port() for _ in IDS]
        self.robots: dict[str, Robot] = {}
        self.age_ms = 50.0
        self.feeding: set[str] = set(IDS)
        self._stop = threading.Event()
        self._feeder = threading.Thread(target=self._feed, name="diag-feeder", daemon=True)
        ends = [f"tcp/127.0.0.1:{p}" for p in ports]
        for k, rid in enumerate(IDS):
            bus = Bus(self.cfg.key_prefix, rid, isolated_config([ends[k]], ends[:k])).open()
            alive: dict[str, bool] = {}
            watch = MarginWatch(self.cfg, "strict", rid, lambda r, a=alive: a.get(r) is True)
            bus.subscribe_alive(lambda r, up, a=alive: a.__setitem__(r, up))
            bus.subscribe_diag(watch.on_diag)
            bus.subscribe_verdicts(watch.on_verdict)
            self.robots[rid] = Robot(rid, bus, watch, alive)
        for r in self.robots.values():
            r.watch.start(r.bus.publish_verdict)
        self._feeder.start()

    def _feed(self) -> None:
        links = [(d.source, d.target) for d in self.cfg.directed_links()]
        while not self._stop.wait(0.5):
            for rid in list(self.feeding):
                nbs = {j: {"age_ms": self.age_ms} for j, i in links if i == rid}
                try:
                    self.robots[rid].bus.publish_diag(encode_diag({"id": rid, "neighbours": nbs}))
                except Exception:  # a bus the test closed
                    self.feeding.discard(rid)

    def close(self) -> None:
        self._stop.set()
        self._feeder.join(5.0)
        for r in self.robots.values():
            r.watch.stop()
            r.bus.close()


@pytest.fixture
def fleet() -> Iterator[Fleet]:
    f = Fleet()
    try:
        yield f
    finally:
        f.close()


def wait_for(pred: Callable[[], bool], what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def test_elect_takes_the_first_alive_robot_of_the_order() -> None:
    order = ("r1", "r2", "r3")
    assert elect(order, "r3", lambda r: True) == "r1"
    assert elect(order, "r3", lambda r: r == "r2") == "r2"
    assert elect(order, "r2", lambda r: False) == "r2"
    assert elect(order, "r1", lambda r: False) == "r1"


def test_verdict_message_round_trip_and_checks() -> None:
    v = FleetVerdict("r1", 3, 10**18, "measured", False, 0.8, 0.02, "r2", 1.5, 4,
                     (("r1", "r2", 0.0612),), ())
    back = decode_verdict(encode_verdict(v))
    assert back.delays == (("r1", "r2", pytest.approx(0.0612)),)
    assert (back.id, back.stable, back.computed_by, back.basis) == ("r1", False, "r2", "measured")
    bad = encode_verdict(FleetVerdict("r1", 1, 1, "measured", None, None, None, "r1", 0.0, 0,
                                      (), (("r1", "r2"),)))
    assert decode_verdict(bad).missing == (("r1", "r2"),)
    from fleet.net.messages import WireError

    with pytest.raises(WireError, match="inconsistent"):
        decode_verdict(encode_verdict(FleetVerdict(
            "r1", 1, 1, "measured", True, 1.2, None, "r1", 0.0, 0, (), (("r1", "r2"),))))
    with pytest.raises(WireError, match="not_map"):
        decode_verdict(b"\x01")


@pytest.mark.timeout(150)
def test_one_agent_computes_another_takes_over_and_a_stale_verdict_holds(
    fleet: Fleet,
) -> None:
    r1, r2, r3 = (fleet.robots[r] for r in IDS)
    # every agent elects r1; the others go by its verdict: first on the configured
    # delays, then (five diags later) on the measured ages
    wait_for(lambda: all(r.watch.leader == "r1" for r in (r1, r2, r3)), "all elect r1")
    wait_for(lambda: all((v := r.watch.verdict()) is not None and v.basis == "measured"
                         and v.stable is True for r in (r1, r2, r3)),
             "a stable verdict on the measured ages, everywhere")
    for r in (r2, r3):
        d = r.watch.diag()
        assert d["computed_by"] == "r1" and d["elected"] == "r1" and d["reason"] == ""
        assert r.watch.computed == 0  # only the elected agent computes
    assert r1.watch.computed >= 2  # the configured delays', then the measured ages'
    judged = r1.watch.verdict().delays[("r1", "r2")]  # type: ignore[union-attr]
    cell = quantize_up(0.050 + CELL_FLOOR_S) - CELL_FLOOR_S  # 50 ms, rounded up
    assert judged == pytest.approx(cell - 0.01)  # less half a period

    # the delays grow 4 x: r1 computes the new verdict, and everyone holds on it
    fleet.age_ms = 200.0
    wait_for(lambda: all((v := r.watch.verdict()) is not None and v.stable is False
                         for r in (r1, r2, r3)), "the margin is lost, everywhere")
    why = r3.watch.reason()
    assert why.startswith("margin:lost r") and "->r3" in why and "(measured)" in why, why
    assert "over the margin" in why
    assert r2.watch.computed == 0 and r3.watch.computed == 0

    # r1's agent goes (its token with it): r2 is elected and sends r1's verdict on at
    # once, so r3 is never without a fresh verdict; then r2's own: r1's in-links are
    # unmeasured now (its diag went with it), so the verdict is unknown
    fleet.feeding.discard("r1")
    r1.watch.stop()
    r1.bus.close()
    gone_at = time.monotonic()
    unknown = 0.0
    while r3.watch.diag()["elected"] != "r2" or r3.watch.verdict() is None:
        assert time.monotonic() - gone_at < 30.0, ("r2 did not take over", r3.watch.diag())
        if r3.watch.verdict() is None:
            unknown = max(unknown, time.monotonic() - gone_at)
        time.sleep(0.05)
    # (each watch checks every 0.2 s on its own: r2 may see r1 gone a check after r3)
    wait_for(lambda: r2.watch.leader == "r2", "r2 elects itself", timeout_s=10.0)
    assert unknown == 0.0, f"r3 went {unknown:.1f} s without a verdict at the takeover"
    wait_for(lambda: r3.watch.reason().startswith("margin:unmeasured r")
             and r3.watch.reason().endswith("->r1"), "r1's in-links unmeasured (r2's verdict)")
    assert r3.watch.diag()["computed_by"] == "r2"

    # r2's agent stops computing but keeps its token: r3 still elects it, hears no
    # verdict and, after the bound, holds saying whose verdict is stale
    r2.watch.stop()
    wait_for(lambda: r3.watch.verdict() is None, "r3's verdict goes stale",
             timeout_s=VERDICT_STALE_S + 10.0)
    assert r3.watch.leader == "r2"
    why = r3.watch.reason()
    assert why.startswith("margin:stale r2 "), why
    from fleet.control.holds import describe

    assert "no fresh delay-margin verdict" in describe(why) and "r2" in describe(why)
