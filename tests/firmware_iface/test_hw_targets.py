"""Protocol conformance of a motor board and a UWB tag: one suite, two targets.

By default every test talks to the emulator through a real pseudo-terminal; with
``--motor-port DEV`` / ``--uwb-port DEV`` the same tests talk to real hardware.
Only what any conforming device must do is checked here (no fault injection, no
world positions); the emulator-only behaviour is in test_motor.py and test_uwb.py.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator

import pytest

from firmware_iface.errors import MotorNackError
from firmware_iface.motor import MotorBoard
from firmware_iface.motor_messages import EncoderReport, NackCode
from firmware_iface.uwb import UwbTag
from sim_hw.motor_board import EmulatedMotorBoard
from sim_hw.uwb_tag import EmulatedUwbTag
from sim_hw.world import World, WorldClock

ROOM = ((0.0, 0.0, 2.0), (4.0, 0.0, 2.0), (4.0, 5.0, 2.0), (0.0, 5.0, 2.0))
SLOW = 0.5  # rad/s: a wheel speed that is safe on a stand


@pytest.fixture
def motor_port(request: pytest.FixtureRequest) -> Iterator[str]:
    port = request.config.getoption("--motor-port")
    if port:
        yield str(port)
        return
    world = World(starts=((1.0, 1.0),))
    with WorldClock(world, rate_hz=500.0), EmulatedMotorBoard(world, 0) as board:
        yield board.path


@pytest.fixture
def uwb_port(request: pytest.FixtureRequest) -> Iterator[str]:
    port = request.config.getoption("--uwb-port")
    if port:
        yield str(port)
        return
    with EmulatedUwbTag(lambda: (1.0, 2.0, 0.15), ROOM, seed=5) as tag:
        yield tag.path


@pytest.fixture
def motor(motor_port: str) -> Iterator[MotorBoard]:
    board = MotorBoard(motor_port, timeout_s=0.2)
    try:
        yield board
    finally:
        try:
            board.set_wheel_speeds(0.0, 0.0, 0.0)
        finally:
            board.close()


@pytest.fixture
def uwb(uwb_port: str) -> Iterator[UwbTag]:
    tag = UwbTag(uwb_port, timeout_s=0.5)
    try:
        yield tag
    finally:
        tag.close()


# ------------------------------------------------------------------ motor board


def test_motor_info_is_plausible(motor: MotorBoard) -> None:
    info = motor.info()
    assert len(info.firmware_version) == 3
    assert info.ticks_per_rev > 0
    assert 0.005 < info.wheel_radius_m < 0.2
    assert 0.02 < info.base_radius_m < 0.5


def test_motor_configure_acks_and_refuses_out_of_range(motor: MotorBoard) -> None:
    motor.configure(500, 0)
    with pytest.raises(MotorNackError) as nack:
        motor.configure(9, 0)  # below the 10 ms minimum of PROTOCOL.md
    assert nack.value.code == NackCode.BAD_VALUE


def test_motor_unknown_type_is_nacked(motor: MotorBoard) -> None:
    seq = motor.send_raw(0x7E, b"")
    nack = motor.nack_for(seq, timeout_s=1.0)
    assert nack is not None and nack.code == NackCode.UNKNOWN_TYPE


def test_motor_time_sync_is_consistent(motor: MotorBoard) -> None:
    first = motor.time_sync()
    time.sleep(0.05)
    second = motor.time_sync()
    assert 0 < first.round_trip_ns < 50_000_000
    # the board clock runs at the host's rate: the offset moves by less than the
    # round trips plus 1 ms over 50 ms
    drift = abs(second.board_minus_host_ns - first.board_minus_host_ns)
    assert drift < first.round_trip_ns + second.round_trip_ns + 1_000_000


def test_motor_encoder_reports_at_the_configured_rate(motor: MotorBoard) -> None:
    motor.configure(500, 50)
    try:
        motor.drain_reports()
        time.sleep(1.0)
        reports = [r for r in motor.drain_reports() if isinstance(r.message, EncoderReport)]
    finally:
        motor.configure(500, 0)
    assert 35 <= len(reports) <= 65  # 50 Hz over 1 s, with scheduling slack
    stamps = [r.board_time_us for r in reports]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert all(g > 0 for g in gaps)
    assert abs(sorted(gaps)[len(gaps) // 2] - 20_000) < 2_000  # median spacing 20 ms


def test_motor_watchdog_trips_and_the_next_setpoint_clears_it(motor: MotorBoard) -> None:
    motor.configure(100, 0)
    # tripped first (at power-on, or 100 ms without a setpoint), so that clearing it is
    # a change the board reports at once rather than with its next 2 Hz STATUS
    assert motor.wait_status(lambda s: s.watchdog_tripped, timeout_s=1.5) is not None
    seq = motor.set_wheel_speeds(SLOW, -SLOW, 0.0)
    ok = motor.wait_status(lambda s: s.last_command_seq == seq and not s.watchdog_tripped)
    assert ok is not None
    tripped = motor.wait_status(lambda s: s.watchdog_tripped, timeout_s=1.5)
    assert tripped is not None  # no setpoint for >= 100 ms
    seq = motor.set_wheel_speeds(0.0, 0.0, 0.0)
    assert motor.wait_status(lambda s: s.last_command_seq == seq and not s.watchdog_tripped)
    motor.configure(500, 0)


def test_motor_estop_refuses_setpoints_until_released(motor: MotorBoard) -> None:
    motor.configure(500, 0)
    motor.estop(True)
    try:
        seq = motor.set_wheel_speeds(SLOW, SLOW, SLOW)
        nack = motor.nack_for(seq, timeout_s=1.0)
        assert nack is not None and nack.code == NackCode.ESTOPPED
        assert motor.wait_status(lambda s: s.estopped) is not None
    finally:
        motor.estop(False)
    seq = motor.set_wheel_speeds(0.0, 0.0, 0.0)
    assert motor.nack_for(seq, timeout_s=0.3) is None
    assert motor.wait_status(lambda s: not s.estopped) is not None


# ------------------------------------------------------------------ UWB tag


def test_uwb_update_rate_round_trip(uwb: UwbTag) -> None:
    uwb.set_update_rate(0.1, 1.0)
    rate = uwb.get_update_rate()
    assert rate.active_s == pytest.approx(0.1) and rate.stationary_s == pytest.approx(1.0)


def test_uwb_position_and_ranges_are_plausible(uwb: UwbTag) -> None:
    pos = uwb.pos_get()
    assert 0 <= pos.quality <= 100
    assert all(math.isfinite(c) and abs(c) < 1e4 for c in (pos.x_m, pos.y_m, pos.z_m))
    report = uwb.loc_get()
    assert report.ranges, "a tag in a working UWB system ranges to at least one anchor"
    assert all(0.0 < r.distance_m < 100.0 for r in report.ranges)
    assert all(0 <= r.quality <= 100 for r in report.ranges)


def test_uwb_unknown_command_answers_error_tlv(uwb: UwbTag) -> None:
    response = uwb.request(0x7F)
    assert response.status == 1  # unknown command or broken TLV frame
