"""`fleet demo` end to end: real processes (emulator, netem, one agent per robot), real
Zenoh on loopback, real ptys, judged on the emulator's ground truth.

Each test runs one demo of 12-20 s of motion and then checks that nothing of it is left:
no process whose command line names the run directory, no pty device path, no agent
port still listening. Times are bounded by pytest-timeout; nothing depends on how fast
the machine is beyond a startup timeout of a minute.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console

from fleet.analysis.formation import MOVED_M, read_truth
from fleet.config import parse_config
from fleet.ops.demo import run_demo

ROOT = Path(__file__).resolve().parents[2]

# An undirected 4-ring, equal 50 ms delays (exact margin 0.256 s at zeta = 1), starts on a
# larger square around the formation so that no two paths cross (the separation guard,
# which the model does not have, stays out of it), limits that do not bind.
RING4 = """
[fleet]
name = "{name}"
rate_hz = 50
noise_bound = 1.0
noise_floor = 1.0

[gains]
k1 = 1.0
k2 = 1.4

[[robots]]
id = "r1"
offset = [0.5, 0.5]
start = [{s1}]
[[robots]]
id = "r2"
offset = [-0.5, 0.5]
start = [{s2}]
[[robots]]
id = "r3"
offset = [-0.5, -0.5]
start = [{s3}]
[[robots]]
id = "r4"
offset = [0.5, -0.5]
start = [{s4}]

[[links]]
from = "r1"
to = "r2"
delay = {delay}
both_ways = true
[[links]]
from = "r2"
to = "r3"
delay = {delay}
both_ways = true
[[links]]
from = "r3"
to = "r4"
delay = {delay}
both_ways = true
[[links]]
from = "r4"
to = "r1"
delay = {delay}
both_ways = true

[safety]
{safety}
"""

WIDE_STARTS = {"s1": "3.0, 3.6", "s2": "1.1, 3.3", "s3": "1.0, 1.3", "s4": "3.1, 1.6"}


def _ring4(name: str, delay: float, safety: str, starts: dict[str, str] = WIDE_STARTS) -> str:
    return RING4.format(name=name, delay=delay, safety=safety, **starts)


def _leftovers(run_dir: Path) -> list[str]:
    """Live processes whose command line mentions ``run_dir`` (every child of a demo's
    does: they are all given files in it)."""
    needle = str(run_dir).encode()
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if needle in cmdline:
            text = cmdline.replace(b"\0", b" ").decode(errors="replace")
            found.append(f"{pid}: {text}")
    return found


def _listening(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, int(port))) == 0


def _assert_cleaned_up(run_dir: Path) -> None:
    # The children are waited for by the demo; give the kernel a moment to reap any
    # grandchild.
    deadline = time.monotonic() + 5.0
    while _leftovers(run_dir) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _leftovers(run_dir) == []
    devices = json.loads((run_dir / "devices.json").read_text())
    for entry in devices.values():
        for path in entry.values():
            assert not os.path.lexists(path), f"{path} left behind"
    endpoints = json.loads((run_dir / "endpoints.json").read_text())["robots"]
    for endpoint in endpoints.values():
        assert not _listening(endpoint), f"{endpoint} still listening"


def assert_link_latencies(links: list[dict[str, Any]], slack_ms: float) -> None:
    """Every link of the physical experiment's summary has its configured delay (r1 <->
    r2 the mean of its two, 79.5 ms), never early by more than 0.5 ms and late by less
    than ``slack_ms`` beyond what this machine added to every link at once, measured on
    the links themselves: their median excess over their delays."""
    def want_ms(link: dict[str, Any]) -> float:
        pair = {link["from"], link["to"]}
        return 79.5 if pair == {"r1", "r2"} else float(link["delay_s"]) * 1e3

    assert all(link["latency_ms"] is not None for link in links), links
    common = max(0.0, float(np.median([link["latency_ms"] - want_ms(link) for link in links])))
    for link in links:
        want = want_ms(link)
        assert want - 0.5 <= link["latency_ms"] < want + common + slack_ms, (link, common)


def _quiet() -> Console:
    return Console(file=StringIO(), width=120)


@pytest.mark.timeout(150)
def test_fleet_demo_default_converges_and_measures_its_links(
    physical_demo: tuple[Path, dict[str, Any]],
) -> None:
    """The main job as a user runs it: `fleet demo` on the embedded physical experiment
    (the run is tests/conftest.py's, shared with tests/recording/test_recording_e2e.py)."""
    run_dir, summary = physical_demo
    assert summary == json.loads((run_dir / "summary.json").read_text())
    for key in ("robots", "converged", "formation_error_m", "velocity_spread_mps",
                "time_to_converge_s", "mcap", "plot"):
        assert key in summary
    assert summary["robots"] == 4
    assert summary["converged"] is True
    assert summary["formation_error_m"] < 0.05
    assert summary["velocity_spread_mps"] < 0.02
    assert summary["time_to_converge_s"] is not None
    assert summary["time_to_converge_s"] < 30.0
    assert (run_dir / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    endpoints = json.loads((run_dir / "endpoints.json").read_text())["robots"]
    assert sorted(endpoints) == ["r1", "r2", "r3", "r4"]
    assert all(e.startswith("tcp/127.0.0.1:") for e in endpoints.values())
    # The delays are real and nothing bypasses the proxies: every link's transport
    # latency (publish to receipt in the agent, clock offset applied) is its configured
    # delay plus the path's own: the proxy's +0.15-0.5 ms (tests/sim_hw/test_netem.py pins the
    # proxy alone to 1 ms), two Zenoh hops of ~0.15 ms, the offset estimate's error
    # (half the asymmetry of its best exchange, a few tenths) - about 0.8 ms measured,
    # 2 ms allowed for a busy machine. A bypass (a direct or relayed connection) would
    # show ~0.3 ms in all. r1 <-> r2 is the one pair whose two directions differ (77 and
    # 82 ms): NTP-style offsets cannot see that asymmetry, so both read the mean. Beyond
    # the 2 ms, what this machine's wake-ups add to every link at once (a quiet VM on a
    # busy host: 81.85 for 79.5)
    assert_link_latencies(summary["links"], 2.0)
    for link in summary["links"]:
        # the age at use adds up to one control period (20 ms) and the estimate's age
        assert link["latency_ms"] <= link["age_ms"] < link["latency_ms"] + 25.0, link
    # The verdict on the ages the controllers saw (each less half a period: the transport
    # delay), on the loop as built: still stable, near the configured delays' x1.309
    # (tests/ops/test_verdicts_agree.py holds the tools together)
    verdict = summary["measured_delays_verdict"]
    assert verdict["stable"] is True and verdict["delay_scale_margin"] > 1.0, verdict
    assert (verdict["delay_input"], verdict["plant"]) == ("age_at_use", "as_built")
    assert summary["configured_delays_verdict"] == {
        "stable": True, "delay_scale_margin": pytest.approx(1.309, abs=0.01),
        "plant": "as_built"}
    for robot in summary["per_robot"].values():
        assert robot["exit_code"] == 0
        assert robot["state"] == "driving"
        assert robot["drops"] == {}
    _assert_cleaned_up(run_dir)


@pytest.mark.timeout(120)
def test_demo_agrees_with_fleet_sim(tmp_path: Path) -> None:
    """Runtime against model: the true trajectories against `fleet sim`'s digital
    controller from the same starts, with the loop's measured delays.

    Tolerance 4 cm RMS over the run. What separates the two: UWB fixes (sigma 7 cm at
    10 Hz) reach the controller through the Kalman filter, whose position error is
    about 1-2 cm; wheel-speed tracking lag (the boards' first-order response) and the
    spread of the delays around their mean (each State waits 0-20 ms for the next
    control tick). Measured here: about 1.3 cm.
    """
    # arming off: the model starts with the first motion, and the test is about the model
    cfg = parse_config(_ring4("model-check", 0.05,
                              'max_speed = 1.0\nmax_accel = 4.0\narming = "off"'), "ring4")
    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=12.0, console=_quiet())
    print(f"model RMS {summary['model_rms_m']} m, final error {summary['formation_error_m']} m")
    # What would explain a miss (one CI run: 7.3 cm): a robot held by its safety layer
    # (the model never holds), a link's age far from the others, a late loop.
    for rid, robot in summary["per_robot"].items():
        print(rid, {k: robot[k] for k in ("safety_stops", "hold_reasons", "jitter_ms")})
    print("link ages (ms):", {f"{lk['from']}->{lk['to']}": lk["age_ms"] for lk in summary["links"]})
    # Two more suspects (a second CI miss, 6.2 cm, showed none of the above): robots that
    # set off at different moments (the model starts them together), and the emulated
    # world falling behind real time.
    run = tmp_path / "run"
    traj = read_truth(run / "truth.jsonl", cfg.robot_ids)
    moved = np.linalg.norm(traj.pos - traj.pos[0], axis=2) > MOVED_M
    firsts = {rid: float(traj.t[np.argmax(moved[:, i])]) for i, rid in enumerate(cfg.robot_ids)}
    t0 = min(firsts.values())
    print("first motion (ms after the first robot's):",
          {rid: round((t - t0) * 1e3, 1) for rid, t in firsts.items()})
    emulate_log = (run / "logs" / "emulate.log").read_text().splitlines()
    behind = [ln for ln in emulate_log if "behind" in ln]
    print("emulated world behind:", behind or "never")
    assert summary["converged"] is True
    assert summary["model_diverged"] is False
    assert summary["model_rms_m"] is not None
    assert summary["model_rms_m"] < 0.04
    # The comparison is not trivial: the robots moved about a metre.
    assert summary["initial_formation_error_m"] > 0.5
    for robot in summary["per_robot"].values():
        assert robot["guard_actions"] == {}  # nothing the model lacks acted
    _assert_cleaned_up(tmp_path / "run")


@pytest.mark.timeout(120)
def test_delays_above_the_margin_do_not_converge_and_stay_inside(tmp_path: Path) -> None:
    """0.40 s on every link, 1.56 x the exact margin (0.256 s): the model diverges
    (rightmost root +0.87 1/s); the runtime oscillates at its speed limit, does not
    converge, and the safety layer keeps every robot inside the fenced room and apart."""
    from fleet.analysis.analyze import analyze, configured_delays_stable

    starts = {"s1": "2.65, 3.35", "s2": "1.35, 3.25", "s3": "1.35, 1.95", "s4": "2.65, 2.05"}
    # A 1 s stale limit: at 0.40 s a State is 0.42 s old when used, and with the default
    # 0.5 s any hiccup of 80 ms holds a robot (one CI run: the fleet never swung out to
    # the fence in 20 s); the test is about the margin and the fence, not staleness.
    # arming off: strict arming (the default) would hold this fleet still
    room = 'room = [[1.05, 1.65], [2.95, 3.65]]\nneighbour_stale_s = 1.0\narming = "off"'
    # The paper's law (k3 = 0): the default velocity damping k3 = 1 makes the same fleet
    # swing so much less that in 20 s it no longer reaches the fence this test is about.
    text = _ring4("too-slow", 0.40, room, starts).replace("k2 = 1.4", "k2 = 1.4\nk3 = 0.0")
    cfg = parse_config(text, "ring4-slow")
    assert cfg.gains.k3 == 0.0
    assert configured_delays_stable(analyze(cfg)) is False
    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=20.0, console=_quiet())
    assert summary["converged"] is False
    assert summary["measured_delays_verdict"]["stable"] is False
    # and it said so before the run, from the configured delays (the loop as built)
    assert summary["configured_delays_verdict"]["stable"] is False
    assert summary["configured_delays_verdict"]["plant"] == "as_built"
    traj = read_truth(tmp_path / "run" / "truth.jsonl", cfg.robot_ids)
    (x0, y0), (x1, y1) = cfg.room
    margin = cfg.safety.fence_margin
    # The guard brakes to the fence as the robot sees it: its own estimate, fed by UWB
    # fixes (sigma 7 cm, 10 Hz) through the Kalman filter, which is off by 1-3 cm and at
    # times more, plus the wheels' response lag. 8 cm allows for both (3.3 cm past the
    # fence was seen in 1 run of ~10 here, 5.3 cm once on a loaded CI runner); the
    # room's walls are another 25 cm out, which is what the fence margin is for.
    out = {
        "x_min": x0 + margin - traj.pos[..., 0].min(),
        "x_max": traj.pos[..., 0].max() - (x1 - margin),
        "y_min": y0 + margin - traj.pos[..., 1].min(),
        "y_max": traj.pos[..., 1].max() - (y1 - margin),
    }
    print("past the fence (m):", {k: round(float(v), 4) for k, v in out.items()},
          "guard actions:", [r["guard_actions"] for r in summary["per_robot"].values()])
    assert all(v < 0.08 for v in out.values()), out
    gaps = np.linalg.norm(traj.pos[:, :, None, :] - traj.pos[:, None, :, :], axis=-1)
    gaps[:, np.arange(4), np.arange(4)] = np.inf
    assert gaps.min() > cfg.safety.min_separation - 0.03
    speeds = np.linalg.norm(traj.vel, axis=-1)
    assert speeds.max() > 0.2  # it did move: the containment is not that of a parked fleet
    assert speeds.max() < cfg.safety.max_speed + 0.05
    actions = [r["guard_actions"] or {} for r in summary["per_robot"].values()]
    assert sum(a.get("fence", 0) + a.get("separation", 0) for a in actions) > 0
    _assert_cleaned_up(tmp_path / "run")


@pytest.mark.timeout(120)
def test_agent_with_an_offset_clock_still_converges(tmp_path: Path) -> None:
    """Robot r2's wall clock is 2 s ahead (a robot without NTP). Its neighbours measure
    the offset by ping and the fleet forms up as if nothing were wrong."""
    cfg = parse_config(_ring4("skewed", 0.05,
                              'max_speed = 1.0\nmax_accel = 4.0\narming = "off"'), "ring4")
    summary = run_demo(
        cfg,
        run_dir=tmp_path / "run",
        duration_s=12.0,
        console=_quiet(),
        extra_agent_args={"r2": ("--clock-offset-ms", "2000")},
    )
    assert summary["converged"] is True
    offsets = {(lk["from"], lk["to"]): lk["clock_offset_ms"] for lk in summary["links"]}
    # Symmetric links, one host: the estimate is the injected offset to a millisecond.
    for (src, dst), offset in offsets.items():
        want = 2000.0 if src == "r2" else -2000.0 if dst == "r2" else 0.0
        assert offset is not None and abs(offset - want) < 1.0, (src, dst, offset)
    latencies = [lk["latency_ms"] for lk in summary["links"]]
    # Each link's median latency is its 50 ms plus the path's own (netem's timer,
    # two Zenoh hops): a 2 s offset error would show as 2000 ms. The path's share was
    # measured at 3.07 ms on CI (a quiet machine, the suite's computation worker
    # beside it at nice 10), over the 2 ms once allowed.
    assert all(49.5 < lat < 55.0 for lat in latencies), latencies
    _assert_cleaned_up(tmp_path / "run")


def _interrupt_demo(tmp_path: Path, ready: Path, what: str, settle_s: float = 0.0,
                    unless: Path | None = None) -> bytes:
    """A default ``fleet demo`` into ``tmp_path/run``, sent SIGINT ``settle_s`` after
    ``ready`` appears (and while ``unless`` does not yet); it must exit 130. Its stderr."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "demo", "--out", str(tmp_path / "run"),
         "--duration", "300"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 60.0
        while not ready.exists():
            assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, f"the demo did not {what}"
            time.sleep(0.05)
        if unless is not None:
            assert not unless.exists()
        time.sleep(settle_s)  # settle_s > 0: let the robots move
        proc.send_signal(signal.SIGINT)
        try:
            _out, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # the demo prints where each thread waits
            time.sleep(1.0)
            proc.kill()
            err = proc.communicate()[1]
            tail = err.decode()[-6000:]
            raise AssertionError(f"the demo did not stop in 60 s:\n{tail}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err.decode()[-2000:]
    return err


@pytest.mark.timeout(120)
def test_ctrl_c_stops_everything_and_keeps_the_summary(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    err = _interrupt_demo(tmp_path, run_dir / "endpoints.json", "come up", settle_s=3.0)
    # the demo says how long the fleet took to stop, before the summary's own work
    stopped = re.search(rb"the fleet stopped in ([0-9.]+) s", err)
    assert stopped is not None, err.decode()[-2000:]
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert summary["converged"] is False  # an interrupted run is not called converged
    for rid in ("r1", "r2", "r3", "r4"):
        log = (run_dir / "logs" / f"agent-{rid}.log").read_text()
        assert "e-stop engaged" in log, log[-500:]
    _assert_cleaned_up(run_dir)


@pytest.mark.timeout(120)
def test_ctrl_c_while_the_fleet_starts_still_leaves_a_summary_and_clean_logs(
    tmp_path: Path,
) -> None:
    """Ctrl-C before the robots drive (the agents are starting): what had started is
    stopped, the summary says the run was interrupted, and no log ends in a traceback."""
    run_dir = tmp_path / "run"
    # not up yet (no endpoints): still starting
    err = _interrupt_demo(tmp_path, run_dir / "logs" / "agent-r1.log", "start its agents",
                          unless=run_dir / "endpoints.json")
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["converged"] is False
    assert summary["mcap"] is None or Path(summary["mcap"]).exists()
    for log in (run_dir / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log
    assert "Traceback" not in err.decode()
    # nothing left running, no device left behind (no endpoints were written: the
    # fleet never came up)
    deadline = time.monotonic() + 5.0
    while _leftovers(run_dir) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _leftovers(run_dir) == []
    if (run_dir / "devices.json").exists():
        for entry in json.loads((run_dir / "devices.json").read_text()).values():
            for path in entry.values():
                assert not os.path.lexists(path), f"{path} left behind"


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--robots", "1"], "at least 2"),
        (["--robots", "40"], "at most 20"),
        (["--config", "examples/paper_physical.toml", "--delay", "0.1"], "--robots only"),
        (["--config", "nope.toml"], "no such file"),
        (["--robots", "4", "--config", "examples/paper_physical.toml"], "not allowed"),
    ],
)
def test_demo_refuses_bad_usage_in_one_line(args: list[str], needle: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", *args],
        capture_output=True,
        text=True,
        timeout=50,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
