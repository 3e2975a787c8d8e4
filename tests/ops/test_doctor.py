"""`fleet doctor` on an emulated fleet: a healthy robot passes, and each fault injected is
found and named with its fix.

One `fleet emulate` process (with its control socket) and one `fleet agent` (r2) serve
every test of the module; r1 is the robot checked, its devices named in the fleet file
by the emulator's paths, as a real robot's are. Faults: a reversed encoder (the
emulator's ``reverse``), a silent tag (``freeze``), a wrong anchor (a fleet file whose
anchor is not where the emulated one is) and a dead neighbour (a robot whose agent is
not started). Each test undoes its fault in a ``finally``. The doctor runs in this
process (``run_doctor``, and ``fleet.cli.main.main`` for the exit codes), against real
ptys and real Zenoh sessions on loopback; multicast scouting is off and the fleet name
unique, so no other run is heard. Every process is ended by the fixture, bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from firmware_iface.motor import MotorBoard
from fleet.cli.main import main
from fleet.config import FleetConfig, load_config
from fleet.net.bus import Bus, isolated_config
from fleet.ops import doctor
from fleet.ops.doctor import DoctorRefusedError, DoctorReport, run_doctor
from fleet.ops.launch import free_port
from sim_hw.emulator import EmulatedRobot, FleetEmulator
from sim_hw.emulator_control import control, read_control_file
from sim_hw.emulator_control import main as emulator_control

ANCHORS = ((0.0, 0.0, 2.0), (4.0, 0.0, 2.0), (4.0, 5.0, 2.0), (0.0, 5.0, 2.0))
START_WAIT_S = 60.0  # a loaded 2-core machine was seen taking 15 s to start the emulator


def fleet_toml(name: str, devices: dict[str, dict[str, str]] | None, *,
               anchors: tuple[tuple[float, float, float], ...] = ANCHORS,
               extra: str = "") -> str:
    """Two robots linked both ways; their devices ``"sim"`` (the emulator's file) or the
    emulator's paths (the file a robot uses)."""
    def dev(rid: str, kind: str) -> str:
        return "sim" if devices is None else devices[rid][kind]

    listed = ", ".join(f'{{id = "a{i + 1}", pos = [{x}, {y}, {z}]}}'
                       for i, (x, y, z) in enumerate(anchors))
    return f"""
[fleet]
name = "{name}"

[[robots]]
id = "r1"
start = [1.0, 1.5]
motor = "{dev('r1', 'motor')}"
uwb = "{dev('r1', 'uwb')}"

[[robots]]
id = "r2"
start = [2.5, 3.0]
motor = "{dev('r2', 'motor')}"
uwb = "{dev('r2', 'uwb')}"
{extra}
[[links]]
from = "r1"
to = "r2"
both_ways = true
delay = 0.02

[uwb]
anchors = [{listed}]

[survey]
samples = 5  # pings per robot: enough to see each answer, few to keep the tests short
rate_hz = 50
"""


def wait_for_file(path: Path, proc: subprocess.Popen[bytes], log: Path) -> Any:
    deadline = time.monotonic() + START_WAIT_S
    while not path.exists():
        assert proc.poll() is None, log.read_text()[-2000:]
        assert time.monotonic() < deadline, f"{path.name} not written: {log.read_text()[-2000:]}"
        time.sleep(0.05)
    return json.loads(path.read_text())


def wait_alive(prefix: str, endpoint: str, robot: str, proc: subprocess.Popen[bytes],
               log: Path) -> None:
    """Until ``robot``'s liveliness token is seen at ``endpoint``."""
    with Bus(prefix, None, isolated_config(["tcp/127.0.0.1:0"], [endpoint])) as bus:
        deadline = time.monotonic() + START_WAIT_S
        while robot not in bus.alive_peers(0.5):
            assert proc.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() < deadline, f"{robot} never up: {log.read_text()[-2000:]}"
            time.sleep(0.1)


def stop_process(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> int | None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)
        return None


@dataclass
class Rig:
    """The module's running emulator and r2's agent."""

    dir: Path
    name: str
    prefix: str
    devices: dict[str, dict[str, str]]
    control: tuple[str, int]
    endpoint: str  # r2's agent

    def config(self, **kwargs: Any) -> tuple[Path, FleetConfig]:
        path = self.dir / f"fleet-{uuid.uuid4().hex[:6]}.toml"
        path.write_text(fleet_toml(self.name, self.devices, **kwargs))
        return path, load_config(path)

    def zenoh(self) -> zenoh.Config:
        return isolated_config(["tcp/127.0.0.1:0"], [self.endpoint])

    def fault(self, **request: Any) -> dict[str, Any]:
        reply = control(self.control, request)
        assert reply["ok"] is True, reply
        return reply

    def cli_zenoh(self) -> list[str]:
        return ["--no-multicast-scouting", "--no-gossip-scouting", "-l", "tcp/127.0.0.1:0",
                "-e", self.endpoint]


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    where = tmp_path_factory.mktemp("doctor")
    name = f"doc-{uuid.uuid4().hex[:8]}"
    emu_toml = where / "emulate.toml"
    emu_toml.write_text(fleet_toml(name, None))
    devices_json, control_json = where / "devices.json", where / "emulator_control.json"
    emu_log, agent_log = where / "emulate.log", where / "agent-r2.log"
    with open(emu_log, "wb") as out:
        emu = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(emu_toml),
             "--devices-json", str(devices_json), "--control-file", str(control_json),
             "--duration", "600"], stdout=out, stderr=subprocess.STDOUT, cwd=where)
    agent: subprocess.Popen[bytes] | None = None
    paths: list[str] = []
    try:
        devices = wait_for_file(devices_json, emu, emu_log)
        paths = [p for entry in devices.values() for p in entry.values()]
        robot_toml = where / "fleet.toml"
        robot_toml.write_text(fleet_toml(name, devices))
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with open(agent_log, "wb") as out:
            agent = subprocess.Popen(
                [sys.executable, "-m", "fleet.cli", "agent", "--config", str(robot_toml),
                 "--robot", "r2", "-l", endpoint, "--no-multicast-scouting",
                 "--no-gossip-scouting"], stdout=out, stderr=subprocess.STDOUT, cwd=where)
        wait_alive(f"fleet/{name}", endpoint, "r2", agent, agent_log)
        yield Rig(where, name, f"fleet/{name}", devices, read_control_file(control_json),
                  endpoint)
    finally:
        codes = []
        if agent is not None:
            codes.append(("agent r2", stop_process(agent)))
        codes.append(("fleet emulate", stop_process(emu, signal.SIGTERM)))
        assert all(code == 0 for _, code in codes), (codes, agent_log.read_text()[-2000:])
        left = [p for p in paths if os.path.lexists(p)]
        assert not left, f"device paths left behind: {left}"


def rows(report: DoctorReport, robot: str = "r1") -> dict[str, doctor.Check]:
    return {c.name: c for c in report.of(robot)}


def assert_ok(row: doctor.Check, *statuses: str) -> None:
    assert row.status in (statuses or ("pass",)), (row.name, row.status, row.detail, row.fix)


def release(rig: Rig) -> None:
    """r1's e-stop released (a failed move engages it), through its board."""
    with MotorBoard(rig.devices["r1"]["motor"], timeout_s=0.2) as motor:
        motor.estop(False)


# --------------------------------------------------------------------------- healthy


@pytest.mark.timeout(60)
def test_a_healthy_robot_passes_every_check(rig: Rig) -> None:
    release(rig)
    _, cfg = rig.config()
    report = run_doctor(cfg, ["r1"], rig.zenoh(), threading.Event())
    got = rows(report)
    assert list(got) == ["board", "wheels", "tag", "anchors", "position", "zenoh",
                         "reach r2", "clock r2", "delays"]
    for name in ("board", "tag", "anchors", "position", "zenoh", "reach r2", "clock r2",
                 "delays"):
        assert_ok(got[name])
    assert report.ok, [(c.name, c.status, c.detail) for c in report.checks]
    assert got["wheels"].status == "skip" and "--move" in got["wheels"].detail
    board = got["board"].data
    assert board["firmware"] == "1.0.0" and board["ticks_per_rev"] == 2000
    # the emulated watchdog trips on time; the STATUS reaches us within the slack
    assert 250 - doctor.WATCHDOG_EARLY_MS <= board["watchdog_trip_ms"] <= 250 + \
        doctor.WATCHDOG_LATE_MS
    assert got["anchors"].data["heard"] and all(
        h["gap_m"] is not None and h["gap_m"] < 0.01 for h in got["anchors"].data["heard"])
    x, y = got["position"].data["xy"]
    assert abs(x - 1.0) < 0.3 and abs(y - 1.5) < 0.3  # r1's start, within a few UWB sigma
    assert got["reach r2"].data["answered"] > 0
    assert abs(got["clock r2"].data["offset_ms"]) < 5.0  # one host, one clock
    assert got["delays"].data["stable"] is True
    print(f"healthy: {report.duration_s:.2f} s; "
          + "; ".join(f"{c.name}: {c.detail}" for c in report.checks))


@pytest.mark.timeout(60)
def test_move_spins_the_wheels_each_counting_its_way(rig: Rig) -> None:
    """--move on the idle robot: the fleet check listens first (r2's agent is not on
    this session), then each wheel counts forwards, then backwards."""
    release(rig)
    _, cfg = rig.config()
    bare = f"tcp/127.0.0.1:{free_port()}"  # a Zenoh peer without any agent: an idle fleet
    moving: list[tuple[str, float]] = []
    with contextlib.closing(zenoh.open(isolated_config([bare], []))):
        report = run_doctor(cfg, ["r1"], isolated_config(["tcp/127.0.0.1:0"], [bare]),
                            threading.Event(), move=True,
                            on_moving=lambda rid, s: moving.append((rid, s)))
    got = rows(report)
    assert_ok(got["wheels"])
    assert moving == [("r1", 2 * (doctor.MOVE_S + doctor.COAST_S))]
    data = got["wheels"].data
    for k in range(3):
        assert data["forward_ticks"][k] > doctor.MIN_COUNT_FRACTION * data["expected_ticks"][k]
        assert data["backward_ticks"][k] < -doctor.MIN_COUNT_FRACTION * data["expected_ticks"][k]
    check = report.fleet_check
    assert check is not None and check.checked and check.zenoh_nodes == 1
    for name in ("reach r2", "clock r2", "delays"):
        assert got[name].status == "skip" and "--move" in got[name].detail
    assert_ok(got["zenoh"])
    assert report.ok
    listed = rig.fault(cmd="list")["robots"]["r1"]["motor"]
    assert listed["estopped"] is False  # a passed move leaves the e-stop released


# ----------------------------------------------------------------------------- faults


@pytest.mark.timeout(60)
def test_a_reversed_encoder_is_found_with_move_and_the_e_stop_engaged(
    rig: Rig, capsys: pytest.CaptureFixture[str],
) -> None:
    release(rig)
    _, cfg = rig.config()
    # the fault as an operator injects it: python -m sim_hw.emulator_control reverse ...
    where = ["--address", f"{rig.control[0]}:{rig.control[1]}"]
    assert emulator_control(["reverse", "r1", "motor", "--wheel", "1", *where]) == 0
    assert "REVERSED encoder 1" in capsys.readouterr().out
    assert emulator_control(["reverse", "r1", "uwb", "--wheel", "1", *where]) == 1
    assert "has no encoders" in capsys.readouterr().err
    listed = rig.fault(cmd="list")["robots"]["r1"]["motor"]
    assert listed["reversed_encoders"] == [1]
    try:
        # r2's agent runs, but stands still (it waits for r1): --no-fleet-check
        report = run_doctor(cfg, ["r1"], rig.zenoh(), threading.Event(), move=True,
                            fleet_check=False)
    finally:
        assert emulator_control(["reverse", "r1", "motor", "--off", *where]) == 0
    assert "REVERSED" not in capsys.readouterr().out
    wheels = rows(report)["wheels"]
    assert wheels.status == "fail" and not report.ok
    assert "wheel 1 (M2)" in wheels.detail and "wheel 0" not in wheels.detail
    assert "swap its encoder's A and B channels" in wheels.fix
    forward, backward = wheels.data["forward_ticks"], wheels.data["backward_ticks"]
    assert forward[1] < 0 < backward[1] and forward[0] > 0 > backward[0]
    assert rig.fault(cmd="list")["robots"]["r1"]["motor"]["estopped"] is True
    # the latch holds: the next run warns about it, and --move without --release-estop fails
    again = run_doctor(cfg, ["r1"], rig.zenoh(), threading.Event(), move=True,
                       fleet_check=False)
    got = rows(again)
    assert got["board"].status == "warn" and "--release-estop" in got["board"].fix
    assert got["wheels"].status == "fail" and "--release-estop" in got["wheels"].fix


@pytest.mark.timeout(60)
def test_a_silent_tag_is_found_and_named(rig: Rig) -> None:
    _, cfg = rig.config()
    rig.fault(cmd="freeze", robot="r1", device="uwb")
    try:
        report = run_doctor(cfg, ["r1"], rig.zenoh(), threading.Event())
    finally:
        rig.fault(cmd="thaw", robot="r1", device="uwb")
    got = rows(report)
    assert got["tag"].status == "fail" and "no answer" in got["tag"].detail
    assert "UART generic (TLV) mode" in got["tag"].fix
    assert got["anchors"].status == "skip" and got["position"].status == "skip"
    assert got["board"].status in ("pass", "warn")  # the board is another port


@pytest.mark.timeout(60)
def test_a_dead_neighbour_is_found_and_named(rig: Rig) -> None:
    r3 = """
[[robots]]
id = "r3"
start = [3.0, 1.0]
motor = "/dev/omnifleet-test-no-such-board"
uwb = "/dev/omnifleet-test-no-such-tag"

[[links]]
from = "r3"
to = "r1"
both_ways = true
delay = 0.0317  # not 0.03: x16 (the margin search's cap) lands on a tick, where it fails
"""
    _, cfg = rig.config(extra=r3)
    report = run_doctor(cfg, ["r1", "r2"], rig.zenoh(), threading.Event())
    got = rows(report)
    dead = got["reach r3"]
    assert dead.status == "fail" and not report.ok
    assert "no agent of r3 heard" in dead.detail
    assert "fleet agent --config F --robot r3" in dead.fix
    assert_ok(got["reach r2"])
    assert got["clock r3"].status == "skip"
    # the verdict still judges r1's measured links, r3's as configured
    assert_ok(got["delays"])
    assert "r3->r1, r1->r3 as configured" in got["delays"].detail
    # r2's agent runs and holds its devices: skipped, saying why; its network is checked
    of_r2 = rows(report, "r2")
    for name in ("board", "wheels", "tag", "anchors", "position"):
        assert of_r2[name].status == "skip" and "agent is running" in of_r2[name].detail
        assert "systemctl stop omnifleet-agent@r2" in of_r2[name].fix
    assert of_r2["reach r3"].status == "fail" and of_r2["reach r1"].status == "fail"




# ------------------------------------------------------------------- the command line


@pytest.mark.timeout(60)
def test_a_wrong_anchor_is_named_and_the_command_exits_3_or_2_when_refused(
    rig: Rig, capsys: pytest.CaptureFixture[str],
) -> None:
    """`fleet doctor --json` as a user runs it, on a fleet file whose a2 is half a metre
    from where the (emulated) anchor is."""
    moved = (ANCHORS[0], (4.5, 0.0, 2.0), ANCHORS[2], ANCHORS[3])
    path, _ = rig.config(anchors=moved)
    code = main(["doctor", "--config", str(path), "--robot", "r1", "--json", *rig.cli_zenoh()])
    out = capsys.readouterr()
    assert code == 3, out.err
    report = json.loads(out.out)
    assert report["ok"] is False and report["failed"] == 1
    failed = [c for c in report["checks"] if c["status"] == "fail"]
    assert [c["check"] for c in failed] == ["anchors"]
    anchors = failed[0]
    assert "0xA001" in anchors["detail"] and "a2" in anchors["detail"]
    assert "0.500 m" in anchors["detail"] and "survey anchor a2 again" in anchors["fix"]
    assert {c["check"]: c["status"] for c in report["checks"]}["tag"] == "pass"

    # --move while r2's agent runs: refused before anything moves
    code = main(["doctor", "--config", str(path), "--robot", "r1", "--move",
                 *rig.cli_zenoh()])
    out = capsys.readouterr()
    assert code == 2 and out.out == ""
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and "r2" in lines[0] and "running" in lines[0], out.err

    for args, needle in ((["--robot", "r9"], "no robot 'r9'"),):
        code = main(["doctor", "--config", str(path), *args, *rig.cli_zenoh()])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    sim = rig.dir / "sim.toml"
    sim.write_text(fleet_toml(rig.name, None))
    code = main(["doctor", "--config", str(sim), "--robot", "r1", *rig.cli_zenoh()])
    err = capsys.readouterr().err
    assert code == 2 and '"sim"' in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(DoctorRefusedError):
        run_doctor(load_config(sim), ["r2"], rig.zenoh(), threading.Event())


# -------------------------------------------------------- the emulator's reversed encoder


@pytest.mark.timeout(30)
def test_the_emulated_reversal_counts_on_without_a_jump() -> None:
    """In process: a reversed encoder goes on from its count, then counts down while its
    wheel turns forwards; restored, it goes on from there again."""
    emu = FleetEmulator([EmulatedRobot("r1", (1.0, 1.5))],
                        [(f"a{i}", p) for i, p in enumerate(ANCHORS)])
    emu.start()
    try:
        board = emu.boards["r1"]
        with MotorBoard(board.path, timeout_s=0.2) as motor:
            motor.configure(250, 200)

            def ticks() -> tuple[int, int, int]:
                rec = motor.wait_encoder(1.0, after_ns=time.monotonic_ns())
                assert rec is not None
                return rec.message.ticks

            def spin(w: float) -> None:
                end = time.monotonic() + 0.3
                while time.monotonic() < end:
                    motor.set_wheel_speeds(w, w, w)
                    time.sleep(0.02)
                motor.set_wheel_speeds(0.0, 0.0, 0.0)
                time.sleep(0.3)  # the wheels come to rest (50 ms lag)

            spin(2.0)
            before = ticks()
            board.reverse_encoders([0])
            assert board.reversed_encoders == frozenset({0})
            assert ticks() == before  # no jump at the change
            spin(2.0)
            after = ticks()
            assert after[0] - before[0] < -20 and after[1] - before[1] > 20
            board.reverse_encoders([])
            assert ticks() == after
            with pytest.raises(ValueError, match="among 0, 1, 2"):
                board.reverse_encoders([3])
    finally:
        emu.stop()
    with contextlib.suppress(FileNotFoundError):
        assert not os.path.lexists(board.path)

