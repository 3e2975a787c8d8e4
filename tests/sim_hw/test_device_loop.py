"""One DeviceLoop thread serving several emulated devices on real ptys, and its world;
each test of the shared fixture runs with the loop waking on input and on the grid."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_iface.motor import MotorBoard
from firmware_iface.uwb import UwbTag
from firmware_iface.uwb_tlv import Tlv
from sim_hw.device_loop import DeviceLoop
from sim_hw.motor_board import EmulatedMotorBoard
from sim_hw.uwb_tag import EmulatedUwbTag
from sim_hw.world import World, WorldConfig

pytestmark = pytest.mark.timeout(60)

STARTS = [(1.0, 1.0), (2.0, 2.5), (3.0, 4.0)]


def _tag(
    world: World, i: int, link_dir: Path, cls: type[EmulatedUwbTag] = EmulatedUwbTag
) -> EmulatedUwbTag:
    def source() -> tuple[float, float, float]:
        x, y, _ = world.pose(i)
        return (x, y, world.config.tag_height_m)

    return cls(source, world.config.anchors, seed=i, link_dir=link_dir, name=f"r{i}-uwb")


class Served:
    def __init__(
        self,
        tmp_path: Path,
        tag_cls: type[EmulatedUwbTag] = EmulatedUwbTag,
        *,
        on_grid: bool = False,
        rate_hz: float = 1000.0,
    ) -> None:
        self.world = World(WorldConfig(), starts=STARTS)
        self.loop = DeviceLoop(self.world, rate_hz=rate_hz, on_grid=on_grid)
        self.boards = [
            EmulatedMotorBoard(self.world, i, link_dir=tmp_path, name=f"r{i}-motor")
            for i in range(len(STARTS))
        ]
        self.tags = [_tag(self.world, i, tmp_path, tag_cls) for i in range(len(STARTS))]
        for device in [*self.boards, *self.tags]:
            device.serve_on(self.loop).start()
        self.loop.start()

    def stop(self) -> None:
        for device in [*self.boards, *self.tags]:
            device.stop()
        self.loop.stop()


@pytest.fixture(params=[False, True], ids=["on-input", "on-grid"])
def served(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Served]:
    before = set(threading.enumerate())
    s = Served(tmp_path, on_grid=request.param)
    try:
        yield s
    finally:
        s.stop()
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not left, left


def test_one_thread_serves_every_board_and_tag_and_steps_the_world(served: Served) -> None:
    ours = [t.name for t in threading.enumerate() if t.name.startswith(("motor-board", "uwb-tag"))]
    assert ours == []  # no thread per device
    assert [t.name for t in threading.enumerate()].count("sim_hw-devices") == 1
    motors = [MotorBoard(b.path, timeout_s=0.5) for b in served.boards]
    tags = [UwbTag(t.path) for t in served.tags]
    try:
        for motor in motors:
            assert motor.info().ticks_per_rev == served.world.config.ticks_per_rev
            motor.configure(300, 50)
        for i, tag in enumerate(tags):
            pos = tag.pos_get()
            x, y, _ = served.world.pose(i)
            assert abs(pos.x_m - x) < 0.5 and abs(pos.y_m - y) < 0.5
        w = served.world.config.inverse_kinematics([0.3, 0.0, 0.0])
        t0 = served.world.time_s
        deadline = time.monotonic() + 10.0
        while served.world.pose(1)[0] < STARTS[1][0] + 0.05 and time.monotonic() < deadline:
            motors[1].set_wheel_speeds(float(w[0]), float(w[1]), float(w[2]))
            time.sleep(0.02)
        assert served.world.pose(1)[0] >= STARTS[1][0] + 0.05  # the commanded robot moved
        assert served.world.pose(0)[:2] == pytest.approx(STARTS[0])  # the others did not
        assert served.world.time_s > t0
        # the loop steps on while this reads: a step or two between the two reads
        assert abs(served.loop.ticks - served.world.time_s * 1000.0) <= 2
        encoders = [m.encoder for m in motors]
        assert all(e is not None for e in encoders)  # reports from every board
    finally:
        for client in [*motors, *tags]:
            client.close()


def test_unplug_and_replug_follow_the_new_ptys(served: Served) -> None:
    a, b = served.boards[0], served.boards[1]
    old = a.pty_path
    # Both away, then back in the other order: b's new pty may take a's old fd numbers.
    a.unplug()
    b.unplug()
    assert not os.path.exists(a.path) and not os.path.exists(b.path)
    b.replug()
    a.replug()
    assert a.pty_path is not None and os.path.exists(a.path)
    for board in (a, b):
        motor = MotorBoard(board.path, timeout_s=0.5)
        try:
            assert motor.info().firmware_version == board.firmware_version
        finally:
            motor.close()
    assert old is not None


def test_a_stopped_device_is_let_go_and_the_others_still_answer(served: Served) -> None:
    tag = served.tags[0]
    tag.stop()
    assert not served.loop.serves(tag)
    assert not os.path.exists(tag.path)
    client = UwbTag(served.tags[1].path)
    try:
        client.pos_get()
    finally:
        client.close()
    with pytest.raises(RuntimeError, match="not running"):
        tag.unplug()


class _BrokenTag(EmulatedUwbTag):
    def answer(self, request: Tlv) -> bytes:
        raise RuntimeError("tag firmware broke")


def test_a_device_whose_turn_raises_ends_alone(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    s = Served(tmp_path, tag_cls=_BrokenTag)
    try:
        broken = UwbTag(s.tags[0].path, timeout_s=0.2)
        with caplog.at_level(logging.ERROR, logger="sim_hw.device_loop"):
            with pytest.raises(Exception):  # noqa: B017 - no answer comes: a timeout
                broken.pos_get()
            broken.close()
            deadline = time.monotonic() + 5.0
            while s.loop.serves(s.tags[0]) and time.monotonic() < deadline:
                time.sleep(0.01)
        assert not s.loop.serves(s.tags[0])
        assert "emulated device stopped by an error" in caplog.text
        assert s.loop.running
        motor = MotorBoard(s.boards[2].path, timeout_s=0.5)
        try:
            motor.info()  # the board next to it still answers
        finally:
            motor.close()
    finally:
        s.stop()


def test_a_world_that_raises_ends_the_loop_and_stop_reraises() -> None:
    class Broken(World):
        def step(self, dt: float) -> None:
            raise RuntimeError("physics broke")

    loop = DeviceLoop(Broken(starts=[(2.0, 2.5)]), rate_hz=100.0).start()
    deadline = time.monotonic() + 5.0
    while loop.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not loop.running
    with pytest.raises(RuntimeError, match="physics broke"):
        loop.stop()


def test_the_world_keeps_its_schedule_faster_than_real_time() -> None:
    world = World(starts=[(2.0, 2.5)])
    with DeviceLoop(world, rate_hz=500.0, speed=50.0) as loop:
        assert loop.running
        for k in range(1, 6):
            assert world.wait_for_time(0.2 * k, timeout=10.0)
    assert not loop.running
    assert world.time_s == pytest.approx(loop.ticks / 500.0)
    frozen = world.time_s
    assert not world.wait_for_time(frozen + 1.0, timeout=0.05)


def test_on_the_grid_a_request_waits_for_the_next_world_step(tmp_path: Path) -> None:
    # 10 Hz steps: a request sent right after the reply to the last one (itself sent at
    # a step) waits most of a 100 ms period; on input it would be answered at once (that
    # way round, this test fails with waits of 0.1 ms). One short wait is allowed: a
    # stall of the loop's thread past a step makes the next one come at once.
    s = Served(tmp_path, on_grid=True, rate_hz=10.0)
    motor = MotorBoard(s.boards[0].path, timeout_s=1.0)
    try:
        motor.info()  # lands the client on the grid: this reply came at a step
        waits = []
        for _ in range(5):
            t0 = time.monotonic()
            motor.info()
            waits.append(time.monotonic() - t0)
        assert sum(w >= 0.05 for w in waits) >= 4, waits
    finally:
        motor.close()
        s.stop()


def test_on_the_grid_needs_a_world() -> None:
    with pytest.raises(ValueError, match="give it a world"):
        DeviceLoop(None, on_grid=True)


def test_bad_rates_are_refused_before_anything_runs() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        DeviceLoop(World(), rate_hz=0.0)
    with pytest.raises(ValueError, match="speed"):
        DeviceLoop(World(), speed=-1.0)
