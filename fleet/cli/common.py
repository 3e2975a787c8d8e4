"""What every command group of ``fleet`` shares: exit codes, flag types and flag sets,
config loading, consoles, the Zenoh settings from the flags.

A leaf: it imports no other module of :mod:`fleet.cli`, and nothing heavy at import
time, since building the parser (``fleet --help`` too) imports it. Exit status
(DESIGN.md): 0 fine; 2 bad usage or config; 3 the delays exceed the stability margin or
the fleet did not converge; 130 interrupted; 1 anything else, with a one-line reason on
stderr, never a bare traceback (``FLEET_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet.errors import FleetError

if TYPE_CHECKING:
    from rich.console import Console

    from fleet.config import FleetConfig

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_UNSTABLE = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # the shell's 128 + SIGINT


def positive(kind: type[float] | type[int]) -> Callable[[str], Any]:
    """An argparse type: a finite number of ``kind`` above 0."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
        return value

    return parse


def non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= 0")
    return value


def add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-C", required=True, metavar="F", help="fleet.toml (see examples/)")
    p.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout, nothing else"
    )


def add_zenoh_flags(p: argparse.ArgumentParser, *, tool: bool = False) -> None:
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


def load(args: argparse.Namespace) -> FleetConfig:
    """The fleet.toml of ``--config``; a bad one raises ConfigError, which ``main`` prints
    as one line naming the file and the key."""
    # pydantic comes with fleet.config: only commands that read a config pay for it.
    from fleet.config import load_config

    return load_config(args.config)


def console(*, stderr: bool = False) -> Console:
    """A rich console on stdout (tables, reports) or stderr (progress, notes)."""
    # rich is imported here, not at the top, so that `fleet --help` does not load it.
    from rich.console import Console

    return Console(stderr=stderr)


def emit_json(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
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


def zenoh_from_args(args: argparse.Namespace, cfg: FleetConfig) -> Any:
    """The Zenoh config from :func:`add_zenoh_flags`' flags: for a tool (ping, monitor),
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
