"""``fleet emulate`` and ``fleet agent``: the long-running processes of a fleet, the
hardware emulator (:mod:`sim_hw.emulator`, the one place ``fleet`` imports ``sim_hw``)
and a robot's agent (:mod:`fleet.runtime.agent`), or several robots' agents in one
process (``--robot r1,r2,r3,r4``, :func:`fleet.runtime.together.run_together`), for a
computer that emulates more robots than it has cores for a process each.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet.cli.common import (
    EXIT_OK,
    add_zenoh_flags,
    console,
    load,
    non_negative,
    non_negative_int,
    positive,
    stop_on_signals,
    zenoh_from_args,
)
from fleet.errors import ConfigError, FleetError

if TYPE_CHECKING:
    import zenoh
    from rich.console import Console

    from fleet.config import FleetConfig, Robot
    from sim_hw.emulator import FleetEmulator

__all__ = ["add_parsers", "cmd_agent", "cmd_emulate"]

# sim_hw.world.WorldConfig's motor_time_constant_s, repeated so that building the parser
# imports no sim_hw (tests/ops/test_identify.py checks that they agree)
MOTOR_LAG_S = 0.05


def add_parsers(sub: Any) -> None:
    """Register ``emulate`` and ``agent`` on ``sub``, the ``fleet`` parser's subparsers."""
    _add_emulate(sub)
    _add_agent(sub)


def _add_emulate(sub: Any) -> None:
    em = sub.add_parser(
        "emulate",
        help="the hardware emulator alone: emulated motor boards and UWB tags on ptys",
        description="Run one emulated world with a motor board and a UWB tag behind a "
        'pseudo-terminal for every robot whose motor or uwb is "sim", print each '
        "robot's device paths and keep serving until Ctrl-C (SIGINT) or SIGTERM, or for "
        "--duration seconds. Robots start at their configured start, all shifted together "
        "if needed to fit the room. Stopping is the normal end: exit 0 after a signal "
        'too, with every pty and device path removed. Exit 2 when no device is "sim".',
    )
    em.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml (see examples/)")
    em.add_argument(
        "--devices-json",
        metavar="FILE",
        help='write {"<id>": {"motor": PATH, "uwb": PATH}, ...} here (atomically) once the '
        "devices exist",
    )
    em.add_argument(
        "--truth",
        metavar="FILE",
        help="write the robots' true poses and velocities here, 20 lines a second "
        "(JSON lines: t_ns, world_s, robots {id: [x, y, theta, vx, vy]})",
    )
    em.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="noise seed, >= 0 (default 0)",
    )
    em.add_argument(
        "--speed",
        type=positive(float),
        default=1.0,
        metavar="S",
        help="world time per wall-clock second (default 1); board timers stay real time",
    )
    em.add_argument(
        "--duration",
        type=positive(float),
        metavar="SECONDS",
        help="stop after this many wall-clock seconds (default: run until Ctrl-C)",
    )
    em.add_argument(
        "--motor-lag",
        type=non_negative,
        default=MOTOR_LAG_S,
        metavar="SECONDS",
        help=f"the emulated motors' first-order time constant: each wheel follows its "
        f"setpoint with this lag (default {MOTOR_LAG_S:g}, [plant] actuator_tau_s's "
        "default; 0 = no lag; fleet identify measures it)",
    )
    em.add_argument(
        "--control-file",
        metavar="FILE",
        help="serve the devices' fault hooks (unplug, freeze, garbage...) on a loopback "
        'port and write {"emulator_control": "127.0.0.1:PORT"} here (atomically, before '
        "--devices-json; removed at exit), for python -m sim_hw.emulator_control",
    )
    em.add_argument(
        "--serving",
        choices=("loop", "grid", "threads"),  # sim_hw.emulator.SERVING_MODES, not imported here
        default="loop",
        help="loop (default): one thread serves every device and steps the world; "
        "grid: that thread serves the devices only at the world's 1 kHz steps, as board "
        "firmware would (replies wait up to 1 ms; an agent's write no longer wakes it); "
        "threads: a thread per device and one for the world (the same bytes, more CPU)",
    )
    em.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the serving thread(s) SCHED_FIFO at priority N (1-99; needs root, "
        "CAP_SYS_NICE or an rtprio limit), for an emulator that keeps time beside busy "
        "agents: below theirs (docs/scaling.md: 5 under agents at 10); default 0, normal "
        "scheduling",
    )
    em.set_defaults(func=cmd_emulate)


def _add_agent(sub: Any) -> None:
    ag = sub.add_parser(
        "agent",
        help="the agent of a robot (or several in one process): estimator, consensus "
        "controller, motor board, Zenoh",
        description="Run robot ID's agent: read its motor board's encoders and its UWB "
        "tag, publish its State, run the consensus controller on its in-neighbours' "
        "States and drive the wheels, until Ctrl-C (SIGINT) or SIGTERM, or for "
        "--duration seconds. Ctrl-C and SIGTERM engage the board's e-stop; the end of "
        "--duration only zeroes the wheels; both exit 0. The robot is held still while "
        "a neighbour's data, its clock offset, the UWB fix or the motor link is missing "
        "or stale, and its velocity is capped near the walls ([safety] room) and near "
        "other robots ([safety] min_separation). --robot r1,r2,r3,r4 runs several "
        "robots' agents in this process, each with its own devices and Zenoh session, "
        "their loops on one thread, each in its own slot of the period (for a computer "
        "that emulates many robots, docs/scaling.md); a per-robot flag then takes ID=VALUE "
        "(--motor r1=DEV, -l r1=ENDPOINT), a flag without ID= applies to every robot, "
        "and a signal stops them all, every e-stop engaged.",
    )
    ag.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml (see examples/)")
    ag.add_argument(
        "--robot",
        required=True,
        metavar="ID[,ID...]",
        help="this robot's id; several, comma-separated, run in this one process",
    )
    ag.add_argument(
        "--motor",
        action="append",
        default=[],
        metavar="[ID=]DEV",
        help="motor board device or pyserial URL (several robots: ID=DEV, repeated)",
    )
    ag.add_argument(
        "--uwb",
        action="append",
        default=[],
        metavar="[ID=]DEV",
        help="UWB tag device or pyserial URL (several robots: ID=DEV, repeated)",
    )
    ag.add_argument(
        "--devices-json",
        metavar="FILE",
        help="every robot's devices as fleet emulate --devices-json writes them "
        '({"<id>": {"motor": PATH, "uwb": PATH}, ...}); --motor and --uwb override it',
    )
    add_zenoh_flags(ag)
    ag.add_argument(
        "--release-estop",
        action="store_true",
        help="release the board's e-stop if it is engaged at start (it stays engaged after "
        "Ctrl-C or a crash, so that only an operator lets the robot move again)",
    )
    ag.add_argument(
        "--clock-offset-ms",
        action="append",
        default=[],
        metavar="[ID=]MS",
        help="add MS to this agent's wall clock, as on a robot without NTP (for tests of "
        "the clock-offset estimation on one host)",
    )
    ag.add_argument(
        "--duration",
        type=positive(float),
        metavar="SECONDS",
        help="stop after this many wall-clock seconds (default: run until Ctrl-C)",
    )
    ag.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="[ID=]FILE",
        help="write every control tick's inputs and outputs into this MCAP file, for "
        "fleet replay --check (a write error is logged; the robot goes on); several "
        "robots: ID=FILE, repeated",
    )
    ag.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the control loop's thread SCHED_FIFO at priority N (1-99; needs root, "
        "CAP_SYS_NICE or an rtprio limit): it then wakes on time on a busy computer "
        "(docs/scaling.md); with several robots their one loop thread; default 0, "
        "normal scheduling",
    )
    ag.add_argument(
        "--device-wait",
        type=positive(float),
        default=5.0,  # fleet.runtime.devices.DEVICE_WAIT_S, not imported here
        metavar="SECONDS",
        help="at the start, wait up to this long for a motor board or UWB tag that does not "
        "answer at once, with growing timeouts (default 5; a busy computer's emulator can "
        "answer seconds late); a board still silent then is an error (its e-stop still "
        "sent), a silent tag holds the robot until it answers",
    )
    ag.add_argument(
        "--shared-session",
        action="store_true",
        help="several robots: one Zenoh session for all of them (listening on every "
        "robot's -l, connected to every -e that is not one of them), so that their "
        "messages to each other stay inside the process and cost about a third less CPU "
        "(docs/scaling.md); not through netem proxies (those messages would skip the "
        "links' delays), and not with [zenoh] security (one session, one identity)",
    )
    ag.add_argument(
        "--rt-all-threads",
        action="store_true",
        help="with --rt-priority N: once every agent is open, every thread of this process "
        "(Zenoh's, the serial readers') SCHED_FIFO at N too, so that no thread holding the "
        "interpreter lock the loop needs waits behind other processes (as the jitter bench "
        "runs 32 robots on 2 cores; it starves normal processes such as netem proxies: "
        "docs/scaling.md)",
    )
    ag.add_argument(
        "--switch-interval",
        type=positive(float),
        default=None,
        metavar="SECONDS",
        help="how long a thread of this process may hold the interpreter lock while "
        "another waits for it (Python's sys.setswitchinterval; its default is 0.005): a "
        "woken control loop waits at most about this long for Zenoh's or a serial "
        "reader's thread (0.0005 for a host of 32 emulated robots: docs/scaling.md)",
    )
    ag.set_defaults(func=cmd_agent)


class _StopSignal(BaseException):
    """SIGINT or SIGTERM asked a long-running command to stop (its normal end).

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way
    swallows it.
    """


class _FirstSignalStops:
    """A SIGINT/SIGTERM handler: the first signal raises _StopSignal out of whatever runs
    (start, the wait); later ones, and any once ``stopping`` is set (the cleanup began),
    are ignored so that nothing interrupts the cleanup."""

    def __init__(self) -> None:
        self.stopping = False

    def __call__(self, signum: int, frame: object) -> None:
        if not self.stopping:
            self.stopping = True
            raise _StopSignal(signum)


def cmd_emulate(args: argparse.Namespace) -> int:
    from fleet.runtime.realtime import check_priority

    check_priority(args.rt_priority)  # a bad number fails before the config is read
    cfg = load(args)
    emu, robots = _build_emulator(cfg, args)
    on_signal = _FirstSignalStops()
    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        _serve(emu, robots, args, on_signal)
    except _StopSignal:
        # The signal landed outside _serve's try (while the handlers were being set, or
        # as its finally began): stop() is idempotent and safe on an emulator never started.
        emu.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return EXIT_OK


def _build_emulator(
    cfg: FleetConfig, args: argparse.Namespace
) -> tuple[FleetEmulator, list[Robot]]:
    """The emulator of every robot with a "sim" device, at its start (shifted into the
    room if need be), and those robots; not started yet."""
    from fleet.config import SIM_DEVICE

    # DESIGN.md: fleet imports sim_hw only where the CLI launches the emulator.
    from sim_hw.emulator import EmulatedRobot, FleetEmulator, shift_into_room
    from sim_hw.world import WorldConfig

    source = str(args.config)
    robots = [r for r in cfg.robots if SIM_DEVICE in (r.motor, r.uwb)]
    if not robots:
        raise ConfigError(
            source,
            "robots",
            f'no robot has motor = "{SIM_DEVICE}" or uwb = "{SIM_DEVICE}"; nothing to emulate',
        )
    # The emulated room: the world's default (4 m x 5 m), grown to hold the fleet's own
    # room (the geofence, or the anchors' footprint) when that reaches farther.
    (_, _), (x1, y1) = cfg.room
    default = WorldConfig()
    world_config = WorldConfig(
        anchors=tuple(a.pos for a in cfg.uwb.anchors), motor_time_constant_s=args.motor_lag,
        room_width_m=max(default.room_width_m, x1),
        room_length_m=max(default.room_length_m, y1),
    )
    try:
        starts, shift = shift_into_room([r.start for r in robots], world_config)
    except ValueError as exc:
        raise ConfigError(source, "robots", f"start: {exc}") from None
    if shift != (0.0, 0.0):
        # A plain print: a note is one line, and rich would wrap it at the terminal width.
        print(
            f"fleet emulate: starts shifted by ({shift[0]:+.3f}, {shift[1]:+.3f}) m so every "
            f"robot fits the {world_config.room_width_m:g} m x "
            f"{world_config.room_length_m:g} m room",
            file=sys.stderr,
        )
    emu = FleetEmulator(
        [
            EmulatedRobot(r.id, xy, motor=r.motor == SIM_DEVICE, uwb=r.uwb == SIM_DEVICE)
            for r, xy in zip(robots, starts, strict=True)
        ],
        [(a.id, a.pos) for a in cfg.uwb.anchors],
        world_config=world_config,
        seed=args.seed,
        speed=args.speed,
        serving=args.serving,
    )
    return emu, robots


def _serve(
    emu: FleetEmulator,
    robots: list[Robot],
    args: argparse.Namespace,
    on_signal: _FirstSignalStops,
) -> None:
    """Start the emulator and the --truth log and --control-file server, publish the
    devices, serve until --duration or a signal (_StopSignal), then stop it all."""
    import contextlib

    from fleet.runtime.realtime import make_thread_normal, make_thread_realtime
    from sim_hw.emulator_control import EmulatorControlServer, write_control_file
    from sim_hw.truth_log import TruthLog

    truth: TruthLog | None = None
    control: EmulatorControlServer | None = None
    try:
        # The serving threads (one, or a thread per device and the world's) inherit the
        # priority from this thread as emu.start() makes them; this thread and what it
        # starts later (truth log, control server) are normal again. A refusal comes
        # first, before any pty exists.
        make_thread_realtime(args.rt_priority, inherit=True, who="fleet emulate")
        try:
            emu.start()
        finally:
            if args.rt_priority:
                make_thread_normal()
        if args.truth:
            try:
                truth = TruthLog(emu.world, [r.id for r in robots], args.truth).start()
            except OSError as exc:
                raise FleetError(
                    f"--truth {args.truth}: cannot write: {exc.strerror or exc}"
                ) from None
        if args.control_file:
            # Before the devices file: whoever waits for that one finds this too.
            control = EmulatorControlServer(emu).start()
            try:
                write_control_file(args.control_file, control.address)
            except OSError as exc:
                raise FleetError(
                    f"--control-file {args.control_file}: cannot write: "
                    f"{exc.strerror or exc}"
                ) from None
        devices = emu.devices()
        # The table first: a script that waits for the JSON may signal at once, and
        # the paths must have been shown by then.
        _render_devices(emu, robots, console(), args.rt_priority)
        if args.devices_json:
            _write_json_atomic(Path(args.devices_json), devices)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while True:
            if not emu.running:
                raise FleetError("the emulated world stopped unexpectedly (see the log)")
            left = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
            if left <= 0.0:
                break
            # Nothing to synchronise with: the devices serve on their own threads and
            # a signal interrupts this sleep; waking each second notices a dead world.
            time.sleep(left)
    finally:
        on_signal.stopping = True
        if control is not None:
            control.stop()
            # A dead port in a run's files would only mislead the next tool.
            with contextlib.suppress(OSError):
                os.unlink(args.control_file)
        if truth is not None:
            truth.stop()
        emu.stop()


def _render_devices(
    emu: FleetEmulator, robots: Sequence[Robot], out: Console, rt_priority: int = 0
) -> None:
    from rich.table import Table

    from fleet.config import SIM_DEVICE

    ptys = emu.pty_paths()
    t = Table(title=f"Emulated devices ({emu.device_dir})")
    for col in ("robot", "device", "path", "pty"):
        t.add_column(col, overflow="fold")
    for robot_id, entry in emu.devices().items():
        for kind, path in entry.items():
            t.add_row(robot_id, kind, Path(path).name, ptys[robot_id].get(kind, "—"))
    out.print(t)
    real = [
        f"{r.id} {kind} {dev}"
        for r in robots
        for kind, dev in (("motor", r.motor), ("uwb", r.uwb))
        if dev != SIM_DEVICE
    ]
    if real:
        out.print("not emulated: " + ", ".join(real), highlight=False)
    if rt_priority:
        out.print(f"serving SCHED_FIFO {rt_priority} ({emu.serving})", highlight=False)
    out.print("Ctrl-C to stop")
    out.file.flush()


def _write_json_atomic(path: Path, obj: dict[str, Any]) -> None:
    from fleet.ops.launch import write_json_atomic

    try:
        write_json_atomic(path, obj)
    except OSError as exc:
        raise FleetError(f"--devices-json {path}: cannot write: {exc.strerror or exc}") from None


def cmd_agent(args: argparse.Namespace) -> int:
    import logging

    import zenoh

    from firmware_iface.errors import FirmwareError
    from fleet.runtime.agent import Agent

    cfg = load(args)
    ids = _robot_ids(args.robot, cfg, str(args.config))
    several = len(ids) > 1
    # The agent's log is its record of every hold, guard action and e-stop. Several
    # agents share it: each line then names its robot (fleet.runtime.together.RobotTag).
    handler = logging.StreamHandler(sys.stderr)
    if several:
        from fleet.runtime.together import RobotTag

        handler.addFilter(RobotTag())
        handler.setFormatter(
            logging.Formatter("%(asctime)s %(levelname)s [%(robot)s] %(message)s")
        )
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=[handler])
    if args.rt_all_threads and not args.rt_priority:
        raise FleetError("--rt-all-threads: give the priority too, --rt-priority N")
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
        logging.getLogger("fleet.agent").info(
            "interpreter switch interval %g s", sys.getswitchinterval())
    plan = _agent_plan(args, ids, cfg)
    shared = _shared_session_config(cfg, plan) if args.shared_session else None
    agents = [
        Agent(
            cfg,
            rid,
            motor_url=p.motor,
            uwb_url=p.uwb,
            zenoh=None if shared is not None else zenoh_from_args(p.zenoh_args, cfg),
            session=shared,
            clock_offset_ns=round(p.clock_offset_ms * 1e6),
            release_estop=args.release_estop,
            log_path=p.log,
            rt_priority=args.rt_priority,
            device_wait_s=args.device_wait,
        )
        for rid, p in plan.items()
    ]

    with stop_on_signals() as stop:  # seen by the loop within one period
        try:
            if several or args.rt_all_threads:
                from fleet.runtime.together import run_together

                run_together(
                    agents,
                    stop,
                    duration_s=args.duration,
                    rt_all_threads=args.rt_priority if args.rt_all_threads else 0,
                )
            else:
                agents[0].run(stop, duration_s=args.duration)
        except (FirmwareError, zenoh.ZError) as exc:
            raise FleetError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
        finally:
            if shared is not None:
                shared.close()  # type: ignore[no-untyped-call]
    for agent in agents:
        st = agent.stats
        print(
            f"fleet agent {agent.robot_id}: stopped after {st.loops} loops, {st.overruns} "
            f"overruns, {st.safety_stops} safety stops, {st.published} states published"
            + (", e-stop engaged" if st.estop_engaged else "")
            + (", e-stop sent but NOT confirmed by the board" if st.estop_unconfirmed else ""),
            file=sys.stderr,
        )
    return EXIT_OK


class _AgentPlan:
    """One robot's share of ``fleet agent``'s flags: its devices, Zenoh flags (a copy of
    the parsed flags with only its own ``-l``/``-e`` and ``robot`` set to it, for
    :func:`fleet.cli.common.zenoh_from_args`), tick log and clock offset."""

    def __init__(
        self,
        motor: str | None,
        uwb: str | None,
        zenoh_args: argparse.Namespace,
        log: str | None,
        clock_offset_ms: float,
    ) -> None:
        self.motor = motor
        self.uwb = uwb
        self.zenoh_args = zenoh_args
        self.log = log
        self.clock_offset_ms = clock_offset_ms


def _robot_ids(text: str, cfg: FleetConfig, source: str) -> list[str]:
    """``--robot``'s ids, in order: each a robot of the config, none twice."""
    ids = [part.strip() for part in text.split(",")]
    if any(not rid for rid in ids):
        raise FleetError(f"--robot {text}: give robot ids separated by commas, e.g. r1,r2")
    for rid in ids:
        if rid not in cfg.robot_ids:
            raise ConfigError(
                source, "robots", f"no robot {rid!r}; the robots are {', '.join(cfg.robot_ids)}"
            )
    twice = sorted({rid for rid in ids if ids.count(rid) > 1})
    if twice:
        raise FleetError(f"--robot {text}: {', '.join(twice)} given twice; give each robot once")
    return ids


def _per_robot(
    flag: str,
    values: Sequence[str],
    ids: Sequence[str],
    robots: Sequence[str],
    *,
    shared: bool = False,
) -> tuple[dict[str, list[str]], list[str]]:
    """Split a repeatable flag's ``values`` into ``ID=VALUE`` ones (per robot; ``ID`` a
    robot of the config, ``robots``) and plain ones. A plain value is its robot's with
    one robot; with several it applies to every robot when ``shared``, else it is
    refused (one device or file cannot serve two)."""
    mine: dict[str, list[str]] = {rid: [] for rid in ids}
    common: list[str] = []
    for value in values:
        head, eq, rest = value.partition("=")
        if eq and head in mine:
            mine[head].append(rest)
        elif eq and head in robots:
            raise FleetError(
                f"{flag} {value}: {head} is not one of --robot {','.join(ids)}; "
                f"give {flag} ID=VALUE for one of those"
            )
        elif len(ids) == 1:
            mine[ids[0]].append(value)
        elif shared:
            common.append(value)
        else:
            raise FleetError(
                f"{flag} {value}: with several robots give each its own, "
                f"{flag} {ids[0]}=VALUE (repeated)"
            )
    return mine, common


def _last(values: list[str]) -> str | None:
    """A single-valued flag given more than once: the last one counts, as argparse's own
    flags do (LocalFleet.restart appends a new --log to an agent's command line)."""
    return values[-1] if values else None


def _agent_plan(
    args: argparse.Namespace, ids: Sequence[str], cfg: FleetConfig
) -> dict[str, _AgentPlan]:
    """Each robot's :class:`_AgentPlan` from ``fleet agent``'s flags; a bad flag is one
    line naming it (before any device or session is opened)."""
    devices = _read_devices(args.devices_json) if args.devices_json else {}
    known = cfg.robot_ids
    motors, _ = _per_robot("--motor", args.motor, ids, known)
    uwbs, _ = _per_robot("--uwb", args.uwb, ids, known)
    logs, _ = _per_robot("--log", args.log, ids, known)
    offsets, offset_all = _per_robot(
        "--clock-offset-ms", args.clock_offset_ms, ids, known, shared=True
    )
    listens, listen_all = _per_robot("--listen", args.listen, ids, known, shared=True)
    connects, connect_all = _per_robot("--connect", args.connect, ids, known, shared=True)
    if len(ids) > 1:
        for endpoint in listen_all:
            # Several sessions of this process cannot all listen on one port.
            if not endpoint.split("#", 1)[0].endswith(":0"):
                raise FleetError(
                    f"--listen {endpoint}: several robots cannot listen on one endpoint; "
                    f"give each its own, -l {ids[0]}={endpoint}"
                )
    plan: dict[str, _AgentPlan] = {}
    for rid in ids:
        text = _last(offsets[rid]) or _last(offset_all) or "0"
        try:
            offset_ms = float(text)
        except ValueError:
            offset_ms = math.nan
        if not math.isfinite(offset_ms):
            raise FleetError(f"--clock-offset-ms {text}: give a finite number")
        zargs = argparse.Namespace(**vars(args))
        zargs.robot = rid  # the identity of [zenoh] security is the robot's
        zargs.listen = [*listen_all, *listens[rid]]
        zargs.connect = [*connect_all, *connects[rid]]
        entry = devices.get(rid, {})
        plan[rid] = _AgentPlan(
            motor=_last(motors[rid]) or entry.get("motor"),
            uwb=_last(uwbs[rid]) or entry.get("uwb"),
            zenoh_args=zargs,
            log=_last(logs[rid]),
            clock_offset_ms=offset_ms,
        )
    return plan


def _shared_session_config(cfg: FleetConfig, plan: dict[str, _AgentPlan]) -> zenoh.Session:
    """``--shared-session``: one session for every robot of ``plan``, opened here
    (before any device): it listens on every robot's endpoints and connects to every
    endpoint none of them listens on."""
    import zenoh

    if cfg.zenoh.security != "none":
        raise FleetError(
            f"--shared-session: [zenoh] security is {cfg.zenoh.security!r}, which gives "
            "each robot its own identity; leave --shared-session out"
        )
    listen: list[str] = []
    for p in plan.values():
        listen += [e for e in p.zenoh_args.listen if e not in listen]
    connect: list[str] = []
    for p in plan.values():
        connect += [e for e in p.zenoh_args.connect if e not in listen and e not in connect]
    zargs = argparse.Namespace(**vars(next(iter(plan.values())).zenoh_args))
    zargs.listen, zargs.connect = listen, connect
    try:
        return zenoh.open(zenoh_from_args(zargs, cfg))
    except zenoh.ZError as exc:
        raise FleetError(f"--shared-session: {str(exc).splitlines()[0]}") from None


def _read_devices(path: str) -> dict[str, dict[str, str]]:
    """``--devices-json``: fleet emulate's ``{"<id>": {"motor": PATH, "uwb": PATH}}``."""
    import json

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(data, dict) or not all(
            isinstance(v, dict) and all(isinstance(x, str) for x in v.values())
            for v in data.values()
        ):
            raise TypeError
    except FileNotFoundError:
        raise FleetError(
            f"--devices-json {path}: no such file (fleet emulate --devices-json FILE "
            "writes it once the devices exist)"
        ) from None
    except (OSError, ValueError, TypeError):
        raise FleetError(
            f'--devices-json {path}: not a devices file ({{"r1": {{"motor": PATH, '
            '"uwb": PATH}}, ...}}, as fleet emulate --devices-json writes)'
        ) from None
    return data
