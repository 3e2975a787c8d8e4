"""The per-robot agent: sense -> estimate -> publish -> control -> guard -> actuate.

One :class:`Agent` drives one robot (DESIGN.md "Data flow on one robot")::

    motor board encoders --+                      neighbours' States (Zenoh callback)
    UWB tag (<= 10 Hz) ----+-> PlanarEstimator -> State --publish--> <prefix>/<id>/state
                                                  |
                     ConsensusController <--------+--- latest State of each in-neighbour,
                            | v_cmd (world frame)      its t_ns moved onto our clock
                            v
             fleet.control.safety (geofence, separation) -> kinematics (heading hold)
                            -> wheel limit -> SETPOINT -> motor board

From the controller on, a tick is :class:`~fleet.control.control_step.ControlCore`'s pure
function of its inputs (the sensing side here decides whether the robot may move);
``log_path`` logs both sides of every tick, so a run can be re-checked offline.

Clocks. Each State, ping and diag is stamped with the sender's *fleet clock*: its wall
clock read once at start, then moved on by ``time.monotonic()`` (:meth:`Agent.clock_ns`),
so a step of the wall clock while the agent runs (NTP, an operator) moves no stamp and
the States and the pings that place them stay on one timeline. :class:`~fleet.net.clock_sync.
ClockSync` pings every in-neighbour (NTP-style, ``Bus.ping``) and keeps the offset of the
minimum-delay exchange, restarting at once when an exchange shows the offset stepped (a
neighbour restarted on another clock); a neighbour's stamp minus that offset is on our
fleet clock, hence on our monotonic clock, the controller's time base. A neighbour whose
offset is not known yet, or whose stamps are more than ``FUTURE_TOL_S`` in our future,
is not used (the robot holds with reason ``clock_sync``). A neighbour whose liveliness
token goes (its agent stopped or crashed) holds the robot at once (``neighbour_gone``),
and its seq and offset are forgotten for its next run. ``clock_offset_ns`` shifts this
agent's wall clock: a robot without NTP, for tests on one host.

Heading. UWB gives no heading, so the robot must be placed at heading 0 (x of its body
along the room's x) and the agent holds it there: the heading is integrated from the
wheel encoders and ``omega = -K_HEADING * heading`` (capped) is commanded with every
velocity, which also turns the encoder velocities into the world frame.

Safety, on by default, from ``[safety]``: the controller's speed and acceleration limits;
the velocity guard of :mod:`fleet.control.safety` (room geofence, minimum separation from every
robot whose State arrived within the stale limit); and a *hold* (wheels at zero, kept
being sent so the board's watchdog of :data:`WATCHDOG_MS` stays fed, controller re-seeded
on resume) while any of these holds, checked in this order: the board's e-stop is
engaged, the motor link is lost or its encoder reports are older than
``motor_stale_s``, there is no position yet, the last UWB reading is older than
``uwb_stale_s``, a neighbour's clock offset is unknown, a neighbour's liveliness token
has gone, a neighbour's State is older than ``neighbour_stale_s`` (or too far in the
future); and, until the robot has first moved, some robot of the fleet has
not reported itself ready, or the start the fleet agreed on has not come
(``start_together``: each State carries ``ready``, true when none of the conditions
before holds the sender, and ``go_ns``, the start it proposes; see
``_Loop.fleet_reason``). The robot
resumes by itself when the cause is gone, except for
the e-stop, which only an operator releases (``release_estop``). Every hold and guard
action is logged and counted (:class:`AgentStats`, and the diag message).

Exit: on the stop event (Ctrl-C, SIGTERM) and on any unhandled error the board's e-stop
is engaged; at the end of ``duration_s`` the wheels are only zeroed. A loop that hangs is
stopped by the board's watchdog.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from firmware_iface.errors import DeviceError, DeviceTimeoutError, FirmwareError
from firmware_iface.motor import MotorBoard, Received
from firmware_iface.motor_messages import EncoderReport, Info, Status
from firmware_iface.uwb import Reading, UwbPoller, UwbTag
from fleet.config import SIM_DEVICE, FleetConfig
from fleet.control.control_step import NO_POSITION, ControlCore, TickInput, TickOutput
from fleet.control.controller import Link
from fleet.control.estimator import PlanarEstimator
from fleet.control.kinematics import wheels_to_world_xy
from fleet.control.safety import Fence
from fleet.errors import FleetError
from fleet.net.bus import Bus, StatePoll
from fleet.net.clock_sync import ClockSync, wall_minus_monotonic_ns
from fleet.net.diag import RingStats, encode_diag, percentiles_ms
from fleet.net.messages import SeqFilter, State
from fleet.net.survey import SurveyResponder
from fleet.recording.agent_log import AgentLog, agent_metadata
from fleet.runtime import gc_pauses
from fleet.runtime.arming import MarginWatch
from fleet.runtime.realtime import (
    check_priority,
    make_thread_normal,
    make_thread_realtime,
    thread_policy,
)

__all__ = ["WATCHDOG_MS", "Agent", "AgentStats", "run_together"]

log = logging.getLogger(__name__)

WATCHDOG_MS = 250
# how long the agent waits at its start for a board that does not answer yet
BOARD_WAIT_S = 5.0
UWB_RATE_MAX_HZ = 10.0
DIAG_PERIOD_S = 1.0
GUARD_LOG_S = 5.0
# <prefix>/<id>/pose, every robot's position for everyone (separation, readiness), is
# dead-reckoned as in distributed simulation: the others extrapolate the last pose with
# its velocity, and a new one goes out when that extrapolation is off by more than
# POSE_TOLERANCE_M (at most POSE_RATE_HZ), or POSE_HEARTBEAT_S after the last one
# anyway (well inside neighbour_stale_s: a robot that says nothing is stale). A fleet
# holding its formation sends 4 poses a second instead of 10: poses go to everyone, so
# they are the part of every agent's load that grows with the fleet.
POSE_RATE_HZ = 10.0
POSE_TOLERANCE_M = 0.02
POSE_HEARTBEAT_S = 0.25
TIMING_WINDOW_S = 60.0
PROCESSING_WINDOW_S = 10.0
# a stop slower than this is logged step by step (fleet demo kills at STOP_TIMEOUT_S)
SLOW_STOP_S = 2.0

# Hold reasons (the part before ":" in AgentStats.stop_reason; counted in reasons).
ESTOP = "estop"
MOTOR_LOST = "motor_lost"
MOTOR_STALE = "motor_stale"
UWB_STALE = "uwb_stale"
CLOCK_SYNC = "clock_sync"
NEIGHBOUR_STALE = "neighbour_stale"
NEIGHBOUR_GONE = "neighbour_gone"  # its liveliness token went: the agent stopped or crashed
# A neighbour's State stamped further ahead of our clock than this has an offset that
# cannot be right yet (its clock stepped, or it restarted on another): not extrapolated.
FUTURE_TOL_S = 0.1
WAITING_FOR_FLEET = "waiting_for_fleet"
STARTING = "starting"  # the fleet is ready; the agreed start time has not come yet


@dataclass
class AgentStats:
    """Counters of one run; read from any thread (plain values, updated by the loop)."""

    loops: int = 0
    overruns: int = 0  # periods whose deadline had already passed when the step ended
    safety_stops: int = 0  # times the robot went from driving to holding
    stopped: bool = True  # the wheels are held at zero right now
    stop_reason: str = "starting"
    published: int = 0
    poses: int = 0  # of them also sent as poses (dead-reckoned, POSE_*)
    uwb_fixes: int = 0  # fixes fused into the estimator
    uwb_rejected: int = 0
    encoder_reports: int = 0
    motor_errors: int = 0  # writes that failed (board unplugged)
    reconfigures: int = 0  # the board was configured again after a reconnect
    estop_engaged: bool = False  # this agent engaged the e-stop on exit
    reasons: dict[str, int] = field(default_factory=dict)  # holds by reason
    actions: dict[str, int] = field(default_factory=dict)  # guard actions (steps limited)
    seq_drops: dict[str, int] = field(default_factory=dict)  # old / duplicate States


@dataclass(frozen=True, slots=True)
class _Seen:
    """Another robot's latest State, with our monotonic receive time (s)."""

    state: State
    rx_mono: float


@dataclass
class _Neighbour:
    """Per in-neighbour numbers for the diag message."""

    latency: RingStats
    states: int = 0
    ages: list[float] = field(default_factory=list)  # ages at use since the last diag


def _wrap_i32(delta: int) -> int:
    return (delta + (1 << 31)) % (1 << 32) - (1 << 31)


def _wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Agent:
    """The agent of robot ``robot_id`` of ``cfg``; :meth:`run` blocks until ``stop``.

    ``motor_url``/``uwb_url`` override the robot's configured devices (which must then not
    be ``"sim"``: the emulator's ptys are given explicitly). ``zenoh`` is the session
    config (see :func:`fleet.net.bus.zenoh_config`); or ``session``, an open session that
    several agents of one process share (:class:`fleet.net.bus.Bus`). ``release_estop`` lets
    the agent release an e-stop it finds engaged at start. ``log_path``: write every
    control tick's inputs and outputs there (:mod:`fleet.recording.agent_log`), for ``fleet replay
    --check``. ``rt_priority``: the loop thread's ``SCHED_FIFO`` priority
    (:mod:`fleet.runtime.realtime`; 0, normal scheduling). ``states_at_tick``: take the
    in-neighbours' States from a ring at each tick, like the poses, instead of on
    Zenoh's thread as they arrive: the controller sees the same States at the same
    tick, a Zenoh thread no longer takes the GIL for each, and the diag's
    ``latency_ms`` becomes the age at the tick (for a computer emulating many robots,
    docs/scaling.md). ``freeze_gc``: before the loop starts, put everything alive into
    the garbage collector's permanent generation (:mod:`fleet.runtime.gc_pauses`): a full
    collection then walks only what the run made, not the 12-17 ms of an agent's
    start-up (docs/scaling.md).
    """

    def __init__(
        self,
        cfg: FleetConfig,
        robot_id: str,
        *,
        motor_url: str | None = None,
        uwb_url: str | None = None,
        zenoh: zenoh.Config | None = None,
        session: zenoh.Session | None = None,
        clock_offset_ns: int = 0,
        release_estop: bool = False,
        log_path: str | Path | None = None,
        rt_priority: int = 0,
        states_at_tick: bool = False,
        freeze_gc: bool = True,
    ) -> None:
        robots = {r.id: r for r in cfg.robots}
        if robot_id not in robots:
            raise FleetError(f"no robot {robot_id!r} in the config; robots: {', '.join(robots)}")
        robot = robots[robot_id]
        self.cfg = cfg
        self.robot_id = robot_id
        self.motor_url = motor_url if motor_url is not None else robot.motor
        self.uwb_url = uwb_url if uwb_url is not None else robot.uwb
        for what, url in (("motor", self.motor_url), ("uwb", self.uwb_url)):
            if url == SIM_DEVICE:
                raise FleetError(
                    f'robot {robot_id} {what} is "sim": give the emulated device path '
                    f"(fleet emulate prints it) with --{what}"
                )
        if (zenoh is None) == (session is None):
            raise FleetError("Agent: give zenoh= (its own session's config) or session=")
        self.zenoh_config = zenoh
        self.session = session  # shared with other agents of this process (fleet.net.bus.Bus)
        self.safety = cfg.safety
        try:
            Fence.from_room(cfg.room, cfg.safety.fence_margin)  # fail before any device
        except ValueError as exc:
            raise FleetError(f"[safety]: {exc}") from None
        self.release_estop = release_estop
        self.rt_priority = check_priority(rt_priority)
        self.states_at_tick = states_at_tick
        self.freeze_gc = freeze_gc
        self.scheduling: tuple[str, int] = ("other", 0)  # the loop thread's, once running
        self.log_path = None if log_path is None else Path(log_path)
        self.log: AgentLog | None = None  # open while running, with log_path
        self.period_s = 1.0 / cfg.fleet.rate_hz
        self.links = {
            d.source: Link(d.weight, np.array(robots[d.source].offset))
            for d in cfg.directed_links()
            if d.target == robot_id
        }
        self.offset = np.array(robot.offset)
        self._clock_offset_ns = int(clock_offset_ns)
        self.stats = AgentStats()
        self._lock = threading.Lock()
        self._seen: dict[str, _Seen] = {}  # every other robot (separation)
        # old, duplicate and restarted senders (fleet.net.messages); the poses repeat some
        # States' seqs, so they have a filter of their own
        self._seq = SeqFilter()
        self._seq_pose = SeqFilter()
        window = max(1, round(TIMING_WINDOW_S * cfg.fleet.rate_hz))
        self._periods = RingStats(window)
        self._nb = {j: _Neighbour(RingStats(window)) for j in self.links}
        # step time, sensing to wheel command (s), over a shorter window than the periods:
        # the survey's and the margin's processing term should not keep start-up's slow
        # steps (imports, first connections) for a minute
        self._processing = RingStats(max(1, round(PROCESSING_WINDOW_S * cfg.fleet.rate_hz)))
        self._last_ages: dict[str, tuple[float | None, float | None]] = {}  # ms, last diag
        self.margin = MarginWatch(cfg, cfg.safety.arming)
        self._survey: SurveyResponder | None = None
        self._clock_sync: ClockSync | None = None
        self._bus: Bus | None = None
        self._poses: StatePoll | None = None
        self._states: StatePoll | None = None  # states_at_tick
        # The fleet clock: the wall clock read once, at start, then carried on by the
        # monotonic clock (module doc, "Clocks").
        self._wall_minus_mono_ns = wall_minus_monotonic_ns(self.wall_ns)
        self._alive: dict[str, bool] = {}  # robot -> its liveliness token is present
        self.liveliness_lost: dict[str, int] = {}

    def wall_ns(self) -> int:
        """This robot's wall clock (ns since the epoch, plus ``clock_offset_ns``)."""
        return time.time_ns() + self._clock_offset_ns

    def clock_ns(self) -> int:
        """The fleet clock: every State, ping and diag stamp. It is the wall clock at
        start, moved on by the monotonic clock, so a step of the wall clock while the
        agent runs (NTP, an operator) moves no stamp: the stamps of the States and of the
        pings that measure their offset stay on one timeline."""
        return time.monotonic_ns() + self._wall_minus_mono_ns

    def _on_alive(self, robot_id: str, alive: bool) -> None:
        with self._lock:
            was = self._alive.get(robot_id)
            self._alive[robot_id] = alive
            if alive or not was:
                if alive and was is False:
                    log.info("%s: %s is back (liveliness)", self.robot_id, robot_id)
                return
            self.liveliness_lost[robot_id] = self.liveliness_lost.get(robot_id, 0) + 1
            # Its next States come from a new run: a new seq, maybe another clock.
            self._seq.forget(robot_id)
            self._seq_pose.forget(robot_id)
            self._seen.pop(robot_id, None)
        if robot_id in self.links and self._clock_sync is not None:
            self._clock_sync.forget(robot_id)
        log.warning("%s: %s's liveliness token is gone (its agent stopped, or the link "
                    "to it is down)", self.robot_id, robot_id)

    def gone(self, robot_id: str) -> bool:
        """Whether ``robot_id``'s token was seen and has gone since."""
        return self._alive.get(robot_id) is False

    # -- other robots' States (Zenoh threads) ----------------------------------------------

    def _on_pose(self, state: State) -> None:
        # Drained once a tick, so this is up to a period after its arrival: the
        # separation guard's extrapolation (velocity x age) is short by as much, 1 cm at
        # 0.5 m/s and 50 Hz, against margins of decimetres.
        rx_mono = time.monotonic()
        with self._lock:
            if self._alive.get(state.id) is False:
                return  # waited in the ring past its sender's going (see _on_alive)
            if self._check_seq(self._seq_pose, state):
                self._seen[state.id] = _Seen(state, rx_mono)

    def _check_seq(self, seq: SeqFilter, state: State) -> bool:
        verdict = seq.check_state(state)
        if not verdict.accepted:
            key = str(verdict)
            self.stats.seq_drops[key] = self.stats.seq_drops.get(key, 0) + 1
        return verdict.accepted

    def _on_state(self, state: State) -> None:
        rx_wall = self.clock_ns()
        rx_mono = time.monotonic()
        sync = self._clock_sync
        offset = None if sync is None else sync.offset_ns(state.id)
        with self._lock:
            if not self._check_seq(self._seq, state):
                return
            self._seen[state.id] = _Seen(state, rx_mono)
            nb = self._nb.get(state.id)
            if nb is not None:
                nb.states += 1
                if offset is not None:
                    nb.latency.add((rx_wall - (state.t_ns - offset)) / 1e9)

    def _snapshot(self) -> dict[str, _Seen]:
        with self._lock:
            return dict(self._seen)

    def _neighbours(
        self, seen: dict[str, _Seen]
    ) -> tuple[dict[str, tuple[float, float, float, float, float]], str]:
        """In-neighbours' latest States as ``(t, x0, x1, v0, v1)``, t on our monotonic
        clock (s), and the first hold reason they give (``""`` if none)."""
        out: dict[str, tuple[float, float, float, float, float]] = {}
        sync = self._clock_sync
        for j in self.links:
            got = seen.get(j)
            offset = None if sync is None else sync.offset_ns(j)
            if got is None:
                continue
            if offset is None:
                return out, f"{CLOCK_SYNC}:{j}"
            s = got.state
            t_ns = s.t_ns - offset - self._wall_minus_mono_ns
            (x0, x1), (v0, v1) = s.pos, s.vel
            out[j] = (t_ns / 1e9, x0, x1, v0, v1)
        return out, ""

    def neighbour_states(self) -> int:
        """States from in-neighbours that passed the seq filter, in all."""
        with self._lock:
            return sum(nb.states for nb in self._nb.values())

    def reset_timing(self) -> None:
        """Start the diag's timing windows afresh (loop periods, neighbour latencies and
        ages, loop and overrun counts): a benchmark leaves its start-up out this way."""
        with self._lock:
            self._periods.clear()
            for nb in self._nb.values():
                nb.latency.clear()
                nb.ages.clear()
            self._processing.clear()
            self.stats.loops = 0
            self.stats.overruns = 0

    def processing_ms(self) -> dict[str, Any]:
        """The step time (sensing to wheel command) over the last PROCESSING_WINDOW_S:
        ``p50``, ``p99``, ``max`` (ms, ``None`` before the first step) and ``n``."""
        with self._lock:
            values = self._processing.values()
        stats = percentiles_ms(values)
        return {**stats, "n": int(values.size)}

    def last_ages(self) -> dict[str, tuple[float | None, float | None]]:
        """Each in-neighbour's (mean, max) age at use over the last diag's second (ms)."""
        with self._lock:
            return dict(self._last_ages)

    def drops(self) -> dict[str, int]:
        """Every bad or unusable State dropped so far: the bus's decode drops (malformed,
        missing keys, wrong types, non-finite, unknown robot, key mismatch) and the seq
        filter's (old, duplicate)."""
        out = {} if self._bus is None else self._bus.drops()
        with self._lock:
            for k, n in self.stats.seq_drops.items():
                out[k] = out.get(k, 0) + n
        return out

    # -- the loop --------------------------------------------------------------------------

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Open the devices and the bus, run the loop until ``stop`` is set (or for
        ``duration_s``), then stop the robot and close everything. Errors propagate,
        after the e-stop is engaged."""
        with self._running(stop) as loop:
            loop.finished = loop.run(stop, duration_s)

    @contextlib.contextmanager
    def _running(self, stop: threading.Event) -> Iterator[_Loop]:
        """The devices, bus and helpers open, and the loop made; on exit the robot is
        stopped (e-stop engaged unless the loop says it ``finished`` its duration) and
        everything closed. :meth:`run` runs the loop on the caller's thread;
        :func:`run_together` runs several agents' loops on one."""
        motor: MotorBoard | None = None
        tag: UwbTag | None = None
        poller: UwbPoller | None = None
        bus: Bus | None = None
        estop = True
        # First, before any device: a refusal fails cleanly, and every thread started
        # from here on (serial readers, Zenoh's) is a normal one (SCHED_RESET_ON_FORK).
        make_thread_realtime(self.rt_priority)
        self.scheduling = thread_policy()
        try:
            motor = MotorBoard(self.motor_url)
            info, status = self._first_contact(motor, stop)
            if self.log_path is not None:
                self.log = AgentLog(
                    self.log_path,
                    agent_metadata(
                        self.cfg, self.robot_id, info.wheel_radius_m, info.base_radius_m
                    ),
                )
            self._check_estop(motor, status)
            tag = UwbTag(self.uwb_url)
            poller = UwbPoller(tag, min(UWB_RATE_MAX_HZ, self.cfg.fleet.rate_hz)).start()
            bus = Bus(
                self.cfg.key_prefix,
                self.robot_id,
                self.zenoh_config,
                clock=self.clock_ns,
                session=self.session,
            )
            bus.open()
            self._bus = bus
            ids = frozenset(self.cfg.robot_ids)
            if self.states_at_tick:
                self._states = bus.poll_states(
                    self._on_state, ids, capacity=8, kind="state", senders=self.links
                )
            else:
                bus.subscribe_states(self._on_state, ids, senders=self.links)
            # everyone's poses: drained by the loop once a tick (Bus.poll_states), 4
            # ticks' worth of room for every robot
            self._poses = bus.poll_states(
                self._on_pose, ids, capacity=max(64, 4 * len(ids)), kind="pose"
            )
            bus.subscribe_alive(self._on_alive)
            self._clock_sync = ClockSync(bus.ping, self.links).start()
            self._survey = SurveyResponder(
                bus,
                tuple(self.links),
                control_rate_hz=self.cfg.fleet.rate_hz,
                processing=self.processing_ms,
                ages=self.last_ages,
            ).start()
            if self.margin.mode != "off":
                bus.subscribe_diag(self.margin.on_diag)
                self.margin.start()
            loop = _Loop(self, motor, poller, bus, info)
            gc_pauses.watch()
            if self.freeze_gc:
                gc_pauses.freeze()
            yield loop
            estop = not loop.finished
        finally:
            # Every helper told to stop first, so their waits (a ping's timeout, a survey's
            # window) run together, and the wheels and the log do not wait for them.
            helpers = [h for h in (self._clock_sync, self._survey, self.margin) if h is not None]
            for helper in helpers:
                helper.stop(wait=False)
            if motor is not None:
                self._stop_motor(motor, estop)
            self.stats.stopped = True
            self._close_all(
                ("log", self.log.close if self.log is not None else None),
                *((type(h).__name__, h.stop) for h in helpers),
                ("uwb poller", poller.stop if poller is not None else None),
                ("uwb tag", tag.close if tag is not None else None),
                ("bus", bus.close if bus is not None else None),
                ("motor board", motor.close if motor is not None else None),
            )
            if self.rt_priority:
                make_thread_normal()  # the caller's thread goes on as it came

    def _close_all(self, *closers: tuple[str, Callable[[], object] | None]) -> None:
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
                log.exception("%s: closing the %s failed", self.robot_id, name)
            took.append((time.monotonic() - t0, name))
        total = time.monotonic() - started
        if total > SLOW_STOP_S:
            slowest = ", ".join(f"{n} {t:.1f} s" for t, n in sorted(took, reverse=True)[:3])
            log.warning("%s: closing took %.1f s (%s)", self.robot_id, total, slowest)

    def _first_contact(self, motor: MotorBoard, stop: threading.Event) -> tuple[Info, Status]:
        """Configure the board, read its geometry (INFO) and status, waiting up to
        ``BOARD_WAIT_S`` for it to answer: a board still booting, or an emulator busy
        starting many robots, misses the first requests' 50 ms."""
        deadline = time.monotonic() + BOARD_WAIT_S
        waiting = False
        while True:
            try:
                motor.configure(WATCHDOG_MS, max(1, min(1000, round(self.cfg.fleet.rate_hz))))
                info = motor.info()
                status = motor.heartbeat()
            except DeviceTimeoutError as exc:
                if stop.is_set() or time.monotonic() >= deadline:
                    raise
                if not waiting:
                    log.warning("%s: %s; waiting up to %.0f s for it", self.robot_id, exc,
                                BOARD_WAIT_S)
                    waiting = True
                continue
            if waiting:
                log.info("%s: the motor board answered", self.robot_id)
            return info, status

    def _check_estop(self, motor: MotorBoard, status: Status) -> None:
        if status.estopped:
            if self.release_estop:
                log.warning("%s: releasing the board's e-stop (--release-estop)", self.robot_id)
                motor.estop(False)
            else:
                log.warning(
                    "%s: the board's e-stop is engaged; the robot holds until it is "
                    "released (fleet agent --release-estop)",
                    self.robot_id,
                )

    def _stop_motor(self, motor: MotorBoard, estop: bool) -> None:
        with contextlib.suppress(Exception):
            motor.set_wheel_speeds(0.0, 0.0, 0.0)
        if estop:
            try:
                motor.estop(True)
                self.stats.estop_engaged = True
                log.warning("%s: e-stop engaged", self.robot_id)
            except (FirmwareError, OSError) as exc:
                log.error("%s: could not engage the e-stop: %s", self.robot_id, exc)

    # -- diagnostics -----------------------------------------------------------------------

    def _margin_diag(self) -> dict[str, Any]:
        v = self.margin.verdict()
        return {
            "arming": self.margin.mode,
            "stable": None if v is None else v.stable,
            "delay_scale_margin": None if v is None else v.delay_scale_margin,
            "reason": "" if v is None else v.explain(self.robot_id),
            "verdicts": self.margin.computed,
        }

    def margin_reason(self) -> str:
        """``[safety] arming = "strict"``: why the delay margin holds the robot, or ``""``."""
        if self.margin.mode != "strict":
            return ""
        v = self.margin.verdict()
        if v is None:
            return "margin:no verdict yet"
        return v.explain(self.robot_id)

    def diag(self, now: float, seq: int, extra: dict[str, Any]) -> dict[str, Any]:
        """The diag map of DESIGN.md / :mod:`fleet.net.diag` (called by the loop)."""
        with self._lock:
            periods = self._periods.values()
        nominal = self.period_s
        st = self.stats
        sync = self._clock_sync
        neighbours: dict[str, Any] = {}
        processing = self.processing_ms()
        proc_p99 = processing["p99"]
        with self._lock:
            for j, nb in self._nb.items():
                ages = np.array(nb.ages)
                nb.ages.clear()
                est = None if sync is None else sync.estimate(j)
                age = None if ages.size == 0 else round(float(ages.mean()) * 1e3, 3)
                age_max = None if ages.size == 0 else round(float(ages.max()) * 1e3, 3)
                self._last_ages[j] = (age, age_max)
                neighbours[j] = {
                    "age_ms": age,
                    "age_max_ms": age_max,
                    # the effective delay of the link for the stability verdict
                    "tau_ms": None
                    if age_max is None or proc_p99 is None
                    else round(age_max + proc_p99, 3),
                    "latency_ms": percentiles_ms(nb.latency.values()),
                    "offset_ms": None if est is None else est.offset_ns / 1e6,
                    "rtt_ms": None if est is None else 2.0 * est.delay_ns / 1e6,
                    "states": nb.states,
                }
        return {
            "id": self.robot_id,
            "t_ns": self.clock_ns(),
            "seq": seq,
            "rate_hz": self.cfg.fleet.rate_hz,
            "window_s": TIMING_WINDOW_S,
            "loop": {
                "loops": st.loops,
                "overruns": st.overruns,
                "period_ms": percentiles_ms(periods, mean=True),
                "jitter_ms": percentiles_ms(np.abs(periods - nominal)),
                "gc": gc_pauses.summary(TIMING_WINDOW_S),
            },
            "neighbours": neighbours,
            "processing_ms": processing,
            "margin": self._margin_diag(),
            "drops": self.drops(),
            "liveliness_lost": dict(self.liveliness_lost),
            "safety": {
                "driving": not st.stopped,
                "reason": st.stop_reason,
                "stops": st.safety_stops,
                "reasons": dict(st.reasons),
                "actions": dict(st.actions),
            },
            **extra,
        }


def run_together(
    agents: Sequence[Agent], stop: threading.Event, duration_s: float | None = None
) -> None:
    """Run several agents' control loops on the calling thread, each in its own slot of
    the period, until ``stop`` is set (or for ``duration_s``).

    For a host that emulates several robots in one process: its K loops never wait for
    one another's interpreter lock. Each runs in a slot of its own, ``k / K`` of the
    period after the first, so that no step moves another's start. Each agent opens as in
    :meth:`Agent.run`, in order, and closes in the reverse order; an error in one ends
    them all, each with its e-stop engaged.
    """
    if not agents:
        raise ValueError("run_together needs at least one agent")
    rates = sorted({a.cfg.fleet.rate_hz for a in agents})
    if len(rates) != 1:
        raise FleetError(f"run_together runs agents of one rate_hz, got {rates}")
    with contextlib.ExitStack() as stack:
        loops = [stack.enter_context(a._running(stop)) for a in agents]
        start = time.monotonic()
        slot = loops[0].a.period_s / len(loops)
        for k, loop in enumerate(loops):
            # Each loop in a slot of its own in the period, so that one's step does not
            # move the next one's start; and their diags (about a millisecond each) in
            # different periods.
            loop.begin(start + k * slot, None if duration_s is None else duration_s - k * slot)
            loop.next_diag += DIAG_PERIOD_S * k / len(loops)
        while not stop.is_set():
            loop = min(loops, key=lambda lp: lp.next_t)
            wait = loop.next_t - time.monotonic()
            if wait > 0.0 and stop.wait(wait):
                return
            if not loop.iterate(time.monotonic()):
                for done in loops:
                    done.finished = True
                return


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


class _Loop:
    """One run of the control loop; its state lives here rather than in locals."""

    def __init__(
        self, agent: Agent, motor: MotorBoard, poller: UwbPoller, bus: Bus, info: Any
    ) -> None:
        self.a = agent
        self.motor = motor
        self.poller = poller
        self.bus = bus
        self.core = ControlCore.from_board(
            agent.cfg, agent.robot_id, info.wheel_radius_m, info.base_radius_m
        )
        self.geometry = self.core.geometry
        self.rad_per_tick = 2.0 * math.pi / info.ticks_per_rev
        self.tick = 0
        self.estimator = PlanarEstimator()
        self.heading = 0.0
        self.last_enc: Received[EncoderReport] | None = None
        self.last_reading: Reading | None = None
        self.last_fix: tuple[float, float] | None = None
        self.reconnects = motor.reconnects
        self.motor_lost = False
        self.armed = False  # start_together: every robot was seen ready once
        self.ready = False  # nothing of this robot's own holds it (sent in its States)
        self.go_mono: float | None = None  # the agreed start (monotonic s), once known
        self.guarding: frozenset[str] = frozenset()  # guard rules acting in the last step
        self.guard_logged: dict[str, float] = {}
        # Long enough for the earliest proposal to cross the graph (a hop per robot at
        # most, each a link delay and two periods) before anyone starts.
        worst = max((d.delay for d in agent.cfg.directed_links()), default=0.0)
        self.start_delay_s = 0.3 + len(agent.cfg.robots) * (worst + 2.0 * agent.period_s)
        self.pose_flags: tuple[bool, int] | None = None  # (ready, go_ns) of the last pose
        self.pose_sent: tuple[float, float, float, float, float] | None = None  # t, x, v
        self.pose_heartbeat_s = min(POSE_HEARTBEAT_S, agent.safety.neighbour_stale_s / 2)
        # a quarter tick's slack: a 10 Hz cap at 50 Hz is every 5th tick, not 6th
        self.pose_gap_s = 1.0 / POSE_RATE_HZ - 0.25 * agent.period_s
        self.seq = 0
        self.diag_seq = 0
        self.finished = False  # ran its whole duration (no e-stop at the end)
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

    def iterate(self, now: float) -> bool:
        """The step due at ``now`` and the diag when due, then :attr:`next_t` moved on;
        False (and nothing done) once the duration is over."""
        a = self.a
        if self.deadline is not None and now >= self.deadline:
            return False
        if self.last_start is not None:
            with a._lock:
                a._periods.add(now - self.last_start)
        self.last_start = now
        self.step()
        a.stats.loops += 1
        if now >= self.next_diag:
            self.next_diag += DIAG_PERIOD_S
            self.publish_diag(now)
        self.next_t, late = next_deadline(self.next_t, time.monotonic(), a.period_s)
        if late:
            a.stats.overruns += 1
        return True

    # -- one step --------------------------------------------------------------------------

    def sense(self) -> None:
        a, enc = self.a, self.motor.encoder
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
                a.stats.encoder_reports += 1
            self.last_enc = enc
        reading = self.poller.latest()
        if reading is not None and reading is not self.last_reading:
            self.last_reading = reading
            pos = reading.position
            if pos is not None and (pos.x_m, pos.y_m) != self.last_fix:
                self.last_fix = (pos.x_m, pos.y_m)
                if self.estimator.update_uwb(reading.t_ns / 1e9, self.last_fix):
                    a.stats.uwb_fixes += 1
                else:
                    a.stats.uwb_rejected += 1

    def motor_reason(self, now: float) -> str:
        motor = self.motor
        if motor.reconnects != self.reconnects and motor.connected:
            # A replugged board starts with its defaults: configure it again.
            try:
                motor.configure(WATCHDOG_MS, max(1, min(1000, round(self.a.cfg.fleet.rate_hz))))
                self.reconnects = motor.reconnects
                self.a.stats.reconfigures += 1
                self.motor_lost = False
            except FirmwareError as exc:
                log.warning("%s: configuring the new board failed: %s", self.a.robot_id, exc)
                return MOTOR_LOST
        if self.motor_lost or not motor.connected:
            return MOTOR_LOST
        status = motor.status
        if status is not None and status.message.estopped:
            return ESTOP
        enc = self.last_enc
        if enc is None or now - enc.host_ns / 1e9 > self.a.safety.motor_stale_s:
            return MOTOR_STALE
        return ""

    def step(self) -> None:
        started = time.monotonic()
        self._step()
        done = time.monotonic()
        with self.a._lock:
            self.a._processing.add(done - started)
        self.publish()

    def publish(self) -> None:
        """The State, last in the step: the estimate predicted to this instant and
        stamped with it, so that nothing of the step runs between the stamp and the put
        (the step's work after an early put delayed Zenoh's send thread on a busy
        2-core machine, ~0.1-0.15 ms of every State's latency); its "ready" and "go_ns"
        are this step's."""
        if not self.estimator.initialized:
            return
        a = self.a
        now = time.monotonic()
        est = self.estimator.estimate_xy(now)
        self.seq += 1
        state = State(
            a.robot_id,
            self.seq,
            round(now * 1e9) + a._wall_minus_mono_ns,
            (est[0], est[1]),
            (est[2], est[3]),
            ready=self.ready,
            go_ns=0 if self.go_mono is None else self.go_wall_ns(),
        )
        self.bus.publish_state(state)
        # Until the fleet has started, a State whose "ready" or "go_ns" differs from
        # the last pose's is a pose at once: the others wait for this one's "ready",
        # and a 10 Hz pose would stagger their starts. (Every State was a pose before
        # the start: with N agents, N^2 full-rate messages, which kept a 16-agent
        # 100 Hz fleet on a 2-core machine too busy ever to become ready.)
        flags = (state.ready, state.go_ns)
        due = pose_due(self.pose_sent, now, est, self.pose_heartbeat_s, self.pose_gap_s)
        if (not self.armed and flags != self.pose_flags) or due:
            self.bus.publish_state(state, pose=True)
            self.pose_flags = flags
            self.pose_sent = (now, est[0], est[1], est[2], est[3])
            a.stats.poses += 1
        a.stats.published += 1

    def _step(self) -> None:
        a, sf = self.a, self.a.safety
        self.sense()
        # The estimate and the control step share one instant, taken after sensing.
        now = time.monotonic()
        est = None if not self.estimator.initialized else self.estimator.estimate_xy(now)
        reason = self.motor_reason(now)
        if a._states is not None:
            a._states.drain()
        if a._poses is not None:
            a._poses.drain()
        seen = a._snapshot()
        neighbours, nb_reason = a._neighbours(seen)
        # Ages are the links' effective delays whether or not the robot moves (strict
        # arming judges them before the start), but a stale State is a link down, which
        # holds the robot anyway, not a delay.
        with a._lock:
            for j, got in neighbours.items():
                if now - got[0] <= sf.neighbour_stale_s:
                    a._nb[j].ages.append(now - got[0])
        if not reason:
            if est is None:
                reason = NO_POSITION
            elif self.last_reading is None or now - self.last_reading.t_ns / 1e9 > sf.uwb_stale_s:
                reason = UWB_STALE
            elif nb_reason:
                reason = nb_reason
            else:
                for j in a.links:
                    if a.gone(j):
                        reason = f"{NEIGHBOUR_GONE}:{j}"
                        break
                    s = neighbours.get(j)
                    if s is None or now - s[0] > sf.neighbour_stale_s:
                        reason = f"{NEIGHBOUR_STALE}:{j}"
                        break
                    if s[0] - now > FUTURE_TOL_S:
                        reason = f"{CLOCK_SYNC}:{j}"
                        break
                else:
                    reason = a.margin_reason()
        self.ready = not reason
        if not reason and not self.armed:
            reason = self.fleet_reason(now, seen)
        others: list[tuple[float, float]] = []
        if not reason and est is not None:
            for rid, g in seen.items():
                dt_seen = now - g.rx_mono
                if rid != a.robot_id and dt_seen <= sf.neighbour_stale_s:
                    (px, py), (pvx, pvy) = g.state.pos, g.state.vel
                    others.append((px + pvx * dt_seen, py + pvy * dt_seen))
        self.tick += 1
        inp = TickInput(self.tick, now, est, self.heading, neighbours, tuple(others), reason)
        out = self.core.tick(inp)
        if a.log is not None:
            a.log.write(inp, out, a.clock_ns())
        if not out.driving:
            self.hold(out.reason)
            return
        if a.stats.stopped:
            log.info("%s: driving", a.robot_id)
        a.stats.stopped = False
        a.stats.stop_reason = ""
        self.count_guard(now, out)
        self.send(*out.wheels)

    def count_guard(self, now: float, out: TickOutput) -> None:
        a = self.a
        actions = frozenset(out.guard)
        for action in actions - self.guarding:
            # an episode's first step, at most one line per rule per GUARD_LOG_S
            if now - self.guard_logged.get(action, -math.inf) >= GUARD_LOG_S:
                self.guard_logged[action] = now
                log.warning(
                    "%s: %s guard acting (nearest robot %.2f m; %d steps so far)",
                    a.robot_id, action,
                    math.inf if out.nearest_m is None else out.nearest_m,
                    a.stats.actions.get(action, 0),
                )
        self.guarding = actions
        for action in actions:
            a.stats.actions[action] = a.stats.actions.get(action, 0) + 1

    def fleet_reason(self, now: float, seen: dict[str, _Seen]) -> str:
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
        a = self.a
        if not a.safety.start_together:
            return self._arm()
        sync = a._clock_sync
        for j in a.links:
            got = seen.get(j)
            offset = None if sync is None else sync.offset_ns(j)
            if got is not None and got.state.go_ns > 0 and offset is not None:
                go = (got.state.go_ns - offset - a._wall_minus_mono_ns) / 1e9
                if self.go_mono is None or go < self.go_mono:
                    self.go_mono = go
        if self.go_mono is None:
            for rid in a.cfg.robot_ids:
                if rid == a.robot_id:
                    continue
                got = seen.get(rid)
                stale = got is None or now - got.rx_mono > a.safety.neighbour_stale_s
                if stale or got is None or not got.state.ready:
                    return f"{WAITING_FOR_FLEET}:{rid}"
            self.go_mono = now + self.start_delay_s
            log.info("%s: the fleet is ready; starting in %.2f s", a.robot_id, self.start_delay_s)
        if now < self.go_mono:
            return STARTING
        return self._arm()

    def go_wall_ns(self) -> int:
        assert self.go_mono is not None
        return round(self.go_mono * 1e9) + self.a._wall_minus_mono_ns

    def _arm(self) -> str:
        self.armed = True
        log.info("%s: moving", self.a.robot_id)
        return ""

    def hold(self, reason: str) -> None:
        a = self.a
        if not a.stats.stopped:
            a.stats.safety_stops += 1
            key = reason.split(":", 1)[0]
            a.stats.reasons[key] = a.stats.reasons.get(key, 0) + 1
            log.warning("%s: holding: %s", a.robot_id, reason)
        a.stats.stopped = True
        a.stats.stop_reason = reason
        self.send(0.0, 0.0, 0.0)

    def send(self, w0: float, w1: float, w2: float) -> None:
        try:
            self.motor.set_wheel_speeds(w0, w1, w2)
            self.motor_lost = False
        except DeviceError as exc:
            if not self.motor_lost:
                log.warning("%s: motor link lost: %s", self.a.robot_id, exc)
            self.motor_lost = True
            self.a.stats.motor_errors += 1

    def publish_diag(self, now: float) -> None:
        self.diag_seq += 1
        enc, reading = self.last_enc, self.last_reading
        extra = {
            "heading_rad": round(self.heading, 5),
            "sent": {"states": self.a.stats.published, "poses": self.a.stats.poses},
            "scheduling": {"policy": self.a.scheduling[0], "priority": self.a.scheduling[1]},
            "uwb": {
                "fixes": self.a.stats.uwb_fixes,
                "rejected": self.a.stats.uwb_rejected,
                "errors": dict(self.poller.errors),  # failed polls by kind
                "age_ms": None if reading is None else round((now - reading.t_ns / 1e9) * 1e3, 2),
            },
            "motor": {
                "reconnects": self.motor.reconnects,
                "errors": self.a.stats.motor_errors,
                "age_ms": None if enc is None else round((now - enc.host_ns / 1e9) * 1e3, 2),
            },
        }
        try:
            self.bus.publish_diag(encode_diag(self.a.diag(now, self.diag_seq, extra)))
        except zenoh.ZError as exc:
            log.warning("%s: diag not published: %s", self.a.robot_id, exc)

