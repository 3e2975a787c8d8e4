"""The motor board's start-up and the robot's stop, for the agent (:mod:`fleet.runtime.agent`).

Start-up: the board is configured (its watchdog, :data:`WATCHDOG_MS`, and report rate),
waited for up to :data:`BOARD_WAIT_S` if it does not answer yet, and its e-stop found
engaged is released only when the operator asked (``--release-estop``). Stop: the wheels
zeroed and, unless the run ended at its duration, the e-stop engaged; then everything
closed, in order, through errors, with a slow stop logged step by step.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

from firmware_iface.errors import DeviceTimeoutError, FirmwareError
from firmware_iface.motor import MotorBoard
from firmware_iface.motor_messages import Info, Status

__all__ = [
    "BOARD_WAIT_S",
    "SLOW_STOP_S",
    "WATCHDOG_MS",
    "check_estop",
    "close_all",
    "configure_board",
    "first_contact",
    "stop_motor",
]

log = logging.getLogger(__name__)

WATCHDOG_MS = 250
# how long the agent waits at its start for a board that does not answer yet
BOARD_WAIT_S = 5.0
# a stop slower than this is logged step by step (fleet demo kills at STOP_TIMEOUT_S)
SLOW_STOP_S = 2.0


def configure_board(motor: MotorBoard, rate_hz: float) -> None:
    """The board's watchdog and its encoder report rate, the loop's (1-1000 Hz)."""
    motor.configure(WATCHDOG_MS, max(1, min(1000, round(rate_hz))))


def first_contact(
    motor: MotorBoard, rate_hz: float, robot_id: str, stop: threading.Event
) -> tuple[Info, Status]:
    """Configure the board, read its geometry (INFO) and status, waiting up to
    ``BOARD_WAIT_S`` for it to answer: a board still booting, or an emulator busy
    starting many robots, misses the first requests' 50 ms."""
    deadline = time.monotonic() + BOARD_WAIT_S
    waiting = False
    while True:
        try:
            configure_board(motor, rate_hz)
            info = motor.info()
            status = motor.heartbeat()
        except DeviceTimeoutError as exc:
            if stop.is_set() or time.monotonic() >= deadline:
                raise
            if not waiting:
                log.warning("%s: %s; waiting up to %.0f s for it", robot_id, exc, BOARD_WAIT_S)
                waiting = True
            continue
        if waiting:
            log.info("%s: the motor board answered", robot_id)
        return info, status


def check_estop(motor: MotorBoard, status: Status, robot_id: str, release: bool) -> None:
    """An e-stop engaged at start: released with ``release``, else logged (the robot
    holds until an operator releases it)."""
    if status.estopped:
        if release:
            log.warning("%s: releasing the board's e-stop (--release-estop)", robot_id)
            motor.estop(False)
        else:
            log.warning(
                "%s: the board's e-stop is engaged; the robot holds until it is "
                "released (fleet agent --release-estop)",
                robot_id,
            )


def stop_motor(motor: MotorBoard, estop: bool, robot_id: str) -> bool:
    """Zero the wheels and, with ``estop``, engage the e-stop; whether it was engaged."""
    with contextlib.suppress(Exception):
        motor.set_wheel_speeds(0.0, 0.0, 0.0)
    if not estop:
        return False
    try:
        motor.estop(True)
    except (FirmwareError, OSError) as exc:
        log.error("%s: could not engage the e-stop: %s", robot_id, exc)
        return False
    log.warning("%s: e-stop engaged", robot_id)
    return True


def close_all(robot_id: str, *closers: tuple[str, Callable[[], object] | None]) -> None:
    """Run every closer, in order, through errors; a stop slower than
    ``SLOW_STOP_S`` is logged with its slowest steps (a supervisor that gives up
    waiting kills the agent, and what was not finished is lost)."""
    took: list[tuple[float, str]] = []
    started = time.monotonic()
    for name, closer in closers:
        if closer is None:
            continue
        t0 = time.monotonic()
        try:
            closer()
        except Exception:  # keep closing the rest
            log.exception("%s: closing the %s failed", robot_id, name)
        took.append((time.monotonic() - t0, name))
    total = time.monotonic() - started
    if total > SLOW_STOP_S:
        slowest = ", ".join(f"{n} {t:.1f} s" for t, n in sorted(took, reverse=True)[:3])
        log.warning("%s: closing took %.1f s (%s)", robot_id, total, slowest)
