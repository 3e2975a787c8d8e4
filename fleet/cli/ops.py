"""``fleet ping``, ``fleet monitor``, ``fleet demo``, ``fleet router`` and ``fleet
identify``: operating a fleet, by surveying and watching a running one
(:mod:`fleet.net.survey`, :mod:`fleet.ops.ping_report`, :mod:`fleet.ops.monitor`), running
a whole one on emulated hardware (:mod:`fleet.ops.demo`), relaying its Zenoh traffic
between hosts (:mod:`fleet.net.router`), measuring one robot's actuator lag and dead
time on its motor board while the fleet is stopped (:mod:`fleet.ops.identify`), or
checking a robot's board, wheels, tag, anchors and network (:mod:`fleet.ops.doctor`).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

from fleet.cli.analysis import peak_speed_sim, suggestion_json
from fleet.cli.common import (
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_UNSTABLE,
    EXIT_USAGE,
    add_config,
    add_zenoh_flags,
    console,
    emit_json,
    load,
    non_negative,
    non_negative_int,
    positive,
    stop_on_signals,
    zenoh_from_args,
)
from fleet.errors import ConfigError, FleetError

__all__ = ["add_parsers", "cmd_demo", "cmd_doctor", "cmd_identify", "cmd_monitor", "cmd_ping",
           "cmd_router"]

# fleet.ops.identify's defaults, repeated so that building the parser imports nothing of it
# (tests/ops/test_identify.py checks that they agree)
IDENTIFY_SPEED_MPS = 0.1
IDENTIFY_HOLD_S = 0.75
IDENTIFY_HOLD_MAX_S = 5.0

# fleet.ops.live_view's defaults, repeated so that building the parser imports nothing of it
FOXGLOVE_DEFAULT = ("127.0.0.1", 8765)


def foxglove_address(text: str) -> tuple[str, int]:
    """``--foxglove``'s ``[HOST:]PORT`` (``[::1]:PORT`` for an IPv6 address)."""
    host, sep, port = text.rpartition(":")
    bad = False
    if not sep:
        host = FOXGLOVE_DEFAULT[0]
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        bad = True  # an IPv6 address needs its brackets: [::1]:8765
    if bad or not host or not port.isdigit() or int(port) > 65535:
        raise argparse.ArgumentTypeError(
            f"'{text}' is not [HOST:]PORT: give a port 0-65535 (0: any free one), e.g. 8765 "
            "or 127.0.0.1:8765 ([::1]:8765 for IPv6)")
    return host, int(port)


def _add_foxglove(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--foxglove", nargs="?", const=FOXGLOVE_DEFAULT, type=foxglove_address,
        metavar="[HOST:]PORT",
        help="also serve the fleet live to Foxglove (its WebSocket protocol; in Foxglove: "
        "Open connection, Foxglove WebSocket, ws://HOST:PORT; layout: "
        "examples/foxglove_layout.json): poses, transforms, a 3D scene of the room, robots, "
        "targets and links coloured by their share of the margin, every diag, and the "
        "verdict and link delays once a second. Default address 127.0.0.1:8765 (loopback "
        "only; another host is said in one line: no authentication, no TLS)",
    )


def add_parsers(sub: Any) -> None:
    """Register ``ping``, ``monitor``, ``demo``, ``router`` and ``identify`` on ``sub``,
    the ``fleet`` parser's subparsers."""
    _add_ping(sub)
    _add_monitor(sub)
    _add_demo(sub)
    _add_router(sub)
    _add_identify(sub)
    _add_doctor(sub)


def _add_ping(sub: Any) -> None:
    pg = sub.add_parser(
        "ping",
        help="survey every link's delay (the paper's PING procedure), then the verdict",
        description="Ask every agent to ping the robots whose States it uses (-n samples "
        "per link, paced at --rate), build each link's delay tau = one-way delay + the "
        "sender's sampling period + the receiver's processing time, and judge them as "
        "fleet analyze does: the paper's tau_max, the exact margin, the verdict for the "
        "measured per-link delays and its delay_scale_margin (and suggested gains when "
        "unsafe). Joins a running fleet with the [zenoh] section, the Zenoh flags, or "
        "--endpoints. Exit 3 when the measured delays are not stable, 1 when an agent "
        "does not answer (named).",
    )
    add_config(pg)
    pg.add_argument(
        "-n", "--samples", type=positive(int), metavar="N",
        help="pings per link (default: [survey] samples, 20)",
    )
    pg.add_argument(
        "-w", "--warmup", type=non_negative, default=0.2, metavar="SECONDS",
        help="pings before the measured ones, seconds (default 0.2)",
    )
    pg.add_argument(
        "-s", "--size", type=non_negative_int, default=0, metavar="BYTES",
        help="ping payload size in bytes, both ways (default: a bare ping, ~40 bytes)",
    )
    pg.add_argument(
        "--rate", type=positive(float), metavar="HZ",
        help="pings per second per link, at most 200 (default: [survey] rate_hz, 25, "
        "lowered so that the fleet's survey sends at most 200 pings/s in all)",
    )
    pg.add_argument(
        "--delay-estimate", choices=["rtt", "half_rtt", "clock"],
        help="the one-way delay the verdict judges: RTT/2 (the NTP estimate, right on "
        "symmetric links), the whole RTT (covers any asymmetry, doubles a symmetric link), "
        "or t4-t3 (externally synchronised clocks); default: [survey] delay_estimate, "
        "half_rtt",
    )
    pg.add_argument(
        "--timeout", type=positive(float), metavar="SECONDS",
        help="give up on agents that have not answered by then (default: the survey's "
        "own duration + 5 s)",
    )
    pg.add_argument(
        "--no-suggest", action="store_true", help="do not search gains when unsafe"
    )
    add_zenoh_flags(pg, tool=True)
    pg.set_defaults(func=cmd_ping)


def _add_monitor(sub: Any) -> None:
    mon = sub.add_parser(
        "monitor",
        help="the running fleet live: links by their share of the stability margin, "
        "formation error, safety states",
        description="Join a running fleet (the [zenoh] section, the Zenoh flags, or "
        "--endpoints) and show it live on stderr: every robot's position, safety state, "
        "arming verdict, loop jitter and when it was last heard from; every link's "
        "effective delay tau (from its receiver's diag: largest age at use over the last "
        "second + step time) coloured by its share of the stability margin (green < 0.7, "
        "yellow < 1, red >= 1: the larger of the fleet's share 1/delay_scale_margin and "
        "tau / the uniform-delay margin); the formation error from the poses; and the "
        "verdict on the measured delays, recomputed every second. Runs until Ctrl-C "
        "(exit 130; SIGTERM too) or for --duration seconds. --once waits until every "
        "robot has sent two diags (the first covers the second in which the monitor "
        "joined) and every link is measured, prints one snapshot and exits (1 naming "
        "the silent robots or unmeasured links after --timeout). Exit 3 when the last "
        "verdict is not stable (unknown counts as not stable), 0 otherwise.",
    )
    add_config(mon)
    mon_when = mon.add_mutually_exclusive_group()
    mon_when.add_argument(
        "--duration", type=positive(float), metavar="SECONDS",
        help="stop after this many seconds (default: run until Ctrl-C)",
    )
    mon_when.add_argument(
        "--once", action="store_true",
        help="wait for every robot's diags and every link's delay, print one snapshot, exit",
    )
    mon.add_argument(
        "--timeout", type=positive(float), default=10.0, metavar="SECONDS",
        help="--once: give up after this long (default 10 s)",
    )
    _add_foxglove(mon)
    add_zenoh_flags(mon, tool=True)
    mon.set_defaults(func=cmd_monitor)


def _add_demo(sub: Any) -> None:
    dm = sub.add_parser(
        "demo",
        help="the main job: a whole fleet on emulated hardware, live view, summary, plot",
        description="Start the hardware emulator, a netem proxy per linked pair of robots "
        "(the config's link delays, made real on loopback TCP) and one `fleet agent` "
        "process per robot over Zenoh on loopback; show each robot live; at the end (or "
        "Ctrl-C) stop everything, judge the formation on the emulator's ground truth and "
        "write summary.json, plot.png, endpoints.json (as soon as the agents are up), "
        "netem.json (for python -m sim_hw.netem_control), run.mcap and agents/<id>.mcap "
        "(unless --no-record) and the logs into --out. "
        "Default: the paper's physical experiment (four robots). Exit 3 when the fleet "
        "did not converge (formation error >= 5 cm or velocity spread >= 2 cm/s).",
    )
    which = dm.add_mutually_exclusive_group()
    which.add_argument("--config", "-C", metavar="F", help="fleet.toml to run (default: "
                       "the paper's physical experiment with the velocity damping k3 = 1, "
                       "fleet/examples/paper_physical.toml, embedded; "
                       "examples/paper_physical.toml is the paper's own law)")
    which.add_argument(
        "--robots",
        type=positive(int),
        metavar="N",
        help="N robots on a bidirectional ring, formation offsets on a circle, "
        "scattered starts (seeded by --seed)",
    )
    dm.add_argument(
        "--delay",
        type=non_negative,
        metavar="S",
        help="with --robots: the delay of every link (s, default 0.05)",
    )
    dm.add_argument(
        "--duration",
        type=positive(float),
        default=30.0,
        metavar="SECONDS",
        help="how long to run once every agent is up (default 30)",
    )
    dm.add_argument("--out", metavar="DIR", help="the run's directory (default runs/<date-time>)")
    dm.add_argument(
        "--seed", type=non_negative_int, default=0, metavar="N", help="noise seed (default 0)"
    )
    dm.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    dm.add_argument(
        "--no-record",
        action="store_true",
        help="do not record (by default the fleet goes to DIR/run.mcap through fleet "
        "record, and each agent's ticks to DIR/agents/<id>.mcap for fleet replay --check)",
    )
    _add_foxglove(dm)
    dm.add_argument(
        "--secure",
        action="store_true",
        help="run the fleet secured, as docs/security.md sets one up: a fleet CA made for "
        "this run (its key deleted once used), a certificate per robot and one for the "
        "operator \"ops\" (or those of [zenoh] operators; keys 0600, in DIR/pki, mode "
        "0700), and the access control "
        "generated from the config (DIR/pki/acl.json5: each robot publishes only its own "
        "keys); every agent, the recorder and the demo's own session (the live view "
        "too) connect with their certificates over TLS, through the same netem proxies. "
        "A session without a certificate of this run's CA cannot connect. Tools join "
        "with --config DIR/fleet.toml --endpoints DIR/endpoints.json. A --config file's "
        "own [zenoh] security is replaced for the run. The summary's \"security\" says "
        "where the files are",
    )
    dm.set_defaults(func=cmd_demo)


def _add_router(sub: Any) -> None:
    rt = sub.add_parser(
        "router",
        help="a Zenoh router in this process, for fleets spread over several hosts",
        description="Run a Zenoh router for the fleet: agents on other hosts (or network "
        "namespaces) join it as clients (fleet agent -m client -e tcp/ROUTER:PORT), and "
        "so do the tools (fleet ping, monitor, record with -m client -e ...). Prints "
        "robots as their liveliness tokens come and go; runs until Ctrl-C or SIGTERM "
        "(exit 0). Multicast scouting is off unless --multicast-scouting.",
    )
    rt.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml")
    rt.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447 "
                    "(default: [zenoh] listen)")
    rt.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to link to (repeatable)")
    rt.add_argument("-c", "--zenoh-config", metavar="FILE", help="a Zenoh config file (json5)")
    rt.add_argument("--multicast-scouting", action="store_true",
                    help="let Zenoh's multicast scouting find peers and routers")
    rt.add_argument("--duration", type=positive(float), metavar="SECONDS",
                    help="stop after this long (default: until Ctrl-C)")
    rt.set_defaults(func=cmd_router)


def _hold(text: str) -> float:
    value: float = positive(float)(text)
    if value > IDENTIFY_HOLD_MAX_S:
        raise argparse.ArgumentTypeError(
            f"{text!r}: at most {IDENTIFY_HOLD_MAX_S:g} s (the test is four holds long)"
        )
    return value


def _add_identify(sub: Any) -> None:
    idf = sub.add_parser(
        "identify",
        help="measure one robot's actuator lag and dead time with a short step test "
        "(the fleet stopped)",
        description="Measure robot ID's actuator time constant (tau) and dead time for "
        "[plant] with a short step test on its motor board: the robot spins in place, its "
        "wheels stepping 0 -> +w -> 0 -> -w -> 0 at --speed rim speed, each step held "
        "--hold seconds (3.3 s in all by default), with the board's watchdog fed; a "
        "first-order lag plus dead time is fitted to every wheel's speeds from the "
        "encoder reports (200 Hz) and printed with its standard error, beside the "
        "robot's [plant] values. The dead time runs from the host's write to the wheels' "
        "response, so it includes the serial path. First it listens 1 s on the fleet's "
        "Zenoh (as fleet monitor joins) and refuses (exit 2) while any agent of the fleet "
        "runs; also for an unknown robot, a motor port that cannot be opened or is "
        '"sim" without --motor, an engaged e-stop without --release-estop. The wheels '
        "are zeroed at the end, and on Ctrl-C or an error also the e-stop engaged (exit "
        "130 for Ctrl-C). --write stores the values in the robot's plant = {...} in the "
        "fleet file. Exit 1, with the reason, when the fit is not credible (the wheels "
        "did not move, a wheel turned the wrong way, a lag too long for --hold, a "
        "response that is not first-order).",
    )
    add_config(idf)
    idf.add_argument("--robot", required=True, metavar="ID", help="the robot to measure")
    idf.add_argument(
        "--motor", metavar="DEV",
        help="its motor board device or pyserial URL (default: the robot's motor; needed "
        "when that is \"sim\": the path fleet emulate prints)",
    )
    idf.add_argument(
        "--speed", type=positive(float), default=IDENTIFY_SPEED_MPS, metavar="M/S",
        help=f"the wheels' rim speed during the steps, at most [safety] max_speed (default "
        f"{IDENTIFY_SPEED_MPS:g}; the robot turns at speed / base radius)",
    )
    idf.add_argument(
        "--hold", type=_hold, default=IDENTIFY_HOLD_S, metavar="SECONDS",
        help=f"how long each of the four steps is held, at most {IDENTIFY_HOLD_MAX_S:g} "
        f"(default {IDENTIFY_HOLD_S:g}; give at least 3 tau)",
    )
    idf.add_argument(
        "--write", action="store_true",
        help="write the fitted actuator_tau_s and dead_time_s into the robot's plant = "
        "{...} in the --config file (rewritten with every key, comments not kept), when "
        "the fit is credible",
    )
    idf.add_argument(
        "--release-estop", action="store_true",
        help="release the board's e-stop if it is engaged (the robot is clear to spin)",
    )
    idf.add_argument(
        "--no-fleet-check", action="store_true",
        help="do not listen for running agents first (only when the fleet's Zenoh cannot "
        "be reached and you know no agent runs)",
    )
    add_zenoh_flags(idf, tool=True)
    idf.set_defaults(func=cmd_identify)


def _add_doctor(sub: Any) -> None:
    dr = sub.add_parser(
        "doctor",
        help="check a robot as a technician would: board, wheels, tag, anchors, position, "
        "Zenoh, clocks, delays",
        description="Check robot ID (default: every robot of the file) through the clients "
        "the agent uses, and print a pass/fail table with the fix for each failure: the "
        "motor board answers (firmware version, geometry, faults) and its watchdog is "
        "armed (one zero setpoint, then it must trip); with --move, the robot spins in "
        "place for 0.7 s (0.05 m/s rim speed, 7 degrees each way and back) and each "
        "wheel's encoder must count in the commanded direction (the wheels zeroed after, "
        "the e-stop engaged if anything failed); the UWB tag answers in TLV mode at "
        "[plant] uwb_period_s; the anchors it reports are the file's [uwb] anchors "
        "(within 0.1 m); its position is inside the fence; the fleet's Zenoh reaches a "
        "router or peer and every other robot's agent (liveliness, pings); each linked "
        "neighbour's clock offset; the measured delays inside the as-built margin (as "
        "fleet ping judges them). A robot whose agent runs keeps its devices: they are "
        "skipped. --move is refused (exit 2) while any agent of the fleet runs, and then "
        "skips the network rows. Exit 0 when no check fails (warnings and skips pass), "
        "3 when one does, 2 for bad input, 130 for Ctrl-C.",
    )
    add_config(dr)
    dr.add_argument("--robot", metavar="ID",
                    help="the robot to check (default: every robot of the file)")
    dr.add_argument(
        "--move", action="store_true",
        help="also spin the robot in place for 0.7 s to check each wheel's encoder "
        "direction (on a stand, or with room to turn; refused while the fleet runs)",
    )
    dr.add_argument(
        "--release-estop", action="store_true",
        help="release the board's e-stop if it is engaged (the robot is clear to move)",
    )
    dr.add_argument(
        "--no-fleet-check", action="store_true",
        help="with --move: do not listen for running agents first (only when the fleet's "
        "Zenoh cannot be reached and you know no agent runs)",
    )
    add_zenoh_flags(dr, tool=True)
    dr.set_defaults(func=cmd_doctor)


_SURVEY_FLAGS = {"samples": "-n/--samples", "warmup_s": "-w/--warmup", "size": "-s/--size",
                 "rate_hz": "--rate"}


def cmd_ping(args: argparse.Namespace) -> int:
    import threading

    from pydantic import ValidationError
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from fleet.net.bus import Bus
    from fleet.net.survey import SurveyRequest, paced_rate, request_surveys
    from fleet.ops.ping_report import missing_links, ping_report
    from fleet.report.render import render_ping

    cfg = load(args)
    try:
        request = SurveyRequest(
            samples=args.samples or cfg.survey.samples,
            warmup_s=args.warmup,
            size=args.size,
            rate_hz=args.rate or paced_rate(cfg.survey.rate_hz, len(cfg.directed_links())),
        )
    except ValidationError as exc:  # the survey's own bounds, named by their flag
        bad = exc.errors(include_url=False)[0]
        flag = _SURVEY_FLAGS.get(str(bad["loc"][0]), str(bad["loc"][0]))
        raise ConfigError(flag, "", f"{bad['input']!r}: {bad['msg']}") from None
    mode = args.delay_estimate or cfg.survey.delay_estimate
    timeout = args.timeout or request.duration_s() + 5.0
    targets = list(dict.fromkeys(d.target for d in cfg.directed_links()))
    if not targets:
        raise ConfigError(str(args.config), "links", "no links: there is nothing to survey")
    err = console(stderr=True)
    started = time.monotonic()
    answered: list[str] = []
    with Bus(cfg.key_prefix, None, zenoh_from_args(args, cfg)) as bus:
        result: list[Any] = []
        worker = threading.Thread(
            target=lambda: result.append(
                request_surveys(bus, targets, request, timeout, answered.append)
            ),
            daemon=True,
        )
        worker.start()
        with Progress(
            TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
            console=err, transient=True, disable=args.json or not err.is_terminal,
        ) as progress:
            links = len(cfg.directed_links())
            task = progress.add_task("", total=100)
            while worker.is_alive():
                frac = min(0.95, (time.monotonic() - started) / request.duration_s())
                progress.update(
                    task,
                    completed=100 * max(frac, len(answered) / len(targets)),
                    description=f"surveying {links} links: {len(answered)}/{len(targets)} "
                    "robots answered",
                )
                worker.join(0.1)
    answers, failures = result[0]
    if failures:
        why = [failures[r] for r in targets if r in failures]
        raise FleetError("no survey from " + "; ".join(why))
    lost = missing_links(cfg, answers)
    if lost:
        raise FleetError("links not measured: " + "; ".join(lost))
    report = ping_report(cfg, answers, mode)
    report["request"] = request.model_dump()
    report["duration_s"] = round(time.monotonic() - started, 3)
    suggestion = None
    if report["stable"] is False and not args.no_suggest:
        from fleet.analysis.gain_design import suggest_gains
        from fleet.analysis.margin import with_delays

        # the gains for the delays the verdict judged (fleet.analysis.margin)
        measured = {(r["from"], r["to"]): r["delay_s"] for r in report["link_delays"]}
        show = not args.json and err.is_terminal  # as the survey's progress bar
        with err.status("searching gains", spinner="dots") if show else nullcontext():
            suggestion = suggest_gains(with_delays(cfg, measured), peak_speed=peak_speed_sim,
                                       max_speed=cfg.safety.max_speed)
        report["suggested_gains"] = suggestion_json(suggestion)
    if args.json:
        emit_json(report, units=True)
    else:
        out = console()
        render_ping(report, out, source=str(args.config))
        if suggestion is not None:
            from fleet.report.render import render_suggestion

            render_suggestion(suggestion, out)
    return EXIT_OK if report["stable"] else EXIT_UNSTABLE


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    from fleet.ops.monitor import FleetMonitor, render, wait_complete, watch

    cfg = load(args)
    zconf = zenoh_from_args(args, cfg)
    err = console(stderr=True)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends the monitor as Ctrl-C does

    previous = signal.signal(signal.SIGTERM, on_term)
    interrupted = False
    try:
        with FleetMonitor(cfg, zconf) as monitor, _live_view(args, monitor, err, "monitor"):
            if args.once:
                with err.status("waiting for every robot's diag", spinner="dots") \
                        if err.is_terminal else nullcontext():
                    complete = wait_complete(monitor, args.timeout)
                if not complete:
                    silent = monitor.silent()
                    if silent:
                        raise FleetError(
                            f"no diag within {args.timeout:g} s from " + ", ".join(silent)
                        )
                    lost = [f"{a}->{b}" for a, b in monitor.measured()[1]]
                    if lost:
                        raise FleetError(
                            f"links not measured within {args.timeout:g} s: " + ", ".join(lost)
                        )
                    raise FleetError(f"only one diag within {args.timeout:g} s from "
                                     + ", ".join(monitor.silent(2)))
                snap = monitor.snapshot()
                if not args.json:
                    console().print(render(snap))
            else:
                snap, interrupted = watch(monitor, err, args.duration)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.json:
        emit_json(snap, units=True)
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if snap["verdict"]["stable"] is True else EXIT_UNSTABLE


def cmd_demo(args: argparse.Namespace) -> int:
    import datetime
    from importlib import resources

    from fleet.analysis.formation import ring_config
    from fleet.cli.common import check_output
    from fleet.config import parse_config
    from fleet.ops.demo import run_demo
    from fleet.runtime.procs import Interrupt

    if args.out is not None:
        # before the emulator, the agents and the run: a directory that cannot be made
        # fails now, in one line, not as a traceback from deep in the launch
        check_output(args.out, "--out", directory=True)
    if args.delay is not None and args.robots is None:
        raise ConfigError("--delay", "", "applies to --robots only; a --config file has its own")
    if args.robots is not None:
        try:
            cfg = ring_config(
                args.robots, seed=args.seed, delay_s=0.05 if args.delay is None else args.delay
            )
        except ValueError as exc:
            raise ConfigError("--robots", "", str(exc)) from None
        source = f"ring of {args.robots}"
    elif args.config is not None:
        cfg = load(args)
        source = Path(args.config).name
    else:
        text = (resources.files("fleet") / "examples" / "paper_physical.toml").read_text()
        cfg = parse_config(text, "paper_physical.toml (embedded)")
        source = "paper_physical.toml"
    if args.out is not None:
        run_dir = Path(args.out)
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path("runs") / stamp
    if run_dir.exists() and not run_dir.is_dir():
        raise FleetError(f"--out {run_dir}: exists and is not a directory; give a directory")
    if args.foxglove is not None:
        _foxglove_first(args.foxglove, "demo")

    # SIGTERM ends the run as Ctrl-C does: agents first, then the emulator, summary kept
    with Interrupt().installed() as interrupt:
        summary = run_demo(
            cfg, run_dir=run_dir, duration_s=args.duration, seed=args.seed, source=source,
            record=not args.no_record, foxglove=args.foxglove, secure=args.secure,
            interrupt=interrupt,
        )
    if args.json:
        print(json.dumps(summary))
    if summary["interrupted"]:
        return EXIT_INTERRUPTED
    return EXIT_OK if summary["converged"] else EXIT_UNSTABLE


def _foxglove_first(address: tuple[str, int], command: str) -> None:
    """Before anything starts: the address must be free, and one beyond loopback is said."""
    import logging

    from fleet.ops.live_view import check_listen, exposure_note

    # The SDK logs every viewer that drops its connection as an error; a viewer coming
    # and going is not the fleet's business (the view's own failures are raised).
    logging.getLogger("foxglove").setLevel(logging.CRITICAL)
    check_listen(*address)
    note = exposure_note(*address)
    if note is not None:
        console(stderr=True).print(f"fleet {command}: {note}", highlight=False, markup=False,
                                   soft_wrap=True)


@contextmanager
def _live_view(args: argparse.Namespace, monitor: Any, err: Any, command: str) -> Iterator[None]:
    """``--foxglove``: a live view on ``monitor`` while the block runs (else nothing)."""
    if args.foxglove is None:
        yield
        return
    from fleet.ops.live_view import LiveView

    _foxglove_first(args.foxglove, command)
    with LiveView(monitor, *args.foxglove) as view:
        err.print(f"[dim]fleet {command}:[/] Foxglove live view on {view.url}", highlight=False,
                  soft_wrap=True)
        yield


def cmd_router(args: argparse.Namespace) -> int:
    from fleet.net.router import Router

    cfg = load(args)
    router = Router(
        cfg, args.listen, args.connect, config_file=args.zenoh_config,
        multicast_scouting=bool(args.multicast_scouting),
    )
    err = console(stderr=True)
    with stop_on_signals() as stop, router:
        info = router.info()
        err.print(f"fleet router {info.get('zid', '?')}: listening on "
                  f"{', '.join(router.listen)}", highlight=False)
        known: list[str] = []
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            now = router.robots()
            if now != known:
                came = sorted(set(now) - set(known))
                went = sorted(set(known) - set(now))
                err.print(f"fleet router: robots {', '.join(now) or '-'}"
                          + (f" (+{', '.join(came)})" if came else "")
                          + (f" (-{', '.join(went)})" if went else ""), highlight=False)
                known = now
            stop.wait(0.5)
    return EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    import sys

    from fleet.ops.identify import (
        FleetCheck,
        IdentifyRefusedError,
        StepPlan,
        check_fleet_idle,
        identify_robot,
        motor_url_of,
        render,
        to_json,
        write_plant,
        written_values,
    )

    cfg = load(args)
    if args.robot not in cfg.robot_ids:
        raise ConfigError(
            str(args.config), "robots",
            f"no robot {args.robot!r}; the robots are {', '.join(cfg.robot_ids)}",
        )
    if args.speed > cfg.safety.max_speed:
        raise ConfigError(
            "--speed", "", f"{args.speed:g} m/s is above [safety] max_speed "
            f"{cfg.safety.max_speed:g} m/s of {args.config}; give a smaller --speed",
        )

    def moving(plan: StepPlan) -> None:
        # A safety notice, on stderr also with --json: the robot is about to turn. A plain
        # print: a note is one line, and rich would wrap it at the terminal width.
        print(f"fleet identify {args.robot}: the wheels turn now for {plan.duration_s:.1f} s "
              f"(spinning in place at ±{plan.speed_mps:g} m/s rim speed); Ctrl-C stops them",
              file=sys.stderr, flush=True)

    try:
        motor_url = motor_url_of(cfg, args.robot, args.motor)
        with stop_on_signals() as stop:
            check = FleetCheck(checked=False)
            if not args.no_fleet_check:
                check = check_fleet_idle(cfg, zenoh_from_args(args, cfg), stop)
            if stop.is_set():
                print("fleet identify: interrupted before the test; nothing moved",
                      file=sys.stderr)
                return EXIT_INTERRUPTED
            result = identify_robot(
                cfg, args.robot, motor_url, stop, speed_mps=args.speed, hold_s=args.hold,
                release_estop=args.release_estop, fleet_check=check, on_moving=moving,
            )
    except IdentifyRefusedError as exc:
        print(f"fleet identify: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if result.recording.interrupted:
        print("fleet identify: interrupted; the wheels are stopped and the e-stop engaged "
              "(fleet agent --release-estop releases it)", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.write and result.credible and result.fit is not None:
        write_plant(args.config, args.robot, written_values(result.fit))
        result.written = str(args.config)
    if args.json:
        emit_json(to_json(result))
    else:
        render(result, console())
    if not result.credible:
        note = " (nothing written)" if args.write else ""
        print(f"fleet identify: the fit is not credible: {'; '.join(result.problems)}{note}",
              file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK


def cmd_doctor(args: argparse.Namespace) -> int:
    import sys

    from fleet.ops.doctor import DoctorRefusedError, render, run_doctor, to_json

    cfg = load(args)
    if args.robot is not None and args.robot not in cfg.robot_ids:
        raise ConfigError(
            str(args.config), "robots",
            f"no robot {args.robot!r}; the robots are {', '.join(cfg.robot_ids)}",
        )
    robots = [args.robot] if args.robot is not None else list(cfg.robot_ids)

    def moving(robot: str, seconds: float) -> None:
        # a safety notice, on stderr also with --json; a plain print (one line)
        print(f"fleet doctor {robot}: the wheels turn now for {seconds:.1f} s (spinning in "
              "place); Ctrl-C stops them", file=sys.stderr, flush=True)

    try:
        with stop_on_signals() as stop:
            report = run_doctor(
                cfg, robots, zenoh_from_args(args, cfg), stop, move=args.move,
                release_estop=args.release_estop, fleet_check=not args.no_fleet_check,
                on_moving=moving,
            )
    except DoctorRefusedError as exc:
        print(f"fleet doctor: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        emit_json(to_json(report))
    else:
        render(report, console())
    if stop.is_set():
        print("fleet doctor: interrupted; the wheels are stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if report.ok else EXIT_UNSTABLE
