"""``fleet``: the parser of every command group, and the one place that turns errors
into exit codes.

Each subcommand is a ``cmd_*`` function of its group's module taking the parsed
arguments; the work itself is in library modules (``fleet.analysis.analyze``,
``fleet.analysis.sim``, ...) that tests call directly, and the group modules are the
only ones that print. Building the parser imports no library module and nothing heavy
(pydantic, rich, numpy, zenoh...): each command imports what it uses when it runs, so
that ``fleet --help`` and the light commands start quickly. Exit codes: see
:mod:`fleet.cli.common`.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import os
import signal
import sys
import traceback
from collections.abc import Sequence
from typing import Any

from fleet import __version__
from fleet.cli import analysis, ops, record, runtime, security
from fleet.cli.common import (
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    usage_hint,
    zenoh_config_file,
)
from fleet.errors import ConfigError, FleetError

__all__ = ["build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    """argparse that keeps its usage errors to one line (exit status 2), with a hint
    when Zenoh's habit ``-c FILE`` is the cause (:func:`~fleet.cli.common.usage_hint`)."""

    _argv: list[str] | None = None
    commands: dict[str, _Parser] | None = None  # the top parser's: name -> its parser

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        # kept for error(): a subcommand's parser is handed the arguments after its name
        self._argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> Any:  # argparse's signature returns NoReturn
        hint = usage_hint(self._argv or [], message,
                          takes_zenoh_config="-c" in self._option_string_actions)
        more = f"; {hint}" if hint else ""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}{more} (see {self.prog} --help)\n")


def build_parser() -> _Parser:
    parser = _Parser(
        prog="fleet",
        description="omnifleet: formation control of omnidirectional robots by "
        "second-order consensus under delay and noise.",
    )
    parser.add_argument("--version", action="version", version=f"omnifleet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    # In this order, the order `fleet --help` lists the commands in.
    for group in (analysis, runtime, ops, record, security):
        group.add_parsers(sub)
    parser.commands = sub.choices
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # argparse's parse_args reports these as the top parser ("fleet: error: ..."); the
        # command's own parser names the command and knows its flags (the -c hint)
        command = (parser.commands or {}).get(getattr(args, "command", None) or "", parser)
        command.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    # `kill -USR1 <pid>` prints every thread's stack to stderr: what a process that
    # does not stop is waiting for, without a debugger on the robot (not where stderr
    # is no file, as when main() runs inside another program that captures it)
    with contextlib.suppress(OSError, ValueError, AttributeError):
        faulthandler.register(signal.SIGUSR1, file=sys.stderr.fileno(), all_threads=True)
    zenoh_file = getattr(args, "zenoh_config", None)
    if zenoh_file:
        # add_zenoh_flags checks its -c as it parses; a command's own -c (fleet router's)
        # is checked here, so that no command hands a fleet.toml to Zenoh
        try:
            zenoh_config_file(zenoh_file)
        except argparse.ArgumentTypeError as exc:
            print(f"fleet {args.command}: error: argument -c/--zenoh-config: {exc} (see "
                  f"fleet {args.command} --help)", file=sys.stderr)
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
        return EXIT_INTERRUPTED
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
