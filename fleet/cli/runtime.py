"""``fleet emulate`` and ``fleet agent``: the long-running processes of a fleet, the
hardware emulator (:mod:`sim_hw.emulator`, the one place ``fleet`` imports ``sim_hw``)
and one robot's agent (:mod:`fleet.runtime.agent`).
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
    em.set_defaults(func=cmd_emulate)


def _add_agent(sub: Any) -> None:
    ag = sub.add_parser(
        "agent",
        help="the agent of one robot: estimator, consensus controller, motor board, Zenoh",
        description="Run robot ID's agent: read its motor board's encoders and its UWB "
        "tag, publish its State, run the consensus controller on its in-neighbours' "
        "States and drive the wheels, until Ctrl-C (SIGINT) or SIGTERM, or for "
        "--duration seconds. Ctrl-C and SIGTERM engage the board's e-stop; the end of "
        "--duration only zeroes the wheels; both exit 0. The robot is held still while "
        "a neighbour's data, its clock offset, the UWB fix or the motor link is missing "
        "or stale, and its velocity is capped near the walls ([safety] room) and near "
        "other robots ([safety] min_separation).",
    )
    ag.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml (see examples/)")
    ag.add_argument("--robot", required=True, metavar="ID", help="this robot's id")
    ag.add_argument("--motor", metavar="DEV", help="motor board device or pyserial URL")
    ag.add_argument("--uwb", metavar="DEV", help="UWB tag device or pyserial URL")
    add_zenoh_flags(ag)
    ag.add_argument(
        "--release-estop",
        action="store_true",
        help="release the board's e-stop if it is engaged at start (it stays engaged after "
        "Ctrl-C or a crash, so that only an operator lets the robot move again)",
    )
    ag.add_argument(
        "--clock-offset-ms",
        type=float,
        default=0.0,
        metavar="MS",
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
        metavar="FILE",
        help="write every control tick's inputs and outputs into this MCAP file, for "
        "fleet replay --check (a write error is logged; the robot goes on)",
    )
    ag.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the control loop's thread SCHED_FIFO at priority N (1-99; needs root, "
        "CAP_SYS_NICE or an rtprio limit): it then wakes on time on a busy computer "
        "(docs/scaling.md); default 0, normal scheduling",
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
    world_config = WorldConfig(
        anchors=tuple(a.pos for a in cfg.uwb.anchors), motor_time_constant_s=args.motor_lag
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

    from sim_hw.emulator_control import EmulatorControlServer, write_control_file
    from sim_hw.truth_log import TruthLog

    truth: TruthLog | None = None
    control: EmulatorControlServer | None = None
    try:
        emu.start()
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
        _render_devices(emu, robots, console())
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


def _render_devices(emu: FleetEmulator, robots: Sequence[Robot], out: Console) -> None:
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
    if args.robot not in cfg.robot_ids:
        raise ConfigError(
            str(args.config),
            "robots",
            f"no robot {args.robot!r}; the robots are {', '.join(cfg.robot_ids)}",
        )
    # The agent's log is its record of every hold, guard action and e-stop.
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    zconf = zenoh_from_args(args, cfg)
    if not math.isfinite(args.clock_offset_ms):
        raise FleetError(f"--clock-offset-ms {args.clock_offset_ms}: give a finite number")
    agent = Agent(
        cfg,
        args.robot,
        motor_url=args.motor,
        uwb_url=args.uwb,
        zenoh=zconf,
        clock_offset_ns=round(args.clock_offset_ms * 1e6),
        release_estop=args.release_estop,
        log_path=args.log,
        rt_priority=args.rt_priority,
    )

    with stop_on_signals() as stop:  # seen by the loop within one period
        try:
            agent.run(stop, duration_s=args.duration)
        except (FirmwareError, zenoh.ZError) as exc:
            raise FleetError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    st = agent.stats
    print(
        f"fleet agent {args.robot}: stopped after {st.loops} loops, {st.overruns} overruns, "
        f"{st.safety_stops} safety stops, {st.published} states published"
        + (", e-stop engaged" if st.estop_engaged else ""),
        file=sys.stderr,
    )
    return EXIT_OK
