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
import errno
import json
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet.errors import ConfigError, FleetError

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
        type=zenoh_config_file,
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
    as one line naming the file and the key. What the file allows but is rarely meant
    (:func:`fleet.config.warnings.config_warnings`) is printed as one line each on
    stderr, and the command goes on."""
    # pydantic comes with fleet.config: only commands that read a config pay for it.
    from fleet.config import load_config
    from fleet.config.warnings import config_warnings

    try:
        cfg = load_config(args.config)
    except ConfigError:
        # A Zenoh config given where the fleet.toml goes (the two files sit side by
        # side, and Zenoh's tools call theirs -c/--config): say so, not "TOML syntax".
        if looks_like_zenoh_config(args.config):
            command = getattr(args, "command", None)
            there = ("a Zenoh config goes to -c/--zenoh-config" if hasattr(args, "zenoh_config")
                     else f"fleet {command} reads no Zenoh config" if command
                     else "this command reads no Zenoh config")
            raise ConfigError(
                str(args.config), "", "is a Zenoh config file, not a fleet.toml: --config/-C "
                f"takes the fleet.toml (see examples/); {there}"
            ) from None
        raise
    for warning in config_warnings(cfg):
        print(f"fleet {getattr(args, 'command', '')}: warning: {args.config}: {warning}",
              file=sys.stderr)
    return cfg


# -- fleet.toml and Zenoh config files told apart ------------------------------------
# The fleet's file is --config/-C; Zenoh's tools (zenohd, z_sub...) call their own config
# file -c/--config, and that habit hands one to the other. Either mix-up is recognised
# from the file itself and named with the right flag, instead of Zenoh's 3 KB
# deserialization error or a TOML syntax error.

_PEEK_BYTES = 1 << 20  # a config file is a few KB; read no more than this to tell
_FLEET_TABLES = frozenset({"fleet", "robots", "links", "gains", "safety", "survey", "plant",
                           "uwb"})
# top-level keys of a Zenoh config (zenoh's Config), none of them a fleet.toml table
_ZENOH_KEYS = frozenset({"id", "metadata", "mode", "connect", "listen", "open", "scouting",
                         "timestamping", "queries_default_timeout", "routing", "aggregation",
                         "qos", "transport", "adminspace", "namespace", "downsampling",
                         "access_control", "low_pass_filter", "plugins_loading", "plugins"})
_JSON5_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)


def _peek(path: str | os.PathLike[str]) -> str | None:
    try:
        with open(path, "rb") as f:
            return f.read(_PEEK_BYTES).decode("utf-8-sig", errors="replace")
    except OSError:
        return None


def _toml_tables(text: str) -> set[str] | None:
    import tomllib

    try:
        return set(tomllib.loads(text))
    except tomllib.TOMLDecodeError:
        return None


def looks_like_fleet_toml(path: str | os.PathLike[str]) -> bool:
    """``path`` is TOML with ``[fleet]`` or ``[[robots]]`` (a fleet.toml's only required
    part), which no Zenoh config has."""
    text = _peek(path)
    tables = _toml_tables(text) if text is not None else None
    return tables is not None and bool(tables & {"fleet", "robots"})


def looks_like_zenoh_config(path: str | os.PathLike[str]) -> bool:
    """``path`` is a Zenoh config: a JSON5 object, a ``.json5``/``.json``/``.yaml`` file,
    or TOML with Zenoh's top-level keys and no fleet.toml table."""
    if Path(path).suffix.lower() in (".json5", ".json", ".yaml", ".yml"):
        return True
    text = _peek(path)
    if text is None:
        return False
    if _JSON5_COMMENT.sub("", text).lstrip().startswith("{"):
        return True
    tables = _toml_tables(text)
    return tables is not None and bool(tables & _ZENOH_KEYS) and not tables & _FLEET_TABLES


def zenoh_config_file(text: str) -> str:
    """The argparse type of ``-c/--zenoh-config``: the path as given, unless it is a
    fleet.toml (the file is left for Zenoh to read and judge otherwise)."""
    if looks_like_fleet_toml(text):
        raise argparse.ArgumentTypeError(
            f"{text} is a fleet.toml: -c takes a Zenoh config file (json5); fleet.toml goes "
            "to --config/-C"
        )
    return text


def _flag_value(argv: list[str], *names: str) -> str | None:
    """The value given to the option ``names`` in ``argv`` (``-c F``, ``-cF``,
    ``--zenoh-config=F``), if any."""
    for i, token in enumerate(argv):
        if token == "--":
            return None
        for name in names:
            if token == name:
                return argv[i + 1] if i + 1 < len(argv) else ""
            if token.startswith(name + "=") and name.startswith("--"):
                return token[len(name) + 1 :]
            if len(name) == 2 and token.startswith(name) and not token.startswith("--"):
                return token[2:]
    return None


def usage_hint(argv: list[str], message: str, *, takes_zenoh_config: bool) -> str:
    """A hint for argparse's ``message`` about ``argv`` when ``-c`` is the cause: Zenoh's
    habit ``-c fleet.toml``, on a command without ``-c`` or one whose ``-c`` is the Zenoh
    config; "" when there is none."""
    names = ("-c", "--zenoh-config") if takes_zenoh_config else ("-c",)
    value = _flag_value(argv, *names)
    if value is None or "is a fleet.toml" in message:
        return ""
    fleet_file = bool(value) and looks_like_fleet_toml(value)
    if not takes_zenoh_config and ("-c" in message or "--config/-C" in message):
        head = "-c is not a flag of this command"
        if fleet_file:
            return f"{head}: the fleet.toml goes to --config/-C (-C {value})"
        if "--config/-C" in message:
            return f"{head}: the fleet.toml goes to --config/-C (capital C)"
        return f"{head}, which reads no Zenoh config"
    if takes_zenoh_config and "--config/-C" in message and fleet_file:
        return (f"{value} is a fleet.toml: -c takes a Zenoh config file; fleet.toml goes to "
                "--config/-C")
    return ""


# -- output paths ------------------------------------------------------------------


def check_output(path: str | os.PathLike[str], flag: str, *, directory: bool = False) -> Path:
    """``path``, after checking that the command will be able to write it, so that a
    typo fails at once (exit 2, one line naming ``flag``) rather than after the work.

    A file (``directory=False``): not a directory, in a directory that exists, and
    creatable there (an existing file: openable for writing; it is not changed). A
    directory (``directory=True``, created by the command with its parents): an
    existing one writable, or one whose nearest existing parent is a writable
    directory. Writability is tried with a real file, since ``os.access`` says yes to
    root everywhere, /proc included."""
    out = Path(path)
    where = str(path)
    if directory:
        if out.exists() and not out.is_dir():
            raise ConfigError(flag, where, "exists and is not a directory; give a directory")
        base = out
        while not base.exists():
            if base.parent == base:
                break
            base = base.parent
        if not base.is_dir():
            raise ConfigError(flag, where, f"{base} is a file, not a directory; give a "
                              "directory path")
        _try_create(base, flag, where)
        return out
    if out.is_dir():
        raise ConfigError(flag, where, "is a directory; give a file name")
    parent = out.parent
    if not parent.exists():
        raise ConfigError(flag, where, f"the directory {parent} does not exist; create it "
                          "(mkdir -p) or choose another path")
    if not parent.is_dir():
        raise ConfigError(flag, where, f"cannot create its directory: {parent} is a file, "
                          "not a directory")
    if out.exists():
        try:
            # append, so nothing changes; non-blocking, so a FIFO without a reader does
            # not hang the check (ENXIO: it is writable once one opens it)
            os.close(os.open(out, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK))
        except OSError as exc:
            if exc.errno != errno.ENXIO:
                raise ConfigError(flag, where, f"cannot be written: {_why(exc)}") from None
        return out
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:  # appeared meanwhile: whoever made it can write there
        return out
    except OSError as exc:
        raise ConfigError(flag, where, f"cannot be created: {_why(exc)}") from None
    os.close(fd)
    os.unlink(out)
    return out


def _try_create(directory: Path, flag: str, where: str) -> None:
    import tempfile  # here: it pulls in random and shutil, which `fleet --help` needs not

    try:
        fd, probe = tempfile.mkstemp(prefix=".fleet-write-check-", dir=directory)
    except OSError as exc:
        raise ConfigError(flag, where, f"cannot create anything in {directory}: "
                          f"{_why(exc)}") from None
    os.close(fd)
    os.unlink(probe)


def _why(exc: OSError) -> str:
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{exc.strerror}; choose a path you can write"
    if exc.errno == errno.ENOENT:
        return "no files can be made there; choose another path"
    return f"{exc.strerror or exc}; choose another path"


def console(*, stderr: bool = False) -> Console:
    """A rich console on stdout (tables, reports) or stderr (progress, notes)."""
    # rich is imported here, not at the top, so that `fleet --help` does not load it.
    from rich.console import Console

    return Console(stderr=stderr)


# Physical JSON keys named before their names carried a unit, and the name with it. The
# old name stays beside the new one, same value, for one release (docs/reference.md,
# "Keys with units"); emit_json(..., units=True) adds the new names in every map of the
# output where the old ones occur.
UNIT_KEYS: dict[str, str] = {
    # fleet analyze, fleet ping, fleet monitor
    "max_delay": "max_delay_s",
    "paper_tau_max": "paper_tau_max_s",
    "exact_tau_max": "exact_tau_max_s",
    "k1_limit": "k1_limit_per_s2",
    "k1_limit_paper": "k1_limit_paper_per_s2",
    "rightmost_real": "rightmost_real_per_s",
    "rightmost_imag": "rightmost_imag_rad_s",
    "margin_frequency": "margin_frequency_rad_s",
    "min_decay": "min_decay_per_s",
    "max_speed": "max_speed_mps",
    # fleet sim
    "position_spread": "position_spread_m",
    "initial_position_spread": "initial_position_spread_m",
    "velocity_spread": "velocity_spread_mps",
    "threshold": "threshold_m",
    "t_end": "t_end_s",
    "duration": "duration_s",
    "dt": "dt_s",
    "measurement_sigma": "measurement_sigma_m",
}


def with_unit_keys(obj: Any) -> Any:
    """``obj`` with every map's :data:`UNIT_KEYS` also under the name with its unit,
    right after the old one (a copy: the caller's maps are left alone)."""
    if isinstance(obj, list):
        return [with_unit_keys(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    out: dict[str, Any] = {}
    for key, value in obj.items():
        out[key] = with_unit_keys(value)
        new = UNIT_KEYS.get(key)
        if new is not None and new not in obj:
            out[new] = out[key]
    return out


def emit_json(obj: dict[str, Any], *, units: bool = False) -> None:
    """One JSON object on stdout; ``units``: with :func:`with_unit_keys`."""
    sys.stdout.write(
        json.dumps(with_unit_keys(obj) if units else obj, indent=2, allow_nan=False) + "\n"
    )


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


def zenoh_from_args(args: argparse.Namespace, cfg: FleetConfig | None) -> Any:
    """The Zenoh config from :func:`add_zenoh_flags`' flags: for a tool (ping, monitor),
    ``--endpoints`` connects to every agent listed, scouting off, as the demo's own
    observer does; otherwise the [zenoh] section and Zenoh's flags. ``cfg`` None (``fleet
    record`` without a fleet.toml): the [zenoh] section's defaults (security "none")."""
    import zenoh

    from fleet.config import ZenohSection
    from fleet.net.bus import isolated_config, zenoh_config

    section = cfg.zenoh if cfg is not None else ZenohSection()
    try:
        if getattr(args, "endpoints", None):
            agents = list(read_endpoints(args.endpoints).values())
            if section.security == "none":
                return isolated_config(["tcp/127.0.0.1:0"], [*agents, *args.connect])
            # a TLS or usrpwd fleet: the same wiring, as the operator identity, on an
            # endpoint of the fleet's own protocol
            proto = agents[0].split("/", 1)[0] if agents else "tls"
            return zenoh_config(
                section, listen=(f"{proto}/127.0.0.1:0",), connect=(*agents, *args.connect),
                multicast_scouting=False, gossip_scouting=False, fleet=cfg,
            )
        return zenoh_config(
            section,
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


def read_endpoints(path: str) -> dict[str, str]:
    """An endpoints.json (``fleet demo --out DIR`` writes ``DIR/endpoints.json``): robot
    id -> its agent's Zenoh endpoint; FleetError naming ``--endpoints`` if it is none."""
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
    return dict(robots)
