"""`fleet ping` and strict arming end to end, on `fleet demo`'s emulated fleet.

Real processes (emulator, netem proxies, one `fleet agent` per robot), real Zenoh on
loopback; `fleet ping` is run as a user runs it, with ``--endpoints`` into the running
demo (the demo's ``on_ready`` hook starts it once every agent is up).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console

from fleet.analysis.analyze import analyze
from fleet.analysis.formation import read_truth
from fleet.config import load_config, parse_config
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_demo import _assert_cleaned_up, _ring4  # noqa: E402


def _quiet() -> Console:
    return Console(file=StringIO(), width=120)


def _wait_moving(fleet: LocalFleet, timeout_s: float = 40.0, speed: float = 0.05) -> None:
    """Until some robot moves faster than ``speed`` (m/s) on the emulator's ground truth.
    Strict arming holds a fleet until its first verdict, which on a machine busy with
    other work came after more than the 4 s this test once waited ("the fleet never
    moved before the links were slowed", 1.82 cores busy, 0.05 stolen)."""
    path = fleet.truth_path
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            traj = read_truth(path, fleet.cfg.robot_ids)
            if traj.t.size and np.linalg.norm(traj.vel, axis=-1).max() > speed:
                return
        time.sleep(0.25)
    raise AssertionError(f"no robot moved faster than {speed} m/s in {timeout_s:g} s")


def _wait_links_up(fleet: LocalFleet, timeout_s: float = 30.0) -> None:
    """Until every agent's diag shows States from each of its in-neighbours: the demo
    is "up" once every agent's liveliness token is seen, which can be before every
    proxied pair has connected (a survey then finds the link down: its pings lost)."""
    from fleet.net.bus import Bus, isolated_config

    eps = list(json.loads(fleet.endpoints_path.read_text())["robots"].values())
    latest: dict[str, dict[str, Any]] = {}
    with Bus(fleet.cfg.key_prefix, None, isolated_config(["tcp/127.0.0.1:0"], eps)) as bus:
        bus.subscribe_diag(lambda rid, d: latest.__setitem__(rid, d))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            snap = dict(latest)
            if len(snap) == len(fleet.cfg.robots) and all(
                nb.get("states", 0) > 0 for d in snap.values()
                for nb in d.get("neighbours", {}).values()
            ):
                return
            time.sleep(0.2)
    raise AssertionError(f"the fleet's links did not all come up in {timeout_s:g} s")


def _ping(fleet: LocalFleet, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fleet.cli", "ping", "--config", str(fleet.config_path),
         "--endpoints", str(fleet.endpoints_path), "--json", *args],
        capture_output=True, text=True, timeout=60,
    )


@pytest.mark.timeout(150)
def test_ping_measures_the_physical_experiment_and_strict_arming_lets_it_go(
    tmp_path: Path,
) -> None:
    """The paper's physical experiment (77, 63, 68, 82 ms) with ``arming = "strict"``.

    In "clock" mode (one host: the clocks agree) each direction's delay comes back from
    netem within a millisecond or two, and k1 = 1, k2 = 1.4 are judged safe. The "rtt"
    reading takes the whole round trip (~160 ms) as the one-way delay: that is over this
    fleet's as-built margin (x1.15), so it says unsafe (exit 3) - which is why it is not
    the default.
    """
    base = load_config(PHYSICAL)
    cfg = base.model_copy(
        update={"safety": base.safety.model_copy(update={"arming": "strict"})}
    )
    pings: dict[str, subprocess.CompletedProcess[str]] = {}

    def on_ready(fleet: LocalFleet) -> None:
        _wait_links_up(fleet)
        # no gain search if it says unsafe: the margin's assertion below says that better
        # than a survey that runs into its timeout while the search goes on
        pings["clock"] = _ping(fleet, "--delay-estimate", "clock", "--no-suggest")
        pings["rtt"] = _ping(fleet, "--delay-estimate", "rtt", "--no-suggest")

    # strict arming starts the fleet only after the survey's verdict: 15 s left a slow
    # machine too little time to converge once
    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=20.0, console=_quiet(),
                       on_ready=on_ready)
    clock = pings["clock"]
    assert clock.returncode in (0, 3), clock.stderr
    report: dict[str, Any] = json.loads(clock.stdout)
    assert report["delay_estimate"] == "clock"
    # each direction's own delay, judged on the loop as built: the configured delays'
    # margin (x1.309) less what the proxy and Zenoh add to the mean of 20 samples (one
    # quiet run took the worst sample then: x1.054)
    assert report["delay_input"] == "one_way"
    configured = analyze(cfg)["delays"]["delay_scale_margin"]
    # A loaded host adds to the means it judges (the suite beside it once took the
    # margin to x0.78 of the configured one; the medians below stayed in their bounds):
    # the bound gives way by the most any link's mean, sampling period added, grew.
    grown = max((r["one_way_stats_ms"]["mean"] + r["sampling_ms"])
                / (r["configured_delay_s"] * 1e3 + r["sampling_ms"]) for r in report["links"])
    print("ping clock margin", report["delay_scale_margin"], "configured", configured,
          "links' means grew up to", round(grown, 3))
    assert 0.85 * configured / max(1.0, grown) <= report["delay_scale_margin"]
    assert report["delay_scale_margin"] <= 1.02 * configured
    for key in ("paper_tau_max", "exact_tau_max", "delay_scale_margin", "links"):
        assert key in report
    assert len(report["links"]) == len(cfg.directed_links())
    configured_ms = {(d.source, d.target): d.delay * 1e3 for d in cfg.directed_links()}
    # what this machine adds to every link at once (the proxies', Zenoh's and the clock
    # sync's wake-ups), measured on the links themselves: their median excess over the
    # configured delay (a quiet VM on a busy host: 2.7 ms on one link's median)
    common_ms = max(0.0, float(np.median([
        r["one_way_stats_ms"]["median"] - r["configured_delay_s"] * 1e3
        for r in report["links"]])))
    for row in report["links"]:
        want_ms = row["configured_delay_s"] * 1e3
        # The stamps are the agents' fleet clocks, which their clock sync aligns by a
        # two-way exchange: on a pair with two delays (r1 -> r2 77 ms, r2 -> r1 82 ms)
        # that reads half the difference as an offset once it has settled, and a
        # direction then measures up to that much off (CI: 79.53 ms on r1 -> r2).
        back_ms = configured_ms.get((row["to"], row["from"]), want_ms)
        skew_ms = abs(back_ms - want_ms) / 2.0
        # the proxy and two Zenoh hops add a few tenths of a ms; a loaded CI runner once
        # added 1.24 ms to a whole survey's median, so 2 ms beyond what every link got
        median = row["one_way_stats_ms"]["median"]
        assert want_ms - skew_ms <= median < want_ms + skew_ms + common_ms + 2.0, (
            row, common_ms)
        assert row["processing_ms"] > 0.0  # the receiving agent's own step time
        assert row["sampling_ms"] == 20.0
        assert row["lost"] == 0
        assert row["tau_s"] >= (want_ms + 20.0) / 1e3
    rtt = pings["rtt"]
    assert rtt.returncode == 3, rtt.stderr
    assert json.loads(rtt.stdout)["stable"] is False
    # strict arming waited for the verdict and then let the fleet form up
    assert summary["converged"] is True, summary
    for robot in summary["per_robot"].values():
        assert robot["state"] == "driving"
    _assert_cleaned_up(tmp_path / "run")


@pytest.mark.timeout(150)
def test_strict_arming_keeps_a_fleet_with_too_slow_links_still(tmp_path: Path) -> None:
    """0.40 s on every link of a 4-ring, 1.56 x the exact margin: `fleet ping` says
    unsafe (exit 3), and with ``arming = "strict"`` no robot moves; each one says which
    link and by how much."""
    cfg = parse_config(_ring4("strict", 0.40, 'arming = "strict"'), "ring4-strict")
    pings: list[subprocess.CompletedProcess[str]] = []

    def on_ready(fleet: LocalFleet) -> None:
        _wait_links_up(fleet)
        pings.append(_ping(fleet, "--delay-estimate", "half_rtt", "--no-suggest"))

    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=10.0, console=_quiet(),
                       on_ready=on_ready)
    assert pings[0].returncode == 3, pings[0].stderr
    report = json.loads(pings[0].stdout)
    assert report["stable"] is False and report["delay_scale_margin"] < 1.0
    for row in report["links"]:
        # (accuracy is tests/net/test_survey.py's; here 4 agents and the emulator load it:
        # the best sample is the link's fixed delay, the median once ran 62 ms over it
        # on a loaded machine - the scheduling of that moment, not the survey's error)
        assert row["lost"] == 0, row
        assert 400.0 <= row["one_way_stats_ms"]["min"] < 405.0, row
        assert row["one_way_stats_ms"]["median"] >= 400.0, row
    traj = read_truth(tmp_path / "run" / "truth.jsonl", cfg.robot_ids)
    moved = np.linalg.norm(traj.pos - traj.pos[0], axis=-1).max()
    assert moved < 0.02, moved  # UWB-free ground truth: the robots stayed put
    assert summary["converged"] is False
    for rid, robot in summary["per_robot"].items():
        assert str(robot["state"]).startswith("margin:lost"), (rid, robot)
        assert "over the margin" in str(robot["state"])
        log = (tmp_path / "run" / "logs" / f"agent-{rid}.log").read_text()
        assert "delay margin lost" in log
    _assert_cleaned_up(tmp_path / "run")


@pytest.mark.timeout(150)
def test_strict_arming_stops_the_fleet_when_the_margin_is_lost_while_moving(
    tmp_path: Path,
) -> None:
    """A 4-ring at 50 ms (margin x5) starts and moves; then every link is slowed to 400 ms
    through the netem control socket (x1.56 over the exact margin). Within a few seconds
    (1 s of diag, 2 s for the median of a link's last three ages to rise, a verdict at
    most every 5 s, computed by r1 and sent to the others)
    every robot holds on ``margin:lost`` and stays still to the end. The stale limit is
    1 s here, not 0.5: at 400 ms a State is already 0.42 s old when used, and a hiccup of
    80 ms on the way would hold a robot on ``neighbour_stale`` (checked before the margin)
    instead, as happened once in CI."""
    from sim_hw.netem_control import control, parse_address

    cfg = parse_config(
        _ring4("lose-margin", 0.05, 'arming = "strict"\nneighbour_stale_s = 1.0'), "ring4-lose"
    )
    slowed: list[float] = []

    def on_ready(fleet: LocalFleet) -> None:
        _wait_links_up(fleet)
        _wait_moving(fleet)
        time.sleep(1.0)  # moving for a while
        address = parse_address(json.loads(fleet.netem_path.read_text())["netem_control"])
        reply = control(address, {"cmd": "set", "link": "*", "forward": {"delay_ms": 400.0},
                                  "backward": {"delay_ms": 400.0}})
        assert reply["ok"] is True, reply
        slowed.append(time.time())

    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=25.0, console=_quiet(),
                       on_ready=on_ready)
    traj = read_truth(tmp_path / "run" / "truth.jsonl", cfg.robot_ids)
    speeds = np.linalg.norm(traj.vel, axis=-1).max(axis=1)  # fastest robot, per sample
    before = traj.t < slowed[0]
    assert speeds[before].max() > 0.05, "the fleet never moved before the links were slowed"
    still = speeds < 0.01
    # the first time after the slow-down from which every robot stays still to the end
    moving_after = np.nonzero(~still & ~before)[0]
    stopped_at = traj.t[moving_after[-1] + 1] if moving_after.size else slowed[0]
    print(f"held {stopped_at - slowed[0]:.1f} s after the links were slowed")
    assert stopped_at - slowed[0] < 15.0
    assert traj.t[-1] - stopped_at > 3.0  # and stayed still for the rest of the run
    for rid, robot in summary["per_robot"].items():
        assert str(robot["state"]).startswith("margin:lost"), (rid, robot)
        assert (robot["hold_reasons"] or {}).get("margin", 0) >= 1, robot
    _assert_cleaned_up(tmp_path / "run")
