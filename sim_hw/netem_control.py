"""Run-time control of :mod:`sim_hw.netem` proxies: a JSON-lines socket and a CLI.

Why: the emulated fleet puts a :class:`~sim_hw.netem.Proxy` on every link, and an
experiment (or a person watching the demo) needs to change a link's delay, cut it
and restore it while the fleet runs, from another process. :class:`ControlServer`
serves the proxies of one run on a loopback TCP port; :func:`control` is the client
and ``python -m sim_hw.netem_control`` the command line on top of it.

Protocol: one JSON object per line (UTF-8, ``\\n``-terminated, at most 64 KiB) in,
exactly one JSON object per line out, in order, on one connection as long as the
client likes. Links are named by the caller of :class:`ControlServer` (e.g.
``"r1-r2"``); ``"link": "*"`` means every link for ``set``, ``cut`` and ``restore``.

- ``{"cmd": "list"}`` -> ``{"ok": true, "links": {NAME: LINK}}``, where ``LINK`` is
  ``{"cut": bool, "forward": IMP, "backward": IMP, "stats": STATS, "endpoint":
  "tcp/HOST:PORT" or null}``; ``IMP`` holds the fields of
  :class:`~sim_hw.netem.Impairment` and ``STATS`` those of
  :class:`~sim_hw.netem.ProxyStats`.
- ``{"cmd": "set", "link": NAME, "forward": {FIELD: VALUE, ...}, "backward": {...}}``
  changes the given fields only (either direction may be left out, not both); the
  new impairment is validated as a whole before any link is changed.
- ``{"cmd": "cut", "link": NAME, "drop": false}``: stop forwarding (``drop``: also
  reset the live connections). ``{"cmd": "restore", "link": NAME}``: forward again.

``set``, ``cut`` and ``restore`` reply like ``list`` with the links they touched.
A bad request (not JSON, unknown command, link, field or key, bad value) gets
``{"ok": false, "error": "..."}``: one line naming the input and the fix; the
connection and the server keep going. Requests are served one at a time by one
thread, so a partial ``set`` never races another. The transport is
:class:`sim_hw.jsonl_control.JsonLinesServer`, shared with the emulator's control
socket (:mod:`sim_hw.emulator_control`).

The server listens on loopback only: it has no authentication, and anyone who can
reach it can cut the fleet's links. A run writes its address to a control file
(``{"netem_control": "127.0.0.1:PORT"}``, see :func:`write_control_file`) that the
CLI reads with ``--control-file``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from sim_hw.jsonl_control import (
    MAX_CLIENTS,
    MAX_LINE,
    ControlError,
    JsonLinesServer,
    JsonObject,
    RequestError,
    UsageError,
    add_target_options,
    command_of,
    parse_address,
    read_address_file,
    run_cli,
    write_address_file,
    write_json_atomic,
)
from sim_hw.jsonl_control import request as send_request
from sim_hw.jsonl_control import short as _short
from sim_hw.netem import Impairment, Proxy

__all__ = [
    "MAX_CLIENTS",
    "MAX_LINE",
    "ControlError",
    "ControlServer",
    "control",
    "main",
    "parse_address",
    "read_control_file",
    "write_control_file",
    "write_json_atomic",
]

ALL_LINKS = "*"
CONTROL_FILE_KEY = "netem_control"
_IMPAIRMENT_FIELDS = tuple(f.name for f in dataclasses.fields(Impairment))
_KEYS: dict[str, frozenset[str]] = {
    "list": frozenset({"cmd"}),
    "set": frozenset({"cmd", "link", "forward", "backward"}),
    "cut": frozenset({"cmd", "link", "drop"}),
    "restore": frozenset({"cmd", "link"}),
}


# --------------------------------------------------------------------- server


class ControlServer(JsonLinesServer):
    """Serve run-time control of ``proxies`` on ``host``:``port`` (loopback only).

    ``port=0`` picks a free port; read :attr:`port` or :attr:`address` after
    :meth:`start`. The proxies are not started or stopped here. The transport (lines,
    errors, clients) is :class:`~sim_hw.jsonl_control.JsonLinesServer`'s.
    """

    def __init__(
        self, proxies: Mapping[str, Proxy], host: str = "127.0.0.1", port: int = 0
    ) -> None:
        for name in proxies:
            if not isinstance(name, str) or not name or name == ALL_LINKS:
                raise ValueError(
                    f"link name {name!r} is not usable: give a non-empty string other "
                    f"than {ALL_LINKS!r}"
                )
        super().__init__(self.handle, name="netem_control", host=host, port=port)
        self._proxies = dict(proxies)

    def handle(self, request: object) -> JsonObject:
        """Carry out one decoded request; returns the reply without ``"ok"``.

        Raises :class:`RequestError` for a bad request (nothing changed then).
        Called on the server thread; exposed for tests and in-process callers.
        """
        cmd = command_of(request, _KEYS)
        assert isinstance(request, dict)
        if cmd == "list":
            return {"links": {name: _describe(p) for name, p in self._proxies.items()}}
        names = self._links(cmd, request.get("link"))
        if cmd == "set":
            self._set(names, request)
        elif cmd == "cut":
            drop = request.get("drop", False)
            if not isinstance(drop, bool):
                raise RequestError(f"cut: drop must be true or false, got {_short(drop)}")
            for name in names:
                self._proxies[name].cut(drop=drop)
        else:
            for name in names:
                self._proxies[name].restore()
        return {"links": {name: _describe(self._proxies[name]) for name in names}}

    def _links(self, cmd: str, link: object) -> list[str]:
        known = ", ".join(self._proxies) or "(none)"
        if link is None:
            raise RequestError(
                f'{cmd}: no "link"; give a link name ({known}) or "{ALL_LINKS}" for all'
            )
        if link == ALL_LINKS:
            return list(self._proxies)
        if not isinstance(link, str) or link not in self._proxies:
            raise RequestError(
                f'{cmd}: unknown link {_short(link)}; known links: {known} (or "{ALL_LINKS}")'
            )
        return [link]

    def _set(self, names: list[str], request: JsonObject) -> None:
        changes: dict[str, JsonObject] = {}
        for direction in ("forward", "backward"):
            if direction in request:
                changes[direction] = _impairment_changes(direction, request[direction])
        if not changes:
            raise RequestError(
                'set: nothing to change; give "forward" and/or "backward", e.g. '
                '{"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": 30}}'
            )
        # Build every new impairment first, so that a bad value changes no link.
        planned: list[tuple[Proxy, Impairment | None, Impairment | None]] = []
        for name in names:
            proxy = self._proxies[name]
            new: dict[str, Impairment | None] = {"forward": None, "backward": None}
            for direction, fields in changes.items():
                current = _current(proxy, direction == "forward")
                try:
                    new[direction] = dataclasses.replace(current, **fields)
                except ValueError as exc:
                    raise RequestError(
                        f"set: {name} {direction}: {exc}; nothing was changed"
                    ) from None
            planned.append((proxy, new["forward"], new["backward"]))
        for proxy, forward, backward in planned:
            proxy.set(forward=forward, backward=backward)


def _impairment_changes(direction: str, fields: object) -> JsonObject:
    """Check the shape and types of a ``set`` direction; the ranges are Impairment's."""
    if not isinstance(fields, dict):
        raise RequestError(
            f"set: {direction} must be an object of impairment fields, got {_short(fields)}; "
            f'e.g. "{direction}": {{"delay_ms": 30}}'
        )
    out: JsonObject = {}
    for key, value in fields.items():
        if key not in _IMPAIRMENT_FIELDS:
            raise RequestError(
                f"set: unknown field {_short(key)} in {direction}; fields are "
                f"{', '.join(_IMPAIRMENT_FIELDS)}"
            )
        where = f"set: {direction}.{key}"
        if key == "jitter_dist":
            if value not in ("uniform", "normal"):
                raise RequestError(f'{where} must be "uniform" or "normal", got {_short(value)}')
            out[key] = value
            continue
        if value is None and key == "bandwidth":
            out[key] = None
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            hint = " or null (unlimited)" if key == "bandwidth" else ""
            raise RequestError(f"{where} must be a number{hint}, got {_short(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise RequestError(f"{where} is too large: {_short(value)}") from None
        if not math.isfinite(number):
            raise RequestError(f"{where} must be finite, got {_short(value)}")
        out[key] = number
    return out


def _current(proxy: Proxy, forward: bool) -> Impairment:
    return proxy.impairments()[0 if forward else 1]


def _describe(proxy: Proxy) -> JsonObject:
    try:
        endpoint: str | None = proxy.endpoint
    except RuntimeError:  # not started yet
        endpoint = None
    return {
        "cut": proxy.is_cut,
        "forward": dataclasses.asdict(_current(proxy, True)),
        "backward": dataclasses.asdict(_current(proxy, False)),
        "stats": dataclasses.asdict(proxy.stats()),
        "endpoint": endpoint,
    }




# --------------------------------------------------------------------- client


def control(
    address: tuple[str, int], request_obj: Mapping[str, Any], timeout_s: float = 2.0
) -> JsonObject:
    """Send one request to the server at ``address`` and return its reply.

    A reply with ``"ok": false`` is returned, not raised. Raises :class:`OSError`
    (e.g. ``ConnectionRefusedError``, ``TimeoutError``) when the server cannot be
    reached or does not answer within ``timeout_s``, and :class:`ControlError`
    when its answer is not a JSON object.
    """
    return send_request(address, request_obj, timeout_s, what="a netem control server")


def write_control_file(path: str | os.PathLike[str], address: tuple[str, int]) -> None:
    """Write ``{"netem_control": "HOST:PORT"}`` to ``path`` (atomically, via rename)."""
    write_address_file(path, CONTROL_FILE_KEY, address)


def read_control_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """The ``(host, port)`` in a control file; :class:`ControlError` saying what is wrong."""
    return read_address_file(path, CONTROL_FILE_KEY, "netem.json")


# ------------------------------------------------------------------------ CLI


def _bandwidth(text: str) -> float | None:
    if text.strip().lower() in ("none", "unlimited", "off"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of bytes/s or 'none'") from None


def _add_target_options(parser: argparse.ArgumentParser, default: Any) -> None:
    add_target_options(
        parser, default, timeout_s=2.0,
        file_help='a JSON file {"netem_control": "HOST:PORT"}, e.g. a run\'s DIR/netem.json',
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sim_hw.netem_control",
        description="Show and change the emulated links of a running fleet "
        "(the netem proxies behind a control server).",
        epilog='Use "*" as LINK for every link (quote it for the shell).',
    )
    _add_target_options(parser, None)
    sub = parser.add_subparsers(dest="cmd", metavar="COMMAND", required=True)

    def command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        _add_target_options(p, argparse.SUPPRESS)
        return p

    command("list", "show every link: cut or up, impairments, traffic counters")
    p = command("set", "change a link's impairments (fields not given keep their value)")
    p.add_argument("link", metavar="LINK", help='link name, e.g. r1-r2, or "*" for all')
    p.add_argument("--delay-ms", type=float, metavar="MS", help="fixed delay (ms)")
    p.add_argument("--jitter-ms", type=float, metavar="MS", help="jitter half-width (ms)")
    p.add_argument("--jitter-dist", choices=("uniform", "normal"), help="jitter distribution")
    p.add_argument("--loss", type=float, metavar="P", help="probability a chunk stalls (0..1)")
    p.add_argument("--stall-ms", type=float, metavar="MS", help="how long a lost chunk stalls")
    p.add_argument(
        "--bandwidth",
        type=_bandwidth,
        metavar="B",
        default=argparse.SUPPRESS,
        help="bottleneck in bytes/s, or 'none' for unlimited",
    )
    p.add_argument(
        "--direction",
        choices=("forward", "backward", "both"),
        default="both",
        help="forward: client to target; backward: the replies (default both)",
    )
    p = command("cut", "stop forwarding on a link (bytes are held until restore)")
    p.add_argument("link", metavar="LINK", help='link name, or "*" for all')
    p.add_argument(
        "--drop", action="store_true", help="also reset the live connections, as a dead link"
    )
    p = command("restore", "forward again on a cut link; held bytes that are due go at once")
    p.add_argument("link", metavar="LINK", help='link name, or "*" for all')
    return parser


def _request(args: argparse.Namespace) -> JsonObject:
    if args.cmd == "list":
        return {"cmd": "list"}
    if args.cmd == "cut":
        return {"cmd": "cut", "link": args.link, "drop": args.drop}
    if args.cmd == "restore":
        return {"cmd": "restore", "link": args.link}
    fields: JsonObject = {
        name: getattr(args, name)
        for name in ("delay_ms", "jitter_ms", "jitter_dist", "loss", "stall_ms")
        if getattr(args, name) is not None
    }
    if hasattr(args, "bandwidth"):
        fields["bandwidth"] = args.bandwidth
    if not fields:
        raise UsageError(
            "set: nothing to change; give --delay-ms, --jitter-ms, --loss, --bandwidth, ..."
        )
    request: JsonObject = {"cmd": "set", "link": args.link}
    for direction in ("forward", "backward"):
        if args.direction in (direction, "both"):
            request[direction] = dict(fields)
    return request


def _fmt_num(value: float) -> str:
    return f"{value:g}"


def _fmt_impairment(imp: Mapping[str, Any]) -> str:
    parts = []
    if imp.get("delay_ms"):
        parts.append(f"{_fmt_num(imp['delay_ms'])} ms")
    if imp.get("jitter_ms"):
        dist = "" if imp.get("jitter_dist") == "uniform" else f" {imp.get('jitter_dist')}"
        parts.append(f"±{_fmt_num(imp['jitter_ms'])} ms{dist}")
    if imp.get("loss"):
        parts.append(f"loss {_fmt_num(100 * imp['loss'])}% (stall {_fmt_num(imp['stall_ms'])} ms)")
    if imp.get("bandwidth") is not None:
        parts.append(f"{_fmt_num(imp['bandwidth'])} B/s")
    return ", ".join(parts) or "-"


def _table(links: Mapping[str, Any]) -> str:
    header = ("LINK", "STATE", "FORWARD", "BACKWARD", "BYTES FWD/BWD", "CONN", "ENDPOINT")
    rows = [header]
    for name, link in links.items():
        stats = link.get("stats", {})
        rows.append(
            (
                name,
                "CUT" if link.get("cut") else "up",
                _fmt_impairment(link.get("forward", {})),
                _fmt_impairment(link.get("backward", {})),
                f"{stats.get('bytes_forward', 0)}/{stats.get('bytes_backward', 0)}",
                f"{stats.get('active', 0)}/{stats.get('connections', 0)}",
                str(link.get("endpoint") or "-"),
            )
        )
    if len(rows) == 1:
        return "no links"
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
        for row in rows
    )


def _show(args: argparse.Namespace, reply: JsonObject) -> None:
    links = reply.get("links", {})
    if args.cmd == "list":
        print(_table(links))
        return
    for name, link in links.items():
        state = "CUT" if link.get("cut") else "up"
        print(
            f"{name}: {state}; forward {_fmt_impairment(link.get('forward', {}))}; "
            f"backward {_fmt_impairment(link.get('backward', {}))}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status (0 ok, 1 server error or unreachable, 2 usage)."""
    return run_cli(_parser(), argv, _request, read_control_file, 2.0, _show)


if __name__ == "__main__":
    sys.exit(main())
