"""Start-up on a busy machine: the board and tag clients wait for a device that answers
late (growing timeouts up to a stated total), a device that never answers is a clear
error within that total, and the e-stop is still sent, again and again, whatever reply
was just missed.

Real parts: an in-process :class:`~sim_hw.emulator.FleetEmulator` (real ptys), its
faults set over its control socket (:mod:`sim_hw.emulator_control`: ``freeze`` is a
hung firmware that reads and drops what it is sent; ``garbage`` every 1 is a board that
acts on every frame but whose every answer is corrupted, so that no reply ever reaches
the client while the board records what it did, ``estopped`` among it). Waits are
polled with bounds, never slept for a fixed time; the time bounds allow for a loaded
machine (the totals are stated, the slack is generous).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from firmware_iface.errors import DeviceTimeoutError
from firmware_iface.motor import MotorBoard
from firmware_iface.patience import Patience
from firmware_iface.uwb import UwbTag
from fleet.config import parse_config
from fleet.net.bus import isolated_config
from fleet.ops.launch import free_port
from fleet.runtime.agent import Agent
from fleet.runtime.devices import first_contact, stop_motor, tag_contact
from sim_hw.emulator import EmulatedRobot, FleetEmulator
from sim_hw.emulator_control import EmulatorControlServer, control

ANCHORS = [("a1", (0.0, 0.0, 2.0)), ("a2", (4.0, 0.0, 2.0)), ("a3", (4.0, 5.0, 2.0)),
           ("a4", (0.0, 5.0, 2.0))]
# what a loaded 2-core machine may add to a stated wait before the error is seen
SLACK_S = 2.0


@pytest.fixture
def emu() -> Iterator[tuple[FleetEmulator, EmulatorControlServer]]:
    e = FleetEmulator([EmulatedRobot("r1", (1.0, 1.5))], ANCHORS, seed=3)
    e.start()
    server: EmulatorControlServer | None = None
    try:
        server = EmulatorControlServer(e).start()
        yield e, server
    finally:
        if server is not None:
            server.stop()
        e.stop()


def _fault(server: EmulatorControlServer, cmd: str, device: str, **more: Any) -> dict[str, Any]:
    reply = control(server.address, {"cmd": cmd, "robot": "r1", "device": device, **more})
    assert reply["ok"] is True, reply
    dev: dict[str, Any] = reply["robots"]["r1"][device]
    return dev


def _board_state(server: EmulatorControlServer) -> dict[str, Any]:
    reply = control(server.address, {"cmd": "list"})
    assert reply["ok"] is True, reply
    dev: dict[str, Any] = reply["robots"]["r1"]["motor"]
    return dev


def _wait_for(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.02)


def _messages(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records]


def test_patience_grows_from_the_clients_timeout_up_to_its_cap_and_total() -> None:
    clock = Patience(10.0, max_attempt_s=0.5).clock(0.05)
    got = [next(clock) for _ in range(7)]
    assert got == pytest.approx([0.05, 0.1, 0.2, 0.4, 0.5, 0.5, 0.5])
    # a total shorter than one attempt still makes the first, then stops
    short = Patience(1e-3).clock(0.05)
    assert next(short) == pytest.approx(0.05)
    time.sleep(0.002)
    with pytest.raises(StopIteration):
        next(short)
    cancel = threading.Event()
    cancelled = Patience(10.0, cancel=cancel).clock(0.05)
    next(cancelled)
    cancel.set()
    with pytest.raises(StopIteration):
        next(cancelled)
    assert cancelled.cancelled and "1 attempt of 0.05 s" in cancelled.describe()
    for bad in ({"total_s": 0.0}, {"total_s": float("inf")}, {"total_s": 1.0, "factor": 0.5}):
        with pytest.raises(ValueError):
            Patience(**bad)  # type: ignore[arg-type]


@pytest.mark.timeout(30)
def test_a_board_that_answers_late_is_waited_for_and_said(
    emu: tuple[FleetEmulator, EmulatorControlServer], caplog: pytest.LogCaptureFixture,
) -> None:
    e, server = emu
    path = e.devices()["r1"]["motor"]
    _fault(server, "freeze", "motor")
    got: list[Any] = []
    stop = threading.Event()
    with caplog.at_level(logging.INFO, logger="fleet.runtime.devices"), \
            MotorBoard(path) as motor:
        t = threading.Thread(target=lambda: got.append(
            first_contact(motor, 50.0, "r1", stop, wait_s=10.0)))
        started = time.monotonic()
        t.start()
        # silent until the client has said that it waits (it missed its first 50 ms)
        _wait_for(lambda: any("waiting up to 10 s for the motor board" in m
                              for m in _messages(caplog)), 10.0, "the waiting line")
        _fault(server, "thaw", "motor")
        t.join(15.0)
        took = time.monotonic() - started
        assert not t.is_alive() and got, "first_contact did not return"
        info, status = got[0]
        assert info.ticks_per_rev > 0 and not status.estopped
    assert took < 10.0
    msgs = _messages(caplog)
    first = next(m for m in msgs if "waiting up to" in m)
    assert path in first and "no reply to CONFIGURE yet" in first and "--device-wait" in first
    assert any(m.startswith("r1: the motor board answered after") and path in m for m in msgs)


@pytest.mark.timeout(30)
def test_a_board_that_never_answers_fails_in_the_stated_time_and_still_gets_the_estop(
    emu: tuple[FleetEmulator, EmulatorControlServer], caplog: pytest.LogCaptureFixture,
) -> None:
    e, server = emu
    path = e.devices()["r1"]["motor"]
    _fault(server, "garbage", "motor", every=1)  # acts on frames, no answer gets through
    assert _board_state(server)["estopped"] is False
    wait_s = 1.0
    with caplog.at_level(logging.INFO, logger="fleet.runtime.devices"), \
            MotorBoard(path) as motor:
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as err:
            first_contact(motor, 50.0, "r1", threading.Event(), wait_s=wait_s)
        took = time.monotonic() - started
        text = str(err.value)
        print(f"gave up after {took:.2f} s: {text}")
        assert wait_s * 0.95 <= took < wait_s + SLACK_S
        assert text.startswith("r1: ") and path in text and "CONFIGURE" in text
        assert "attempts of 0.05-" in text and "--device-wait 2" in text
        assert len(text.splitlines()) == 1
        # the e-stop does not depend on the replies just missed: sent until its own bound
        started = time.monotonic()
        confirmed = stop_motor(motor, True, "r1", wait_s=wait_s)
        took = time.monotonic() - started
    assert confirmed is False
    assert wait_s * 0.95 <= took < wait_s + SLACK_S
    assert _board_state(server)["estopped"] is True  # the board has it all the same
    errors = [m for m in _messages(caplog) if "e-stop NOT confirmed" in m]
    assert len(errors) == 1 and path in errors[0] and "watchdog" in errors[0], errors


@pytest.mark.timeout(30)
def test_the_estop_is_sent_again_until_a_silent_board_acknowledges_it(
    emu: tuple[FleetEmulator, EmulatorControlServer], caplog: pytest.LogCaptureFixture,
) -> None:
    e, server = emu
    path = e.devices()["r1"]["motor"]
    with caplog.at_level(logging.INFO, logger="fleet.runtime.devices"), \
            MotorBoard(path) as motor:
        first_contact(motor, 50.0, "r1", threading.Event())
        _fault(server, "freeze", "motor")  # hangs: every ESTOP frame meanwhile is lost
        result: list[bool] = []
        t = threading.Thread(target=lambda: result.append(
            stop_motor(motor, True, "r1", wait_s=10.0)))
        t.start()
        # the fault's length, not a synchronisation: the frozen board loses the first
        # frame whatever the timing, and the attempts of these 0.3 s with it
        time.sleep(0.3)
        _fault(server, "thaw", "motor")
        t.join(15.0)
        assert not t.is_alive()
    assert result == [True]
    assert _board_state(server)["estopped"] is True
    lines = [m for m in _messages(caplog) if "e-stop engaged" in m]
    assert len(lines) == 1 and "confirmed after" in lines[0] and "sent" in lines[0], lines


@pytest.mark.timeout(30)
def test_an_agent_whose_board_never_answers_exits_with_the_estop_sent(
    emu: tuple[FleetEmulator, EmulatorControlServer], caplog: pytest.LogCaptureFixture,
) -> None:
    e, server = emu
    devices = e.devices()["r1"]
    cfg = parse_config('[fleet]\nname = "backoff"\n[[robots]]\nid = "r1"\n', "backoff")
    agent = Agent(
        cfg, "r1", motor_url=devices["motor"], uwb_url=devices["uwb"],
        zenoh=isolated_config([f"tcp/127.0.0.1:{free_port()}"], []), device_wait_s=1.0,
    )
    _fault(server, "garbage", "motor", every=1)
    started = time.monotonic()
    with caplog.at_level(logging.INFO, logger="fleet.runtime"), \
            pytest.raises(DeviceTimeoutError, match="no reply to CONFIGURE"):
        agent.run(threading.Event())
    took = time.monotonic() - started
    print(f"the agent gave up and stopped in {took:.2f} s")
    # the board's wait (1 s), then the e-stop's (ESTOP_WAIT_S, 2 s: it is never acked)
    assert took < 1.0 + 2.0 + 2 * SLACK_S
    assert agent.stats.estop_unconfirmed and not agent.stats.estop_engaged
    assert _board_state(server)["estopped"] is True
    assert any("e-stop NOT confirmed" in m for m in _messages(caplog))


@pytest.mark.timeout(30)
def test_a_tag_that_answers_late_is_waited_for_and_one_that_never_does_is_said(
    emu: tuple[FleetEmulator, EmulatorControlServer], caplog: pytest.LogCaptureFixture,
) -> None:
    e, server = emu
    path = e.devices()["r1"]["uwb"]
    _fault(server, "freeze", "uwb")
    with caplog.at_level(logging.INFO, logger="fleet.runtime.devices"), UwbTag(path) as tag:
        got: list[Any] = []
        t = threading.Thread(target=lambda: got.append(
            tag_contact(tag, "r1", threading.Event(), wait_s=10.0)))
        t.start()
        _wait_for(lambda: any("waiting up to 10 s for the UWB tag" in m
                              for m in _messages(caplog)), 10.0, "the waiting line")
        _fault(server, "thaw", "uwb")
        t.join(15.0)
        assert not t.is_alive() and got and got[0] is not None, got
        assert abs(got[0].x_m - 1.0) < 0.5 and abs(got[0].y_m - 1.5) < 0.5
        assert any(m.startswith("r1: the UWB tag answered after") for m in _messages(caplog))

        _fault(server, "freeze", "uwb")
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as err:
            tag.wait_ready(Patience(1.0))
        took = time.monotonic() - started
        assert 0.95 <= took < 1.0 + SLACK_S
        text = str(err.value)
        assert path in text and "no answer from the UWB tag after" in text
        assert "attempts of 0.30-" in text and "TLV" in text
        # the agent's start-up goes on without it: the robot holds, and says why
        caplog.clear()
        assert tag_contact(tag, "r1", threading.Event(), wait_s=0.5) is None
        warned = [m for m in _messages(caplog) if "holds (no position from the tag)" in m]
        assert len(warned) == 1 and path in warned[0], _messages(caplog)
