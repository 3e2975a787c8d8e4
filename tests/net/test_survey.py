"""The link survey (fleet.net.survey, fleet.ops.ping_report) against delays injected by netem.

Two robots' Bus sessions, r1 and r2, whose only connection goes through a
``sim_hw.netem.Proxy`` (r2 connects to the proxy, which forwards to r1; scouting off).
Each runs a real SurveyResponder on its Zenoh queryable; a third session, the
operator's, connects to both directly and asks for the surveys as ``fleet ping`` does.

Directions: the proxy's ``forward`` carries r2 -> r1 bytes, ``backward`` r1 -> r2. r2's
survey is of the link r1 -> r2 (r2 uses r1's States): r2 pings r1 and the reply comes
back r1 -> r2, so that link's true one-way delay is ``backward``; r1's survey is of
r2 -> r1, whose delay is ``forward``.

Stand-in: no control loop runs here, so each responder reports a fixed step time
(``PROCESSING_MS``) in place of the agent's measured one; the agents' real figure is
covered by tests/ops/test_ping_e2e.py.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import pytest

from fleet.config import parse_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.link_delays import link_report
from fleet.net.messages import survey_key
from fleet.net.survey import SurveyError, SurveyRequest, SurveyResponder, request_surveys
from fleet.ops.launch import free_port
from fleet.ops.ping_report import ping_report
from sim_hw.netem import Impairment, Proxy

LOCALHOST = "127.0.0.1"
PREFIX = "fleet/surveytest"
PROCESSING_MS = 2.5
pytestmark = pytest.mark.timeout(60)

PAIR_TOML = """
[fleet]
name = "surveytest"
rate_hz = 50
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[links]]
from = "r1"
to = "r2"
delay = {delay}
both_ways = true
"""


@dataclass
class Pair:
    r1: Bus
    r2: Bus
    operator: Bus
    proxy: Proxy
    responders: dict[str, SurveyResponder]

    def survey(self, request: SurveyRequest, robots: tuple[str, ...] = ("r1", "r2")) -> Any:
        return request_surveys(self.operator, robots, request, timeout_s=20.0)


def _processing() -> dict[str, Any]:
    return {"p50": PROCESSING_MS / 2, "p99": PROCESSING_MS, "max": PROCESSING_MS, "n": 100}


@contextmanager
def survey_pair(
    forward: Impairment,
    backward: Impairment,
    *,
    clock_r1: Callable[[], int] = time.time_ns,
    clock_r2: Callable[[], int] = time.time_ns,
) -> Iterator[Pair]:
    ep1, ep2 = f"tcp/{LOCALHOST}:{free_port()}", f"tcp/{LOCALHOST}:{free_port()}"
    proxy = Proxy(LOCALHOST, int(ep1.rsplit(":", 1)[1]), forward=forward, backward=backward,
                  seed=1)
    opened: list[Any] = []
    try:
        proxy.start()
        opened.append(proxy)
        r1 = Bus(PREFIX, "r1", isolated_config([ep1], []), clock=clock_r1).open()
        opened.append(r1)
        r2 = Bus(PREFIX, "r2", isolated_config([ep2], [proxy.endpoint]), clock=clock_r2).open()
        opened.append(r2)
        operator = Bus(PREFIX, None, isolated_config([], [ep1, ep2])).open()
        opened.append(operator)
        responders = {}
        for bus, peer in ((r1, "r2"), (r2, "r1")):
            responder = SurveyResponder(
                bus, (peer,), control_rate_hz=50.0, processing=_processing,
                ages=lambda: {},
            ).start()
            opened.append(responder)
            responders[bus.robot_id or ""] = responder
        # the proxied connection is up once r2 can ping r1
        deadline = time.monotonic() + 10.0
        while r2.ping("r1", 1.0) is None:
            assert time.monotonic() < deadline, "r1 and r2 never connected through the proxy"
        yield Pair(r1, r2, operator, proxy, responders)
    finally:
        for thing in reversed(opened):
            (thing.stop if isinstance(thing, Proxy | SurveyResponder) else thing.close)()


@dataclass
class PathLatency:
    """The path's best (minimum) latency each way, ms."""

    back_ms: float  # the reply's way (one_way in "clock" mode)
    forward_ms: float  # the query's way: it also holds part of session.get() (fleet.net.bus)


@pytest.fixture(scope="module")
def path() -> PathLatency:
    """The path's own one-way latency, measured alongside: the proxy with no delay and
    two Zenoh hops (each way's best sample, ms). The tests below judge what netem adds,
    within a millisecond, on top of it, on each link's best sample too: netem's delay
    is fixed and queueing only adds to it, so the minimum is what the link is. (The
    medians were judged before: under load they ran 3.9 and 5.5 ms over a delay whose
    path median had been 1.7 ms a minute earlier - the scheduling of that moment, not
    the survey's error.)"""
    none = Impairment(delay_ms=0.0)
    with survey_pair(none, none) as pair:
        answers, _ = pair.survey(SurveyRequest(samples=20, warmup_s=0.1))
    row = link_report(answers["r2"].links["r1"], "clock", 20.0, 0.0)
    out = PathLatency(row["one_way_stats_ms"]["min"], row["forward_ms"]["min"])
    assert 0.0 < out.back_ms < 5.0 and 0.0 < out.forward_ms < 5.0, row
    return out


@pytest.fixture(scope="module")
def path_ms(path: PathLatency) -> float:
    """Either way's path latency, the larger (for the modes that mix both ways)."""
    return max(path.back_ms, path.forward_ms)


def _cfg(delay: float) -> Any:
    return parse_config(PAIR_TOML.format(delay=delay), "pair.toml")


@pytest.mark.parametrize("delay_ms", [10.0, 40.0, 80.0])
def test_symmetric_links_measured_within_a_millisecond(delay_ms: float, path_ms: float) -> None:
    imp = Impairment(delay_ms=delay_ms)
    with survey_pair(imp, imp) as pair:
        answers, failures = pair.survey(SurveyRequest(samples=10, warmup_s=0.1))
    assert failures == {}
    cfg = _cfg(delay_ms / 1e3)
    for mode in ("half_rtt", "rtt", "clock"):
        report = ping_report(cfg, answers, mode)
        assert report["delay_estimate"] == mode
        for row in report["links"]:
            assert row["samples"] == 10 and row["lost"] == 0
            assert delay_ms <= row["one_way_stats_ms"]["min"] < delay_ms + path_ms + 1.0, row
            assert 2 * delay_ms <= row["rtt_ms"]["min"] < 2 * (delay_ms + path_ms + 1.0), row
            assert row["one_way_stats_ms"]["median"] >= delay_ms, row  # never early
            assert abs(row["offset_ms"]) < 1.0, row  # one host, one clock
            assert row["sampling_ms"] == 20.0 and row["processing_ms"] == PROCESSING_MS
            want = {"rtt": row["rtt_ms"]["mean"], "half_rtt": row["rtt_ms"]["mean"] / 2,
                    "clock": row["one_way_stats_ms"]["mean"]}[mode]
            assert row["one_way_ms"] == pytest.approx(want, abs=1e-3)
            assert row["tau_s"] == pytest.approx((want + 20.0 + PROCESSING_MS) / 1e3, abs=1e-5)
            assert row["paper_tau_s"] == pytest.approx(
                (row["rtt_ms"]["max"] + PROCESSING_MS) / 1e3, abs=1e-5
            )


def test_asymmetric_pair_clock_mode_sees_each_direction(path: PathLatency) -> None:
    """10 ms r2 -> r1, 40 ms r1 -> r2. On one host the clocks agree, so "clock" gets each
    direction; the RTT-based modes can only see the mean (25 ms) and say so."""
    with survey_pair(Impairment(delay_ms=10.0), Impairment(delay_ms=40.0)) as pair:
        answers, failures = pair.survey(SurveyRequest(samples=10, warmup_s=0.1))
    assert failures == {}
    cfg = _cfg(0.025)
    clock = {(r["from"], r["to"]): r for r in ping_report(cfg, answers, "clock")["links"]}
    top = max(path.back_ms, path.forward_ms) + 1.0
    assert 40.0 <= clock[("r1", "r2")]["one_way_stats_ms"]["min"] < 40.0 + path.back_ms + 1
    assert 10.0 <= clock[("r2", "r1")]["one_way_stats_ms"]["min"] < 10.0 + path.back_ms + 1
    # and the other direction of each exchange (the query's way) is the other delay
    assert 10.0 <= clock[("r1", "r2")]["forward_ms"]["min"] < 10.0 + path.forward_ms + 1
    half = ping_report(cfg, answers, "half_rtt")
    assert half["delay_estimate"] == "half_rtt"
    way_ms = {("r2", "r1"): 10.0, ("r1", "r2"): 40.0}  # the reply's way; the query's the other
    for row in half["links"]:
        # half the round trip of one exchange is the mean of its two ways, which clock
        # mode measured on the same exchanges: beyond the path's own latency, what this
        # machine added to both at that moment (their medians' excess; a quiet VM on a
        # busy host once held all ten exchanges 2.9 ms late, past the path measured at
        # the module's start)
        same = clock[(row["from"], row["to"])]
        back = way_ms[(row["from"], row["to"])]
        late = ((same["one_way_stats_ms"]["median"] - back)
                + (same["forward_ms"]["median"] - (50.0 - back))) / 2.0
        assert 25.0 <= row["one_way_stats_ms"]["min"] < 25.0 + max(top, late + 1.0), (
            row, late)
        assert row["forward_ms"] is None
        # NTP reads the asymmetry as a clock offset of half of it (15 ms)
        assert abs(abs(row["offset_ms"]) - 15.0) < 1.0, row


def test_jitter_is_bracketed_by_max_and_p99() -> None:
    """20 ms +- 5 ms uniform each way: the one-way samples stay inside [15, 25] ms (plus
    the path's fraction of a ms) and the worst of them reaches the upper part."""
    imp = Impairment(delay_ms=20.0, jitter_ms=5.0)
    with survey_pair(imp, imp) as pair:
        answers, _ = pair.survey(SurveyRequest(samples=40, warmup_s=0.0, rate_hz=50.0))
    link = answers["r2"].links["r1"]
    row = link_report(link, "clock", 20.0, 0.0)
    ow = row["one_way_stats_ms"]
    t = np.array(link.times, dtype=np.int64)
    back = (t[:, 3] - t[:, 2]) / 1e6
    # Nothing arrives before the impairment lets it go. The upper edge is the proxy's
    # and Zenoh's scheduling on top of it: a loaded 2-core CI runner once held two
    # samples for 40 ms more, so up to a tenth of them may lie beyond it.
    assert back.min() >= 15.0 - 0.5, ow
    assert np.count_nonzero(back <= 25.0 + 1.5) >= 0.9 * len(back), back
    assert ow["min"] < 19.0 and np.percentile(back, 90) > 21.0, back
    assert ow["p99"] <= ow["max"] == pytest.approx(back.max(), abs=1e-3), ow
    # the verdict takes the samples' mean, the statistic of the ages the arming judges
    assert row["one_way_ms"] == pytest.approx(back.mean(), abs=1e-3) == ow["mean"]


@pytest.mark.parametrize("offset_s", [2.0, -2.0])
def test_clock_offset_is_estimated_and_one_way_stays_right(
    offset_s: float, path_ms: float
) -> None:
    """r2's clock runs ``offset_s`` off (a robot without NTP). RTT-based one-way delays
    and the offsets are right to a millisecond; "clock" mode warns that the clocks
    disagree and refuses the negative one-way delay the offset makes."""
    shift = round(offset_s * 1e9)
    imp = Impairment(delay_ms=30.0)
    with survey_pair(imp, imp, clock_r2=lambda: time.time_ns() + shift) as pair:
        answers, _ = pair.survey(SurveyRequest(samples=10, warmup_s=0.1))
    cfg = _cfg(0.03)
    report = ping_report(cfg, answers, "half_rtt")
    rows = {(r["from"], r["to"]): r for r in report["links"]}
    # offset = the pinged robot's clock minus the surveying robot's
    assert abs(rows[("r1", "r2")]["offset_ms"] + offset_s * 1e3) < 1.0
    assert abs(rows[("r2", "r1")]["offset_ms"] - offset_s * 1e3) < 1.0
    for row in rows.values():
        assert 30.0 <= row["one_way_stats_ms"]["min"] < 30.0 + path_ms + 1.0, row
    assert report["warnings"] == []
    with pytest.raises(SurveyError, match="clocks are not synchronised"):
        ping_report(cfg, answers, "clock")


def test_missing_agent_and_busy_or_bad_requests_are_refused() -> None:
    imp = Impairment(delay_ms=150.0)
    with survey_pair(imp, imp) as pair:
        # r3 does not exist: named, with the timeout, after it
        answers, failures = request_surveys(
            pair.operator, ("r3",), SurveyRequest(samples=1, warmup_s=0.0), timeout_s=1.0
        )
        assert answers == {} and "r3 did not answer within 1 s" in failures["r3"]
        # a bad request gets an error reply, not silence
        replies = pair.operator.query(
            survey_key(PREFIX, "r1"), msgpack.packb({"samples": -1}), 5.0
        )
        assert len(replies) == 1 and replies[0][1] is None
        assert "bad survey request" in str(replies[0][2])
        # one survey at a time: a second request while the first runs is refused
        slow = SurveyRequest(samples=10, warmup_s=0.0, rate_hz=10.0)
        first: list[Any] = []
        t = threading.Thread(target=lambda: first.append(pair.survey(slow, ("r2",))))
        t.start()
        time.sleep(0.3)
        answers, failures = pair.survey(SurveyRequest(samples=1, warmup_s=0.0), ("r2",))
        t.join(20.0)
        assert "already running" in failures["r2"], failures
        assert first and "r2" in first[0][0]
        assert pair.responders["r2"].refused == 1


def test_survey_is_paced_and_pipelined() -> None:
    """20 samples at 25/s on a 100 ms RTT link: pinging one after the other would take
    20 x 0.1 = 2 s; paced and pipelined it takes 20/25 s plus one RTT."""
    imp = Impairment(delay_ms=50.0)
    with survey_pair(imp, imp) as pair:
        before = pair.proxy.stats()
        start = time.monotonic()
        answers, _ = pair.survey(SurveyRequest(samples=20, warmup_s=0.0, rate_hz=25.0))
        took = time.monotonic() - start
        after = pair.proxy.stats()
    # the pings went through the proxy (both surveys: 2 x 20 pings each way)
    assert after.bytes_forward - before.bytes_forward > 40 * 20
    assert after.bytes_backward - before.bytes_backward > 40 * 20
    assert answers["r2"].links["r1"].lost == 0
    times = np.array(answers["r2"].links["r1"].times)
    gaps = np.diff(times[:, 0]) / 1e6
    # every send 40 ms after the previous one (to the scheduler's precision)
    assert np.median(gaps) == pytest.approx(40.0, abs=2.0)
    assert gaps.min() > 30.0
    assert took < 2.0, took


THREE_TOML = """
[fleet]
name = "surveytest"
rate_hz = 50
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"
[[links]]
from = "r1"
to = "r2"
delay = 0.02
both_ways = true
[[links]]
from = "r2"
to = "r3"
delay = 0.02
"""


def _endpoints_file(tmp_path: Any, pair: Pair) -> str:
    """An endpoints.json naming the pair's two sessions (as `fleet demo` writes it)."""
    import json

    eps = {}
    for rid, bus in (("r1", pair.r1), ("r2", pair.r2)):
        listen = bus._config.get_json("listen/endpoints")
        eps[rid] = json.loads(listen)[0]
    path = tmp_path / "endpoints.json"
    path.write_text(json.dumps({"robots": eps}))
    return str(path)


def test_fleet_ping_cli_table_json_and_a_missing_agent(
    tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    """The command itself: the table, --json, and exit 1 naming the robot that did not
    answer (r3 has an in-link but no agent)."""
    import json

    from fleet.cli.main import main

    imp = Impairment(delay_ms=20.0)
    with survey_pair(imp, imp) as pair:
        endpoints = _endpoints_file(tmp_path, pair)
        cfg_path = tmp_path / "pair.toml"
        cfg_path.write_text(PAIR_TOML.format(delay=0.02))
        code = main(["ping", "--config", str(cfg_path), "--endpoints", endpoints, "-n", "5",
                     "--delay-estimate", "half_rtt", "--json"])
        out = json.loads(capsys.readouterr().out)
        assert code == 0 and out["stable"] is True
        assert {(r["from"], r["to"]) for r in out["links"]} == {("r1", "r2"), ("r2", "r1")}
        for key in ("paper_tau_max", "exact_tau_max", "stable", "delay_scale_margin"):
            assert key in out
        for row in out["links"]:
            for key in ("rtt_ms", "one_way_ms", "processing_ms", "tau_s"):
                assert key in row
            assert set(row["rtt_ms"]) >= {"min", "median", "max"}
        code = main(["ping", "--config", str(cfg_path), "--endpoints", endpoints, "-n", "5"])
        table = capsys.readouterr().out
        assert code == 0 and "r1->r2" in table and "stable" in table and "rtt" in table
        three = tmp_path / "three.toml"
        three.write_text(THREE_TOML)
        code = main(["ping", "--config", str(three), "--endpoints", endpoints, "-n", "3",
                     "--timeout", "2"])
        # (the file's robots have no starts: the config warns that they share one)
        err = "\n".join(ln for ln in capsys.readouterr().err.strip().splitlines()
                        if ": warning: " not in ln)
        assert code == 1
        assert "r3 did not answer within 2 s" in err and len(err.splitlines()) == 1
    code = main(["ping", "--config", str(cfg_path), "--size", "100000"])
    assert code == 2 and "--size" in capsys.readouterr().err
