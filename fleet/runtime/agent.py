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

The robot's part of the config is worked out once (:class:`~fleet.control.robot_view.
RobotView`). The loop (:mod:`fleet.runtime.loop`) senses and decides whether the robot
may move (:mod:`fleet.control.holds`); from the controller on, a tick is
:class:`~fleet.control.control_step.ControlCore`'s pure function of its inputs.
``log_path`` logs both sides of every tick, so a run can be re-checked offline. The
other robots' States and liveliness are :mod:`fleet.runtime.peers`; the loop's and links'
timing, :mod:`fleet.runtime.timing`; the board's start-up and the e-stop on exit,
:mod:`fleet.runtime.devices`; several agents on one thread, :mod:`fleet.runtime.together`.

Clocks. Each State, ping and diag is stamped with the sender's *fleet clock*: its wall
clock read once at start, then moved on by ``time.monotonic()``
(:mod:`fleet.runtime.fleet_clock`), so a step of the wall clock while the agent runs
(NTP, an operator) moves no stamp and the States and the pings that place them stay on
one timeline. :class:`~fleet.net.clock_sync.
ClockSync` pings every in-neighbour (NTP-style, ``Bus.ping``) and keeps the offset of the
minimum-delay exchange, restarting at once when an exchange shows the offset stepped (a
neighbour restarted on another clock); a neighbour's stamp minus that offset is on our
fleet clock, hence on our monotonic clock, the controller's time base. A neighbour whose
offset is not known yet, or whose stamps are more than
:data:`~fleet.control.holds.FUTURE_TOL_S` in our future,
is not used (the robot holds with reason ``clock_sync``). A neighbour whose liveliness
token goes (its agent stopped or crashed) holds the robot at once (``neighbour_gone``),
and its seq and offset are forgotten for its next run. ``clock_offset_ns`` shifts this
agent's wall clock: a robot without NTP, for tests on one host.

Heading. UWB gives no heading, so the robot must be placed at heading 0 (x of its body
along the room's x) and the agent holds it there: the heading is integrated from the
wheel encoders and ``omega = -K_HEADING * heading`` (capped) is commanded with every
velocity, which also turns the encoder velocities into the world frame.

Safety, on by default, from ``[safety]``: the controller's speed and acceleration limits;
the velocity guard of :mod:`fleet.control.safety` (room geofence, minimum separation from
every robot whose State arrived within the stale limit); and a *hold* (wheels at zero,
kept being sent so the board's watchdog of :data:`~fleet.runtime.devices.WATCHDOG_MS`
stays fed, controller re-seeded on resume) while any of these holds, checked in the
order of :mod:`fleet.control.holds`: the motor link is lost, the board's e-stop is
engaged or its encoder reports are older than ``motor_stale_s``, there is no position
yet, the last UWB reading is older than ``uwb_stale_s``, a neighbour's clock offset is
unknown, a neighbour's liveliness token has gone, a neighbour's State is older than
``neighbour_stale_s`` (or too far in the future); and, until the robot has first moved,
some robot of the fleet has not reported itself ready, or the start the fleet agreed on
has not come (``start_together``: each State carries ``ready``, true when none of the
conditions before holds the sender, and ``go_ns``, the start it proposes; see
:meth:`fleet.runtime.loop.ControlLoop.fleet_reason`). The robot resumes by itself when
the cause is gone, except for the e-stop, which only an operator releases
(``release_estop``). Every hold and guard action is logged and counted
(:class:`~fleet.runtime.stats.AgentStats`, and the diag message).

Start-up waits up to ``device_wait_s`` for a board or tag that answers late, saying so
once a second (:mod:`fleet.runtime.devices`); until the robot first drives, its log says
once a second what it waits for, and its diag how long it held by reason
(:mod:`fleet.runtime.waiting`).

Exit: on the stop event (Ctrl-C, SIGTERM) and on any unhandled error the board's e-stop
is engaged, its frame sent again until the board acknowledges it or
:data:`~fleet.runtime.devices.ESTOP_WAIT_S` has passed (``stats.estop_engaged`` or
``estop_unconfirmed``); at the end of ``duration_s`` the wheels are only zeroed. A loop
that hangs is stopped by the board's watchdog.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from firmware_iface.motor import MotorBoard
from firmware_iface.motor_messages import Info
from firmware_iface.uwb import UwbPoller, UwbTag
from fleet.config import SIM_DEVICE, FleetConfig
from fleet.control.robot_view import RobotView
from fleet.errors import FleetError
from fleet.net.bus import Bus, StatePoll
from fleet.net.clock_sync import ClockSync
from fleet.net.diag import percentiles_ms
from fleet.net.survey import SurveyResponder
from fleet.recording.agent_log import AgentLog, agent_metadata
from fleet.runtime import gc_pauses
from fleet.runtime.arming import MarginWatch
from fleet.runtime.devices import (
    DEVICE_WAIT_S,
    check_device_wait,
    check_estop,
    close_all,
    first_contact,
    stop_motor,
    tag_contact,
)
from fleet.runtime.fleet_clock import FleetClock
from fleet.runtime.loop import ControlLoop, LoopParts
from fleet.runtime.peers import Peers
from fleet.runtime.realtime import (
    check_priority,
    make_thread_normal,
    make_thread_realtime,
    thread_policy,
)
from fleet.runtime.stats import AgentStats
from fleet.runtime.timing import TIMING_WINDOW_S, TimingRecords

__all__ = ["Agent"]

UWB_RATE_MAX_HZ = 10.0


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
    start-up (docs/scaling.md). ``device_wait_s``: how long the start-up waits for a
    motor board or tag that does not answer at once (:mod:`fleet.runtime.devices`: a
    board that never answers is an error, with the e-stop still sent; a silent tag
    holds the robot).

    What it holds for others to read: ``view``, the robot's part of the config;
    ``stats``; ``timing`` (:class:`~fleet.runtime.timing.TimingRecords`); ``peers``, the
    other robots as heard (:class:`~fleet.runtime.peers.Peers`, with the clock sync);
    ``fleet_clock``; ``margin``, the online delay-margin check.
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
        device_wait_s: float = DEVICE_WAIT_S,
    ) -> None:
        self.view = RobotView.of(cfg, robot_id)  # fail before any device
        self.device_wait_s = check_device_wait(device_wait_s)
        robot = self.view.robot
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
        self.release_estop = release_estop
        self.rt_priority = check_priority(rt_priority)
        self.states_at_tick = states_at_tick
        self.freeze_gc = freeze_gc
        self.scheduling: tuple[str, int] = ("other", 0)  # the loop thread's, once running
        self.log_path = None if log_path is None else Path(log_path)
        self.log: AgentLog | None = None  # open while running, with log_path
        self.fleet_clock = FleetClock(clock_offset_ns)
        self.stats = AgentStats()
        self.timing = TimingRecords(self.view.in_links, cfg.fleet.rate_hz)
        self.peers = Peers(robot_id, self.view.in_links, self.fleet_clock, self.timing, self.stats)
        self.margin = MarginWatch(cfg, cfg.safety.arming, robot_id, self.peers.is_alive)
        self.bus: Bus | None = None  # open while running

    def neighbour_states(self) -> int:
        """States from in-neighbours that passed the seq filter, in all."""
        return self.timing.neighbour_states()

    def reset_timing(self) -> None:
        """Start the diag's timing windows afresh (loop periods, neighbour latencies and
        ages, loop and overrun counts): a benchmark leaves its start-up out this way."""
        self.timing.clear()
        self.stats.loops = 0
        self.stats.overruns = 0

    def drops(self) -> dict[str, int]:
        """Every bad or unusable State dropped so far: the bus's decode drops (malformed,
        missing keys, wrong types, non-finite, unknown robot, key mismatch) and the seq
        filter's (old, duplicate)."""
        out = {} if self.bus is None else self.bus.drops()
        for k, n in self.peers.seq_drops().items():
            out[k] = out.get(k, 0) + n
        return out

    # -- the loop --------------------------------------------------------------------------

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Open the devices and the bus, run the loop until ``stop`` is set (or for
        ``duration_s``), then stop the robot and close everything. Errors propagate,
        after the e-stop is engaged."""
        with self.running(stop) as loop:
            loop.finished = loop.run(stop, duration_s)

    @contextlib.contextmanager
    def running(self, stop: threading.Event) -> Iterator[ControlLoop]:
        """The devices, bus and helpers open, and the loop made; on exit the robot is
        stopped (e-stop engaged unless the loop says it ``finished`` its duration) and
        everything closed. :meth:`run` runs the loop on the caller's thread;
        :func:`fleet.runtime.together.run_together` runs several agents' loops on one."""
        motor: MotorBoard | None = None
        tag: UwbTag | None = None
        poller: UwbPoller | None = None
        bus: Bus | None = None
        survey: SurveyResponder | None = None
        estop = True
        # First, before any device: a refusal fails cleanly, and every thread started
        # from here on (serial readers, Zenoh's) is a normal one (SCHED_RESET_ON_FORK).
        make_thread_realtime(self.rt_priority)
        self.scheduling = thread_policy()
        try:
            motor = MotorBoard(self.motor_url)
            info, status = first_contact(
                motor, self.view.rate_hz, self.robot_id, stop, self.device_wait_s
            )
            if self.log_path is not None:
                self.log = AgentLog(
                    self.log_path,
                    agent_metadata(
                        self.cfg, self.robot_id, info.wheel_radius_m, info.base_radius_m
                    ),
                )
            check_estop(motor, status, self.robot_id, self.release_estop)
            tag = UwbTag(self.uwb_url)
            tag_contact(tag, self.robot_id, stop, self.device_wait_s)
            poller = UwbPoller(tag, min(UWB_RATE_MAX_HZ, self.cfg.fleet.rate_hz)).start()
            bus = Bus(
                self.cfg.key_prefix,
                self.robot_id,
                self.zenoh_config,
                clock=self.fleet_clock.ns,
                session=self.session,
            )
            bus.open()
            self.bus = bus
            polls = self._subscribe(bus)
            self.peers.clock_sync = ClockSync(bus.ping, self.view.in_links).start()
            survey = SurveyResponder(
                bus,
                tuple(self.view.in_links),
                control_rate_hz=self.cfg.fleet.rate_hz,
                processing=self.timing.processing_ms,
                ages=self.timing.last_ages,
            ).start()
            if self.margin.mode != "off":
                # every agent keeps the fleet's ages (to take over the verdict at once);
                # only the elected one computes it (fleet.runtime.arming)
                bus.subscribe_diag(self.margin.on_diag)
                bus.subscribe_verdicts(self.margin.on_verdict)
                self.margin.start(bus.publish_verdict)
            loop = ControlLoop(self._loop_parts(motor, info, poller, bus, polls))
            gc_pauses.watch()
            if self.freeze_gc:
                gc_pauses.freeze()
            yield loop
            estop = not loop.finished
        finally:
            # Every helper told to stop first, so their waits (a ping's timeout, a survey's
            # window) run together, and the wheels and the log do not wait for them.
            helpers = [h for h in (self.peers.clock_sync, survey, self.margin) if h is not None]
            for helper in helpers:
                helper.stop(wait=False)
            if motor is not None:
                confirmed = stop_motor(motor, estop, self.robot_id)
                self.stats.estop_engaged = confirmed
                self.stats.estop_unconfirmed = estop and not confirmed
            self.stats.stopped = True
            close_all(
                self.robot_id,
                ("log", self.log.close if self.log is not None else None),
                *((type(h).__name__, h.stop) for h in helpers),
                ("uwb poller", poller.stop if poller is not None else None),
                ("uwb tag", tag.close if tag is not None else None),
                ("bus", bus.close if bus is not None else None),
                ("motor board", motor.close if motor is not None else None),
            )
            if self.rt_priority:
                make_thread_normal()  # the caller's thread goes on as it came

    def _subscribe(self, bus: Bus) -> tuple[StatePoll, ...]:
        """The other robots' States, poses and liveliness subscribed on ``bus``; the
        rings the loop drains once a tick."""
        peers = self.peers
        ids = frozenset(self.cfg.robot_ids)
        polls: list[StatePoll] = []
        if self.states_at_tick:
            polls.append(bus.poll_states(
                peers.on_state, ids, capacity=8, kind="state", senders=self.view.in_links
            ))
        else:
            bus.subscribe_states(peers.on_state, ids, senders=self.view.in_links)
        # everyone's poses: drained by the loop once a tick (Bus.poll_states), 4 ticks'
        # worth of room for every robot
        polls.append(
            bus.poll_states(peers.on_pose, ids, capacity=max(64, 4 * len(ids)), kind="pose")
        )
        bus.subscribe_alive(peers.on_alive)
        return tuple(polls)

    def _loop_parts(
        self,
        motor: MotorBoard,
        board: Info,
        poller: UwbPoller,
        bus: Bus,
        polls: tuple[StatePoll, ...],
    ) -> LoopParts:
        return LoopParts(
            cfg=self.cfg,
            view=self.view,
            motor=motor,
            board=board,
            poller=poller,
            bus=bus,
            polls=polls,
            peers=self.peers,
            fleet_clock=self.fleet_clock,
            timing=self.timing,
            stats=self.stats,
            margin=self.margin,
            log=self.log,
            diag=self.diag,
            scheduling=self.scheduling,
        )

    # -- diagnostics -----------------------------------------------------------------------

    def diag(self, now: float, seq: int, extra: dict[str, Any]) -> dict[str, Any]:
        """The diag map of DESIGN.md / :mod:`fleet.net.diag` (called by the loop)."""
        periods = self.timing.periods()
        st = self.stats
        processing = self.timing.processing_ms()
        neighbours = self.timing.links_diag(self.peers.clock_estimate, processing["p99"])
        return {
            "id": self.robot_id,
            "t_ns": self.fleet_clock.ns(),
            "seq": seq,
            "rate_hz": self.cfg.fleet.rate_hz,
            "window_s": TIMING_WINDOW_S,
            "loop": {
                "loops": st.loops,
                "overruns": st.overruns,
                "period_ms": percentiles_ms(periods, mean=True),
                "jitter_ms": percentiles_ms(np.abs(periods - self.view.period_s)),
                "gc": gc_pauses.summary(TIMING_WINDOW_S),
            },
            "neighbours": neighbours,
            "processing_ms": processing,
            "margin": self.margin.diag(),
            "drops": self.drops(),
            "liveliness_lost": dict(self.peers.liveliness_lost),
            "safety": {
                "driving": not st.stopped,
                "reason": st.stop_reason,
                "why": st.stop_why,
                "for_s": round(now - st.hold_since, 2) if st.stopped else None,
                "drove": st.drove_after_s is not None,
                "drove_after_s": None if st.drove_after_s is None else round(st.drove_after_s, 2),
                "held_s": {k: round(v, 2) for k, v in st.held_s.items()},
                "stops": st.safety_stops,
                "reasons": dict(st.reasons),
                "actions": dict(st.actions),
            },
            **extra,
        }
