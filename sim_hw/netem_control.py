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
thread, so a partial ``set`` never races another.

The server listens on loopback only: it has no authentication, and anyone who can
reach it can cut the fleet's links. A run writes its address to a control file
(``{"netem_control": "127.0.0.1:PORT"}``, see :func:`write_control_file`) that the
CLI reads with ``--control-file``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import ipaddress
import json
import logging
import math
import os
import selectors
import socket
import sys
import tempfile
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from sim_hw.netem import Impairment, Proxy, nonblocking_listener

__all__ = [
    "ControlError",
    "ControlServer",
    "control",
    "main",
    "parse_address",
    "read_control_file",
    "write_control_file",
]

logger = logging.getLogger(__name__)

ALL_LINKS = "*"
CONTROL_FILE_KEY = "netem_control"
# Longest request line; a longer one is answered with an error and skipped.
MAX_LINE = 64 * 1024
# Control connections open at once; one more is told so and closed.
MAX_CLIENTS = 16
# Replies a client has not read yet before the server stops reading its requests.
_MAX_PENDING_OUT = 1024 * 1024
# Longest reply the client accepts (a list of many links is well under this).
_MAX_REPLY = 16 * 1024 * 1024
_JOIN_TIMEOUT_S = 5.0
_IMPAIRMENT_FIELDS = tuple(f.name for f in dataclasses.fields(Impairment))
_FLOAT_FIELDS = ("delay_ms", "jitter_ms", "loss", "stall_ms")
_COMMANDS = ("list", "set", "cut", "restore")
_KEYS: dict[str, frozenset[str]] = {
    "list": frozenset({"cmd"}),
    "set": frozenset({"cmd", "link", "forward", "backward"}),
    "cut": frozenset({"cmd", "link", "drop"}),
    "restore": frozenset({"cmd", "link"}),
}

JsonObject = dict[str, Any]


class ControlError(Exception):
    """The control server or its control file could not be used (message says why)."""


class _RequestError(Exception):
    """A bad request; the message is the reply's one-line ``error``."""


def _short(value: object, limit: int = 60) -> str:
    """``repr``-like text of a value from a request, cut short for an error line."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------- server


@dataclasses.dataclass
class _Client:
    sock: socket.socket
    inbuf: bytearray = dataclasses.field(default_factory=bytearray)
    outbuf: bytearray = dataclasses.field(default_factory=bytearray)
    discarding: bool = False  # inside an over-long line: skip up to its newline
    eof: bool = False  # the client shut its side down: answer, then close


class ControlServer:
    """Serve run-time control of ``proxies`` on ``host``:``port`` (loopback only).

    ``port=0`` picks a free port; read :attr:`port` or :attr:`address` after
    :meth:`start`. The proxies are not started or stopped here.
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
        if not _is_loopback(host):
            raise ValueError(
                f"control host {host!r} is not a loopback address: the control socket "
                "has no authentication, so bind it to 127.0.0.1 (or ::1)"
            )
        self._proxies = dict(proxies)
        self._bind = (host, port)
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._clients: dict[socket.socket, _Client] = {}
        self._port: int | None = None
        self._started = False
        self._stopped = False
        self._lock = threading.Lock()

    # ---------------------------------------------------------- lifecycle

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the control server has no port before start()")
        return self._port

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` to pass to :func:`control` or :func:`write_control_file`."""
        return (self._bind[0], self.port)

    def start(self) -> Self:
        """Listen and serve in a daemon thread; returns self."""
        with self._lock:
            if self._started:
                raise RuntimeError(
                    "the control server was already started (a stopped one cannot restart)"
                )
            self._started = True
        listener = nonblocking_listener(self._bind, MAX_CLIENTS)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread = threading.Thread(
            target=self._serve, name=f"netem_control-{self._port}", daemon=True
        )
        self._thread.start()
        logger.debug("netem control on %s:%d for %s", *self.address, ", ".join(self._proxies))
        return self

    def stop(self) -> None:
        """Stop serving, close every socket and join the thread (idempotent)."""
        with self._lock:
            if self._stopped or not self._started:
                self._stopped = True
                return
            self._stopped = True
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(_JOIN_TIMEOUT_S)
            if self._thread.is_alive():
                logger.warning("netem control thread did not stop")
                return  # it still uses the sockets; they go with the process
        for client in list(self._clients.values()):
            client.sock.close()
        self._clients.clear()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()

    def __enter__(self) -> Self:
        return self if self._started else self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ------------------------------------------------------------- I/O loop

    def _serve(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._listener, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while True:
                for key, mask in sel.select():
                    if key.fileobj is self._wake_r:
                        return
                    if key.fileobj is self._listener:
                        self._accept(sel)
                        continue
                    client: _Client = key.data
                    try:
                        if mask & selectors.EVENT_READ:
                            self._on_readable(client)
                        if mask & selectors.EVENT_WRITE or client.outbuf:
                            self._flush(client)
                            self._take_lines(client)
                            self._flush(client)
                    except OSError as exc:
                        logger.debug("netem control client: %s", exc)
                        self._drop(sel, client)
                        continue
                    except Exception:
                        logger.exception("netem control client failed")
                        self._drop(sel, client)
                        continue
                    self._update(sel, client)

    def _accept(self, sel: selectors.BaseSelector) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                logger.exception("netem control: accept failed")
                return
            if len(self._clients) >= MAX_CLIENTS:
                reply = _error(f"too many control connections ({MAX_CLIENTS}): close one and retry")
                with contextlib.suppress(OSError):
                    sock.setblocking(False)
                    sock.send(reply)
                sock.close()
                continue
            sock.setblocking(False)
            client = _Client(sock)
            self._clients[sock] = client
            sel.register(sock, selectors.EVENT_READ, client)

    def _on_readable(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        if not data:
            client.eof = True
            # A last request without its newline (e.g. ``printf ... | nc``) counts too.
            if client.inbuf and not client.discarding:
                client.inbuf += b"\n"
        client.inbuf += data
        self._take_lines(client)

    def _take_lines(self, client: _Client) -> None:
        while len(client.outbuf) < _MAX_PENDING_OUT:
            nl = client.inbuf.find(b"\n")
            if nl < 0:
                if len(client.inbuf) > MAX_LINE:
                    if not client.discarding:
                        client.outbuf += _too_long()
                        client.discarding = True
                    client.inbuf.clear()
                return
            line = bytes(client.inbuf[:nl])
            del client.inbuf[: nl + 1]
            if client.discarding:
                client.discarding = False
                continue
            if len(line) > MAX_LINE:
                client.outbuf += _too_long()
                continue
            reply = self._handle_line(line)
            if reply is not None:
                client.outbuf += reply

    def _flush(self, client: _Client) -> None:
        while client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                return
            del client.outbuf[:sent]

    def _update(self, sel: selectors.BaseSelector, client: _Client) -> None:
        if client.eof and not client.outbuf and b"\n" not in client.inbuf:
            self._drop(sel, client)
            return
        events = 0
        if not client.eof and len(client.outbuf) < _MAX_PENDING_OUT:
            events |= selectors.EVENT_READ
        if client.outbuf:
            events |= selectors.EVENT_WRITE
        if events == 0:  # nothing to wait for (cannot happen, but never hang)
            self._drop(sel, client)
            return
        sel.modify(client.sock, events, client)

    def _drop(self, sel: selectors.BaseSelector, client: _Client) -> None:
        with contextlib.suppress(KeyError, ValueError):
            sel.unregister(client.sock)
        self._clients.pop(client.sock, None)
        client.sock.close()

    # ------------------------------------------------------------ requests

    def _handle_line(self, line: bytes) -> bytes | None:
        text = line.decode("utf-8", errors="replace").strip()
        if not text:
            return None  # blank lines are not requests
        try:
            request = json.loads(text)
        except ValueError as exc:
            return _error(
                f"request {_short(text)} is not JSON ({exc}); send one JSON object "
                'per line, e.g. {"cmd": "list"}'
            )
        try:
            return _encode({"ok": True, **self.handle(request)})
        except _RequestError as exc:
            return _error(str(exc))
        except Exception as exc:
            logger.exception("netem control: request %s failed", _short(request))
            return _error(f"internal error on {_short(request)}: {exc!r}; see the server log")

    def handle(self, request: object) -> JsonObject:
        """Carry out one decoded request; returns the reply without ``"ok"``.

        Raises :class:`_RequestError` for a bad request (nothing changed then).
        Called on the server thread; exposed for tests and in-process callers.
        """
        if not isinstance(request, dict):
            raise _RequestError(
                f'request {_short(request)} is not a JSON object; send e.g. {{"cmd": "list"}}'
            )
        cmd = request.get("cmd")
        if cmd not in _COMMANDS:
            what = 'has no "cmd"' if cmd is None else f"has unknown cmd {_short(cmd)}"
            raise _RequestError(f"request {what}; use one of {', '.join(_COMMANDS)}")
        assert isinstance(cmd, str)
        extra = sorted(set(request) - _KEYS[cmd])
        if extra:
            raise _RequestError(
                f"{cmd}: unknown key(s) {', '.join(map(_short, extra))}; "
                f"{cmd} takes {', '.join(sorted(_KEYS[cmd]))}"
            )
        if cmd == "list":
            return {"links": {name: _describe(p) for name, p in self._proxies.items()}}
        names = self._links(cmd, request.get("link"))
        if cmd == "set":
            self._set(names, request)
        elif cmd == "cut":
            drop = request.get("drop", False)
            if not isinstance(drop, bool):
                raise _RequestError(f"cut: drop must be true or false, got {_short(drop)}")
            for name in names:
                self._proxies[name].cut(drop=drop)
        else:
            for name in names:
                self._proxies[name].restore()
        return {"links": {name: _describe(self._proxies[name]) for name in names}}

    def _links(self, cmd: str, link: object) -> list[str]:
        known = ", ".join(self._proxies) or "(none)"
        if link is None:
            raise _RequestError(
                f'{cmd}: no "link"; give a link name ({known}) or "{ALL_LINKS}" for all'
            )
        if link == ALL_LINKS:
            return list(self._proxies)
        if not isinstance(link, str) or link not in self._proxies:
            raise _RequestError(
                f'{cmd}: unknown link {_short(link)}; known links: {known} (or "{ALL_LINKS}")'
            )
        return [link]

    def _set(self, names: list[str], request: JsonObject) -> None:
        changes: dict[str, JsonObject] = {}
        for direction in ("forward", "backward"):
            if direction in request:
                changes[direction] = _impairment_changes(direction, request[direction])
        if not changes:
            raise _RequestError(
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
                    raise _RequestError(
                        f"set: {name} {direction}: {exc}; nothing was changed"
                    ) from None
            planned.append((proxy, new["forward"], new["backward"]))
        for proxy, forward, backward in planned:
            proxy.set(forward=forward, backward=backward)


def _impairment_changes(direction: str, fields: object) -> JsonObject:
    """Check the shape and types of a ``set`` direction; the ranges are Impairment's."""
    if not isinstance(fields, dict):
        raise _RequestError(
            f"set: {direction} must be an object of impairment fields, got {_short(fields)}; "
            f'e.g. "{direction}": {{"delay_ms": 30}}'
        )
    out: JsonObject = {}
    for key, value in fields.items():
        if key not in _IMPAIRMENT_FIELDS:
            raise _RequestError(
                f"set: unknown field {_short(key)} in {direction}; fields are "
                f"{', '.join(_IMPAIRMENT_FIELDS)}"
            )
        where = f"set: {direction}.{key}"
        if key == "jitter_dist":
            if value not in ("uniform", "normal"):
                raise _RequestError(f'{where} must be "uniform" or "normal", got {_short(value)}')
            out[key] = value
            continue
        if value is None and key == "bandwidth":
            out[key] = None
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            hint = " or null (unlimited)" if key == "bandwidth" else ""
            raise _RequestError(f"{where} must be a number{hint}, got {_short(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise _RequestError(f"{where} is too large: {_short(value)}") from None
        if not math.isfinite(number):
            raise _RequestError(f"{where} must be finite, got {_short(value)}")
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


def _encode(reply: JsonObject) -> bytes:
    return json.dumps(reply, allow_nan=False).encode() + b"\n"


def _error(message: str) -> bytes:
    return _encode({"ok": False, "error": " ".join(message.split())})


def _too_long() -> bytes:
    return _error(f"request line longer than {MAX_LINE} bytes; send one short JSON object per line")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --------------------------------------------------------------------- client


def control(
    address: tuple[str, int], request: Mapping[str, Any], timeout_s: float = 2.0
) -> JsonObject:
    """Send one request to the server at ``address`` and return its reply.

    A reply with ``"ok": false`` is returned, not raised. Raises :class:`OSError`
    (e.g. ``ConnectionRefusedError``, ``TimeoutError``) when the server cannot be
    reached or does not answer within ``timeout_s``, and :class:`ControlError`
    when its answer is not a JSON object.
    """
    line = json.dumps(dict(request), allow_nan=False).encode() + b"\n"
    with socket.create_connection(address, timeout=timeout_s) as sock:
        sock.sendall(line)
        buf = bytearray()
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise ControlError(
                    f"control server {_format_address(address)} closed the connection "
                    "without a reply"
                )
            buf += chunk
            if len(buf) > _MAX_REPLY:
                raise ControlError(
                    f"control server {_format_address(address)} sent a reply over "
                    f"{_MAX_REPLY} bytes"
                )
    text = bytes(buf[: buf.index(b"\n")]).decode("utf-8", errors="replace")
    try:
        reply = json.loads(text)
    except ValueError:
        reply = None
    if not isinstance(reply, dict):
        raise ControlError(
            f"{_format_address(address)} answered {_short(text)}, not a JSON object: "
            "is it a netem control server?"
        )
    return reply


def parse_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (``"[::1]:PORT"`` for IPv6) as ``(host, port)``; ValueError if not."""
    host, sep, port_text = text.strip().rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(f"address {text!r} is not HOST:PORT, e.g. 127.0.0.1:7447")
    return host, int(port_text)


def _format_address(address: tuple[str, int]) -> str:
    host, port = address
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def write_json_atomic(path: str | os.PathLike[str], obj: Mapping[str, Any]) -> None:
    """Write ``obj`` as JSON so that readers see no file or all of it (temp file, rename)."""
    target = Path(path)
    text = json.dumps(obj, indent=2) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or Path("."))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_control_file(path: str | os.PathLike[str], address: tuple[str, int]) -> None:
    """Write ``{"netem_control": "HOST:PORT"}`` to ``path`` (atomically, via rename)."""
    write_json_atomic(path, {CONTROL_FILE_KEY: _format_address(address)})


def read_control_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """The ``(host, port)`` in a control file; :class:`ControlError` saying what is wrong."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ControlError(
            f"control file {os.fspath(path)} does not exist: is the run started, and is "
            "this its netem.json?"
        ) from None
    except OSError as exc:
        raise ControlError(
            f"cannot read control file {os.fspath(path)}: {exc.strerror or exc}"
        ) from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ControlError(f"control file {os.fspath(path)} is not JSON ({exc})") from None
    value = data.get(CONTROL_FILE_KEY) if isinstance(data, dict) else None
    if not isinstance(value, str):
        raise ControlError(
            f'control file {os.fspath(path)} has no "{CONTROL_FILE_KEY}": "HOST:PORT" entry'
        )
    try:
        return parse_address(value)
    except ValueError as exc:
        raise ControlError(f"control file {os.fspath(path)}: {exc}") from None


# ------------------------------------------------------------------------ CLI


class _UsageError(Exception):
    pass


def _bandwidth(text: str) -> float | None:
    if text.strip().lower() in ("none", "unlimited", "off"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of bytes/s or 'none'") from None


def _add_target_options(parser: argparse.ArgumentParser, default: Any) -> None:
    # On the main parser and on every subcommand, so that both ``--address A list``
    # and ``list --address A`` work; the subcommands' defaults are SUPPRESS so that
    # they do not overwrite a value given before the subcommand.
    parser.add_argument(
        "--address",
        metavar="HOST:PORT",
        default=default,
        help="the control server's address (e.g. 127.0.0.1:7500)",
    )
    parser.add_argument(
        "--control-file",
        metavar="FILE",
        default=default,
        help='a JSON file {"netem_control": "HOST:PORT"}, e.g. a run\'s DIR/netem.json',
    )
    parser.add_argument(
        "--json", action="store_true", default=default, help="print the raw JSON reply"
    )
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=float,
        default=default,
        help="seconds to wait for the server (default 2)",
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
        raise _UsageError(
            "set: nothing to change; give --delay-ms, --jitter-ms, --loss, --bandwidth, ..."
        )
    request: JsonObject = {"cmd": "set", "link": args.link}
    for direction in ("forward", "backward"):
        if args.direction in (direction, "both"):
            request[direction] = dict(fields)
    return request


def _address(args: argparse.Namespace) -> tuple[str, int]:
    if args.address is not None and args.control_file is not None:
        raise _UsageError("give --address or --control-file, not both")
    if args.address is not None:
        try:
            return parse_address(args.address)
        except ValueError as exc:
            raise _UsageError(str(exc)) from None
    if args.control_file is not None:
        return read_control_file(args.control_file)
    raise _UsageError("say where the control server is: --address HOST:PORT or --control-file FILE")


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


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status (0 ok, 1 server error or unreachable, 2 usage)."""
    parser = _parser()
    args = parser.parse_args(argv)  # exits 2 on bad usage

    def err(message: str) -> None:
        print(f"{parser.prog}: error: {message}", file=sys.stderr)

    try:
        request = _request(args)
        address = _address(args)
    except _UsageError as exc:
        parser.print_usage(sys.stderr)
        err(str(exc))
        return 2
    except ControlError as exc:
        err(str(exc))
        return 1
    timeout = args.timeout if args.timeout is not None else 2.0
    try:
        reply = control(address, request, timeout_s=timeout)
    except ControlError as exc:
        err(str(exc))
        return 1
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        err(f"cannot reach the control server at {_format_address(address)}: {reason}")
        return 1
    if args.json:
        print(json.dumps(reply, indent=2))
    if reply.get("ok") is not True:
        err(str(reply.get("error", "the server refused the request without saying why")))
        return 1
    if not args.json:
        links = reply.get("links", {})
        if args.cmd == "list":
            print(_table(links))
        else:
            for name, link in links.items():
                state = "CUT" if link.get("cut") else "up"
                print(
                    f"{name}: {state}; forward {_fmt_impairment(link.get('forward', {}))}; "
                    f"backward {_fmt_impairment(link.get('backward', {}))}"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
