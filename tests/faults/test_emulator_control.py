"""sim_hw.emulator_control: the fault hooks of a running emulator over a loopback socket.

The in-process tests drive a real :class:`~sim_hw.emulator.FleetEmulator` (real ptys)
through the server and check each fault with the real host clients
(:mod:`firmware_iface`); the CLI test runs ``fleet emulate --control-file`` as a process
and ``python -m sim_hw.emulator_control`` against it, as a person would.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_iface.errors import DeviceTimeoutError, ProtocolError, UwbError
from firmware_iface.motor import MotorBoard
from firmware_iface.uwb import UwbTag
from sim_hw.emulator import EmulatedRobot, FleetEmulator
from sim_hw.emulator_control import (
    EmulatorControlServer,
    control,
    read_control_file,
    write_control_file,
)
from sim_hw.jsonl_control import ControlError

ANCHORS = [("a1", (0.0, 0.0, 2.0)), ("a2", (4.0, 0.0, 2.0)), ("a3", (4.0, 5.0, 2.0)),
           ("a4", (0.0, 5.0, 2.0))]


@pytest.fixture
def served() -> Iterator[tuple[FleetEmulator, EmulatorControlServer]]:
    emu = FleetEmulator([EmulatedRobot("r1", (1.0, 1.5)),
                         EmulatedRobot("r2", (2.5, 3.0), motor=False)], ANCHORS, seed=5)
    emu.start()
    server: EmulatorControlServer | None = None
    try:
        server = EmulatorControlServer(emu).start()
        yield emu, server
    finally:
        if server is not None:
            server.stop()
        emu.stop()


def _ok(server: EmulatorControlServer, request: dict[str, Any]) -> dict[str, Any]:
    reply = control(server.address, request)
    assert reply["ok"] is True, reply
    return reply


@pytest.mark.timeout(30)
def test_list_unplug_replug_freeze_thaw_and_garbage(
    served: tuple[FleetEmulator, EmulatorControlServer],
) -> None:
    emu, server = served
    robots = _ok(server, {"cmd": "list"})["robots"]
    assert set(robots) == {"r1", "r2"}
    assert set(robots["r1"]) == {"motor", "uwb"} and set(robots["r2"]) == {"uwb"}
    motor_path = robots["r1"]["motor"]["path"]
    assert robots["r1"]["motor"]["plugged"] and os.path.exists(motor_path)

    for _ in range(2):  # idempotent: the second unplug changes nothing
        dev = _ok(server, {"cmd": "unplug", "robot": "r1", "device": "motor"})
        assert dev["robots"]["r1"]["motor"]["plugged"] is False
        assert not os.path.lexists(motor_path)
    dev = _ok(server, {"cmd": "replug", "robot": "r1", "device": "motor"})
    assert dev["robots"]["r1"]["motor"]["plugged"] is True
    with MotorBoard(motor_path, timeout_s=0.5) as motor:  # a board behind the path again
        assert motor.info().ticks_per_rev > 0

    uwb_path = robots["r2"]["uwb"]["path"]
    with UwbTag(uwb_path) as tag:
        tag.pos_get()
        assert _ok(server, {"cmd": "freeze", "robot": "r2", "device": "uwb"})[
            "robots"]["r2"]["uwb"]["frozen"] is True
        with pytest.raises(DeviceTimeoutError):
            tag.pos_get()
        _ok(server, {"cmd": "thaw", "robot": "r2", "device": "uwb"})
        time.sleep(0.2)  # the timed-out request's late bytes: let the client resync
        tag.pos_get()

        _ok(server, {"cmd": "garbage", "robot": "r2", "device": "uwb", "every": 1})
        for _ in range(3):
            with pytest.raises((ProtocolError, UwbError)):
                tag.pos_get()
        dev = _ok(server, {"cmd": "garbage", "robot": "r2", "device": "uwb", "every": 0})
        assert dev["robots"]["r2"]["uwb"]["corrupted"] >= 3
        assert dev["robots"]["r2"]["uwb"]["garbage_every"] == 0
        tag.pos_get()
    assert emu.tags["r2"].answer_faults.corrupt_every == 0

    _ok(server, {"cmd": "garbage", "robot": "r1", "device": "motor", "every": 2})
    assert emu.boards["r1"].output_faults.corrupt_every == 2


@pytest.mark.timeout(30)
def test_bad_requests_get_one_line_and_change_nothing(
    served: tuple[FleetEmulator, EmulatorControlServer],
) -> None:
    emu, server = served
    bad: list[tuple[bytes, str]] = [
        (b"not json\n", "not JSON"),
        (b"[1]\n", "not a JSON object"),
        (b'{"robot": "r1"}\n', 'no "cmd"'),
        (b'{"cmd": "explode"}\n', "unknown cmd"),
        (b'{"cmd": "unplug", "robot": "r9", "device": "motor"}\n', "unknown robot"),
        (b'{"cmd": "unplug", "robot": "r1", "device": "wheel"}\n', "unknown device"),
        (b'{"cmd": "unplug", "robot": "r2", "device": "motor"}\n', "real hardware"),
        (b'{"cmd": "unplug", "robot": "r1"}\n', "unknown device"),
        (b'{"cmd": "garbage", "robot": "r1", "device": "uwb"}\n', "every"),
        (b'{"cmd": "garbage", "robot": "r1", "device": "uwb", "every": -1}\n', "every"),
        (b'{"cmd": "garbage", "robot": "r1", "device": "uwb", "every": true}\n', "every"),
        (b'{"cmd": "freeze", "robot": "r1", "device": "uwb", "now": 1}\n', "unknown key"),
        (b'{"cmd": "list", "all": true}\n', "unknown key"),
    ]
    with socket.create_connection(server.address, timeout=5) as sock:
        f = sock.makefile("rb")
        for line, expected in bad:
            sock.sendall(line)
            reply = json.loads(f.readline())
            assert reply["ok"] is False and expected in reply["error"], (line, reply)
            assert "\n" not in reply["error"]
        sock.sendall(b'{"cmd": "list"}\n')
        assert json.loads(f.readline())["ok"] is True  # the connection still serves
        f.close()
    robots = _ok(server, {"cmd": "list"})["robots"]
    assert robots["r1"]["motor"]["plugged"] and not robots["r1"]["uwb"]["frozen"]
    assert emu.tags["r1"].answer_faults.corrupt_every == 0


def test_control_file_round_trip_and_server_checks(tmp_path: Path) -> None:
    path = tmp_path / "emulator_control.json"
    write_control_file(path, ("127.0.0.1", 7600))
    assert json.loads(path.read_text()) == {"emulator_control": "127.0.0.1:7600"}
    assert read_control_file(path) == ("127.0.0.1", 7600)
    path.write_text('{"netem_control": "127.0.0.1:7600"}')  # the other run file
    with pytest.raises(ControlError, match="emulator_control"):
        read_control_file(path)
    with pytest.raises(ControlError, match="does not exist"):
        read_control_file(tmp_path / "missing.json")
    emu = FleetEmulator([EmulatedRobot("r1", (1.0, 1.5))], ANCHORS)
    with pytest.raises(ValueError, match="loopback"):
        EmulatorControlServer(emu, host="0.0.0.0")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim_hw.emulator_control", *args],
                          capture_output=True, text=True, timeout=30)


@pytest.mark.timeout(60)
def test_fleet_emulate_serves_the_hooks_and_removes_its_control_file(tmp_path: Path) -> None:
    config = tmp_path / "fleet.toml"
    config.write_text('[[robots]]\nid = "r1"\nstart = [1.0, 1.5]\n'
                      '[[robots]]\nid = "r2"\nstart = [2.5, 3.0]\n')
    control_file, devices_json = tmp_path / "emulator_control.json", tmp_path / "devices.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(config),
         "--devices-json", str(devices_json), "--control-file", str(control_file)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 20
        while not devices_json.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "no devices.json"
            time.sleep(0.05)
        assert control_file.exists()  # written before the devices file
        where = ("--control-file", str(control_file))
        listed = _cli(*where, "list")
        assert listed.returncode == 0, listed.stderr
        assert "r1 motor: plugged" in listed.stdout and "r2 uwb: plugged" in listed.stdout
        motor = json.loads(devices_json.read_text())["r1"]["motor"]
        done = _cli("unplug", "r1", "motor", *where)
        assert done.returncode == 0 and "UNPLUGGED" in done.stdout, done.stderr
        assert not os.path.lexists(motor)
        assert _cli(*where, "replug", "r1", "motor").returncode == 0
        assert os.path.exists(motor)
        got = _cli(*where, "--json", "garbage", "r2", "uwb", "--every", "3")
        assert got.returncode == 0, got.stderr
        assert json.loads(got.stdout)["robots"]["r2"]["uwb"]["garbage_every"] == 3
        for args, status in ((("unplug", "r9", "motor"), 1), (("garbage", "r1", "uwb"), 2),
                             (("freeze", "r1", "wheel"), 2), (("list",), 2)):
            full = args if args == ("list",) else (*where, *args)
            result = _cli(*full)
            assert result.returncode == status, (args, result.stderr)
            assert "Traceback" not in result.stderr and result.stderr.strip()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert not control_file.exists()  # no dead port left in the run's files
    unreachable = _cli("--address", "127.0.0.1:1", "list")
    assert unreachable.returncode == 1 and len(unreachable.stderr.strip().splitlines()) == 1
