"""`fleet identify` as a user runs it against `fleet emulate --motor-lag` (real processes,
real pseudo-terminals, real Zenoh sessions on loopback), its refusals and its Ctrl-C; the
fit itself on synthetic data is tests/analysis/test_step_response.py's.

Every process a test starts is ended by the test (SIGTERM, then SIGKILL after a bound),
every Zenoh session closed; the emulator's device paths are checked gone. Fleet names are
unique per test and multicast scouting is off, so no other run's agents are heard.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from firmware_iface.motor import MotorBoard
from fleet.cli import ops as cli_ops
from fleet.cli import runtime as cli_runtime
from fleet.config import load_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.messages import State, encode_state, state_key
from fleet.ops import identify
from fleet.ops.identify import IdentifyRefusedError
from fleet.ops.launch import free_port
from sim_hw.world import WorldConfig

TOLERANCE = 0.10  # the brief: the fitted tau within 10 % of the emulator's lag
QUIET_ZENOH = ("--no-multicast-scouting", "--no-gossip-scouting", "-l", "tcp/127.0.0.1:0")


def fleet_cmd(*args: str, cwd: Path, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fleet.cli", *args],
        capture_output=True, text=True, timeout=timeout, cwd=cwd, check=False,
    )


def write_config(tmp_path: Path, *, r1_plant: str = 'plant = { estimator = "exact" }') -> tuple[
    Path, str
]:
    """A two-robot fleet: r1 on the emulator, r2 on (absent) hardware, so that the
    emulator serves r1 alone. r1 has a plant override of its own, to see --write keep it."""
    name = f"idt-{uuid.uuid4().hex[:8]}"
    path = tmp_path / "fleet.toml"
    path.write_text(f"""
# a comment, which --write does not keep
[fleet]
name = "{name}"

[[robots]]
id = "r1"
start = [1.0, 1.0]
{r1_plant}

[[robots]]
id = "r2"
start = [2.5, 2.5]
motor = "/dev/omnifleet-test-no-such-board"
uwb = "/dev/omnifleet-test-no-such-tag"

[[links]]
from = "r1"
to = "r2"
both_ways = true
""")
    return path, f"fleet/{name}"


@contextlib.contextmanager
def emulator(config: Path, lag: float) -> Iterator[str]:
    """`fleet emulate --motor-lag LAG` as a process; yields r1's motor path. Stopped by
    SIGTERM (its normal end) at exit; its device paths must be gone."""
    devices = config.with_name(f"devices-{lag:g}.json")
    log = open(config.with_name(f"emulate-{lag:g}.log"), "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(config),
         "--devices-json", str(devices), "--motor-lag", f"{lag:g}", "--duration", "120"],
        stdout=log, stderr=subprocess.STDOUT, cwd=config.parent,
    )
    motor = ""
    try:
        deadline = time.monotonic() + 30.0
        while not devices.exists():
            assert proc.poll() is None, config.with_name(f"emulate-{lag:g}.log").read_text()
            assert time.monotonic() < deadline, "the emulator did not publish its devices"
            time.sleep(0.05)
        motor = json.loads(devices.read_text())["r1"]["motor"]
        yield motor
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
            code = None
        log.close()
        assert code == 0, f"fleet emulate ended with {code}"
        assert not motor or not os.path.lexists(motor), f"{motor} left behind"


# ------------------------------------------------------------------ the defaults


def test_cli_defaults_agree_with_the_libraries() -> None:
    # repeated in fleet.cli so that building the parser imports neither
    assert cli_ops.IDENTIFY_SPEED_MPS == identify.DEFAULT_SPEED_MPS
    assert cli_ops.IDENTIFY_HOLD_S == identify.DEFAULT_HOLD_S
    assert WorldConfig().motor_time_constant_s == cli_runtime.MOTOR_LAG_S


# ------------------------------------------------------------------ the fleet check


def test_fleet_check_hears_an_agents_states(tmp_path: Path) -> None:
    """States alone (no liveliness token) on the fleet's State key refuse the test."""
    config, prefix = write_config(tmp_path)
    cfg = load_config(config)
    ep = f"tcp/127.0.0.1:{free_port()}"
    agent = zenoh.open(isolated_config([ep], []))
    stop = threading.Event()

    def publish() -> None:
        seq = 0
        while not stop.wait(0.02):
            seq += 1
            agent.put(state_key(prefix, "r2"),
                      encode_state(State("r2", seq, time.time_ns(), (2.5, 2.5), (0.0, 0.0))))

    worker = threading.Thread(target=publish, daemon=True)
    worker.start()
    try:
        with pytest.raises(IdentifyRefusedError, match=r"robot r2 of fleet .* is running"):
            identify.check_fleet_idle(cfg, isolated_config(["tcp/127.0.0.1:0"], [ep]),
                                      threading.Event())
        other = isolated_config(["tcp/127.0.0.1:0"], [])  # reaches no one: hears nothing
        check = identify.check_fleet_idle(cfg, other, threading.Event(), listen_s=0.3)
        assert check.checked and check.running == () and check.zenoh_nodes == 0
    finally:
        stop.set()
        worker.join(5.0)
        agent.close()


@pytest.mark.timeout(60)
def test_refuses_while_an_agent_of_the_fleet_runs(tmp_path: Path) -> None:
    """A real session doing what an agent does (a Bus with its robot id: State publisher,
    liveliness token) on a loopback port; identify joins it and refuses before it opens
    the motor port (which here does not even exist)."""
    config, prefix = write_config(tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with Bus(prefix, "r2", isolated_config([ep], [])) as bus:

        def publish() -> None:
            seq = 0
            while not stop.wait(0.02):
                seq += 1
                bus.publish_state(State("r2", seq, time.time_ns(), (2.5, 2.5), (0.0, 0.0)))

        worker = threading.Thread(target=publish, daemon=True)
        worker.start()
        try:
            r = fleet_cmd("identify", "-C", str(config), "--robot", "r1", "--motor",
                          str(tmp_path / "no-such-port"), "--no-multicast-scouting",
                          "--no-gossip-scouting", "-e", ep, "-l", "tcp/127.0.0.1:0",
                          cwd=tmp_path)
        finally:
            stop.set()
            worker.join(5.0)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "r2" in lines[0] and "running" in lines[0] and "stop the fleet" in lines[0]
    assert "no-such-port" not in lines[0]  # refused before the port
    assert r.stdout == ""


@pytest.mark.timeout(30)
def test_refusals_are_one_line_exit_2(tmp_path: Path) -> None:
    config, _ = write_config(tmp_path)
    cases = [
        (["--robot", "r9"], "no robot 'r9'"),
        (["--robot", "r1"], 'motor is "sim"'),  # no --motor for an emulated board
        (["--robot", "r2", "--no-fleet-check"], "/dev/omnifleet-test-no-such-board"),
        (["--robot", "r1", "--motor", str(tmp_path / "ttyNONE"), "--no-fleet-check"],
         "cannot open robot r1's motor board"),
        (["--robot", "r1", "--speed", "0.8"], "max_speed"),
        (["--robot", "r1", "--motor", "x", "-m", "client", "-e",
          f"tcp/127.0.0.1:{free_port()}"], "cannot join the fleet's Zenoh"),
    ]
    for extra, needle in cases:
        r = fleet_cmd("identify", "-C", str(config), *extra, *QUIET_ZENOH[:2], cwd=tmp_path)
        assert r.returncode == 2, (extra, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (extra, r.stderr)
        assert r.stdout == ""


# ------------------------------------------------------------------ on the emulator


@pytest.mark.timeout(120)
@pytest.mark.parametrize("lag", [0.05, 0.15])
def test_identify_recovers_the_emulated_lag(tmp_path: Path, lag: float) -> None:
    """The emulated motors' lag (`fleet emulate --motor-lag`) recovered within 10 %; for
    the longer one --write stores it in r1's plant, which loads back with the rest of
    the config (r1's own estimator key too) unchanged."""
    config, _ = write_config(tmp_path)
    before = load_config(config)
    write = lag == 0.15
    started = time.monotonic()
    with emulator(config, lag) as motor:
        r = fleet_cmd("identify", "-C", str(config), "--robot", "r1", "--motor", motor,
                      "--json", *QUIET_ZENOH, *(["--write"] if write else []), cwd=tmp_path)
    took = time.monotonic() - started
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    print(f"lag {lag}: tau {out['tau_s'] * 1e3:.2f} ± {out['tau_se_s'] * 1e3:.2f} ms, dead "
          f"time {out['dead_time_s'] * 1e3:.2f} ± {out['dead_time_se_s'] * 1e3:.2f} ms, "
          f"{out['samples']} samples, residual {out['residual_fraction']:.1%} ({took:.1f} s)")
    assert out["credible"] is True and out["problems"] == []
    assert abs(out["tau_s"] - lag) < TOLERANCE * lag, out
    # the emulator has no dead time of its own: what is fitted is the pty's and the
    # emulator's latency, a few ms at most even on a busy machine
    assert -0.005 < out["dead_time_s"] < 0.02, out
    assert out["steps"] == 4 and out["reports"] > 400
    assert out["fleet_check"]["checked"] is True
    assert out["configured"] == {"actuator_tau_s": 0.05, "dead_time_s": 0.0}
    assert abs(out["net_rotation_deg"]) < 5.0
    after = load_config(config)
    if not write:
        assert after == before and out["written"] is None
        return
    assert out["written"] == str(config)
    values = out["written_values"]
    assert values["actuator_tau_s"] == pytest.approx(out["tau_s"], abs=1e-4)
    assert values["dead_time_s"] == pytest.approx(max(0.0, out["dead_time_s"]), abs=1e-4)
    plant = after.plant_of("r1")
    assert plant.actuator_tau_s == values["actuator_tau_s"]
    assert plant.dead_time_s == values["dead_time_s"]
    assert plant.estimator == "exact"  # r1's own key, kept
    r1 = before.robots[0]
    assert r1.plant is not None
    expected = before.model_copy(update={"robots": (
        r1.model_copy(update={"plant": r1.plant.model_copy(update=values)}),
        before.robots[1],
    )})
    assert after == expected


@pytest.mark.timeout(90)
def test_ctrl_c_stops_the_wheels_and_engages_the_estop(tmp_path: Path) -> None:
    config, _ = write_config(tmp_path)
    with emulator(config, 0.05) as motor:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "identify", "-C", str(config), "--robot",
             "r1", "--motor", motor, "--hold", "3", *QUIET_ZENOH],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        )
        lines: queue.Queue[str] = queue.Queue()
        reader = threading.Thread(
            target=lambda: [lines.put(line) for line in proc.stderr or ()], daemon=True
        )
        reader.start()
        try:
            deadline = time.monotonic() + 30.0
            seen = ""
            while "the wheels turn now" not in seen:
                assert time.monotonic() < deadline, seen
                with contextlib.suppress(queue.Empty):
                    seen += lines.get(timeout=0.5)
            time.sleep(1.0)  # well into the first step: the wheels turn
            proc.send_signal(signal.SIGINT)
            code = proc.wait(20.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5.0)
            reader.join(5.0)
        rest = ""
        while not lines.empty():
            rest += lines.get_nowait()
        assert code == 130, seen + rest
        assert "e-stop engaged" in rest, rest
        with MotorBoard(motor, timeout_s=0.2) as board:
            board.configure(250, 50)
            assert board.heartbeat().estopped
            first = board.wait_encoder(2.0)
            time.sleep(0.3)
            later = board.wait_encoder(2.0, after_ns=first.host_ns if first else None)
            assert first is not None and later is not None
            assert first.message.ticks == later.message.ticks  # the wheels stand still
