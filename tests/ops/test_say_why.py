"""Robots that say why they do not drive, and a demo that says when the computer is too
slow.

* A robot whose tag is frozen from the start (the emulator's control socket, before its
  agent opens it): its agent says once a second that it waits for a position, its diag
  says "no position from the tag" with how long it held, and the summary's sentence for
  it says so (and its neighbours' sentences name it and carry its reason); once the
  tag answers, the fleet drives and the agent says it drives. Real agents, emulator and
  Zenoh, in this process.
* A whole ``fleet demo`` held by the delay margin (strict arming, 0.40 s links, 1.56 x
  the exact margin): every robot's summary sentence names the margin, in summary.json
  and in the printed summary.
* The emulated world falling behind, measured from a truth log: the one line of the
  summary.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from fleet.config import parse_config
from fleet.net.bus import Bus, isolated_config
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet, free_port
from fleet.ops.why import (
    LagWatch,
    machine_report,
    robot_why,
    state_words,
    too_slow_note,
    world_lag,
)
from fleet.recording.run_summary import summarize_recording
from fleet.runtime.agent import Agent
from sim_hw.emulator import EmulatedRobot, FleetEmulator
from sim_hw.emulator_control import EmulatorControlServer, control

# the demo tests' helpers, as tests/ops/test_ping_e2e.py takes them
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_demo import _assert_cleaned_up, _ring4

TRIANGLE = """
[fleet]
name = "saywhy"
rate_hz = 50
[[robots]]
id = "r1"
offset = [0.0, 0.0]
start = [1.2, 1.8]
[[robots]]
id = "r2"
offset = [0.5, 0.0]
start = [2.3, 2.0]
[[robots]]
id = "r3"
offset = [0.25, 0.45]
start = [1.6, 2.9]
[[links]]
from = "r1"
to = "r2"
both_ways = true
[[links]]
from = "r2"
to = "r3"
both_ways = true
[[links]]
from = "r3"
to = "r1"
both_ways = true
"""


def _wait_for(pred: Callable[[], bool], timeout_s: float, what: Callable[[], str]) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what()}"
        time.sleep(0.05)


def _safety(d: dict[str, Any] | None) -> dict[str, Any]:
    return dict((d or {}).get("safety") or {})


@pytest.mark.timeout(60)
def test_a_robot_whose_tag_is_frozen_from_the_start_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = parse_config(TRIANGLE, "saywhy")
    emu = FleetEmulator([EmulatedRobot(r.id, r.start) for r in cfg.robots],
                        [(a.id, a.pos) for a in cfg.uwb.anchors], seed=2)
    emu.start()
    server = EmulatorControlServer(emu).start()
    ports = [f"tcp/127.0.0.1:{free_port()}" for _ in cfg.robots]
    stop = threading.Event()
    threads: list[threading.Thread] = []
    errors: list[BaseException] = []
    diags: dict[str, dict[str, Any]] = {}
    bus: Bus | None = None
    try:
        reply = control(server.address, {"cmd": "freeze", "robot": "r1", "device": "uwb"})
        assert reply["ok"] is True and reply["robots"]["r1"]["uwb"]["sent"] == 0, reply
        devices = emu.devices()
        agents = [
            Agent(cfg, r.id, motor_url=devices[r.id]["motor"], uwb_url=devices[r.id]["uwb"],
                  zenoh=isolated_config([ports[i]], ports[:i]), freeze_gc=False,
                  device_wait_s=0.5)
            for i, r in enumerate(cfg.robots)
        ]

        def run(agent: Agent) -> None:
            try:
                agent.run(stop)
            except BaseException as exc:
                errors.append(exc)

        bus = Bus(cfg.key_prefix, None, isolated_config(["tcp/127.0.0.1:0"], ports)).open()
        bus.subscribe_diag(lambda rid, d: diags.__setitem__(rid, d))
        with caplog.at_level(logging.INFO, logger="fleet.runtime"):
            for a in agents:
                threads.append(threading.Thread(target=run, args=(a,), name=f"agent {a.robot_id}"))
                threads[-1].start()

            def held_for_the_tag() -> bool:
                snap = dict(diags)
                return (
                    len(snap) == 3
                    and _safety(snap["r1"]).get("reason") == "no_position"
                    and (_safety(snap["r1"]).get("held_s") or {}).get("no_position", 0) >= 2.0
                    and all("r1" in _safety(snap[r]).get("reason", "") for r in ("r2", "r3"))
                )

            _wait_for(held_for_the_tag, 30.0, lambda: json.dumps(
                {r: _safety(d) for r, d in diags.items()}))
            snap = dict(diags)
            r1 = _safety(snap["r1"])
            assert r1["driving"] is False and r1["drove"] is False, r1
            assert r1["why"].startswith("no position from the tag"), r1
            assert "polls timed out" in r1["why"], r1  # the tag's failed polls are named
            whys = {rid: robot_why(rid, snap) for rid in cfg.robot_ids}
            print(json.dumps(whys, indent=1))
            assert whys["r1"] is not None and "never drove: no position from the tag" in whys["r1"]
            for rid in ("r2", "r3"):
                why = whys[rid]
                assert why is not None and why.startswith("never drove:") and "r1" in why, why
                assert "r1: no position from the tag" in why, why  # r1's own reason, carried
            text, style = state_words(snap["r1"])
            assert text.startswith("waiting: no position from the tag") and style == "yellow"
            # the agent said what it waits for, once a second, not a line per tick
            said = [r.getMessage() for r in caplog.records
                    if r.getMessage().startswith("r1: waiting: no position from the tag")]
            held_s = r1["held_s"]["no_position"]
            assert 1 <= len(said) <= held_s + 3, (len(said), held_s)

            reply = control(server.address, {"cmd": "thaw", "robot": "r1", "device": "uwb"})
            assert reply["ok"] is True, reply
            _wait_for(lambda: all(_safety(diags.get(r)).get("driving") for r in cfg.robot_ids),
                      30.0, lambda: json.dumps({r: _safety(d) for r, d in diags.items()}))
            assert robot_why("r1", dict(diags)) is None
            assert _safety(diags["r1"])["drove"] is True
            drives = [r.getMessage() for r in caplog.records
                      if r.getMessage().startswith("r1: driving (")]
            assert len(drives) == 1, drives
    finally:
        stop.set()
        for t in threads:
            t.join(15.0)
        if bus is not None:
            bus.close()
        server.stop()
        emu.stop()
    assert not [t for t in threads if t.is_alive()]
    assert errors == []


@pytest.mark.timeout(150)
def test_a_fleet_held_by_the_margin_names_the_margin(tmp_path: Path) -> None:
    cfg = parse_config(
        _ring4("margin-why", 0.40, 'arming = "strict"\nneighbour_stale_s = 1.0'), "ring4-why"
    )
    seen: dict[str, dict[str, Any]] = {}

    def on_ready(fleet: LocalFleet) -> None:
        # until every robot holds on the verdict itself (not on start-up's clock sync)
        eps = list(json.loads(fleet.endpoints_path.read_text())["robots"].values())
        with Bus(cfg.key_prefix, None, isolated_config(["tcp/127.0.0.1:0"], eps)) as bus:
            bus.subscribe_diag(lambda rid, d: seen.__setitem__(rid, d))
            _wait_for(
                lambda: len(seen) == 4 and all(
                    _safety(d).get("reason", "").startswith("margin:lost")
                    for d in dict(seen).values()),
                60.0, lambda: json.dumps({r: _safety(d).get("reason") for r, d in seen.items()}),
            )

    out = StringIO()
    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=2.0,
                       console=Console(file=out, width=200), on_ready=on_ready)
    printed = out.getvalue()
    print(printed[-3000:])
    assert summary["converged"] is False
    assert summary == json.loads((tmp_path / "run" / "summary.json").read_text())
    for rid, robot in summary["per_robot"].items():
        why = robot["why"]
        assert why is not None and why.startswith("never drove: held by the delay margin"), (
            rid, robot)
        assert "over the margin" in why and robot["drove"] is False
        assert robot["held_s"]["margin"] > 0.5, robot
        assert robot["hold_reasons"] == {}  # it never drove: no hold began while driving
    # the printed summary says it too, a line per robot (each names its own worst link)
    lines = [ln for ln in printed.splitlines() if "held by the delay margin" in ln]
    assert sorted(ln.split(":", 1)[0] for ln in lines) == ["r1", "r2", "r3", "r4"], lines
    assert summary["machine"]["emulator_behind_s"] is not None
    # and the recording says it: fleet replay --summary, from the diags it holds
    holds = summarize_recording(summary["mcap"])["holds"]
    assert sorted(holds) == ["r1", "r2", "r3", "r4"], holds
    for rid, h in holds.items():
        assert h["driving"] is False and h["drove"] is False, (rid, h)
        assert h["why"].startswith("held by the delay margin"), (rid, h)
    _assert_cleaned_up(tmp_path / "run")


def _truth(path: Path, rows: list[tuple[float, float]]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for wall, world in rows:
            f.write(json.dumps({"t_ns": int(wall * 1e9), "world_s": world,
                                "robots": {"r1": [0, 0, 0, 0, 0]}}) + "\n")
        f.write('{"t_ns": 1')  # the writer's torn last line


def test_the_emulator_falling_behind_is_measured_and_said(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    # 30 s of wall clock over which the world advanced 25.5 s: 4.5 s behind
    _truth(truth, [(1000.0 + k, 3.0 + k * 25.5 / 30) for k in range(31)])
    lag = world_lag(truth)
    assert lag is not None and lag.behind_s == pytest.approx(4.5) and lag.span_s == 30.0
    assert LagWatch(truth).behind_s() == pytest.approx(4.5)
    until = world_lag(truth, until_wall_s=1010.0)  # the run ended there
    assert until is not None and until.behind_s == pytest.approx(1.5)
    assert too_slow_note(4.5, 16, "ring of 16") == (
        "the emulator fell 4.5 s behind: this machine is too slow for 16 robots; "
        "try --robots 8, or close other programs")
    assert too_slow_note(0.3, 16, "ring of 16") is None  # one dropped backlog is not that
    report = machine_report(lag, {"r1": {"loop": {"loops": 100, "overruns": 7}}}, 16,
                            "ring of 16")
    assert report["too_slow"] is True and report["loop_overrun_share"] == 0.07
    assert report["note"].startswith("the emulator fell 4.5 s behind")
    # a robot that waited for its tag: the late emulator is named beside it
    why = robot_why("r1", {"r1": {"safety": {"driving": False, "reason": "no_position",
                                             "drove": False, "for_s": 12.0}}}, behind_s=4.5)
    assert why == ("never drove: no position from the tag yet (for 12 s); "
                   "the emulator fell 4.5 s behind")
    # a robot without any diag: its agent's exit and last line about it
    gone = robot_why("r2", {}, exit_code=1, log_text=(
        "x INFO r1: waiting: ...\nfleet: r2: /dev/pts/9: no reply to CONFIGURE after 9 "
        "attempts\n"))
    assert gone is not None and gone.startswith("its agent exited (code 1) before it reported")
    assert "no reply to CONFIGURE" in gone
    assert world_lag(tmp_path / "none.jsonl") is None
    assert LagWatch(tmp_path / "none.jsonl").behind_s() is None
