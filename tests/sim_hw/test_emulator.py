"""The emulated fleet: the library with the real clients, and ``fleet emulate`` as a process."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from firmware_iface.motor import MotorBoard
from firmware_iface.uwb import UwbTag
from firmware_iface.uwb_tlv import Position
from sim_hw.emulator import (
    DeviceKind,
    EmulatedRobot,
    FleetEmulator,
    derive_seed,
    shift_into_room,
)
from sim_hw.uwb_tag import EmulatedUwbTag
from sim_hw.world import WorldConfig

STARTS = {"r1": (1.0, 1.0), "r2": (2.0, 2.5), "r3": (3.0, 4.0)}
# World-frame velocity for r1; heading 0, so it is also the body twist.
DRIVE = (0.6, 0.3, 0.0)
DRIVE_S = 0.5
# Per-axis sigma of one emulated fix is about 6 cm (7 cm ranges, four anchors); a mean of
# N_FIXES keeps the difference of two means near 3 cm, so 15 cm is several sigma.
N_FIXES = 8
UWB_TOL_M = 0.15


def _alive_new_threads(before: set[threading.Thread]) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t not in before and t.is_alive()]


@dataclass
class Fleet:
    emu: FleetEmulator
    motors: dict[str, MotorBoard]
    tags: dict[str, UwbTag]


@pytest.fixture(params=["loop", "grid", "threads"])
def fleet3(request: pytest.FixtureRequest) -> Iterator[Fleet]:
    """Three robots, served by one DeviceLoop (the default), that loop on the world's
    grid, or a thread per device."""
    threads_before = set(threading.enumerate())
    emu = FleetEmulator(
        [EmulatedRobot(rid, xy) for rid, xy in STARTS.items()], seed=7, serving=request.param
    )
    motors: dict[str, MotorBoard] = {}
    tags: dict[str, UwbTag] = {}
    try:
        emu.start()
        for rid, dev in emu.devices().items():
            # A roomier timeout than the default keeps a loaded CI machine from retrying.
            motors[rid] = MotorBoard(dev["motor"], timeout_s=0.2)
            tags[rid] = UwbTag(dev["uwb"])
        yield Fleet(emu, motors, tags)
    finally:
        for client in [*motors.values(), *tags.values()]:
            client.close()
        emu.stop()
    assert not _alive_new_threads(threads_before), _alive_new_threads(threads_before)


def _mean_fixes(
    tags: dict[str, UwbTag], n: int, timeout_s: float = 5.0
) -> dict[str, npt.NDArray[np.float64]]:
    """Mean (x, y) of the next ``n`` fresh fixes of every tag (a tag repeats its last fix
    until its update interval has passed, so repeats are skipped)."""
    fixes: dict[str, list[Position]] = {rid: [] for rid in tags}
    deadline = time.monotonic() + timeout_s
    while any(len(f) < n for f in fixes.values()):
        assert time.monotonic() < deadline, {rid: len(f) for rid, f in fixes.items()}
        for rid, tag in tags.items():
            p = tag.pos_get()
            if len(fixes[rid]) < n and (not fixes[rid] or p != fixes[rid][-1]):
                fixes[rid].append(p)
        time.sleep(0.02)  # pacing the polls; the tag makes a new fix every 0.1 s
    return {rid: np.array([[p.x_m, p.y_m] for p in f]).mean(axis=0) for rid, f in fixes.items()}


# --------------------------------------------------------------------------- library


def test_devices_are_stable_symlinks_in_one_dir(fleet3: Fleet) -> None:
    emu = fleet3.emu
    devices = emu.devices()
    assert list(devices) == list(STARTS)
    assert emu.device_dir is not None
    for rid, dev in devices.items():
        assert set(dev) == {"motor", "uwb"}
        for kind, path in dev.items():
            assert Path(path) == emu.device_dir / f"{rid}-{kind}"
            assert os.path.islink(path)
            assert os.path.realpath(path) == emu.pty_paths()[rid][kind]
    assert emu.running


def test_info_everywhere_and_one_robot_drives(fleet3: Fleet) -> None:
    emu, world = fleet3.emu, fleet3.emu.world
    for motor in fleet3.motors.values():
        info = motor.info()
        assert info.ticks_per_rev == world.config.ticks_per_rev
        assert info.wheel_radius_m == pytest.approx(world.config.wheel_radius_m, rel=1e-6)

    before = _mean_fixes(fleet3.tags, N_FIXES)
    for rid, xy in STARTS.items():
        # Each tag measures its own robot: the robots are metres apart.
        assert np.linalg.norm(before[rid] - xy) < UWB_TOL_M, (rid, before[rid])
    poses_before = {rid: world.pose(emu.index(rid)) for rid in STARTS}

    wheels = world.config.inverse_kinematics(DRIVE)
    motor = fleet3.motors["r1"]
    end = time.monotonic() + DRIVE_S
    seq = -1
    while time.monotonic() < end:
        # Well inside the board's 250 ms watchdog, as an agent's control loop would be.
        seq = motor.set_wheel_speeds(float(wheels[0]), float(wheels[1]), float(wheels[2]))
        time.sleep(0.05)
    assert motor.nack_for(seq) is None
    motor.set_wheel_speeds(0.0, 0.0, 0.0)
    # Let the wheels spin down (lag plus the acceleration limit) in simulated time.
    assert world.wait_for_time(world.time_s + 0.5, timeout=5.0)

    true_moved = np.subtract(world.pose(emu.index("r1"))[:2], poses_before["r1"][:2])
    direction = np.array(DRIVE[:2]) / math.hypot(*DRIVE[:2])
    nominal = math.hypot(*DRIVE[:2]) * DRIVE_S
    along = float(true_moved @ direction)
    across = float(true_moved[0] * direction[1] - true_moved[1] * direction[0])
    # Less than nominal by the spin-up lag; a bit more is possible from late loop wakeups.
    assert 0.4 * nominal < along < 1.3 * nominal, true_moved
    assert abs(across) < 0.01, true_moved
    for rid in ("r2", "r3"):
        assert world.pose(emu.index(rid)) == poses_before[rid]

    after = _mean_fixes(fleet3.tags, N_FIXES)
    uwb_moved = after["r1"] - before["r1"]
    assert np.linalg.norm(uwb_moved - true_moved) < UWB_TOL_M, (uwb_moved, true_moved)
    assert float(uwb_moved @ direction) > 0.4 * nominal - UWB_TOL_M
    for rid in ("r2", "r3"):
        assert np.linalg.norm(after[rid] - before[rid]) < UWB_TOL_M, (rid, after, before)


def test_stop_removes_every_path_and_is_idempotent() -> None:
    threads_before = set(threading.enumerate())
    with FleetEmulator([EmulatedRobot("a", (1.0, 1.0)), EmulatedRobot("b", (2.0, 2.0))]) as emu:
        paths = [p for dev in emu.devices().values() for p in dev.values()]
        device_dir = emu.device_dir
        assert device_dir is not None and all(os.path.lexists(p) for p in paths)
    emu.stop()
    assert not any(os.path.lexists(p) for p in paths)
    assert not device_dir.exists()
    assert not emu.running and emu.device_dir is None
    with pytest.raises(RuntimeError):
        emu.devices()
    with pytest.raises(RuntimeError, match="runs once"):
        emu.start()
    assert not _alive_new_threads(threads_before)


def test_start_failing_half_way_cleans_up(monkeypatch: pytest.MonkeyPatch) -> None:
    class BrokenTag(EmulatedUwbTag):
        def start(self) -> BrokenTag:
            if self.path.endswith("b-uwb"):
                raise OSError("no more ptys")
            super().start()
            return self

    monkeypatch.setattr("sim_hw.emulator.EmulatedUwbTag", BrokenTag)
    threads_before = set(threading.enumerate())
    robots = [EmulatedRobot(rid, (1.0 + i, 1.0)) for i, rid in enumerate("abc")]
    emu = FleetEmulator(robots)
    with pytest.raises(OSError, match="no more ptys"):
        emu.start()
    assert set(emu.boards) == {"a", "b"} and set(emu.tags) == {"a", "b"}
    paths = [d.path for d in [*emu.boards.values(), *emu.tags.values()]]
    assert not any(os.path.lexists(p) for p in paths)
    assert not Path(paths[0]).parent.exists()
    assert not _alive_new_threads(threads_before)
    emu.stop()


def test_partial_devices_and_bad_robots() -> None:
    with FleetEmulator(
        [EmulatedRobot("m", (1.0, 1.0), uwb=False), EmulatedRobot("u", (2.0, 2.0), motor=False)]
    ) as emu:
        devices = emu.devices()
        assert set(devices["m"]) == {"motor"} and set(devices["u"]) == {"uwb"}
    bad = [
        [EmulatedRobot("r1", (1.0, 1.0)), EmulatedRobot("r1", (2.0, 2.0))],
        [EmulatedRobot("../x", (1.0, 1.0))],
        [EmulatedRobot("r1", (0.0, 1.0))],  # its disc pokes through the wall
        [],
    ]
    for robots in bad:
        with pytest.raises(ValueError):
            FleetEmulator(robots)
    with pytest.raises(ValueError, match="3 anchors"):
        FleetEmulator([EmulatedRobot("r1", (1.0, 1.0))], [("a1", (0.0, 0.0, 2.0))])
    with pytest.raises(ValueError, match="serving must be one of loop, grid, threads"):
        FleetEmulator([EmulatedRobot("r1", (1.0, 1.0))], serving="processes")


def test_seeds_are_derived_and_deterministic() -> None:
    seeds = {derive_seed(s, i, k) for s in (0, 1) for i in (0, 1, 2) for k in DeviceKind}
    assert len(seeds) == 12
    assert derive_seed(5, 2, DeviceKind.UWB) == derive_seed(5, 2, DeviceKind.UWB)

    def fixes(seed: int) -> list[object]:
        robots = [EmulatedRobot(rid, xy) for rid, xy in STARTS.items()]
        with FleetEmulator(robots, seed=seed) as emu:
            return [emu.tags[rid].measure() for rid in STARTS for _ in range(3)]

    assert fixes(11) == fixes(11)
    assert fixes(11) != fixes(12)


def test_shift_into_room_keeps_the_formation() -> None:
    cfg = WorldConfig()
    starts = [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (4.0, 0.0)]  # the paper's Experiment 1
    shifted, (dx, dy) = shift_into_room(starts, cfg)
    assert dx == pytest.approx(-cfg.body_radius_m) and dy == pytest.approx(cfg.body_radius_m)
    assert np.allclose(np.subtract(shifted, (dx, dy)), starts)
    FleetEmulator([EmulatedRobot(str(i), xy) for i, xy in enumerate(shifted)])  # fits
    assert shift_into_room([(1.0, 1.0)], cfg) == (((1.0, 1.0),), (0.0, 0.0))
    with pytest.raises(ValueError, match="span"):
        shift_into_room([(0.0, 1.0), (3.9, 1.0)], cfg)


# ------------------------------------------------------------------------------- CLI

TWO_ROBOTS = """
[[robots]]
id = "r1"
start = [1.0, 1.5]
[[robots]]
id = "r2"
start = [2.5, 3.0]
[[links]]
from = "r1"
to = "r2"
"""


def _emulate(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_file(path: Path, proc: subprocess.Popen[str], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"fleet emulate exited with {proc.returncode}: {err}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {path.name} after {timeout_s} s")
        time.sleep(0.02)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_cli_serves_devices_until_signalled(tmp_path: Path, signum: signal.Signals) -> None:
    config = tmp_path / "fleet.toml"
    config.write_text(TWO_ROBOTS)
    devices_json = tmp_path / "devices.json"
    proc = _emulate("--config", str(config), "--devices-json", str(devices_json))
    try:
        _wait_for_file(devices_json, proc)
        devices = json.loads(devices_json.read_text())
        assert set(devices) == {"r1", "r2"}
        starts = {"r1": (1.0, 1.5), "r2": (2.5, 3.0)}
        for rid, dev in devices.items():
            assert set(dev) == {"motor", "uwb"}
            with MotorBoard(dev["motor"], timeout_s=0.2) as motor:
                assert motor.info().ticks_per_rev > 0
            with UwbTag(dev["uwb"]) as tag:
                p = tag.pos_get()
            assert math.hypot(p.x_m - starts[rid][0], p.y_m - starts[rid][1]) < 0.3
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Ctrl-C to stop" in out and "r1-motor" in out
    assert "Traceback" not in err
    paths = [Path(p) for dev in devices.values() for p in dev.values()]
    assert not any(os.path.lexists(p) for p in paths)
    assert not paths[0].parent.exists()
    assert not list(tmp_path.glob(".devices.json.*"))  # the atomic write left no temp file


def test_cli_duration_and_shifted_starts(tmp_path: Path) -> None:
    config = tmp_path / "fleet.toml"
    # Default starts are (0, 0): every robot's disc pokes through the walls, so the
    # fleet is shifted into the room as a whole.
    config.write_text('[[robots]]\nid = "a"\n[[robots]]\nid = "b"\nstart = [1.0, 0.0]\n')
    devices_json = tmp_path / "devices.json"
    proc = _emulate(
        "--config", str(config), "--devices-json", str(devices_json), "--duration", "0.3"
    )
    try:
        out, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "starts shifted by (+0.11" in lines[0], err
    assert "4 m x 5 m room" in lines[0]
    assert "Ctrl-C to stop" in out
    devices = json.loads(devices_json.read_text())
    assert not Path(devices["a"]["motor"]).parent.exists()


def test_cli_without_sim_devices_is_usage_error(tmp_path: Path) -> None:
    config = tmp_path / "fleet.toml"
    config.write_text(
        '[[robots]]\nid = "r1"\nstart = [1.0, 1.0]\nmotor = "/dev/ttyUSB0"\nuwb = "/dev/ttyACM0"\n'
    )
    r = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "emulate", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2
    assert r.stdout == ""
    # one robot: the config's warning that it is alone, then the one-line error
    lines = [ln for ln in r.stderr.strip().splitlines() if ": warning: " not in ln]
    assert len(lines) == 1 and str(config) in lines[0] and "sim" in lines[0], r.stderr


def test_cli_help_documents_the_signal_exit() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "emulate", "--help"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "usage: fleet emulate" in text and "--devices-json FILE" in text
    assert "exit 0 after a signal" in text


def test_cli_room_grows_to_the_fleets_room(tmp_path: Path) -> None:
    # starts 7 m apart: more than the default 4 m x 5 m world holds, inside the fleet's
    # 8 m x 10 m room (its geofence): the emulated world is that room
    config = tmp_path / "fleet.toml"
    config.write_text(
        '[[robots]]\nid = "a"\nstart = [0.5, 0.5]\n[[robots]]\nid = "b"\nstart = [7.5, 9.0]\n'
        "[safety]\nroom = [[0.0, 0.0], [8.0, 10.0]]\n"
    )
    devices_json = tmp_path / "devices.json"
    proc = _emulate(
        "--config", str(config), "--devices-json", str(devices_json), "--duration", "0.3"
    )
    try:
        out, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "shifted" not in err and "Ctrl-C to stop" in out
