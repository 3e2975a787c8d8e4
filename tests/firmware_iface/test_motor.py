"""The motor-board client against the emulated board, through a real pseudo-terminal.

The world is stepped by hand where a test compares numbers (kinematics, encoder
ticks), and by a WorldClock where the board's timers matter (watchdog).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import cast

import numpy as np
import pytest

from firmware_iface.errors import DeviceError, DeviceTimeoutError, FirmwareError, MotorNackError
from firmware_iface.motor import MotorBoard, Received
from firmware_iface.motor_messages import (
    EncoderReport,
    Fault,
    Message,
    MsgType,
    NackCode,
    Setpoint,
    Status,
)
from sim_hw.motor_board import EmulatedMotorBoard, OutputFaults
from sim_hw.world import World, WorldClock

START = (1.0, 1.0)
TWIST = (0.3, 0.2, 0.0)  # body vx, vy (m/s), omega (rad/s)


def _until(condition: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _step(world: World, seconds: float, dt: float = 0.001) -> None:
    for _ in range(round(seconds / dt)):
        world.step(dt)


def _wheels(world: World) -> tuple[float, float, float]:
    w = world.config.inverse_kinematics(TWIST)
    return float(w[0]), float(w[1]), float(w[2])


@pytest.fixture
def world() -> World:
    return World(starts=(START,))


@pytest.fixture
def board(world: World) -> Iterator[EmulatedMotorBoard]:
    threads_before = set(threading.enumerate())
    emu = EmulatedMotorBoard(world, 0).start()
    path = emu.path
    try:
        yield emu
    finally:
        emu.stop()
    assert not os.path.lexists(path) and not os.path.exists(os.path.dirname(path))
    leaked = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
    assert not leaked, leaked


@pytest.fixture
def client(board: EmulatedMotorBoard) -> Iterator[MotorBoard]:
    # A roomier timeout than the default keeps a loaded CI machine from retrying.
    motor = MotorBoard(board.path, timeout_s=0.2)
    try:
        yield motor
    finally:
        motor.close()


def _started(client: MotorBoard, world: World, watchdog_ms: int = 5000) -> int:
    """Configure a long watchdog, send the test twist, wait until the board took it."""
    client.configure(watchdog_ms, 0)
    seq = client.set_wheel_speeds(*_wheels(world))
    got = client.wait_status(lambda s: s.last_command_seq == seq and not s.watchdog_tripped)
    assert got is not None
    return seq


# ------------------------------------------------------------------ requests


def test_info_configure_and_time_sync(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    info = client.info()
    cfg = world.config
    assert info.firmware_version == (1, 0, 0)
    assert info.ticks_per_rev == cfg.ticks_per_rev
    assert info.wheel_radius_m == pytest.approx(cfg.wheel_radius_m, rel=1e-6)
    assert info.base_radius_m == pytest.approx(cfg.wheel_base_m, rel=1e-6)

    client.configure(120, 50)
    assert (board.watchdog_ms, board.encoder_rate_hz) == (120, 50)
    for bad in ((9, 0), (0, 0), (100, 1001)):
        with pytest.raises(MotorNackError, match="refused CONFIGURE: BAD_VALUE") as nack:
            client.configure(*bad)
        assert nack.value.code == NackCode.BAD_VALUE and board.path in str(nack.value)
    assert (board.watchdog_ms, board.encoder_rate_hz) == (120, 50)  # all or nothing

    board.busy_configures = 1  # BUSY is retried with a new seq
    client.configure(250, 0)
    assert (board.watchdog_ms, board.encoder_rate_hz) == (250, 0)
    board.busy_configures = 10
    with pytest.raises(MotorNackError, match="BUSY"):
        client.configure(300, 0)
    board.busy_configures = 0

    for _ in range(5):
        before = time.monotonic_ns()
        sync = client.time_sync()
        expected = board.board_ns() - time.monotonic_ns()
        assert 0 < sync.round_trip_ns < 50_000_000
        assert sync.host_ns >= before
        assert abs(sync.board_minus_host_ns - expected) < sync.round_trip_ns + 1_000_000
        # The board clock started with the board.
        assert 0 < sync.board_ns < board.board_ns()


def test_board_starts_tripped_and_heartbeat_does_not_clear_it(
    board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    status = client.heartbeat()
    assert status.watchdog_tripped and not status.estopped and status.faults == Fault.NONE
    assert status.battery_mv == board.battery_mv
    assert client.heartbeat().watchdog_tripped
    assert client.status is not None and client.status.message.watchdog_tripped


def test_status_comes_at_least_at_2_hz_unasked(
    board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    client.drain_reports()
    stamps: list[int] = []
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        rec = client.get_report(0.1)
        if rec is not None and isinstance(rec.message, Status):
            stamps.append(rec.host_ns)
    assert len(stamps) >= 2
    assert max(np.diff(stamps)) <= 0.5e9


def test_refusals_get_the_right_nack(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    def nack(seq: int) -> tuple[int, int] | None:
        got = client.nack_for(seq, 1.0)
        return None if got is None else (got.acked_type, int(got.code))

    assert nack(client.send_raw(0x7E, b"")) == (0x7E, NackCode.UNKNOWN_TYPE)
    assert nack(client.send_raw(MsgType.STATUS, bytes(7))) == (0x82, NackCode.UNKNOWN_TYPE)
    assert nack(client.send_raw(MsgType.HEARTBEAT, b"\x00")) == (0x02, NackCode.BAD_LENGTH)
    assert nack(client.send_raw(MsgType.SETPOINT, bytes(11))) == (0x01, NackCode.BAD_LENGTH)
    assert nack(client.send_raw(MsgType.ESTOP, b"\x02")) == (0x03, NackCode.BAD_VALUE)

    seq = _started(client, world)
    good = world.wheel_setpoints(0)
    too_fast = board.max_wheel_speed_rad_s * 1.01
    for speeds in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -too_fast)):
        refused = client.send(Setpoint(speeds))
        assert nack(refused) == (0x01, NackCode.BAD_VALUE)
    assert np.array_equal(world.wheel_setpoints(0), good)  # the previous setpoint stays
    assert board.last_command_seq == seq
    with pytest.raises(ValueError, match="finite"):
        client.set_wheel_speeds(math.nan, 0.0, 0.0)
    assert client.info().ticks_per_rev == world.config.ticks_per_rev  # still in step


# ------------------------------------------------------------- kinematics


def test_setpoints_move_the_robot_as_kinematics_predict(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    wheels = _wheels(world)
    _started(client, world)
    assert np.allclose(world.wheel_setpoints(0), wheels, rtol=1e-6)  # f32 on the wire
    duration = 0.5
    _step(world, duration)
    x, y, theta = world.pose(0)
    moved = np.array([x - START[0], y - START[1]])
    v = np.array(TWIST[:2])
    cfg = world.config
    # The motor lag costs about tau of travel; the acceleration limit a little more,
    # at most the time to ramp the fastest wheel to speed.
    ramp_s = max(abs(w) for w in wheels) / cfg.max_wheel_accel_rad_s2
    speed = float(np.linalg.norm(v))
    lag_free = speed * (duration - cfg.motor_time_constant_s)
    assert lag_free - speed * ramp_s < np.linalg.norm(moved) <= lag_free + 1e-3
    direction = math.atan2(moved[1], moved[0]) - math.atan2(v[1], v[0])
    assert abs(direction) < math.radians(0.5)
    assert abs(theta) < 1e-6


def test_encoder_reports_at_the_rate_and_match_the_world(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    _started(client, world)
    _step(world, 0.3)
    ticks = tuple(int(t) for t in world.encoder_ticks(0))
    assert min(abs(t) for t in ticks) > 0
    client.configure(5000, 100)
    client.drain_reports()
    first = client.wait_encoder(1.0, after_ns=time.monotonic_ns())
    assert first is not None
    window_s = 0.5
    deadline = first.host_ns + int(window_s * 1e9)
    reports: list[Received[EncoderReport]] = [first]
    while (rec := client.get_report(1.0)) is not None:
        if isinstance(rec.message, EncoderReport) and rec.host_ns > first.host_ns:
            reports.append(cast("Received[EncoderReport]", rec))
        if rec.host_ns >= deadline:
            break
    assert 0.8 * 100 * window_s <= len(reports) <= 1.2 * 100 * window_s + 1
    sample_gaps = np.diff([r.message.sample_time_us for r in reports])
    assert abs(np.median(sample_gaps) - 10_000) < 1_000
    assert all(r.message.ticks == ticks for r in reports)
    assert all(0 <= r.board_time_us - r.message.sample_time_us < 5_000 for r in reports)

    # Ticks follow the wheels, and integrate back to the pose through the kinematics.
    _step(world, 0.2)
    # a report sampled while the world was being stepped may still be on its way on a
    # loaded machine: wait for one sampled after the step (the world no longer moves)
    target = tuple(int(t) for t in world.encoder_ticks(0))
    latest = None
    give_up = time.monotonic() + 2.0
    while time.monotonic() < give_up:
        latest = client.wait_encoder(0.5, after_ns=time.monotonic_ns())
        if latest is not None and latest.message.ticks == target:
            break
    assert latest is not None
    assert latest.message.ticks == target
    angles = np.array(latest.message.ticks) * (2 * math.pi / world.config.ticks_per_rev)
    dx, dy, _ = world.config.forward_kinematics(angles)
    x, y, _ = world.pose(0)
    assert abs(dx - (x - START[0])) < 1e-3 and abs(dy - (y - START[1])) < 1e-3

    client.configure(5000, 0)
    client.drain_reports()
    quiet_from = time.monotonic_ns()
    assert client.wait_encoder(0.1, after_ns=quiet_from + 5_000_000) is None


def test_reports_reach_a_callback(world: World, board: EmulatedMotorBoard) -> None:
    got: list[Received[Message]] = []
    seen = threading.Event()

    def on_report(rec: Received[Message]) -> None:
        got.append(rec)
        if sum(isinstance(r.message, EncoderReport) for r in got) >= 5:
            seen.set()

    with MotorBoard(board.path, timeout_s=0.2, on_report=on_report) as motor:
        motor.configure(5000, 200)
        assert seen.wait(1.0)
    encoders = [r for r in got if isinstance(r.message, EncoderReport)]
    assert [r.host_ns for r in got] == sorted(r.host_ns for r in got)
    assert [r.seq for r in encoders] == sorted(r.seq for r in encoders)
    # The queue saw the same messages as the callback.
    queued = [r for r in motor.drain_reports() if isinstance(r.message, EncoderReport)]
    assert [r.seq for r in queued[: len(encoders)]] == [r.seq for r in encoders[: len(queued)]]


# --------------------------------------------------------- watchdog, e-stop


def test_watchdog_stops_the_robot_and_the_next_setpoint_clears_it(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    with WorldClock(world, rate_hz=1000.0):
        client.configure(100, 0)
        wheels = _wheels(world)
        seq = client.set_wheel_speeds(*wheels)
        assert client.wait_status(lambda s: not s.watchdog_tripped) is not None
        for _ in range(10):  # 0.2 s of setpoints every 20 ms: no trip
            time.sleep(0.02)
            seq = client.set_wheel_speeds(*wheels)
        assert _until(lambda: board.last_command_seq == seq, 1.0)
        assert not board.watchdog_tripped
        assert np.max(np.abs(world.wheel_speeds(0))) > 5.0
        last = time.monotonic_ns()
        tripped = client.wait_status(lambda s: s.watchdog_tripped, 1.0, after_ns=last)
        assert tripped is not None
        assert 0.09 < (tripped.host_ns - last) / 1e9 < 0.3
        assert tripped.message.last_command_seq == seq
        assert world.wait_for_time(world.time_s + 0.3, timeout=2.0)
        assert np.max(np.abs(world.wheel_speeds(0))) < 1e-9
        # A heartbeat feeds the watchdog but neither clears the flag nor drives.
        assert client.heartbeat().watchdog_tripped
        assert np.max(np.abs(world.wheel_setpoints(0))) == 0.0
        seq = client.set_wheel_speeds(*wheels)
        cleared = client.wait_status(lambda s: not s.watchdog_tripped and s.last_command_seq == seq)
        assert cleared is not None
        assert np.allclose(world.wheel_setpoints(0), wheels, rtol=1e-6)


def test_heartbeat_thread_keeps_the_watchdog_fed(world: World, board: EmulatedMotorBoard) -> None:
    with MotorBoard(board.path, timeout_s=0.2, heartbeat_s=0.02) as motor:
        motor.configure(100, 0)
        seq = motor.set_wheel_speeds(*_wheels(world))
        assert motor.wait_status(lambda s: s.last_command_seq == seq and not s.watchdog_tripped)
        start = time.monotonic_ns()
        assert motor.wait_status(lambda s: s.watchdog_tripped, 0.4, after_ns=start) is None
        assert not board.watchdog_tripped
    # Without the client the heartbeats stop, and the board trips.
    assert _until(lambda: board.watchdog_tripped, 1.0)


def test_estop_nacks_setpoints_until_release(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    _started(client, world)
    before = time.monotonic_ns()
    client.estop(True)
    assert client.wait_status(lambda s: s.estopped, after_ns=before) is not None
    assert np.max(np.abs(world.wheel_setpoints(0))) == 0.0
    seq = client.set_wheel_speeds(*_wheels(world))
    refused = client.nack_for(seq, 1.0)
    assert refused is not None and refused.code == NackCode.ESTOPPED
    assert np.max(np.abs(world.wheel_setpoints(0))) == 0.0
    client.estop(True)  # always acked
    assert client.heartbeat().estopped and client.info().ticks_per_rev > 0

    board.set_faults(Fault.OVERCURRENT)
    with pytest.raises(MotorNackError, match="ESTOP: FAULT") as nack:
        client.estop(False)
    assert nack.value.code == NackCode.FAULT and client.heartbeat().faults & Fault.OVERCURRENT
    board.set_faults(Fault.NONE)

    before = time.monotonic_ns()
    client.estop(False)
    assert client.wait_status(lambda s: not s.estopped, after_ns=before) is not None
    # The setpoint held before the e-stop is forgotten.
    assert np.max(np.abs(world.wheel_setpoints(0))) == 0.0
    seq = client.set_wheel_speeds(*_wheels(world))
    assert _until(lambda: board.last_command_seq == seq, 1.0)
    assert client.nack_for(seq) is None
    assert np.allclose(world.wheel_setpoints(0), _wheels(world), rtol=1e-6)


# ------------------------------------------------------------------ faults


def test_corrupt_frames_are_dropped_and_counted(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    _started(client, world)
    _step(world, 0.3)
    ticks = tuple(int(t) for t in world.encoder_ticks(0))
    board.output_faults = OutputFaults(corrupt_every=3, types=frozenset({MsgType.ENCODER_REPORT}))
    dropped_before = client.frame_stats.dropped_segments
    client.configure(5000, 200)
    client.drain_reports()
    seen: list[EncoderReport] = []
    deadline = time.monotonic() + 0.4
    while time.monotonic() < deadline:
        rec = client.get_report(0.1)
        if rec is not None and isinstance(rec.message, EncoderReport):
            seen.append(rec.message)
    client.configure(5000, 0)
    assert len(seen) > 30
    assert all(r.ticks == ticks for r in seen)  # nothing wrong got through
    assert board.frames_corrupted >= 15
    dropped = client.frame_stats.dropped_segments - dropped_before
    assert board.frames_corrupted - 2 <= dropped <= board.frames_corrupted
    assert client.lost_frames >= dropped - 2  # the board's seq gaps show them too

    # Every INFO corrupted: the request times out rather than accept a bad one.
    board.output_faults = OutputFaults(corrupt_every=1, types=frozenset({MsgType.INFO}))
    with pytest.raises(DeviceTimeoutError, match="INFO_REQUEST"):
        client.info()
    # Every second INFO dropped: a retry gets through.
    board.output_faults = OutputFaults(drop_every=2, types=frozenset({MsgType.INFO}))
    for _ in range(3):
        assert client.info().ticks_per_rev == world.config.ticks_per_rev
    assert board.frames_dropped >= 1
    board.output_faults = OutputFaults()
    assert client.info().ticks_per_rev == world.config.ticks_per_rev


def test_split_and_delayed_bytes_are_survived(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    dropped_before = client.frame_stats.dropped_segments
    board.output_faults = OutputFaults(split=7, split_gap_s=0.002)
    assert client.info().ticks_per_rev == world.config.ticks_per_rev
    assert client.heartbeat().watchdog_tripped
    client.configure(5000, 100)
    after = time.monotonic_ns()
    assert client.wait_encoder(1.0, after_ns=after) is not None
    client.configure(5000, 0)
    assert client.frame_stats.dropped_segments == dropped_before

    board.output_faults = OutputFaults(delay_s=0.05)
    sync = client.time_sync()
    assert sync.round_trip_ns >= 50_000_000
    assert client.info().ticks_per_rev == world.config.ticks_per_rev
    board.output_faults = OutputFaults()
    assert client.time_sync().round_trip_ns < 50_000_000
    assert client.frame_stats.dropped_segments == dropped_before


def test_unplug_and_replug_are_survived(
    world: World, board: EmulatedMotorBoard, client: MotorBoard
) -> None:
    _started(client, world, watchdog_ms=100)
    board.unplug()
    assert board.pty_path is None and not os.path.lexists(board.path)
    assert _until(lambda: not client.connected)
    with pytest.raises(DeviceError, match="not connected"):
        client.set_wheel_speeds(0.0, 0.0, 0.0)
    with pytest.raises(DeviceError):
        client.info()
    # The board runs on without its host: the watchdog stops the robot.
    assert _until(lambda: board.watchdog_tripped, 1.0)
    board.replug()
    assert board.pty_path is not None and os.path.realpath(board.path) == board.pty_path
    assert client.wait_connected(2.0) and client.reconnects == 1
    assert client.info().ticks_per_rev == world.config.ticks_per_rev
    assert client.heartbeat().watchdog_tripped
    client.configure(1000, 100)
    assert client.wait_encoder(1.0, after_ns=time.monotonic_ns()) is not None
    client.configure(1000, 0)


def test_frozen_board_times_out_naming_the_port(board: EmulatedMotorBoard) -> None:
    with MotorBoard(board.path) as motor:  # the defaults: 50 ms, 2 retries
        assert motor.info() is not None
        board.freeze()
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="no reply to INFO_REQUEST") as err:
            motor.info()
        assert 0.14 < time.monotonic() - started < 0.5
        assert board.path in str(err.value) and "3 attempts" in str(err.value)
        with pytest.raises(DeviceTimeoutError, match="ESTOP"):
            motor.estop(True)
        board.thaw()
        assert motor.info() is not None
        assert not board.estopped  # a frozen board did not act on what it was sent


def test_sequence_numbers_and_board_clock_wrap(world: World) -> None:
    threads_before = set(threading.enumerate())
    wrap_in_us = 100_000
    with (
        EmulatedMotorBoard(
            world, 0, first_seq=0xFFFD, clock_start_us=(1 << 32) - wrap_in_us
        ) as emu,
        MotorBoard(emu.path, timeout_s=0.2, first_seq=0xFFFE) as motor,
    ):
        for _ in range(6):
            motor.info()
            assert motor.time_sync().round_trip_ns > 0
        motor.configure(5000, 200)
        assert _until(lambda: emu.board_ns() > (1 << 32) * 1000 + 100_000_000, 1.0)
        motor.configure(5000, 0)
        reports = [
            cast("Received[EncoderReport]", r)
            for r in motor.drain_reports()
            if isinstance(r.message, EncoderReport)
        ]
        assert len(reports) > 20
        stamps = [r.board_time_us for r in reports]
        assert stamps == sorted(stamps) and stamps[0] < (1 << 32) < stamps[-1]
        assert max(np.diff(stamps)) < 50_000  # unwrapped: no jump back by 2**32
        assert min(r.message.sample_time_us for r in reports) < wrap_in_us  # raw u32 wrapped
        sync = motor.time_sync()
        assert sync.board_ns > (1 << 32) * 1000  # TIMESYNC's clock is the same, in 64 bits
        assert motor.lost_frames == 0 and motor.late_replies == 0
    assert not [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]


def test_open_errors_and_pyserial_urls() -> None:
    with pytest.raises(DeviceError, match="/nonexistent/tty"):
        MotorBoard("/nonexistent/tty")
    # loop:// hands our own frames back: host types from the "board" are not accepted
    # as answers, so a request times out and nothing is misread.
    with MotorBoard("loop://", timeout_s=0.05, retries=0) as motor:
        motor.set_wheel_speeds(1.0, 2.0, 3.0)
        assert _until(lambda: motor.bad_messages >= 1, 1.0)
        with pytest.raises(DeviceTimeoutError, match="loop://"):
            motor.info()
        assert motor.status is None and motor.encoder is None
    assert issubclass(DeviceTimeoutError, FirmwareError)


def test_socket_url_reaches_the_board_through_a_tcp_bridge(board: EmulatedMotorBoard) -> None:
    # a board on a serial-to-TCP bridge (ser2net and the like): socket:// on loopback,
    # a port the kernel picked, bytes copied both ways to the emulated board's pty
    import select
    import socket

    import serial

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    done = threading.Event()

    def bridge() -> None:
        conn, _ = server.accept()
        tty = serial.Serial(board.path, timeout=0)
        try:
            while not done.is_set():
                ready, _, _ = select.select([conn, tty.fileno()], [], [], 0.05)
                if conn in ready:
                    data = conn.recv(4096)
                    if not data:
                        break
                    tty.write(data)
                if tty.fileno() in ready:
                    conn.sendall(os.read(tty.fileno(), 4096))
        finally:
            tty.close()
            conn.close()

    thread = threading.Thread(target=bridge, name="tcp-bridge")
    thread.start()
    try:
        with MotorBoard(f"socket://127.0.0.1:{port}", timeout_s=0.3) as motor:
            assert motor.info().ticks_per_rev > 0
            motor.configure(200, 0)
            assert motor.time_sync().round_trip_ns > 0
    finally:
        done.set()
        thread.join(timeout=5)
        server.close()
    assert not thread.is_alive()
