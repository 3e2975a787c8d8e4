"""One run of an agent's control loop: sense -> estimate -> hold or control -> actuate,
then publish (:mod:`fleet.runtime.agent` has the whole picture).

:class:`ControlLoop` keeps the run's state (estimator, heading, the last device
readings, the fleet's agreed start) and steps on a grid of monotonic deadlines
(:func:`next_deadline`); everything it works with comes in one :class:`LoopParts`,
made by the agent as it opens its devices and bus. Which reason holds the robot is
:mod:`fleet.control.holds`; from the controller on, a tick is
:class:`~fleet.control.control_step.ControlCore`'s pure function of its inputs.

Poses (``<prefix>/<id>/pose``, every robot's position for everyone: separation,
readiness) are dead-reckoned as in distributed simulation: the others extrapolate the
last pose with its velocity, and a new one goes out when that extrapolation is off by
more than POSE_TOLERANCE_M (at most POSE_RATE_HZ), or POSE_HEARTBEAT_S after the last
one anyway (well inside neighbour_stale_s: a robot that says nothing is stale). A fleet
holding its formation sends 4 poses a second instead of 10: poses go to everyone, so
they are the part of every agent's load that grows with the fleet.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from firmware_iface.errors import DeviceError, FirmwareError
from firmware_iface.motor import MotorBoard, Received
from firmware_iface.motor_messages import EncoderReport, Info
from firmware_iface.uwb import Reading, UwbPoller
from fleet.config import FleetConfig
from fleet.control.control_step import NO_POSITION, ControlCore, TickInput, TickOutput
from fleet.control.estimator import PlanarEstimator
from fleet.control.holds import (
    MOTOR_LOST,
    NEIGHBOUR_STALE,
    STARTING,
    UWB_STALE,
    WAITING_FOR_FLEET,
    describe,
    motor_hold,
    sensing_hold,
)
from fleet.control.kinematics import OmniGeometry, wheels_to_world_xy
from fleet.control.robot_view import RobotView
from fleet.net.bus import Bus, StatePoll
from fleet.net.diag import encode_diag
from fleet.net.messages import State
from fleet.recording.agent_log import AgentLog
from fleet.runtime.arming import MarginWatch
from fleet.runtime.devices import configure_board
from fleet.runtime.fleet_clock import FleetClock
from fleet.runtime.peers import Peers, Seen
from fleet.runtime.stats import AgentStats
from fleet.runtime.timing import TimingRecords
from fleet.runtime.waiting import HoldBook, StartTalk, reason_key

__all__ = [
    "DIAG_PERIOD_S",
    "ControlLoop",
    "LoopParts",
    "next_deadline",
    "pose_due",
]

log = logging.getLogger(__name__)

DIAG_PERIOD_S = 1.0
GUARD_LOG_S = 5.0
POSE_RATE_HZ = 10.0
POSE_TOLERANCE_M = 0.02
POSE_HEARTBEAT_S = 0.25


@dataclass(frozen=True, slots=True)
class LoopParts:
    """What one run of the control loop works with: the robot's config, its devices and
    bus (open), and the agent's records the loop keeps up to date."""

    cfg: FleetConfig
    view: RobotView
    motor: MotorBoard
    board: Info  # the motor board's INFO reply: geometry, encoder ticks per revolution
    poller: UwbPoller
    bus: Bus
    polls: tuple[StatePoll, ...]  # rings of States drained once a tick, in this order
    peers: Peers
    fleet_clock: FleetClock
    timing: TimingRecords
    stats: AgentStats
    margin: MarginWatch
    log: AgentLog | None  # every tick's inputs and outputs (fleet replay --check)
    diag: Callable[[float, int, dict[str, Any]], dict[str, Any]]  # (now, seq, extra) -> map
    scheduling: tuple[str, int]  # the loop thread's policy and priority


# the UWB poller's failed polls by kind (firmware_iface.uwb.UwbPoller.errors), in words
_POLL_FAILURES = {"timeout": "polls timed out", "protocol": "answers garbled",
                  "device": "polls failed on the port", "tag": "polls refused by the tag"}


def _few(ids: list[str], most: int = 6) -> str:
    """``r1, r2, r3`` or ``r1, r2, r3, r4, r5, r6 and 10 more``."""
    if len(ids) <= most:
        return ", ".join(ids)
    return f"{', '.join(ids[:most])} and {len(ids) - most} more"


def _wrap_i32(delta: int) -> int:
    return (delta + (1 << 31)) % (1 << 32) - (1 << 31)


def _wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def next_deadline(due: float, now: float, period_s: float) -> tuple[float, bool]:
    """The deadline after ``due`` on its own grid (``due`` plus whole periods) that is
    still ahead of ``now``, and whether one was missed: a missed deadline is skipped, not
    caught up, and the loop keeps its phase.

    Why the phase: restarting the grid at ``now`` after a miss (as the loop did) puts
    every loop that one stall of the machine held up on the moment it ended, so the loops
    of a host (and ``run_together``'s slots) tick together from then on, and each step
    waits for the others': 32 emulated agents on a 2-core VM met p99 < 1 ms in 7 of 7
    windows keeping the grid (stalls of 53 and 92 ms among them), 4 of 7 restarting it
    (docs/scaling.md)."""
    nxt = due + period_s
    if nxt > now:
        return nxt, False
    nxt += (math.floor((now - nxt) / period_s) + 1) * period_s
    return (nxt if nxt > now else nxt + period_s), True


def pose_due(
    last: tuple[float, float, float, float, float] | None,
    now: float,
    est: tuple[float, float, float, float],
    heartbeat_s: float,
    min_gap_s: float,
    tolerance_m: float = POSE_TOLERANCE_M,
) -> bool:
    """Whether a pose is due at ``now`` for the estimate ``est`` (x, y, vx, vy), the last
    one having been ``last`` (t, x, y, vx, vy; None: none yet): ``heartbeat_s`` after
    it, or when the others' extrapolation of it is off by more than ``tolerance_m``
    (but not within ``min_gap_s`` of it)."""
    if last is None:
        return True
    age = now - last[0]
    if age >= heartbeat_s:
        return True
    if age < min_gap_s:
        return False
    ex, ey = last[1] + last[3] * age - est[0], last[2] + last[4] * age - est[1]
    return ex * ex + ey * ey > tolerance_m * tolerance_m


class ControlLoop:
    """One run of the control loop; its state lives here rather than in locals."""

    def __init__(self, parts: LoopParts) -> None:
        self.parts = parts
        view = parts.view
        self.robot_id = view.robot_id
        self.core = ControlCore(
            view, OmniGeometry(parts.board.wheel_radius_m, parts.board.base_radius_m)
        )
        self.geometry = self.core.geometry
        self.rad_per_tick = 2.0 * math.pi / parts.board.ticks_per_rev
        self.tick = 0
        self.estimator = PlanarEstimator()
        self.heading = 0.0
        self.last_enc: Received[EncoderReport] | None = None
        self.last_reading: Reading | None = None
        self.last_fix: tuple[float, float] | None = None
        self.reconnects = parts.motor.reconnects
        self.motor_lost = False
        self.armed = False  # start_together: every robot was seen ready once
        self.ready = False  # nothing of this robot's own holds it (sent in its States)
        self.go_mono: float | None = None  # the agreed start (monotonic s), once known
        self.guarding: frozenset[str] = frozenset()  # guard rules acting in the last step
        self.guard_logged: dict[str, float] = {}
        # Long enough for the earliest proposal to cross the graph (a hop per robot at
        # most, each a link delay and two periods) before anyone starts.
        worst = max((d.delay for d in parts.cfg.directed_links()), default=0.0)
        self.start_delay_s = 0.3 + len(parts.cfg.robots) * (worst + 2.0 * view.period_s)
        self.pose_flags: tuple[bool, int] | None = None  # (ready, go_ns) of the last pose
        self.pose_sent: tuple[float, float, float, float, float] | None = None  # t, x, v
        self.pose_heartbeat_s = min(POSE_HEARTBEAT_S, view.safety.neighbour_stale_s / 2)
        # a quarter tick's slack: a 10 Hz cap at 50 Hz is every 5th tick, not 6th
        self.pose_gap_s = 1.0 / POSE_RATE_HZ - 0.25 * view.period_s
        self.seq = 0
        self.diag_seq = 0
        self.finished = False  # ran its whole duration (no e-stop at the end)
        self.last_seen: dict[str, Seen] = {}  # the other robots as of the last step
        self.begin(time.monotonic(), None)

    def run(self, stop: threading.Event, duration_s: float | None) -> bool:
        """Loop until ``stop`` (returns False) or the end of ``duration_s`` (True)."""
        self.begin(time.monotonic(), duration_s)
        while not stop.is_set():
            if not self.iterate(time.monotonic()):
                return True
            stop.wait(self.next_t - time.monotonic())
        return False

    def begin(self, start: float, duration_s: float | None) -> None:
        """The schedule: the first step at ``start``, then every period."""
        self.deadline = None if duration_s is None else start + duration_s
        self.next_t = start
        self.next_diag = start + DIAG_PERIOD_S
        self.last_start: float | None = None
        # what held the robot, from here on (diag), and what it waits for (log)
        self.book = HoldBook(self.parts.stats, start)
        self.talk = StartTalk(self.robot_id, start)

    def iterate(self, now: float) -> bool:
        """The step due at ``now`` and the diag when due, then :attr:`next_t` moved on;
        False (and nothing done) once the duration is over."""
        p = self.parts
        if self.deadline is not None and now >= self.deadline:
            return False
        if self.last_start is not None:
            p.timing.add_period(now - self.last_start)
        self.last_start = now
        self.step()
        p.stats.loops += 1
        if now >= self.next_diag:
            self.next_diag += DIAG_PERIOD_S
            self.publish_diag(now)
        self.next_t, late = next_deadline(self.next_t, time.monotonic(), p.view.period_s)
        if late:
            p.stats.overruns += 1
        return True

    # -- one step --------------------------------------------------------------------------

    def sense(self) -> None:
        p, enc = self.parts, self.parts.motor.encoder
        if enc is not None and enc is not self.last_enc:
            last = self.last_enc
            if last is not None and enc.board_time_us > last.board_time_us:
                dt = (enc.board_time_us - last.board_time_us) / 1e6
                wheels = [
                    _wrap_i32(x - y) * self.rad_per_tick / dt
                    for x, y in zip(enc.message.ticks, last.message.ticks, strict=True)
                ]
                vx, vy, omega = wheels_to_world_xy(
                    wheels[0], wheels[1], wheels[2], self.heading, self.geometry
                )
                self.heading = _wrap_angle(self.heading + omega * dt)
                if self.estimator.initialized:
                    self.estimator.update_velocity(enc.host_ns / 1e9, (vx, vy))
                p.stats.encoder_reports += 1
            self.last_enc = enc
        reading = p.poller.latest()
        if reading is not None and reading is not self.last_reading:
            self.last_reading = reading
            pos = reading.position
            if pos is not None and (pos.x_m, pos.y_m) != self.last_fix:
                self.last_fix = (pos.x_m, pos.y_m)
                if self.estimator.update_uwb(reading.t_ns / 1e9, self.last_fix):
                    p.stats.uwb_fixes += 1
                else:
                    p.stats.uwb_rejected += 1

    def motor_reason(self, now: float) -> str:
        p = self.parts
        motor = p.motor
        if motor.reconnects != self.reconnects and motor.connected:
            # A replugged board starts with its defaults: configure it again.
            try:
                configure_board(motor, p.view.rate_hz)
                self.reconnects = motor.reconnects
                p.stats.reconfigures += 1
                self.motor_lost = False
            except FirmwareError as exc:
                log.warning("%s: configuring the new board failed: %s", self.robot_id, exc)
                return MOTOR_LOST
        status = motor.status
        enc = self.last_enc
        return motor_hold(
            now,
            p.view.safety,
            connected=not self.motor_lost and motor.connected,
            estopped=status is not None and status.message.estopped,
            encoder_t=None if enc is None else enc.host_ns / 1e9,
        )

    def margin_reason(self) -> str:
        """``[safety] arming = "strict"``: why the delay margin holds the robot, or ``""``."""
        margin = self.parts.margin
        if margin.mode != "strict":
            return ""
        return margin.reason()  # no fresh verdict, or not stable: fleet.runtime.arming

    def step(self) -> None:
        started = time.monotonic()
        self._step()
        self.parts.timing.add_processing(time.monotonic() - started)
        self.publish()

    def publish(self) -> None:
        """The State, last in the step: the estimate predicted to this instant and
        stamped with it, so that nothing of the step runs between the stamp and the put
        (the step's work after an early put delayed Zenoh's send thread on a busy
        2-core machine, ~0.1-0.15 ms of every State's latency); its "ready" and "go_ns"
        are this step's."""
        if not self.estimator.initialized:
            return
        p = self.parts
        now = time.monotonic()
        est = self.estimator.estimate_xy(now)
        self.seq += 1
        state = State(
            self.robot_id,
            self.seq,
            p.fleet_clock.of_monotonic(now),
            (est[0], est[1]),
            (est[2], est[3]),
            ready=self.ready,
            go_ns=0 if self.go_mono is None else p.fleet_clock.of_monotonic(self.go_mono),
        )
        p.bus.publish_state(state)
        # Until the fleet has started, a State whose "ready" or "go_ns" differs from
        # the last pose's is a pose at once: the others wait for this one's "ready",
        # and a 10 Hz pose would stagger their starts. (Every State was a pose before
        # the start: with N agents, N^2 full-rate messages, which kept a 16-agent
        # 100 Hz fleet on a 2-core machine too busy ever to become ready.)
        flags = (state.ready, state.go_ns)
        due = pose_due(self.pose_sent, now, est, self.pose_heartbeat_s, self.pose_gap_s)
        if (not self.armed and flags != self.pose_flags) or due:
            p.bus.publish_state(state, pose=True)
            self.pose_flags = flags
            self.pose_sent = (now, est[0], est[1], est[2], est[3])
            p.stats.poses += 1
        p.stats.published += 1

    def _step(self) -> None:
        p = self.parts
        sf = p.view.safety
        self.sense()
        # The estimate and the control step share one instant, taken after sensing.
        now = time.monotonic()
        est = None if not self.estimator.initialized else self.estimator.estimate_xy(now)
        motor_reason = self.motor_reason(now)
        for poll in p.polls:
            poll.drain()
        seen = p.peers.snapshot()
        neighbours, unsynced = p.peers.in_neighbours(seen)
        p.timing.add_ages(now, neighbours, sf.neighbour_stale_s)
        reading = self.last_reading
        reason = (
            motor_reason
            or sensing_hold(
                now,
                sf,
                positioned=est is not None,
                uwb_t=None if reading is None else reading.t_ns / 1e9,
                in_links=p.view.in_links,
                neighbours=neighbours,
                unsynced=unsynced,
                gone=p.peers.gone,
            )
            or self.margin_reason()
        )
        self.ready = not reason
        if not reason and not self.armed:
            reason = self.fleet_reason(now, seen)
        others: list[tuple[float, float]] = []
        if not reason and est is not None:
            for rid, g in seen.items():
                dt_seen = now - g.rx_mono
                if rid != self.robot_id and dt_seen <= sf.neighbour_stale_s:
                    (px, py), (pvx, pvy) = g.state.pos, g.state.vel
                    others.append((px + pvx * dt_seen, py + pvy * dt_seen))
        self.tick += 1
        inp = TickInput(self.tick, now, est, self.heading, neighbours, tuple(others), reason)
        out = self.core.tick(inp)
        if p.log is not None:
            p.log.write(inp, out, p.fleet_clock.ns())
        held = "" if out.driving else out.reason
        self.last_seen = seen
        self.book.tick(now, held)
        resumed = self.talk.done  # the first drive is the talk's to say
        self.talk.tick(now, held, lambda: self.words(held, now))
        if not out.driving:
            self.hold(out.reason)
            return
        if p.stats.stopped and resumed:
            log.info("%s: driving", self.robot_id)
        p.stats.stopped = False
        p.stats.stop_reason = ""
        self.count_guard(now, out)
        self.send(*out.wheels)

    def count_guard(self, now: float, out: TickOutput) -> None:
        stats = self.parts.stats
        actions = frozenset(out.guard)
        for action in actions - self.guarding:
            # an episode's first step, at most one line per rule per GUARD_LOG_S
            if now - self.guard_logged.get(action, -math.inf) >= GUARD_LOG_S:
                self.guard_logged[action] = now
                log.warning(
                    "%s: %s guard acting (nearest robot %.2f m; %d steps so far)",
                    self.robot_id, action,
                    math.inf if out.nearest_m is None else out.nearest_m,
                    stats.actions.get(action, 0),
                )
        self.guarding = actions
        for action in actions:
            stats.actions[action] = stats.actions.get(action, 0) + 1

    def fleet_reason(self, now: float, seen: dict[str, Seen]) -> str:
        """``start_together``: why this ready robot may not move yet, or "" (and it is
        armed for the rest of the run).

        Once every robot is seen ready, the robot proposes to start ``start_delay_s``
        later; it adopts any earlier start an in-neighbour announces (``go_ns``, moved
        onto our clock with that neighbour's offset) and announces its own choice in its
        States, so the earliest proposal spreads through the graph and every robot
        starts at the same instant (to the clock-offset error). Robots that started one
        after the other would leave the formed-up fleet drifting with the momentum the
        first ones built alone.
        """
        p = self.parts
        sf = p.view.safety
        if not sf.start_together:
            return self._arm()
        for j in p.view.in_links:
            got = seen.get(j)
            offset = p.peers.offset_ns(j)
            if got is not None and got.state.go_ns > 0 and offset is not None:
                go = p.fleet_clock.to_monotonic(got.state.go_ns - offset)
                if self.go_mono is None or go < self.go_mono:
                    self.go_mono = go
        if self.go_mono is None:
            for rid in p.cfg.robot_ids:
                if rid == self.robot_id:
                    continue
                got = seen.get(rid)
                stale = got is None or now - got.rx_mono > sf.neighbour_stale_s
                if stale or got is None or not got.state.ready:
                    return f"{WAITING_FOR_FLEET}:{rid}"
            self.go_mono = now + self.start_delay_s
            log.info("%s: the fleet is ready; starting in %.2f s", self.robot_id,
                     self.start_delay_s)
        if now < self.go_mono:
            return STARTING
        return self._arm()

    def _arm(self) -> str:
        self.armed = True
        log.info("%s: moving", self.robot_id)
        return ""

    def words(self, reason: str, now: float) -> str:
        """``reason`` in words (:func:`fleet.control.holds.describe`), with what the
        loop knows beside it: which robots the fleet waits for, what the tag said."""
        p = self.parts
        key = reason_key(reason)
        if key == WAITING_FOR_FLEET:
            return self._fleet_words(now)
        j = reason.partition(":")[2]
        if key == NEIGHBOUR_STALE and j not in self.last_seen:
            return f"waiting for neighbour {j}: not heard yet (no State from it)"
        text = describe(reason, p.view.safety)
        if key in (NO_POSITION, UWB_STALE) and p.poller.errors:
            failed = ", ".join(f"{n} {_POLL_FAILURES.get(kind, kind)}"
                               for kind, n in sorted(p.poller.errors.items()))
            text += f" ({failed})"
        return text

    def _fleet_words(self, now: float) -> str:
        """``waiting for the other robots: r3, r4 not heard yet; r2 not ready (3 of 3)``."""
        p = self.parts
        stale_s = p.view.safety.neighbour_stale_s
        unheard: list[str] = []
        unready: list[str] = []
        for rid in p.cfg.robot_ids:
            if rid == self.robot_id:
                continue
            got = self.last_seen.get(rid)
            if got is None or now - got.rx_mono > stale_s:
                unheard.append(rid)
            elif not got.state.ready:
                unready.append(rid)
        parts = [f"{_few(ids)} {what}" for ids, what in
                 ((unheard, "not heard yet"), (unready, "not ready")) if ids]
        if not parts:
            return describe(WAITING_FOR_FLEET)
        n = len(unheard) + len(unready)
        return (f"waiting for the other robots: {'; '.join(parts)} "
                f"({n} of {len(p.cfg.robots) - 1})")

    def hold(self, reason: str) -> None:
        stats = self.parts.stats
        if not stats.stopped:
            stats.safety_stops += 1
            key = reason.split(":", 1)[0]
            stats.reasons[key] = stats.reasons.get(key, 0) + 1
            log.warning("%s: holding: %s", self.robot_id, reason)
        stats.stopped = True
        stats.stop_reason = reason
        self.send(0.0, 0.0, 0.0)

    def send(self, w0: float, w1: float, w2: float) -> None:
        try:
            self.parts.motor.set_wheel_speeds(w0, w1, w2)
            self.motor_lost = False
        except DeviceError as exc:
            if not self.motor_lost:
                log.warning("%s: motor link lost: %s", self.robot_id, exc)
            self.motor_lost = True
            self.parts.stats.motor_errors += 1

    def publish_diag(self, now: float) -> None:
        p = self.parts
        self.diag_seq += 1
        enc, reading = self.last_enc, self.last_reading
        extra = {
            "heading_rad": round(self.heading, 5),
            "sent": {"states": p.stats.published, "poses": p.stats.poses},
            "scheduling": {"policy": p.scheduling[0], "priority": p.scheduling[1]},
            "uwb": {
                "fixes": p.stats.uwb_fixes,
                "rejected": p.stats.uwb_rejected,
                "errors": dict(p.poller.errors),  # failed polls by kind
                "age_ms": None if reading is None else round((now - reading.t_ns / 1e9) * 1e3, 2),
            },
            "motor": {
                "reconnects": p.motor.reconnects,
                "errors": p.stats.motor_errors,
                "age_ms": None if enc is None else round((now - enc.host_ns / 1e9) * 1e3, 2),
            },
        }
        p.stats.stop_why = self.words(p.stats.stop_reason, now) if p.stats.stopped else ""
        try:
            p.bus.publish_diag(encode_diag(p.diag(now, self.diag_seq, extra)))
        except zenoh.ZError as exc:
            log.warning("%s: diag not published: %s", self.robot_id, exc)
