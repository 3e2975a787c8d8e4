"""The devices' start-up and the robot's stop, for the agent (:mod:`fleet.runtime.agent`).

Start-up: the motor board is configured (its watchdog, :data:`WATCHDOG_MS`, and report
rate), asked for its geometry and status; the UWB tag for a position. A device that
does not answer at once is waited for up to ``wait_s`` (``fleet agent --device-wait``,
default :data:`DEVICE_WAIT_S`) with growing timeouts (:mod:`firmware_iface.patience`):
a board still booting, or an emulator on a busy computer, answers late, and a fixed
50 ms per attempt missed every answer of a board that needed 60. While waiting the
agent says so once a second, naming the device. A board that never answers is an error
naming its path, what was tried and what to do (the load average says when the
computer is the likelier cause); a tag that never answers is not (the robot holds with
no position until it does, which its diag and the demo say). An e-stop found engaged is
released only when the operator asked (``--release-estop``).

Stop: the wheels zeroed and, unless the run ended at its duration, the e-stop engaged.
The e-stop does not hang on the one short reply the start-up may just have missed: its
frame is sent again, with growing timeouts, until the board acknowledges one or
:data:`ESTOP_WAIT_S` has passed, and the log says which (an unconfirmed e-stop leaves
the board's own watchdog, which stops the wheels :data:`WATCHDOG_MS` after the last
command, as the wheels' stop). Then everything closed, in order, through errors, with a
slow stop logged step by step.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable

from firmware_iface.errors import DeviceTimeoutError, FirmwareError
from firmware_iface.motor import MotorBoard
from firmware_iface.motor_messages import Info, Status
from firmware_iface.patience import Patience
from firmware_iface.uwb import UwbTag
from firmware_iface.uwb_tlv import Position
from fleet.errors import FleetError

__all__ = [
    "BOARD_WAIT_S",
    "DEVICE_WAIT_S",
    "ESTOP_WAIT_S",
    "SLOW_STOP_S",
    "WATCHDOG_MS",
    "busy_note",
    "check_device_wait",
    "check_estop",
    "close_all",
    "configure_board",
    "first_contact",
    "stop_motor",
    "tag_contact",
]

log = logging.getLogger(__name__)

WATCHDOG_MS = 250
# how long the agent waits at its start for a device that does not answer yet
DEVICE_WAIT_S = 5.0
BOARD_WAIT_S = DEVICE_WAIT_S  # the name of before; the board's is the devices' wait
# how long the stop keeps sending the e-stop until the board acknowledges it
ESTOP_WAIT_S = 2.0
# a stop slower than this is logged step by step (fleet demo kills at STOP_TIMEOUT_S)
SLOW_STOP_S = 2.0
# the load average per core above which a device's silence is blamed on the computer
BUSY_LOAD_PER_CORE = 1.0
_SAY_EVERY_S = 1.0


def check_device_wait(wait_s: float) -> float:
    """``--device-wait``: a finite number of seconds > 0, or FleetError saying so."""
    if not (math.isfinite(wait_s) and wait_s > 0):
        raise FleetError(f"--device-wait {wait_s}: give the seconds to wait, > 0 (default "
                         f"{DEVICE_WAIT_S:g})")
    return wait_s


def busy_note() -> str:
    """`` (the computer is busy: load average 7.9 on 2 cores)`` when its 1-minute load
    average exceeds :data:`BUSY_LOAD_PER_CORE` per core, else ``""``."""
    try:
        load = os.getloadavg()[0]
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return ""
    if load <= BUSY_LOAD_PER_CORE * cores:
        return ""
    return f" (the computer is busy: load average {load:.1f} on {cores} cores)"


class _Say:
    """Says what a robot waits for: at once, then once a second (``on_retry`` of a
    :class:`~firmware_iface.patience.Patience`)."""

    def __init__(self, robot_id: str, device: str, wait_s: float) -> None:
        self.robot_id = robot_id
        self.device = device  # "the motor board /dev/ttyUSB0"
        self.missing = "no answer yet"  # what it has not had yet
        self.wait_s = wait_s
        self.started = time.monotonic()
        self.said_at: float | None = None

    def __call__(self, _attempt_waited_s: float = 0.0, _attempts: int = 0) -> None:
        now = time.monotonic()
        if self.said_at is not None and now - self.said_at < _SAY_EVERY_S:
            return
        if self.said_at is None:
            log.info("%s: waiting up to %g s for %s (%s; fleet agent --device-wait S to "
                     "wait longer)", self.robot_id, self.wait_s, self.device, self.missing)
        else:
            log.info("%s: still waiting for %s (%s): %.1f s of %g s%s", self.robot_id,
                     self.device, self.missing, now - self.started, self.wait_s, busy_note())
        self.said_at = now

    def answered(self) -> None:
        if self.said_at is not None:
            what, _, path = self.device.rpartition(" ")
            log.info("%s: %s answered after %.1f s (%s)", self.robot_id, what,
                     time.monotonic() - self.started, path)


def configure_board(
    motor: MotorBoard, rate_hz: float, patience: Patience | None = None
) -> None:
    """The board's watchdog and its encoder report rate, the loop's (1-1000 Hz)."""
    motor.configure(WATCHDOG_MS, max(1, min(1000, round(rate_hz))), patience=patience)


def first_contact(
    motor: MotorBoard,
    rate_hz: float,
    robot_id: str,
    stop: threading.Event,
    wait_s: float = DEVICE_WAIT_S,
) -> tuple[Info, Status]:
    """Configure the board, read its geometry (INFO) and status, all within ``wait_s``
    (module doc); DeviceTimeoutError naming the board, the attempts and the fix."""
    say = _Say(robot_id, f"the motor board {motor.url}", wait_s)
    deadline = time.monotonic() + wait_s

    def patience(what: str) -> Patience:
        say.missing = f"no reply to {what} yet"
        return Patience(max(1e-3, deadline - time.monotonic()), cancel=stop, on_retry=say)

    try:
        configure_board(motor, rate_hz, patience("CONFIGURE"))
        info = motor.info(patience=patience("INFO"))
        status = motor.heartbeat(patience=patience("HEARTBEAT"))
    except DeviceTimeoutError as exc:
        fix = "" if stop.is_set() else (
            f" If it is only slow, give it longer: fleet agent --device-wait {2 * wait_s:g}"
        )
        raise DeviceTimeoutError(f"{robot_id}: {exc}{busy_note()}{fix}") from exc
    say.answered()
    return info, status


def tag_contact(
    tag: UwbTag, robot_id: str, stop: threading.Event, wait_s: float = DEVICE_WAIT_S
) -> Position | None:
    """The tag's first answer within ``wait_s`` (module doc): its position, or None
    when it answered without one or did not answer (logged: the robot holds)."""
    say = _Say(robot_id, f"the UWB tag {tag.url}", wait_s)
    try:
        pos = tag.wait_ready(Patience(wait_s, cancel=stop, on_retry=say))
    except DeviceTimeoutError as exc:
        if not stop.is_set():
            log.warning(
                "%s: %s%s. The robot holds (no position from the tag) until it answers",
                robot_id, exc, busy_note(),
            )
        return None
    say.answered()
    if pos is None:
        log.info("%s: the UWB tag %s answers but has no position yet", robot_id, tag.url)
    return pos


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


def stop_motor(
    motor: MotorBoard, estop: bool, robot_id: str, wait_s: float = ESTOP_WAIT_S
) -> bool:
    """Zero the wheels and, with ``estop``, engage the e-stop, sending it again until
    the board acknowledges it or ``wait_s`` has passed (module doc); whether the board
    confirmed it."""
    with contextlib.suppress(Exception):
        motor.set_wheel_speeds(0.0, 0.0, 0.0)
    if not estop:
        return False
    sent = [1]

    def again(_waited_s: float, attempts: int) -> None:
        sent[0] = attempts + 1

    started = time.monotonic()
    try:
        motor.estop(True, patience=Patience(wait_s, on_retry=again))
    except (FirmwareError, OSError) as exc:
        log.error(
            "%s: e-stop NOT confirmed (%s): the board may not have it; its watchdog stops "
            "the wheels %d ms after the last command if its firmware runs: check the robot",
            robot_id, str(exc).split(";", 1)[0], WATCHDOG_MS,
        )
        return False
    took = time.monotonic() - started
    if sent[0] > 1:
        log.warning("%s: e-stop engaged (confirmed after %.2f s, the frame sent %d times)",
                    robot_id, took, sent[0])
    else:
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
