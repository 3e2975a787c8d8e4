"""The ``fleet`` command.

Each subcommand is a ``cmd_*`` function taking parsed arguments; the work itself is
in library modules (``fleet.analysis.analyze``, ``fleet.analysis.sim``, ...) that tests call
directly. Only this module prints. Exit status (DESIGN.md): 0 fine; 2 bad usage or
config; 3 the delays exceed the stability margin or the fleet did not converge; 1
anything else, with a one-line reason on stderr, never a bare traceback
(``FLEET_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console

from fleet import __version__
from fleet.config import SIM_DEVICE, FleetConfig, Robot, load_config
from fleet.errors import ConfigError, FleetError

if TYPE_CHECKING:
    from sim_hw.emulator import FleetEmulator

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_UNSTABLE = 0, 1, 2, 3


class _Parser(argparse.ArgumentParser):
    """argparse that keeps its usage errors to one line (exit status 2)."""

    def error(self, message: str) -> Any:  # argparse's signature returns NoReturn
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


@contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event that SIGINT and SIGTERM set, the previous handlers back on exit. A signal
    only sets it: the command's loop sees it and its own cleanup (wheels zeroed, files
    finished, sessions closed) runs undisturbed."""
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _positive(kind: type[float] | type[int]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
        return value

    return parse


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= 0")
    return value


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml (see examples/)")
    p.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout, nothing else"
    )


def _add_zenoh_flags(p: argparse.ArgumentParser, *, tool: bool = False) -> None:
    """Zenoh's own connection flags (as its tools spell them); ``tool``: also
    ``--endpoints`` (a running fleet's endpoints.json)."""
    p.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="Zenoh session mode")
    p.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable)",
    )
    p.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="disable Zenoh's multicast scouting (then only --connect/--listen are used)",
    )
    p.add_argument(
        "--no-gossip-scouting",
        action="store_true",
        help="disable Zenoh's gossip scouting, so peers learn no endpoints from each other "
        "(needed when links go through netem proxies)",
    )
    p.add_argument(
        "-c",
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh config file (json5), under the [zenoh] section and the flags above "
        "(Zenoh's own tools call this -c/--config; --config here is the fleet.toml)",
    )
    if tool:
        p.add_argument(
            "--endpoints",
            metavar="FILE",
            help="connect to every agent listed in this endpoints.json (fleet demo --out "
            "DIR writes DIR/endpoints.json), with scouting off",
        )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="fleet",
        description="omnifleet: formation control of omnidirectional robots by "
        "second-order consensus under delay and noise.",
    )
    parser.add_argument("--version", action="version", version=f"omnifleet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    an = sub.add_parser(
        "analyze",
        help="eigenvalues, Lemma 2, the paper's bound, exact margins, verdict for the delays",
        description="Stability analysis of a fleet.toml: Laplacian eigenvalues, Lemma 2 "
        "(paper and corrected), Theorem 1/2 as printed, the exact uniform-delay margin "
        "and the exact verdict for the configured per-link delays, worst case over "
        "zeta in [noise_floor, noise_bound]. Exit 3 when the delays are not stable.",
    )
    _add_config(an)
    an.add_argument("--self-delay", choices=["matched", "none"], help="override [fleet] self_delay")
    an.add_argument(
        "--suggest", action="store_true", help="also search gains (k1, k2) with a larger margin"
    )
    an.add_argument(
        "--min-decay",
        type=_positive(float),
        metavar="RATE",
        help="--suggest: slowest acceptable convergence rate (1/s); default: the "
        "configured gains' own rate",
    )
    an.add_argument(
        "--max-speed",
        type=_positive(float),
        default=1.2,
        metavar="V",
        help="--suggest: peak robot speed allowed in the transient (m/s, default 1.2)",
    )
    an.set_defaults(func=cmd_analyze)

    sm = sub.add_parser(
        "sim",
        help="numerical simulation of the paper's system (14)",
        description="Simulate the fleet's consensus with per-link delays, formation "
        "offsets and noise (method of steps). Exit 3 when it does not converge.",
    )
    _add_config(sm)
    sm.add_argument("--duration", type=_positive(float), default=30.0, help="seconds (default 30)")
    sm.add_argument("--dt", type=_positive(float), default=1e-3, help="step, s (default 0.001)")
    sm.add_argument(
        "--noise",
        choices=["none", "constant", "uniform", "gaussian"],
        default="none",
        help="none: zeta = 1; constant: zeta = noise_bound; uniform/gaussian: random "
        "zeta(t) within [noise_floor, noise_bound]",
    )
    sm.add_argument(
        "--measurement-noise",
        type=_non_negative,
        default=0.0,
        metavar="SIGMA",
        help="Gaussian position-measurement noise, metres",
    )
    sm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sm.add_argument("--runs", type=_positive(int), default=1, help="Monte-Carlo runs")
    sm.add_argument("--self-delay", choices=["matched", "none"], help="override [fleet] self_delay")
    sm.add_argument(
        "--sampled",
        action="store_true",
        help="simulate the digital controller at [fleet] rate_hz with zero-order hold",
    )
    sm.add_argument(
        "--delay-scale",
        type=_non_negative,
        default=1.0,
        metavar="S",
        help="multiply every link delay by S (explore the margin)",
    )
    sm.add_argument("--plot", metavar="PNG", help="draw x(t), v(t) per robot to this file")
    sm.set_defaults(func=cmd_sim)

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
        type=_non_negative_int,
        default=0,
        metavar="N",
        help="noise seed, >= 0 (default 0)",
    )
    em.add_argument(
        "--speed",
        type=_positive(float),
        default=1.0,
        metavar="S",
        help="world time per wall-clock second (default 1); board timers stay real time",
    )
    em.add_argument(
        "--duration",
        type=_positive(float),
        metavar="SECONDS",
        help="stop after this many wall-clock seconds (default: run until Ctrl-C)",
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
    _add_zenoh_flags(ag)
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
        type=_positive(float),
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
    _add_config(pg)
    pg.add_argument(
        "-n", "--samples", type=_positive(int), metavar="N",
        help="pings per link (default: [survey] samples, 20)",
    )
    pg.add_argument(
        "-w", "--warmup", type=_non_negative, default=0.2, metavar="SECONDS",
        help="pings before the measured ones, seconds (default 0.2)",
    )
    pg.add_argument(
        "-s", "--size", type=_non_negative_int, default=0, metavar="BYTES",
        help="ping payload size in bytes, both ways (default: a bare ping, ~40 bytes)",
    )
    pg.add_argument(
        "--rate", type=_positive(float), metavar="HZ",
        help="pings per second per link, at most 200 (default: [survey] rate_hz, 25, "
        "lowered so that the fleet's survey sends at most 200 pings/s in all)",
    )
    pg.add_argument(
        "--delay-estimate", choices=["rtt", "half_rtt", "clock"],
        help="the one-way delay tau is built on: the whole RTT (conservative), RTT/2 "
        "(symmetric links), or t4-t3 (externally synchronised clocks); default: "
        "[survey] delay_estimate, rtt",
    )
    pg.add_argument(
        "--timeout", type=_positive(float), metavar="SECONDS",
        help="give up on agents that have not answered by then (default: the survey's "
        "own duration + 5 s)",
    )
    pg.add_argument(
        "--no-suggest", action="store_true", help="do not search gains when unsafe"
    )
    _add_zenoh_flags(pg, tool=True)
    pg.set_defaults(func=cmd_ping)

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
    _add_config(mon)
    mon_when = mon.add_mutually_exclusive_group()
    mon_when.add_argument(
        "--duration", type=_positive(float), metavar="SECONDS",
        help="stop after this many seconds (default: run until Ctrl-C)",
    )
    mon_when.add_argument(
        "--once", action="store_true",
        help="wait for every robot's diags and every link's delay, print one snapshot, exit",
    )
    mon.add_argument(
        "--timeout", type=_positive(float), default=10.0, metavar="SECONDS",
        help="--once: give up after this long (default 10 s)",
    )
    _add_zenoh_flags(mon, tool=True)
    mon.set_defaults(func=cmd_monitor)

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
                       "examples/paper_physical.toml, embedded)")
    which.add_argument(
        "--robots",
        type=_positive(int),
        metavar="N",
        help="N robots on a bidirectional ring, formation offsets on a circle, "
        "scattered starts (seeded by --seed)",
    )
    dm.add_argument(
        "--delay",
        type=_non_negative,
        metavar="S",
        help="with --robots: the delay of every link (s, default 0.05)",
    )
    dm.add_argument(
        "--duration",
        type=_positive(float),
        default=30.0,
        metavar="SECONDS",
        help="how long to run once every agent is up (default 30)",
    )
    dm.add_argument("--out", metavar="DIR", help="the run's directory (default runs/<date-time>)")
    dm.add_argument(
        "--seed", type=_non_negative_int, default=0, metavar="N", help="noise seed (default 0)"
    )
    dm.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    dm.add_argument(
        "--no-record",
        action="store_true",
        help="do not record (by default the fleet goes to DIR/run.mcap through fleet "
        "record, and each agent's ticks to DIR/agents/<id>.mcap for fleet replay --check)",
    )
    dm.set_defaults(func=cmd_demo)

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
    rt.add_argument("--duration", type=_positive(float), metavar="SECONDS",
                    help="stop after this long (default: until Ctrl-C)")
    rt.set_defaults(func=cmd_router)

    from fleet.cli import record as cli_record  # imports this module's helpers

    cli_record.add_parsers(sub)
    from fleet.cli import security as cli_security  # imports this module's helpers

    cli_security.add_parsers(sub)
    return parser


def _load(args: argparse.Namespace) -> FleetConfig:
    cfg = load_config(args.config)
    return cfg


def _emit_json(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")


def cmd_analyze(args: argparse.Namespace) -> int:
    from fleet.analysis.analyze import analyze, configured_delays_stable
    from fleet.report.render import render_analysis, render_suggestion

    cfg = _load(args)
    if args.self_delay:
        cfg = cfg.model_copy(
            update={"fleet": cfg.fleet.model_copy(update={"self_delay": args.self_delay})}
        )
    err = Console(stderr=True)
    with err.status("analysing", spinner="dots") if not args.json else nullcontext():
        report = analyze(cfg)
    suggestion = None
    if args.suggest and report["spanning_tree"]:
        from fleet.analysis.gain_design import suggest_gains

        with err.status("searching gains", spinner="dots") if not args.json else nullcontext():
            suggestion = suggest_gains(
                cfg,
                min_decay=args.min_decay,
                max_speed=args.max_speed,
                peak_speed=_peak_speed_sim,
            )
        report["suggested_gains"] = _suggestion_json(suggestion)
    if args.json:
        _emit_json(report)
    else:
        out = Console()
        render_analysis(report, out, source=str(args.config))
        if suggestion is not None:
            render_suggestion(suggestion, out)
    return EXIT_OK if configured_delays_stable(report) else EXIT_UNSTABLE


def _zenoh_from_args(args: argparse.Namespace, cfg: FleetConfig) -> Any:
    """The Zenoh config from :func:`_add_zenoh_flags`' flags: for a tool (ping, monitor),
    ``--endpoints`` connects to every agent listed, scouting off, as the demo's own
    observer does; otherwise the [zenoh] section and Zenoh's flags."""
    import zenoh

    from fleet.net.bus import isolated_config, zenoh_config

    try:
        if getattr(args, "endpoints", None):
            agents = _read_endpoints(args.endpoints)
            if cfg.zenoh.security == "none":
                return isolated_config(["tcp/127.0.0.1:0"], [*agents, *args.connect])
            # a TLS or usrpwd fleet: the same wiring, as the operator identity, on an
            # endpoint of the fleet's own protocol
            proto = agents[0].split("/", 1)[0] if agents else "tls"
            return zenoh_config(
                cfg.zenoh, listen=(f"{proto}/127.0.0.1:0",), connect=(*agents, *args.connect),
                multicast_scouting=False, gossip_scouting=False, fleet=cfg,
            )
        return zenoh_config(
            cfg.zenoh,
            mode=args.mode,
            connect=args.connect,
            listen=args.listen,
            multicast_scouting=False if args.no_multicast_scouting else None,
            gossip_scouting=False if args.no_gossip_scouting else None,
            config_file=args.zenoh_config,
            # an agent is its robot ([zenoh] security); a tool its operator identity
            identity=getattr(args, "robot", None),
            fleet=cfg,
        )
    except zenoh.ZError as exc:
        raise FleetError(f"bad Zenoh settings: {exc}") from None


def _read_endpoints(path: str) -> list[str]:
    try:
        data = json.loads(Path(path).read_text())
        robots = data["robots"]
        if not isinstance(robots, dict) or not all(isinstance(v, str) for v in robots.values()):
            raise TypeError
    except FileNotFoundError:
        raise FleetError(f"--endpoints {path}: no such file (fleet demo --out DIR writes "
                         "DIR/endpoints.json once the agents are up)") from None
    except (OSError, ValueError, KeyError, TypeError):
        raise FleetError(f'--endpoints {path}: not an endpoints.json ({{"robots": {{"r1": '
                         '"tcp/HOST:PORT", ...}}}})') from None
    return list(robots.values())


_SURVEY_FLAGS = {"samples": "-n/--samples", "warmup_s": "-w/--warmup", "size": "-s/--size",
                 "rate_hz": "--rate"}


def cmd_ping(args: argparse.Namespace) -> int:
    import threading
    import time

    from pydantic import ValidationError
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from fleet.net.bus import Bus
    from fleet.net.survey import SurveyRequest, paced_rate, request_surveys
    from fleet.ops.ping_report import missing_links, ping_report
    from fleet.report.render import render_ping

    cfg = _load(args)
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
    err = Console(stderr=True)
    started = time.monotonic()
    answered: list[str] = []
    with Bus(cfg.key_prefix, None, _zenoh_from_args(args, cfg)) as bus:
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

        measured = {(r["from"], r["to"]): r["tau_s"] for r in report["links"]}
        with err.status("searching gains", spinner="dots") if not args.json else nullcontext():
            suggestion = suggest_gains(with_delays(cfg, measured), peak_speed=_peak_speed_sim)
        report["suggested_gains"] = _suggestion_json(suggestion)
    if args.json:
        _emit_json(report)
    else:
        out = Console()
        render_ping(report, out, source=str(args.config))
        if suggestion is not None:
            from fleet.report.render import render_suggestion

            render_suggestion(suggestion, out)
    return EXIT_OK if report["stable"] else EXIT_UNSTABLE


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    from fleet.ops.monitor import FleetMonitor, render, wait_complete, watch

    cfg = _load(args)
    zconf = _zenoh_from_args(args, cfg)
    err = Console(stderr=True)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends the monitor as Ctrl-C does

    previous = signal.signal(signal.SIGTERM, on_term)
    interrupted = False
    try:
        with FleetMonitor(cfg, zconf) as monitor:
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
                    Console().print(render(snap))
            else:
                snap, interrupted = watch(monitor, err, args.duration)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.json:
        _emit_json(snap)
    if interrupted:
        return 130
    return EXIT_OK if snap["verdict"]["stable"] is True else EXIT_UNSTABLE


def cmd_router(args: argparse.Namespace) -> int:
    from fleet.net.router import Router

    cfg = _load(args)
    router = Router(
        cfg, args.listen, args.connect, config_file=args.zenoh_config,
        multicast_scouting=bool(args.multicast_scouting),
    )
    err = Console(stderr=True)
    with _stop_on_signals() as stop, router:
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


def _peak_speed_sim(cfg: FleetConfig) -> float:
    """Largest robot speed in a 30 s transient at zeta = noise_bound (gain design)."""
    import numpy as np

    from fleet.analysis.sim import NoiseSpec, SimProblem, simulate

    noise = NoiseSpec(mode="constant", constant=cfg.fleet.noise_bound)
    res = simulate(SimProblem.from_config(cfg), duration=30.0, dt=2e-3, noise=noise, n_out=1500)
    speed = np.sqrt((res.v * res.v).sum(axis=-1))
    return float(np.nanmax(speed))


def _suggestion_json(s: Any) -> dict[str, Any]:
    from fleet.analysis.analyze import finite_or_none

    def cand(c: Any) -> dict[str, Any] | None:
        if c is None:
            return None
        return {
            "k1": c.k1,
            "k2": c.k2,
            "delay_scale_margin": finite_or_none(c.margin),
            "decay_rate": c.decay,
            "peak_speed": c.peak_speed,
        }

    return {
        "current": cand(s.current),
        "best": cand(s.best),
        "margin_gain": s.margin_gain,
        "min_decay": s.min_decay,
        "max_speed": s.max_speed,
        "reason": s.reason,
    }


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from fleet.analysis.sim import SimProblem, noise_from_config, simulate
    from fleet.report.render import render_sim

    cfg = _load(args)
    if args.delay_scale != 1.0:
        cfg = cfg.scaled_delays(args.delay_scale)
    problem = SimProblem.from_config(cfg, self_delay=args.self_delay)
    noise = noise_from_config(cfg, args.noise, args.measurement_noise)
    rate = cfg.fleet.rate_hz if args.sampled else None
    err = Console(stderr=True)
    show = not args.json and err.is_terminal
    with Progress(
        TextColumn("simulating"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=err,
        disable=not show,
        transient=True,
    ) as bar:
        task = bar.add_task("sim", total=1.0)
        result = simulate(
            problem,
            duration=args.duration,
            dt=args.dt,
            noise=noise,
            runs=args.runs,
            seed=args.seed,
            sampled_rate_hz=rate,
            progress=lambda f: bar.update(task, completed=f),
        )
    summary = result.summary()
    if args.plot:
        from fleet.report.plotting import plot_run

        plot_run(result, args.plot, title=f"{Path(args.config).name}: {_sim_title(args)}")
        summary["plot"] = str(args.plot)
    if args.json:
        _emit_json(summary)
    else:
        render_sim(summary, Console(), source=str(args.config))
    return EXIT_OK if summary["converged"] else EXIT_UNSTABLE


def _sim_title(args: argparse.Namespace) -> str:
    bits = [f"noise {args.noise}"]
    if args.delay_scale != 1.0:
        bits.append(f"delays x{args.delay_scale:g}")
    if args.sampled:
        bits.append("sampled")
    return ", ".join(bits)


class _StopSignal(BaseException):
    """SIGINT or SIGTERM asked a long-running command to stop (its normal end).

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way
    swallows it.
    """


def cmd_emulate(args: argparse.Namespace) -> int:
    import contextlib
    import signal
    import time

    # DESIGN.md: fleet imports sim_hw only where the CLI launches the emulator.
    from sim_hw.emulator import EmulatedRobot, FleetEmulator, shift_into_room
    from sim_hw.emulator_control import EmulatorControlServer, write_control_file
    from sim_hw.truth_log import TruthLog
    from sim_hw.world import WorldConfig

    cfg = _load(args)
    source = str(args.config)
    robots = [r for r in cfg.robots if SIM_DEVICE in (r.motor, r.uwb)]
    if not robots:
        raise ConfigError(
            source,
            "robots",
            f'no robot has motor = "{SIM_DEVICE}" or uwb = "{SIM_DEVICE}"; nothing to emulate',
        )
    world_config = WorldConfig(anchors=tuple(a.pos for a in cfg.uwb.anchors))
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

    # The first SIGINT/SIGTERM raises _StopSignal out of whatever runs (start, the wait);
    # later ones are ignored so that nothing interrupts the cleanup.
    stopping = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stopping
        if not stopping:
            stopping = True
            raise _StopSignal(signum)

    previous: dict[signal.Signals, Any] = {}
    truth: TruthLog | None = None
    control: EmulatorControlServer | None = None
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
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
            _render_devices(emu, robots, Console())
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
            stopping = True
            if control is not None:
                control.stop()
                # A dead port in a run's files would only mislead the next tool.
                with contextlib.suppress(OSError):
                    os.unlink(args.control_file)
            if truth is not None:
                truth.stop()
            emu.stop()
    except _StopSignal:
        # The signal landed outside the inner try (while the handlers were being set, or
        # as its finally began): stop() is idempotent and safe on an emulator never started.
        emu.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return EXIT_OK


def cmd_agent(args: argparse.Namespace) -> int:
    import zenoh

    from firmware_iface.errors import FirmwareError
    from fleet.runtime.agent import Agent

    cfg = _load(args)
    if args.robot not in cfg.robot_ids:
        raise ConfigError(
            str(args.config),
            "robots",
            f"no robot {args.robot!r}; the robots are {', '.join(cfg.robot_ids)}",
        )
    import logging

    # The agent's log is its record of every hold, guard action and e-stop.
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    zconf = _zenoh_from_args(args, cfg)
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

    with _stop_on_signals() as stop:  # seen by the loop within one period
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


def cmd_demo(args: argparse.Namespace) -> int:
    import datetime
    from importlib import resources

    from fleet.analysis.formation import ring_config
    from fleet.config import parse_config
    from fleet.ops.demo import run_demo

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
        cfg = _load(args)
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
    import signal

    def on_term(signum: int, frame: object) -> None:
        # SIGTERM ends the run as Ctrl-C does: agents first, then the emulator, summary kept
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        summary = run_demo(
            cfg, run_dir=run_dir, duration_s=args.duration, seed=args.seed, source=source,
            record=not args.no_record,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.json:
        print(json.dumps(summary))
    if summary["interrupted"]:
        return 130
    return EXIT_OK if summary["converged"] else EXIT_UNSTABLE


def _render_devices(emu: FleetEmulator, robots: Sequence[Robot], out: Console) -> None:
    from rich.table import Table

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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        code: int = args.func(args)
        return code
    except ConfigError as exc:
        print(f"fleet {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except FleetError as exc:
        print(f"fleet {args.command}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"fleet {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # A closed pipe (| head) is not an error of ours; keep stderr quiet too.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:  # the last line of defence: one line, not a traceback
        if os.environ.get("FLEET_DEBUG"):
            traceback.print_exc()
        print(
            f"fleet {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(rerun with FLEET_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
