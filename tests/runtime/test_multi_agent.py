"""``fleet agent --robot r1,r2``: several agents in one process, against ``fleet emulate``.

Real processes as a user runs them: ``fleet emulate --devices-json`` in one, ``fleet
agent --robot r1,r2 --devices-json`` in another, each robot with its own loopback port
(``-l r1=...``, ``-e r2=...``), scouting off; an observer session sees every robot's
State. SIGINT then stops the agents' process, which must engage both boards' e-stops
(read from the emulator's control socket, not from the agent's word). Every process is
stopped and every device path checked gone at the end, pass or fail. Nothing depends
on the machine's speed beyond start-up timeouts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from fleet.config import parse_config
from fleet.errors import FleetError
from fleet.net.bus import Bus, isolated_config
from fleet.net.messages import State
from fleet.ops.launch import free_port
from fleet.runtime.realtime import realtime_refusal
from sim_hw.emulator_control import control, read_control_file

pytestmark = pytest.mark.timeout(120)

FLEET = """
[fleet]
name = "{name}"
rate_hz = 50

[[robots]]
id = "r1"
start = [1.4, 1.6]
offset = [0.0, 0.0]
[[robots]]
id = "r2"
start = [2.6, 2.4]
offset = [0.6, 0.0]
[[robots]]
id = "r3"
start = [1.4, 3.0]
offset = [0.3, 0.5]

[[links]]
from = "r1"
to = "r2"
both_ways = true

[safety]
start_together = false  # r3 is emulated but has no agent: r1 and r2 need not wait for it
arming = "off"  # r3 has no links: the fleet has no spanning tree, strict would hold it
"""

START_TIMEOUT_S = 60.0
RT_OK = not realtime_refusal(10)


def _wait_for(pred: object, timeout_s: float, what: str, proc: subprocess.Popen[str]) -> None:
    assert callable(pred)
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert proc.poll() is None, f"{what}: the process exited ({proc.returncode})"
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:g} s"
        time.sleep(0.1)


def _stop(proc: subprocess.Popen[str], timeout_s: float = 15.0) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def _policies(pid: int) -> dict[str, list[tuple[int, int]]]:
    """Thread name -> [(policy, priority)] of every thread of process ``pid``."""
    out: dict[str, list[tuple[int, int]]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        tid = int(task.name)
        try:
            name = (task / "comm").read_text().strip()
            policy = os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK
            entry = (policy, os.sched_getparam(tid).sched_priority)
        except OSError:
            continue  # the thread ended meanwhile
        out.setdefault(name, []).append(entry)
    return out


@contextmanager
def _emulator(tmp_path: Path, rt_priority: int = 0) -> Iterator[tuple[Path, subprocess.Popen[str]]]:
    """``fleet emulate`` of the three robots; yields the fleet.toml and the process once
    its devices file and control file exist. Stopped, and its devices checked gone, after."""
    cfg_path = tmp_path / "fleet.toml"
    cfg_path.write_text(FLEET.format(name=f"multi{os.getpid()}"))
    devices = tmp_path / "devices.json"
    cmd = [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(cfg_path),
           "--devices-json", str(devices), "--control-file", str(tmp_path / "control.json")]
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    paths: list[str] = []
    try:
        _wait_for(devices.exists, START_TIMEOUT_S, "fleet emulate's devices", emu)
        paths = [p for entry in json.loads(devices.read_text()).values() for p in entry.values()]
        yield cfg_path, emu
    finally:
        _out, err = _stop(emu)
        assert emu.returncode == 0, err[-2000:]
        for path in paths:
            assert not os.path.lexists(path), f"{path} left behind"


@pytest.mark.parametrize(
    "mode",
    [
        "",
        pytest.param("--rt-all-threads",
                     marks=pytest.mark.skipif(not RT_OK, reason="no SCHED_FIFO")),
        # the bench's layout of a 32-robot host: one session, a short switch interval
        "--shared-session --switch-interval 0.0005",
    ],
)
def test_two_agents_in_one_process_drive_publish_and_both_e_stop(
    tmp_path: Path, mode: str
) -> None:
    all_threads = mode == "--rt-all-threads"
    with _emulator(tmp_path) as (cfg_path, _emu):
        cfg = parse_config(cfg_path.read_text(), str(cfg_path))
        control_at = read_control_file(tmp_path / "control.json")
        p1, p2 = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
        agent = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg_path),
             "--robot", "r1,r2", "--devices-json", str(tmp_path / "devices.json"),
             "--no-multicast-scouting", "--no-gossip-scouting",
             "-l", f"r1={p1}", "-l", f"r2={p2}", "-e", f"r2={p1}",
             "--log", f"r1={tmp_path / 'r1.mcap'}", "--log", f"r2={tmp_path / 'r2.mcap'}",
             *(["--rt-priority", "10"] if RT_OK else []),
             *mode.split()],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        seen: dict[str, State] = {}
        diags: dict[str, dict[str, Any]] = {}
        lock = threading.Lock()

        def on_state(state: State) -> None:
            with lock:
                seen[state.id] = state

        def on_diag(robot_id: str, diag: dict[str, Any]) -> None:
            with lock:
                diags[robot_id] = diag

        def driving(rid: str) -> bool:
            with lock:
                return bool(diags.get(rid, {}).get("safety", {}).get("driving"))

        bus = Bus(cfg.key_prefix, None, isolated_config(["tcp/127.0.0.1:0"], [p1, p2]))
        try:
            bus.open()
            bus.subscribe_states(on_state, frozenset(cfg.robot_ids))
            bus.subscribe_diag(on_diag)
            _wait_for(lambda: {"r1", "r2"} <= set(seen), START_TIMEOUT_S, "both States", agent)
            with lock:
                first = {rid: seen[rid].seq for rid in ("r1", "r2")}
            _wait_for(lambda: all(seen[r].seq > first[r] + 10 for r in first), 20.0,
                      "States keep coming", agent)
            # both drive on each other's States (their diags say so, once a second)
            _wait_for(lambda: driving("r1") and driving("r2"), 20.0, "both driving", agent)
            if RT_OK:
                # --rt-priority: the one thread both loops run on, and no other
                got = [e for entries in _policies(agent.pid).values() for e in entries]
                # --rt-all-threads: every thread of the process, Zenoh's and the
                # serial readers' too
                assert got.count((os.SCHED_FIFO, 10)) == (len(got) if all_threads else 1), got
                with lock:
                    assert all(diags[r]["scheduling"] == {"policy": "fifo", "priority": 10}
                               for r in ("r1", "r2")), diags
            reply = control(control_at, {"cmd": "list"})
            assert reply["ok"], reply
            assert not reply["robots"]["r1"]["motor"]["estopped"]
            assert not reply["robots"]["r2"]["motor"]["estopped"]
        finally:
            bus.close()
            _out, err = _stop(agent)
        assert agent.returncode == 0, err[-3000:]
        if "--switch-interval" in mode:
            assert "interpreter switch interval 0.0005 s" in err, err[-3000:]
        # every robot's line names it; the summary line per robot, e-stop engaged
        for rid in ("r1", "r2"):
            assert f"[{rid}] {rid}: e-stop engaged" in err, err[-3000:]
            assert any(
                line.startswith(f"fleet agent {rid}: stopped after") and "e-stop engaged" in line
                for line in err.splitlines()
            ), err[-3000:]
            assert (tmp_path / f"{rid}.mcap").stat().st_size > 0
        reply = control(control_at, {"cmd": "list"})
        assert reply["robots"]["r1"]["motor"]["estopped"] is True
        assert reply["robots"]["r2"]["motor"]["estopped"] is True
        assert reply["robots"]["r3"]["motor"]["estopped"] is False  # not this process's


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--robot", "r1,r2", "--motor", "/dev/null"], "--motor /dev/null: with several robots"),
        (["--robot", "r1", "--motor", "r2=/dev/null"], "r2 is not one of --robot r1"),
        (["--robot", "r1,r1"], "r1 given twice"),
        (["--robot", "r1,,r2"], "give robot ids separated by commas"),
        (["--robot", "r1,r2", "-l", "tcp/127.0.0.1:7447"], "several robots cannot listen"),
        (["--robot", "r1,r2", "--devices-json", "/nonexistent/devices.json"], "no such file"),
        (["--robot", "r1,r2", "--clock-offset-ms", "r1=fast"], "--clock-offset-ms fast"),
        (["--robot", "r1,r2", "--rt-all-threads"], "--rt-all-threads: give the priority"),
    ],
)
def test_per_robot_flags_are_refused_in_one_line(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    """Checked before any device or session is opened: no emulator runs here."""
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(FLEET.format(name="refuse"))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg), *args],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_shared_session_is_refused_where_each_robot_has_its_own_identity(
    tmp_path: Path,
) -> None:
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(FLEET.format(name="secure")
                   + '[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg), "--robot", "r1,r2",
         "--shared-session"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--shared-session: [zenoh] security is 'tls'" in lines[0], lines


def test_an_unknown_robot_among_several_is_a_config_error(tmp_path: Path) -> None:
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(FLEET.format(name="unknown"))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg), "--robot", "r1,r9"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 2, proc.stderr
    assert "r9" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(not RT_OK, reason="this user may not use SCHED_FIFO")
def test_emulate_rt_priority_raises_its_serving_thread_only(tmp_path: Path) -> None:
    with _emulator(tmp_path, rt_priority=5) as (_cfg, emu):
        got = [e for entries in _policies(emu.pid).values() for e in entries]
        # one serving thread (serving "loop", the default); the main thread and the
        # control server's are normal
        assert got.count((os.SCHED_FIFO, 5)) == 1, got
        assert got.count((os.SCHED_OTHER, 0)) == len(got) - 1 >= 2, got


def test_emulate_rt_priority_out_of_range_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(FLEET.format(name="rt"))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(cfg),
         "--rt-priority", "100"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fleet emulate: --rt-priority 100: give 0")


def test_realtime_refusal_is_the_agents_one_line() -> None:
    with pytest.raises(FleetError, match="--rt-priority 100"):
        realtime_refusal(100)
    assert realtime_refusal(0) == ""
