"""``fleet doctor``: check a robot's hardware and network the way a technician would.

Why: a fleet that does not start, or holds, on real robots fails for reasons far from
the control law: a board wired to the wrong port, an encoder counting backwards, a tag
left in shell mode, an anchor surveyed in one place and configured in another, a robot
outside the fence, a neighbour whose agent never started, clocks apart, a radio link
slower than the margin. Each check here names what it found and the fix, through the
same clients the agent uses (:class:`~firmware_iface.motor.MotorBoard`,
:class:`~firmware_iface.uwb.UwbTag`, :class:`~fleet.net.bus.Bus`), so a real port and an
emulated one (``fleet emulate``'s paths in the fleet file's ``motor``/``uwb``) are
checked alike.

The checks of one robot, and how long each may take when what it checks is silent:

========== ======================================================================= =======
check      passes when                                                              bound
========== ======================================================================= =======
board      the board answers CONFIGURE, INFO and HEARTBEAT as at the agent's start   5.4 s
           (:func:`~fleet.runtime.devices.first_contact`, which waits for a booting
           board), reports no drive fault, and its watchdog is armed: after one
           zero SETPOINT (the wheels told to stand still) and a HEARTBEAT, whose
           STATUS must show the flag cleared, and nothing more, STATUS says
           ``watchdog_tripped`` within :data:`WATCHDOG_LATE_MS` of the 250 ms
           configured. An engaged e-stop is a warning: the agent holds until it is
           released (``--release-estop``).
wheels     ``--move`` only: the robot spins in place, +w for :data:`MOVE_S`, coast,     2.2 s
           -w as long, coast (:data:`MOVE_SPEED_MPS` rim speed, the equal halves
           bring it back to its heading), and each wheel's encoder counts forwards
           then backwards, at least :data:`MIN_COUNT_FRACTION` of the ticks asked
           for. The wheels are zeroed at the end, and the e-stop engaged if any
           wheel failed, the board refused or the test was interrupted. Without
           ``--move``: skipped, naming the flag.
tag        the tag answers ``dwm_upd_rate_get`` and ``dwm_loc_get`` in UART generic      0.6 s
           (TLV) mode, its update interval is at most the robot's ``[plant]``         + 6 T
           ``uwb_period_s`` (T, what the as-built verdict assumes), and polled at
           4/T for :data:`RATE_PERIODS` T it gives a new fix on average at least
           every :data:`RATE_SLACK` T.
anchors    every anchor the tag ranges to is one of ``[uwb] anchors``: the same       (polls)
           address where the file gives one, and its position within
           :data:`ANCHOR_TOL_M` (by address, or the nearest configured anchor).
position   the tag's position (the median of its fixes) is inside the fence: the      (polls)
           room (``[safety] room`` or the anchors' footprint) less ``fence_margin``.
zenoh      the fleet's Zenoh session opens and reaches a router or a peer within      1.0 s
           :data:`CONNECT_WAIT_S` (in client mode, its router).
reach <j>  every other robot's agent is up: its liveliness token is seen (a query   1.0 s
           answered within :data:`ALIVE_WAIT_S`) and it answers pings (the Bus).     + pings
clock <j>  each linked neighbour's clock offset, NTP's least-delay exchange, ± half   (pings)
           its round trip; with ``[survey] delay_estimate = "clock"`` it must be
           zero within that bound (the clocks synchronised).
delays     the measured one-way delays of the robot's links (the rest as             (CPU)
           configured) are inside the as-built margin:
           :func:`fleet.analysis.margin.analyze_measured`, the verdict ``fleet ping``
           gives.
========== ======================================================================= =======

The board's bound is :func:`~fleet.runtime.devices.first_contact`'s wait (5 s) and the
watchdog's trip; the wheels' the 0.7 s of motion and up to 0.5 s for each of three
encoder reports; the tag's two timed-out requests (a retry for a lost answer). The pings
are ``[survey] samples`` per robot at ``[survey] rate_hz``, all robots together, each
waited for :data:`PING_TIMEOUT_S` at most; the delay of a link is estimated as ``fleet
ping`` does (``[survey] delay_estimate``, :func:`fleet.net.link_delays.link_report`).
``--move`` first listens :data:`~fleet.ops.identify.FLEET_CHECK_S` (1 s) for agents.

A robot whose own agent runs (its liveliness token is heard) holds its board and tag:
its device checks are skipped, saying so, and its network checks still run. ``--move``
is refused (:class:`DoctorRefusedError`, exit 2) while any agent of the fleet runs, by
``fleet identify``'s own check (:func:`fleet.ops.identify.check_fleet_idle`); with
``--move`` the fleet is stopped, so the reach, clock and delay checks are skipped.
The checks of the board, the tag and the network run on threads of their own, side by
side; the robots' too.
"""

from __future__ import annotations

import json
import math
import statistics
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
import zenoh

from firmware_iface.errors import (
    DeviceError,
    DeviceTimeoutError,
    FirmwareError,
    ProtocolError,
    UwbError,
)
from firmware_iface.motor import MotorBoard
from firmware_iface.motor_messages import Info, NackCode, Status
from firmware_iface.uwb import UwbTag
from firmware_iface.uwb_tlv import LocationReport, Position, UpdateRate
from fleet.analysis.margin import analyze_measured
from fleet.analysis.step_response import DRIVE_FAULTS, fault_names
from fleet.config import SIM_DEVICE, FleetConfig, Robot
from fleet.control.kinematics import OmniGeometry, body_to_wheels
from fleet.control.safety import Fence
from fleet.errors import FleetError
from fleet.net.bus import Bus, PingTimes
from fleet.net.link_delays import CLOCK_SLACK_MS, LinkSamples, link_report
from fleet.ops.identify import FleetCheck, IdentifyRefusedError, check_fleet_idle
from fleet.runtime.devices import WATCHDOG_MS, check_estop, first_contact, stop_motor

__all__ = [
    "ALIVE_WAIT_S",
    "ANCHOR_TOL_M",
    "CONNECT_WAIT_S",
    "MIN_COUNT_FRACTION",
    "MOVE_S",
    "MOVE_SPEED_MPS",
    "RATE_PERIODS",
    "RATE_SLACK",
    "WATCHDOG_LATE_MS",
    "Check",
    "DoctorRefusedError",
    "DoctorReport",
    "check_board",
    "check_tag",
    "refuse_sim_devices",
    "render",
    "run_doctor",
    "to_json",
]

Verdict = Literal["pass", "warn", "fail", "skip"]

# -- the board -------------------------------------------------------------------------
BOARD_TIMEOUT_S: Final = 0.1  # per attempt; PROTOCOL.md: the board answers within 5 ms
WATCHDOG_EARLY_MS: Final = 20.0
"""A trip this much before the configured period means the board runs a shorter watchdog
than CONFIGURE asked for (the serial path can only delay the trip as seen here)."""
WATCHDOG_LATE_MS: Final = 150.0
"""How late after the configured period the trip's STATUS may arrive: the board sends it
at once (PROTOCOL.md section 5); this covers the serial path and a busy host's
scheduling (a loaded 2-core machine delays a thread by tens of ms)."""
# -- the wheels ------------------------------------------------------------------------
MOVE_SPEED_MPS: Final = 0.05
"""Rim speed of the spin: half ``fleet identify``'s step; the robot turns 0.5 rad/s on a
0.1 m base, 7 degrees each way."""
MOVE_S: Final = 0.25  # each direction, driven
COAST_S: Final = 0.1  # after each: the lag's tail is counted with its own direction
RESEND_S: Final = 0.02  # the agent's 50 Hz: the 250 ms watchdog never comes near
MIN_COUNT_FRACTION: Final = 0.3
"""Each half must count at least this share of the ticks its command asks for. A first
order drive of lag tau counts ``1 - tau (1 - exp(-T/tau)) / T`` of them in the driven
T plus most of the rest while coasting: over 0.8 for tau up to 0.15 s (``fleet
identify``'s longest emulated lag), so 0.3 fails only a wheel that hardly turns or an
encoder that hardly counts, not a slow drive."""
# -- the tag ---------------------------------------------------------------------------
TAG_TIMEOUT_S: Final = 0.3  # UwbTag's default: a loc_get answer is ~9 ms at 115200 baud
RATE_PERIODS: Final = 6
"""Polled for this many update periods: at least five intervals between new fixes, so
their mean is known to 1/10 of a period (each fix is seen up to one poll, T/4, late)."""
POLLS_PER_PERIOD: Final = 4
RATE_SLACK: Final = 2.0
"""A new fix at least every 2 update periods on average. The poll grid adds up to a
quarter period to each fix, and a busy host more (0.138 s for a 0.1 s emulated tag was
measured on a 2-core machine at a load of 11); a tag at its stationary rate (seconds,
on a DWM1001 at rest with stationary detection on) or one that has lost its anchors is
far beyond it, and an update rate set slower than ``uwb_period_s`` is caught from the
tag's own answer before."""
ANCHOR_TOL_M: Final = 0.10
"""How far an anchor's position as the tag reports it may be from the fleet file's. The
tag positions itself from the positions stored in the anchors, while the fence, the room
and the formation are in the file's frame, so a disagreement of d moves every fix by up
to about d. 0.1 m is well above what the two can differ by when both come from one
survey (the TLV's 1 mm, a tape or laser survey's 1-3 cm) and at most 0.4 of the default
``fence_margin`` (0.25 m) and a third of ``min_separation`` (0.3 m), so an anchor within
it cannot by itself take a robot across the fence or into another."""
# -- Zenoh -----------------------------------------------------------------------------
CONNECT_WAIT_S: Final = 1.0
"""How long the session may take to reach a router or peer: a loopback or LAN connection
is made in milliseconds; multicast scouting answers within a few hundred."""
ALIVE_WAIT_S: Final = 1.0
"""How long the liveliness query may wait for its answers; it ends as soon as every node
reached has answered, in milliseconds on a LAN."""
PING_TIMEOUT_S: Final = 1.0  # ClockSync's pings wait 3 s; a LAN answers in ms

_SKIP_MOVE = "skipped: with --move the fleet is stopped; run fleet doctor without --move " \
    "once the agents run"


class DoctorRefusedError(FleetError):
    """The checks were not started: ``--move`` while an agent of the fleet runs, or a robot
    whose device is ``"sim"`` (``fleet doctor`` exits 2 with the one-line message)."""


@dataclass(frozen=True, slots=True)
class Check:
    """One row: what was checked on ``robot`` (``peer``: the other robot of a reach or
    clock check), its verdict, what was seen, and the fix when it did not pass."""

    robot: str
    check: str
    status: Verdict
    detail: str
    fix: str = ""
    peer: str | None = None
    data: Mapping[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.check if self.peer is None else f"{self.check} {self.peer}"


@dataclass
class DoctorReport:
    """Every check of every robot asked for, in order."""

    robots: tuple[str, ...]
    checks: list[Check]
    move: bool
    duration_s: float = 0.0
    fleet_check: FleetCheck | None = None

    @property
    def ok(self) -> bool:
        """No check failed (warnings and skips pass)."""
        return not any(c.status == "fail" for c in self.checks)

    def of(self, robot: str) -> list[Check]:
        return [c for c in self.checks if c.robot == robot]


def _first_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text.split("  at ", 1)[0].rstrip()  # not Zenoh's Rust source location


def refuse_sim_devices(cfg: FleetConfig, robots: Sequence[str]) -> None:
    """:class:`DoctorRefusedError` for a robot whose ``motor`` or ``uwb`` is ``"sim"``:
    that names no device to open."""
    for rid in robots:
        robot = next(r for r in cfg.robots if r.id == rid)
        for key in ("motor", "uwb"):
            if getattr(robot, key) == SIM_DEVICE:
                raise DoctorRefusedError(
                    f'robot {rid}\'s {key} is "sim", which names no device: give its '
                    f"device path in the fleet file (fleet emulate prints the emulated "
                    "ones), e.g. motor = \"/dev/ttyUSB0\""
                )


# ============================================================================ the board


def check_board(
    cfg: FleetConfig,
    robot: Robot,
    stop: threading.Event,
    *,
    move: bool = False,
    release_estop: bool = False,
    on_moving: Callable[[str, float], object] | None = None,
) -> list[Check]:
    """The ``board`` and ``wheels`` rows of ``robot`` (module doc). The port is closed at
    the end, the wheels zeroed (and the e-stop engaged after a failed or interrupted
    move). ``on_moving(robot, seconds)`` is called just before the wheels turn."""
    rid, url = robot.id, robot.motor
    no_move = Check(rid, "wheels", "skip", "skipped: rerun with --move, the robot on a "
                    "stand or with room to spin in place (it turns 7° each way)")
    try:
        motor = MotorBoard(url, timeout_s=BOARD_TIMEOUT_S)
    except DeviceError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        return [
            Check(rid, "board", "fail", f"cannot open {url}: {_first_line(cause)}",
                  f"check the cable and robots[{rid}].motor (ls -l /dev/serial/by-id/), "
                  "that this user may open it (group dialout) and that nothing else holds "
                  f"it (the agent: systemctl stop omnifleet-agent@{rid})"),
            _after_board(no_move if not move else None, rid, "the board cannot be opened"),
        ]
    moved = False
    failed_move = True
    try:
        try:
            info, status = first_contact(motor, cfg.fleet.rate_hz, rid, stop)
            if status.estopped and release_estop:
                check_estop(motor, status, rid, True)
                status = motor.heartbeat()
            board = _board_row(rid, url, motor, info, status)
        except DeviceTimeoutError as exc:
            return [Check(rid, "board", "fail", f"no answer: {_first_line(exc)}",
                          "check the board's power and that its UART is wired TX to RX at "
                          "1 000 000 baud 8N1, with firmware speaking "
                          "firmware_iface/PROTOCOL.md version 1"),
                    _after_board(no_move if not move else None, rid, "the board is silent")]
        except FirmwareError as exc:
            return [Check(rid, "board", "fail", _first_line(exc),
                          "a refusal: the board's firmware does not do what PROTOCOL.md "
                          "sections 3 and 5 ask (a FAULT: clear the drive fault first); a "
                          "vanished port: check the cable"),
                    _after_board(no_move if not move else None, rid, "the board failed")]
        if not move:
            return [board, no_move]
        if board.status == "fail":
            return [board, Check(rid, "wheels", "fail", "not moved: the board check failed",
                                 "fix the board first (its row)")]
        if status.estopped:
            return [board, Check(rid, "wheels", "fail", "not moved: the board's e-stop is "
                                 "engaged", "rerun with --release-estop once the robot is "
                                 "on its stand")]
        if on_moving is not None:
            on_moving(rid, 2 * (MOVE_S + COAST_S))
        moved = True
        try:
            wheels = _spin_test(cfg, robot, motor, info, stop)
        except FirmwareError as exc:  # unplugged, say, while the wheels turned
            wheels = Check(rid, "wheels", "fail", f"the board failed during the move: "
                           f"{_first_line(exc)}; the e-stop is engaged", "check the cable "
                           "and the board's power, then release it (--release-estop)")
        failed_move = wheels.status == "fail"
        return [board, wheels]
    finally:
        # the wheels zeroed always; the e-stop engaged once they moved and the test failed
        # or was cut short (an exception, Ctrl-C), as the agent and fleet identify do
        stop_motor(motor, moved and failed_move, rid)
        motor.close()


def _after_board(row: Check | None, rid: str, why: str) -> Check:
    if row is not None:
        return row
    return Check(rid, "wheels", "fail", f"not moved: {why}", "fix the board first (its row)")


def _board_row(rid: str, url: str, motor: MotorBoard, info: Info, status: Status) -> Check:
    major, minor, patch = info.firmware_version
    seen = (f"firmware {major}.{minor}.{patch}, {info.ticks_per_rev} ticks/rev, wheel "
            f"radius {info.wheel_radius_m * 1e3:.1f} mm, base {info.base_radius_m * 1e3:.1f} "
            f"mm, battery {status.battery_v:.2f} V")
    data: dict[str, Any] = {
        "port": url, "firmware": f"{major}.{minor}.{patch}",
        "ticks_per_rev": info.ticks_per_rev, "wheel_radius_m": info.wheel_radius_m,
        "base_radius_m": info.base_radius_m, "battery_v": status.battery_v,
        "faults": int(status.faults), "estopped": status.estopped,
        "watchdog_ms": WATCHDOG_MS, "watchdog_trip_ms": None,
    }
    if not (info.ticks_per_rev > 0 and info.wheel_radius_m > 0 and info.base_radius_m > 0):
        return Check(rid, "board", "fail", f"{seen}: a geometry of zero", "set the board's "
                     "ticks per revolution and radii (INFO, PROTOCOL.md section 3)", data=data)
    if status.faults & DRIVE_FAULTS:
        return Check(rid, "board", "fail", f"{seen}; faults: {fault_names(status.faults)}",
                     "clear the fault (battery voltage, motor current, driver temperature) "
                     "before driving", data=data)
    if status.estopped:
        return Check(rid, "board", "warn", f"{seen}; e-stop engaged, so the watchdog was not "
                     "exercised (a setpoint would be refused)",
                     "the robot holds until the latch is released: start its agent with "
                     "--release-estop (or rerun fleet doctor with --release-estop) once it "
                     "is clear to move", data=data)
    seq = motor.set_wheel_speeds(0.0, 0.0, 0.0)  # standing still: nothing moves
    # The HEARTBEAT's STATUS says whether that setpoint cleared the flag, and the
    # HEARTBEAT is the last feed: the trip is timed from it.
    t_feed = time.monotonic_ns()
    fed = motor.heartbeat()
    after = motor.status
    nack = motor.nack_for(seq)
    if nack is not None or fed.watchdog_tripped or after is None:
        why = (f"refused a zero SETPOINT ({_code_name(nack.code)})" if nack is not None
               else "kept watchdog_tripped set after a valid SETPOINT")
        return Check(rid, "board", "fail", f"{seen}; the board {why}",
                     "PROTOCOL.md section 5: a valid SETPOINT clears watchdog_tripped; "
                     "check the firmware", data=data)
    wait_s = (WATCHDOG_MS + WATCHDOG_LATE_MS) / 1e3
    tripped = motor.wait_status(lambda s: s.watchdog_tripped, wait_s, after_ns=after.host_ns)
    if tripped is None:
        return Check(rid, "board", "fail", f"{seen}; the watchdog did not trip within "
                     f"{wait_s * 1e3:.0f} ms of the last HEARTBEAT ({WATCHDOG_MS} ms "
                     "configured)", "the board would drive on after its host died: fix the "
                     "firmware's watchdog (PROTOCOL.md section 5)", data=data)
    trip_ms = (tripped.host_ns - t_feed) / 1e6
    data["watchdog_trip_ms"] = round(trip_ms, 1)
    if trip_ms < WATCHDOG_MS - WATCHDOG_EARLY_MS:
        return Check(rid, "board", "fail", f"{seen}; the watchdog tripped {trip_ms:.0f} ms "
                     f"after the last feed, {WATCHDOG_MS} ms configured",
                     "the board does not apply CONFIGURE's watchdog_ms: fix the firmware",
                     data=data)
    return Check(rid, "board", "pass", f"{seen}; watchdog armed (tripped {trip_ms:.0f} ms "
                 f"after the last feed, {WATCHDOG_MS} ms configured)", data=data)


def _code_name(code: int) -> str:
    try:
        return NackCode(code).name
    except ValueError:
        return f"code {code}"


def _ticks_now(motor: MotorBoard, timeout_s: float = 0.5) -> tuple[int, int, int] | None:
    """The counters of the first ENCODER_REPORT latched from now on."""
    rec = motor.wait_encoder(timeout_s, after_ns=time.monotonic_ns())
    return None if rec is None else rec.message.ticks


def _delta(a: int, b: int) -> int:
    """b - a of two int32 counters (PROTOCOL.md: differences modulo 2^32)."""
    d = (b - a) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


def _drive(motor: MotorBoard, speeds: tuple[float, float, float], hold_s: float,
           stop: threading.Event) -> int | None:
    """Send ``speeds`` every :data:`RESEND_S` for ``hold_s``; the first seq refused (a NACK
    seen), or None. Stops early on ``stop``."""
    end = time.monotonic() + hold_s
    seqs = [motor.set_wheel_speeds(*speeds)]
    while (left := end - time.monotonic()) > 0:
        if stop.wait(min(RESEND_S, left)):
            break
        seqs.append(motor.set_wheel_speeds(*speeds))
    for seq in seqs:
        if motor.nack_for(seq) is not None:
            return seq
    return None


def _spin_test(cfg: FleetConfig, robot: Robot, motor: MotorBoard, info: Info,
               stop: threading.Event) -> Check:
    rid = robot.id
    geometry = OmniGeometry(info.wheel_radius_m, info.base_radius_m)
    speed = min(MOVE_SPEED_MPS, cfg.safety.max_speed)
    w = body_to_wheels([0.0, 0.0, speed / geometry.wheel_base_m], geometry)
    up = (float(w[0]), float(w[1]), float(w[2]))
    down = (-up[0], -up[1], -up[2])
    zero = (0.0, 0.0, 0.0)
    expected = [abs(x) * MOVE_S / (2 * math.pi) * info.ticks_per_rev for x in up]
    data: dict[str, Any] = {"speed_mps": speed, "wheel_speed_rad_s": round(abs(up[0]), 4),
                            "expected_ticks": [round(e, 1) for e in expected],
                            "forward_ticks": None, "backward_ticks": None}
    start = _ticks_now(motor)
    if start is None:
        return Check(rid, "wheels", "fail", "not moved: the board sends no ENCODER_REPORT "
                     f"(asked for {round(cfg.fleet.rate_hz)} Hz)",
                     "check the firmware's encoder reports (CONFIGURE encoder_rate_hz)",
                     data=data)
    marks = [start]
    for level in (up, down):
        refused = _drive(motor, level, MOVE_S, stop)
        if refused is None and not stop.is_set():
            refused = _drive(motor, zero, COAST_S, stop)
        if stop.is_set():
            return Check(rid, "wheels", "fail", "interrupted; the wheels are stopped and the "
                         "e-stop engaged", "release it with --release-estop", data=data)
        if refused is not None:
            nack = motor.nack_for(refused)
            code = _code_name(nack.code) if nack is not None else "?"
            return Check(rid, "wheels", "fail", f"the board refused a setpoint of "
                         f"{abs(up[0]):.2f} rad/s ({code})",
                         "an ESTOPPED: the e-stop was engaged meanwhile; a BAD_VALUE: the "
                         "board's speed limit is below it", data=data)
        now = _ticks_now(motor)
        if now is None:
            return Check(rid, "wheels", "fail", "the encoder reports stopped during the move",
                         "check the board's firmware and the cable", data=data)
        marks.append(now)
    forward = [_delta(a, b) for a, b in zip(marks[0], marks[1], strict=True)]
    backward = [_delta(a, b) for a, b in zip(marks[1], marks[2], strict=True)]
    data["forward_ticks"], data["backward_ticks"] = forward, backward
    problems: list[str] = []
    fixes: list[str] = []
    for k in range(3):
        need = MIN_COUNT_FRACTION * expected[k]
        f, b = forward[k], backward[k]
        name = f"wheel {k} (M{k + 1})"
        if f <= -need and b >= need:
            problems.append(f"{name} counted {f:+d} then {b:+d} ticks for a forward then "
                            "backward command")
            fixes.append(f"{name} counts against its command: if it turned the commanded "
                         "way (all three wheels together spin the robot counter-clockwise "
                         "seen from above, first), swap its encoder's A and B channels; if it "
                         "turned the other way, swap its motor leads")
        elif f < need or b > -need:
            problems.append(f"{name} counted {f:+d} then {b:+d} ticks, of about "
                            f"±{expected[k]:.0f} asked for")
            fixes.append(f"{name} hardly moves or its encoder hardly counts: check its motor "
                         "power and driver, that it turns freely, its encoder's wiring, and "
                         f"the board's ticks_per_rev ({info.ticks_per_rev})")
    counts = ", ".join(f"{forward[k]:+d}/{backward[k]:+d}" for k in range(3))
    what = (f"spun in place at ±{abs(up[0]):.2f} rad/s ({speed:g} m/s rim), "
            f"{MOVE_S:g} s each way: ticks forward/backward {counts} of ±"
            f"{expected[0]:.0f} asked")
    if problems:
        return Check(rid, "wheels", "fail", f"{what}; " + "; ".join(problems)
                     + "; the e-stop is engaged", "; ".join(fixes)
                     + "; then release the e-stop (--release-estop)", data=data)
    return Check(rid, "wheels", "pass", f"{what}; every wheel counts in its commanded "
                 "direction", data=data)


# ============================================================================== the tag


def check_tag(cfg: FleetConfig, robot: Robot, stop: threading.Event) -> list[Check]:
    """The ``tag``, ``anchors`` and ``position`` rows of ``robot`` (module doc)."""
    rid, url = robot.id, robot.uwb
    period = cfg.plant_of(rid).uwb_period_s

    def rest(why: str) -> list[Check]:
        return [Check(rid, "anchors", "skip", f"skipped: {why}"),
                Check(rid, "position", "skip", f"skipped: {why}")]

    try:
        tag = UwbTag(url, timeout_s=TAG_TIMEOUT_S)
    except DeviceError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        return [Check(rid, "tag", "fail", f"cannot open {url}: {_first_line(cause)}",
                      f"check the USB cable and robots[{rid}].uwb (a DWM1001-DEV shows as "
                      "/dev/ttyACM0; ls -l /dev/serial/by-id/), that this user may open it "
                      f"(group dialout) and that nothing else holds it (the agent: "
                      f"systemctl stop omnifleet-agent@{rid})"),
                *rest("the tag cannot be opened")]
    try:
        try:
            rate = _update_rate(tag)
        except DeviceTimeoutError as exc:
            return [Check(rid, "tag", "fail", f"no answer: {_first_line(exc)}",
                          "check the tag's power and cable; it must be in UART generic (TLV) "
                          "mode at 115200 baud: in its shell (two Enter presses open it) "
                          "type quit, or power-cycle it"),
                    *rest("the tag is silent")]
        except (ProtocolError, UwbError) as exc:
            return [Check(rid, "tag", "fail", f"it answers, but not as a DWM1001 in TLV "
                          f"mode: {_first_line(exc)}", "leave its shell mode (type quit, or "
                          "power-cycle it) and check that it runs Qorvo's PANS firmware"),
                    *rest("the tag does not speak TLV")]
        polls, errors = _poll(tag, period, stop)
    finally:
        tag.close()
    fixes = _new_fixes(polls)
    rows = [_tag_row(rid, url, period, rate, polls, fixes, errors)]
    reports = [r for _, r in polls]
    rows.append(_anchors_row(cfg, rid, reports))
    rows.append(_position_row(cfg, rid, [r for _, r in fixes]))
    return rows


def _update_rate(tag: UwbTag) -> UpdateRate:
    """The tag's update rate; one retry for an answer lost on the line."""
    try:
        return tag.get_update_rate()
    except DeviceTimeoutError:
        return tag.get_update_rate()


def _poll(tag: UwbTag, period_s: float, stop: threading.Event,
          ) -> tuple[list[tuple[float, LocationReport]], list[str]]:
    """``dwm_loc_get`` every ``period_s / POLLS_PER_PERIOD`` for ``RATE_PERIODS`` periods:
    the answers with their monotonic time, and the errors' first lines."""
    step = period_s / POLLS_PER_PERIOD
    polls: list[tuple[float, LocationReport]] = []
    errors: list[str] = []
    start = time.monotonic()
    for k in range(RATE_PERIODS * POLLS_PER_PERIOD + 1):
        try:
            report = tag.loc_get()
        except (DeviceTimeoutError, ProtocolError, UwbError) as exc:
            errors.append(_first_line(exc))
        except DeviceError as exc:  # the tag vanished: nothing more will come
            errors.append(_first_line(exc))
            break
        else:
            polls.append((time.monotonic(), report))
        if stop.wait(max(0.0, start + (k + 1) * step - time.monotonic())):
            break
    return polls, errors


def _new_fixes(polls: Sequence[tuple[float, LocationReport]],
               ) -> list[tuple[float, LocationReport]]:
    """The polls that brought a new measurement (a tag repeats its last one between
    updates; two measurements never agree to the millimetre in every range)."""
    out: list[tuple[float, LocationReport]] = []
    for t, report in polls:
        if not out or report != out[-1][1]:
            out.append((t, report))
    return out


def _tag_row(rid: str, url: str, period: float, rate: UpdateRate,
             polls: Sequence[tuple[float, LocationReport]],
             fixes: Sequence[tuple[float, LocationReport]], errors: Sequence[str]) -> Check:
    interval = ((fixes[-1][0] - fixes[0][0]) / (len(fixes) - 1)) if len(fixes) >= 2 else None
    data: dict[str, Any] = {
        "port": url, "active_s": rate.active_s, "stationary_s": rate.stationary_s,
        "uwb_period_s": period, "polls": len(polls), "errors": len(errors),
        "fixes": len(fixes), "fix_interval_s": None if interval is None else round(interval, 4),
    }
    seen = (f"TLV mode; update rate {rate.active_s:g} s moving / {rate.stationary_s:g} s "
            f"stationary; {len(fixes)} new fixes in {len(polls)} polls"
            + (f", one every {interval:.3f} s" if interval is not None else ""))
    if errors:
        seen += f"; {len(errors)} polls failed ({errors[0]})"
    set_rate = (f"set the tag's update rate to {period:g} s moving and stationary "
                "(dwm_upd_rate_set: firmware_iface.uwb.UwbTag.set_update_rate, or the "
                "Decawave DRTLS app), or [plant] uwb_period_s to what the tag does")
    if rate.active_s > period + 1e-9:
        return Check(rid, "tag", "fail", f"{seen}: slower than [plant] uwb_period_s "
                     f"{period:g} s, which the verdict assumes", set_rate, data=data)
    if interval is None or interval > RATE_SLACK * period:
        return Check(rid, "tag", "fail", f"{seen}: [plant] uwb_period_s is {period:g} s",
                     f"{set_rate}; a tag at rest may be at its stationary rate (turn off its "
                     "stationary detection, or set both rates equal); a tag that repeats "
                     "its fix has lost its anchors (see the anchors row)", data=data)
    if len(errors) > len(polls) // 4:
        return Check(rid, "tag", "warn", seen, "a noisy UART: check the cable and that "
                     "nothing else reads the port", data=data)
    return Check(rid, "tag", "pass", seen, data=data)


def _anchors_row(cfg: FleetConfig, rid: str, reports: Sequence[LocationReport]) -> Check:
    heard: dict[int, Position | None] = {}
    for report in reports:
        for rng in report.ranges:
            if heard.get(rng.address) is None:
                heard[rng.address] = rng.anchor
    configured = cfg.uwb.anchors
    by_address = {a.address: a for a in configured if a.address is not None}
    data: dict[str, Any] = {"tolerance_m": ANCHOR_TOL_M, "heard": []}
    if not heard:
        return Check(rid, "anchors", "fail", "the tag ranges to no anchor",
                     "power the anchors, check that they are in the tag's network (PAN id) "
                     "and initiator role is set on one of them, and that the tag sees them",
                     data=data)
    matched: list[str] = []
    bad: list[str] = []
    resurvey: list[str] = []
    worst = 0.0
    for address, pos in sorted(heard.items()):
        entry: dict[str, Any] = {"address": address, "pos": None if pos is None else
                                 [pos.x_m, pos.y_m, pos.z_m], "anchor": None, "gap_m": None}
        data["heard"].append(entry)
        anchor = by_address.get(address)
        if anchor is None and by_address and len(by_address) == len(configured):
            bad.append(f"0x{address:04X} is not in [uwb] anchors (every one has an address)")
            continue
        if pos is None:
            if anchor is None:
                bad.append(f"0x{address:04X} reports no position (anchor-mode ranges) and "
                           "[uwb] anchors gives no address to match it")
            else:
                matched.append(anchor.id)
                entry["anchor"] = anchor.id
            continue
        here = (pos.x_m, pos.y_m, pos.z_m)
        if anchor is None:
            pool = [a for a in configured if a.address is None] or list(configured)
            anchor = min(pool, key=lambda a: math.dist(a.pos, here))
        gap = math.dist(anchor.pos, here)
        entry["anchor"], entry["gap_m"] = anchor.id, round(gap, 4)
        if gap > ANCHOR_TOL_M:
            how = "that address" if anchor.address == address else "the nearest"
            bad.append(f"0x{address:04X} is at ({_xyz(here)}), {how} in the file, "
                       f"{anchor.id}, at ({_xyz(anchor.pos)}): {gap:.3f} m apart")
            resurvey.append(anchor.id)
        else:
            matched.append(anchor.id)
            worst = max(worst, gap)
    unheard = [a.id for a in configured if a.id not in matched]
    tail = f"; not heard: {', '.join(unheard)}" if unheard and not bad else ""
    if bad:
        which = f"anchor {', '.join(resurvey)}" if resurvey else "the anchors"
        return Check(rid, "anchors", "fail", "; ".join(bad) + f" (tolerance "
                     f"{ANCHOR_TOL_M:g} m)", f"survey {which} again and correct [uwb] anchors "
                     "(pos, address), or the position stored in the anchor (Decawave DRTLS "
                     "app), so that both agree", data=data)
    return Check(rid, "anchors", "pass", f"{len(matched)} anchors heard, each within "
                 f"{ANCHOR_TOL_M:g} m of [uwb] anchors (largest gap {worst:.3f} m){tail}",
                 data=data)


def _xyz(p: Sequence[float]) -> str:
    return ", ".join(f"{c:.3f}" for c in p)


def _position_row(cfg: FleetConfig, rid: str, reports: Sequence[LocationReport]) -> Check:
    positions = [r.position for r in reports if r.position is not None]
    fence = Fence.from_room(cfg.room, cfg.safety.fence_margin)
    data: dict[str, Any] = {"fence": [list(fence.lo), list(fence.hi)], "xy": None,
                            "quality": None}
    box = f"[{fence.lo[0]:g}, {fence.hi[0]:g}] x [{fence.lo[1]:g}, {fence.hi[1]:g}]"
    if not positions:
        return Check(rid, "position", "fail", "the tag has no position",
                     "the tag needs ranges to 3 anchors: see the anchors row", data=data)
    x = statistics.median(p.x_m for p in positions)
    y = statistics.median(p.y_m for p in positions)
    quality = min(p.quality for p in positions)
    data["xy"], data["quality"] = [round(x, 4), round(y, 4)], quality
    seen = (f"({x:.2f}, {y:.2f}) m (median of {len(positions)} fixes, quality >= "
            f"{quality} %); fence {box}")
    if not fence.contains(np.array([x, y])):
        return Check(rid, "position", "fail", f"{seen}: outside it",
                     "move the robot inside the fence (the agent only lets it move back "
                     "towards it), or correct [safety] room / fence_margin or [uwb] anchors",
                     data=data)
    return Check(rid, "position", "pass", f"{seen}: inside", data=data)


# ============================================================================ the network


@dataclass
class _Network:
    """What this computer's Zenoh session saw of the fleet."""

    opened: bool = False
    error: str = ""
    mode: str = "peer"
    routers: int = 0
    peers: int = 0
    alive: set[str] = field(default_factory=set)
    pings: dict[str, tuple[list[PingTimes], int]] = field(default_factory=dict)
    connect: tuple[str, ...] = ()


def _mode_of(zconf: zenoh.Config) -> str:
    try:
        return str(json.loads(zconf.get_json("mode")) or "peer")
    except (ValueError, zenoh.ZError):
        return "peer"


def _connect_of(zconf: zenoh.Config) -> tuple[str, ...]:
    try:
        got = json.loads(zconf.get_json("connect/endpoints"))
    except (ValueError, zenoh.ZError):
        return ()
    if isinstance(got, list):
        return tuple(str(e) for e in got)
    if isinstance(got, dict):  # per-mode endpoints
        return tuple(str(e) for v in got.values() if isinstance(v, list) for e in v)
    return ()


def _nodes(session: zenoh.Session) -> tuple[int, int]:
    info = session.info
    return len(list(info.routers_zid())), len(list(info.peers_zid()))


def _discover(cfg: FleetConfig, zconf: zenoh.Config, stop: threading.Event,
              ) -> tuple[_Network, zenoh.Session | None, Bus | None]:
    """Open the session, wait for it to reach someone, and ask who is alive: a liveliness
    query, which every node reached answers for the tokens it holds (a router for all
    its clients', a peer for its own), so one answer is the whole picture."""
    net = _Network(mode=_mode_of(zconf), connect=_connect_of(zconf))
    try:
        session = zenoh.open(zconf)
    except zenoh.ZError as exc:
        net.error = _first_line(exc)
        return net, None, None
    net.opened = True
    bus = Bus(cfg.key_prefix, None, None, session=session)
    try:
        bus.open()
        deadline = time.monotonic() + CONNECT_WAIT_S
        while True:
            net.routers, net.peers = _nodes(session)
            if net.routers + net.peers or time.monotonic() >= deadline or stop.wait(0.02):
                break
        if net.routers + net.peers:
            known = set(cfg.robot_ids)
            net.alive = {r for r in bus.alive_peers(ALIVE_WAIT_S) if r in known}
            net.routers, net.peers = _nodes(session)
    except BaseException:
        bus.close()
        session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated
        raise
    return net, session, bus


def _ping_all(bus: Bus, peers: Sequence[str], samples: int, rate_hz: float,
              stop: threading.Event) -> dict[str, tuple[list[PingTimes], int]]:
    """``samples`` pings to each of ``peers``, paced at ``rate_hz``, all under way together
    (each waits :data:`PING_TIMEOUT_S`): the exchanges answered and the number lost."""
    got: dict[str, list[PingTimes]] = {p: [] for p in peers}
    lost = dict.fromkeys(peers, 0)
    cond = threading.Condition()
    pending = [0]

    def done_for(peer: str) -> Callable[[PingTimes | None], None]:
        def done(times: PingTimes | None) -> None:
            with cond:
                if times is None:
                    lost[peer] += 1
                else:
                    got[peer].append(times)
                pending[0] -= 1
                cond.notify_all()
        return done

    for _ in range(samples):
        for peer in peers:
            with cond:
                pending[0] += 1
            bus.ping_start(peer, PING_TIMEOUT_S, b"", done_for(peer))
        if stop.wait(1.0 / rate_hz):
            break
    with cond:
        cond.wait_for(lambda: pending[0] <= 0, PING_TIMEOUT_S + 1.0)
    return {p: (sorted(got[p]), lost[p]) for p in peers}


def _zenoh_row(rid: str, net: _Network, move: bool) -> Check:
    data = {"mode": net.mode, "routers": net.routers, "peers": net.peers,
            "connect": list(net.connect)}
    where = ", ".join(net.connect) or "none given"
    if not net.opened:
        return Check(rid, "zenoh", "fail", f"the session does not open: {net.error}",
                     "fix the [zenoh] section or the Zenoh flags (a client needs its router "
                     f"running at [zenoh] connect: {where})", data=data)
    seen = f"{net.mode} mode; {net.routers} router(s), {net.peers} peer(s) reached"
    if net.routers + net.peers == 0:
        if move and net.mode == "peer":
            return Check(rid, "zenoh", "skip", f"{seen} (a peer-mode fleet with every agent "
                         "stopped, as --move needs, has no one to reach)", data=data)
        fix = ("start the router (fleet router --config F -l tcp/0.0.0.0:7447) and check "
               f"[zenoh] connect ({where})" if net.mode == "client" else
               "give the router's or the other agents' endpoints in [zenoh] connect (or "
               f"-e) ({where}), or let multicast scouting find them on this network")
        return Check(rid, "zenoh", "fail", f"{seen} within {CONNECT_WAIT_S:g} s", fix,
                     data=data)
    return Check(rid, "zenoh", "pass", seen, data=data)


def _network_rows(cfg: FleetConfig, rid: str, net: _Network, move: bool) -> list[Check]:
    rows = [_zenoh_row(rid, net, move)]
    others = [r for r in cfg.robot_ids if r != rid]
    links = [d for d in cfg.directed_links() if rid in (d.source, d.target)]
    neighbours = list(dict.fromkeys(d.target if d.source == rid else d.source for d in links))
    if move:
        rows += [Check(rid, "reach", "skip", _SKIP_MOVE, peer=p) for p in others]
        rows += [Check(rid, "clock", "skip", _SKIP_MOVE, peer=p) for p in neighbours]
        rows.append(Check(rid, "delays", "skip", _SKIP_MOVE))
        return rows
    if rows[0].status == "fail":
        why = "skipped: Zenoh reaches no one (the zenoh row)"
        rows += [Check(rid, "reach", "fail", "not reached: Zenoh reaches no one",
                       "fix the zenoh row first", peer=p) for p in others]
        rows += [Check(rid, "clock", "skip", why, peer=p) for p in neighbours]
        rows.append(Check(rid, "delays", "skip", why))
        return rows
    mode = cfg.survey.delay_estimate
    for peer in others:
        rows.append(_reach_row(cfg, rid, peer, net))
    measured: dict[tuple[str, str], float] = {}
    for peer in neighbours:
        times, lost = net.pings.get(peer, ([], 0))
        if not times:
            rows.append(Check(rid, "clock", "skip", f"skipped: {peer} not reached", peer=peer))
            continue
        row = link_report(LinkSamples(peer, rid, tuple(times), lost, None, None), mode,
                          1e3 / cfg.fleet.rate_hz, 0.0)
        rows.append(_clock_row(rid, peer, row, mode))
        back = float(row["one_way_ms"]) / 1e3  # peer -> rid (t4 - t3 in clock mode)
        forward = (float(row["forward_ms"]["max"]) / 1e3 if mode == "clock" else back)
        for d in links:
            if (d.source, d.target) == (peer, rid):
                measured[(peer, rid)] = max(back, 0.0)
            elif (d.source, d.target) == (rid, peer):
                measured[(rid, peer)] = max(forward, 0.0)
    rows.append(_delays_row(cfg, rid, links, measured))
    return rows


def _reach_row(cfg: FleetConfig, rid: str, peer: str, net: _Network) -> Check:
    times, lost = net.pings.get(peer, ([], 0))
    start = (f"start it (fleet agent --config F --robot {peer}, or systemctl start "
             f"omnifleet-agent@{peer})")
    if peer not in net.alive:
        return Check(rid, "reach", "fail", f"no agent of {peer} heard (no liveliness token "
                     "on the fleet's Zenoh)", f"{start}; if it runs, check that it "
                     "joins the same Zenoh: its [zenoh] connect, the router, the network",
                     peer=peer, data={"alive": False, "answered": 0, "lost": lost})
    if not times:
        return Check(rid, "reach", "fail", f"{peer}'s agent is up (liveliness token) but "
                     f"answered none of {lost} pings within {PING_TIMEOUT_S:g} s",
                     "its agent may be hung (restart it) or queries may be denied on the "
                     "way ([zenoh] acl, a router's); check its log", peer=peer,
                     data={"alive": True, "answered": 0, "lost": lost})
    rtt = sorted(((t4 - t1) - (t3 - t2)) / 1e6 for t1, t2, t3, t4 in times)
    seen = (f"agent up; {len(times)} of {len(times) + lost} pings answered, round trip "
            f"{rtt[0]:.1f}/{statistics.median(rtt):.1f}/{rtt[-1]:.1f} ms min/median/max")
    data = {"alive": True, "answered": len(times), "lost": lost,
            "rtt_ms": [round(rtt[0], 3), round(statistics.median(rtt), 3), round(rtt[-1], 3)]}
    if lost:
        return Check(rid, "reach", "warn", seen, "pings lost: a link that drops packets; "
                     "check the radio (signal, channel) and fleet ping", peer=peer, data=data)
    return Check(rid, "reach", "pass", seen, peer=peer, data=data)


def _clock_row(rid: str, peer: str, row: Mapping[str, Any], mode: str) -> Check:
    offset = float(row["offset_ms"])
    bound = float(row["rtt_ms"]["min"]) / 2.0
    data = {"offset_ms": offset, "bound_ms": round(bound, 4)}
    seen = f"{peer}'s clock {offset:+.2f} ms from this computer's (± {bound:.2f} ms)"
    if mode == "clock" and abs(offset) > bound + CLOCK_SLACK_MS:
        return Check(rid, "clock", "fail", f"{seen}, and [survey] delay_estimate = \"clock\" "
                     "needs them synchronised", "synchronise the clocks (chrony or PTP on "
                     "every robot), or set [survey] delay_estimate = \"half_rtt\"",
                     peer=peer, data=data)
    return Check(rid, "clock", "pass", f"{seen}; the agents measure and remove it",
                 peer=peer, data=data)


def _delays_row(cfg: FleetConfig, rid: str, links: Sequence[Any],
                measured: Mapping[tuple[str, str], float]) -> Check:
    if not links:
        return Check(rid, "delays", "skip", f"skipped: {rid} has no links")
    if not measured:
        return Check(rid, "delays", "skip", "skipped: no link of this robot measured (see "
                     "the reach rows)")
    shown_in = ", ".join(f"{a}->{b} {d * 1e3:.1f} ms" for (a, b), d in measured.items())
    try:
        report = analyze_measured(cfg, measured, "one_way")
    except ValueError as exc:  # the verdict's own failure: reported, the other rows kept
        return Check(rid, "delays", "fail", f"one-way {shown_in}: the as-built verdict could "
                     f"not be computed ({exc})", "run fleet analyze --config F on these "
                     "delays and report the error", data={"measured_ms": {
                         f"{a}->{b}": round(d * 1e3, 4) for (a, b), d in measured.items()}})
    verdict = report["delays"]
    shown = ", ".join(f"{a}->{b} {d * 1e3:.1f} ms" for (a, b), d in measured.items())
    data = {"measured_ms": {f"{a}->{b}": round(d * 1e3, 4) for (a, b), d in measured.items()},
            "stable": verdict["stable"], "delay_scale_margin": verdict["delay_scale_margin"],
            "delay_estimate": cfg.survey.delay_estimate}
    unmeasured = [f"{d.source}->{d.target}" for d in links
                  if (d.source, d.target) not in measured]
    rest = (f"; {', '.join(unmeasured)} as configured" if unmeasured else "")
    margin = verdict["delay_scale_margin"]
    others = len(cfg.directed_links()) > len(links)
    seen = (f"one-way ({cfg.survey.delay_estimate}) {shown}{rest}"
            + (", the other links as configured" if others else ""))
    if verdict["stable"] is True:
        more = f"; delay_scale_margin {margin:.2f}" if margin is not None else ""
        return Check(rid, "delays", "pass", f"{seen}: stable as built{more}", data=data)
    why = ("no verdict: " + str(report.get("reason", "no spanning tree"))
           if verdict["stable"] is None else f"not stable as built (delay_scale_margin "
           f"{margin if margin is not None else 0:.2f})")
    return Check(rid, "delays", "fail", f"{seen}: {why}", "run fleet ping for every link "
                 "and its suggested gains (or fleet analyze --suggest), or shorten the links "
                 "(the router's place, the radio channel)", data=data)


# ============================================================================== the whole


def run_doctor(
    cfg: FleetConfig,
    robots: Sequence[str],
    zconf: zenoh.Config,
    stop: threading.Event,
    *,
    move: bool = False,
    release_estop: bool = False,
    fleet_check: bool = True,
    on_moving: Callable[[str, float], object] | None = None,
) -> DoctorReport:
    """Check ``robots`` of ``cfg`` (module doc); the fleet's Zenoh through ``zconf``.

    :class:`DoctorRefusedError` before anything is opened for a ``"sim"`` device, and with
    ``move`` while an agent of the fleet runs (``fleet_check`` False skips that check:
    only when the fleet's Zenoh cannot be reached and no agent surely runs)."""
    started = time.monotonic()
    refuse_sim_devices(cfg, robots)
    idle: FleetCheck | None = None
    if move and fleet_check:
        try:
            idle = check_fleet_idle(cfg, zconf, stop, why="fleet doctor --move drives the "
                                    "wheels itself; run it without --move meanwhile")
        except IdentifyRefusedError as exc:
            raise DoctorRefusedError(str(exc)) from None
    net, session, bus = _discover(cfg, zconf, stop)
    by_id = {r.id: r for r in cfg.robots}
    results: dict[str, list[Check]] = {}
    try:
        with ThreadPoolExecutor(max_workers=2 * len(robots), thread_name_prefix="doctor"
                                ) as pool:
            boards = {}
            tags = {}
            for rid in robots:
                if rid in net.alive:
                    continue  # its agent holds the devices
                boards[rid] = pool.submit(check_board, cfg, by_id[rid], stop, move=move,
                                          release_estop=release_estop, on_moving=on_moving)
                tags[rid] = pool.submit(check_tag, cfg, by_id[rid], stop)
            if bus is not None and not move:
                peers = [r for r in cfg.robot_ids if r in net.alive]
                if peers:
                    net.pings = _ping_all(bus, peers, cfg.survey.samples,
                                          cfg.survey.rate_hz, stop)
            for rid in robots:
                if rid in boards:
                    results[rid] = [*boards[rid].result(), *tags[rid].result()]
        # the verdicts after the devices: seconds of CPU that would hold the interpreter
        # while the board's and the tag's timings are measured
        for rid in robots:
            if rid not in results:
                why = (f"skipped: robot {rid}'s agent is running (its liveliness token is "
                       "on Zenoh) and holds the board and the tag")
                fix = (f"stop it to check them (systemctl stop omnifleet-agent@{rid}, or "
                       "Ctrl-C)")
                results[rid] = [Check(rid, name, "skip", why, fix) for name in
                                ("board", "wheels", "tag", "anchors", "position")]
            results[rid] += _network_rows(cfg, rid, net, move)
    finally:
        if bus is not None:
            bus.close()
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated
    checks = [c for rid in robots for c in results[rid]]
    return DoctorReport(tuple(robots), checks, move, time.monotonic() - started, idle)


# ============================================================================== output


def to_json(report: DoctorReport) -> dict[str, Any]:
    """``fleet doctor --json``: every row, and the verdict."""
    return {
        "ok": report.ok,
        "move": report.move,
        "robots": list(report.robots),
        "failed": sum(c.status == "fail" for c in report.checks),
        "duration_s": round(report.duration_s, 3),
        "checks": [
            {"robot": c.robot, "check": c.check, "peer": c.peer, "status": c.status,
             "detail": c.detail, "fix": c.fix or None, "data": dict(c.data)}
            for c in report.checks
        ],
    }


_STYLE = {"pass": "green", "warn": "yellow", "fail": "bold red", "skip": "dim"}


def render(report: DoctorReport, out: Any) -> None:
    """The rows as a table on the rich console ``out``, then one line per robot."""
    from rich.table import Table
    from rich.text import Text

    table = Table(title="fleet doctor" + (" --move" if report.move else ""),
                  title_justify="left", show_lines=True)
    for col in ("robot", "check", "", "what was seen", "fix"):
        table.add_column(col, overflow="fold")
    for c in report.checks:
        # Text, not markup: the rows name TOML tables ("[uwb] anchors")
        table.add_row(c.robot, c.name, Text(c.status.upper(), style=_STYLE[c.status]),
                      Text(c.detail), Text(c.fix))
    out.print(table)
    for rid in report.robots:
        rows = report.of(rid)
        counts = {s: sum(c.status == s for c in rows) for s in ("pass", "warn", "fail", "skip")}
        failed = [c.name for c in rows if c.status == "fail"]
        out.print(f"{rid}: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n)
                  + (f" (failed: {', '.join(failed)})" if failed else ""), highlight=False)
