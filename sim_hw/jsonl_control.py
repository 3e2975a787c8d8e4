"""A JSON-lines control socket on loopback: the server, its client and its address file.

Why: the emulated fleet's parts run as processes of their own (the netem proxies in
``python -m sim_hw.netem_serve``, the boards and tags in ``fleet emulate``), and a test
or a person needs to act on them while the fleet runs (cut a link, unplug a board).
:class:`JsonLinesServer` is the transport both use; what a request means is the
``handler``'s business (:mod:`sim_hw.netem_control`, :mod:`sim_hw.emulator_control`).

Protocol: one JSON object per line (UTF-8, ``\\n``-terminated, at most :data:`MAX_LINE`
bytes) in, exactly one JSON object per line out, in order, on one connection as long
as the client likes. The handler's reply goes out as ``{"ok": true, ...}``; a bad
request (not JSON, or one the handler refuses with :class:`RequestError`) gets
``{"ok": false, "error": "..."}``, one line naming the input and the fix, and the
connection and the server keep going. Blank lines are not requests. Requests are
served one at a time by one thread, so the handler never races itself.

The server listens on loopback only: it has no authentication, and anyone who can
reach it can do what the handler does. A run writes its address to an address file
(``{KEY: "127.0.0.1:PORT"}``, :func:`write_address_file`) that the command lines read.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import ipaddress
import json
import logging
import os
import selectors
import socket
import sys
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from sim_hw.netem import nonblocking_listener

__all__ = [
    "MAX_CLIENTS",
    "MAX_LINE",
    "ControlError",
    "JsonLinesServer",
    "JsonObject",
    "RequestError",
    "UsageError",
    "add_target_options",
    "check_keys",
    "command_of",
    "format_address",
    "is_loopback",
    "parse_address",
    "read_address_file",
    "request",
    "run_cli",
    "short",
    "target_address",
    "write_address_file",
    "write_json_atomic",
]

logger = logging.getLogger(__name__)

# Longest request line; a longer one is answered with an error and skipped.
MAX_LINE = 64 * 1024
# Control connections open at once; one more is told so and closed.
MAX_CLIENTS = 16
# Replies a client has not read yet before the server stops reading its requests.
_MAX_PENDING_OUT = 1024 * 1024
# Longest reply the client accepts (a list of many links is well under this).
_MAX_REPLY = 16 * 1024 * 1024
_JOIN_TIMEOUT_S = 5.0

JsonObject = dict[str, Any]
Handler = Callable[[object], JsonObject]


class ControlError(Exception):
    """A control server or its address file could not be used (message says why)."""


class RequestError(Exception):
    """A bad request; the message is the reply's one-line ``error``."""


def short(value: object, limit: int = 60) -> str:
    """``repr``-like text of a value from a request, cut short for an error line."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def command_of(request: object, keys: Mapping[str, frozenset[str]]) -> str:
    """The ``cmd`` of a decoded request, checked: a JSON object whose ``cmd`` is one of
    ``keys`` and whose other keys that command takes (RequestError, one line, else)."""
    if not isinstance(request, dict):
        raise RequestError(
            f'request {short(request)} is not a JSON object; send e.g. {{"cmd": "list"}}'
        )
    cmd = request.get("cmd")
    if not isinstance(cmd, str) or cmd not in keys:
        what = 'has no "cmd"' if cmd is None else f"has unknown cmd {short(cmd)}"
        raise RequestError(f"request {what}; use one of {', '.join(keys)}")
    check_keys(cmd, request, keys[cmd])
    return cmd


def check_keys(cmd: str, request: Mapping[str, object], allowed: frozenset[str]) -> None:
    """Refuse a request with keys its command does not take (a typo must not pass)."""
    extra = sorted(set(request) - allowed)
    if extra:
        raise RequestError(
            f"{cmd}: unknown key(s) {', '.join(map(short, extra))}; "
            f"{cmd} takes {', '.join(sorted(allowed))}"
        )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --------------------------------------------------------------------- server


@dataclasses.dataclass
class _Client:
    sock: socket.socket
    inbuf: bytearray = dataclasses.field(default_factory=bytearray)
    outbuf: bytearray = dataclasses.field(default_factory=bytearray)
    discarding: bool = False  # inside an over-long line: skip up to its newline
    eof: bool = False  # the client shut its side down: answer, then close


class JsonLinesServer:
    """Serve ``handler`` on ``host``:``port`` (loopback only), one request at a time.

    ``handler(request)`` gets each decoded request (any JSON value) and returns the
    reply without ``"ok"``; it raises :class:`RequestError` to refuse one. ``name``
    names the serving thread (``<name>-<port>``) and the log lines. ``port=0`` picks a
    free port; read :attr:`port` or :attr:`address` after :meth:`start`.
    """

    def __init__(
        self, handler: Handler, *, name: str, host: str = "127.0.0.1", port: int = 0
    ) -> None:
        if not is_loopback(host):
            raise ValueError(
                f"control host {host!r} is not a loopback address: the control socket "
                "has no authentication, so bind it to 127.0.0.1 (or ::1)"
            )
        self._handler = handler
        self._name = name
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
            raise RuntimeError(f"the {self._name} server has no port before start()")
        return self._port

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` to pass to :func:`request` or :func:`write_address_file`."""
        return (self._bind[0], self.port)

    def start(self) -> Self:
        """Listen and serve in a daemon thread; returns self."""
        with self._lock:
            if self._started:
                raise RuntimeError(
                    f"the {self._name} server was already started (a stopped one cannot "
                    "restart)"
                )
            self._started = True
        listener = nonblocking_listener(self._bind, MAX_CLIENTS)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread = threading.Thread(
            target=self._serve, name=f"{self._name}-{self._port}", daemon=True
        )
        self._thread.start()
        logger.debug("%s on %s:%d", self._name, *self.address)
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
                logger.warning("%s thread did not stop", self._name)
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
                        logger.debug("%s client: %s", self._name, exc)
                        self._drop(sel, client)
                        continue
                    except Exception:
                        logger.exception("%s client failed", self._name)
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
                logger.exception("%s: accept failed", self._name)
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
            decoded = json.loads(text)
        except ValueError as exc:
            return _error(
                f"request {short(text)} is not JSON ({exc}); send one JSON object "
                'per line, e.g. {"cmd": "list"}'
            )
        try:
            return _encode({"ok": True, **self._handler(decoded)})
        except RequestError as exc:
            return _error(str(exc))
        except Exception as exc:
            logger.exception("%s: request %s failed", self._name, short(decoded))
            return _error(f"internal error on {short(decoded)}: {exc!r}; see the server log")


def _encode(reply: JsonObject) -> bytes:
    return json.dumps(reply, allow_nan=False).encode() + b"\n"


def _error(message: str) -> bytes:
    return _encode({"ok": False, "error": " ".join(message.split())})


def _too_long() -> bytes:
    return _error(f"request line longer than {MAX_LINE} bytes; send one short JSON object per line")


# --------------------------------------------------------------------- client


def request(
    address: tuple[str, int],
    obj: Mapping[str, Any],
    timeout_s: float = 2.0,
    *,
    what: str = "a control server",
) -> JsonObject:
    """Send one request to the server at ``address`` and return its reply.

    A reply with ``"ok": false`` is returned, not raised. Raises :class:`OSError`
    (e.g. ``ConnectionRefusedError``, ``TimeoutError``) when the server cannot be
    reached or does not answer within ``timeout_s``, and :class:`ControlError`
    when its answer is not a JSON object (``what`` names the server expected).
    """
    line = json.dumps(dict(obj), allow_nan=False).encode() + b"\n"
    with socket.create_connection(address, timeout=timeout_s) as sock:
        sock.sendall(line)
        buf = bytearray()
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise ControlError(
                    f"control server {format_address(address)} closed the connection "
                    "without a reply"
                )
            buf += chunk
            if len(buf) > _MAX_REPLY:
                raise ControlError(
                    f"control server {format_address(address)} sent a reply over "
                    f"{_MAX_REPLY} bytes"
                )
    text = bytes(buf[: buf.index(b"\n")]).decode("utf-8", errors="replace")
    try:
        reply = json.loads(text)
    except ValueError:
        reply = None
    if not isinstance(reply, dict):
        raise ControlError(
            f"{format_address(address)} answered {short(text)}, not a JSON object: "
            f"is it {what}?"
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


def format_address(address: tuple[str, int]) -> str:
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


def write_address_file(
    path: str | os.PathLike[str], key: str, address: tuple[str, int]
) -> None:
    """Write ``{key: "HOST:PORT"}`` to ``path`` (atomically, via rename)."""
    write_json_atomic(path, {key: format_address(address)})


def read_address_file(path: str | os.PathLike[str], key: str, hint: str) -> tuple[str, int]:
    """The ``(host, port)`` under ``key`` in an address file; :class:`ControlError` saying
    what is wrong (``hint`` names the file a run writes, for the missing-file message)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ControlError(
            f"control file {os.fspath(path)} does not exist: is the run started, and is "
            f"this its {hint}?"
        ) from None
    except OSError as exc:
        raise ControlError(
            f"cannot read control file {os.fspath(path)}: {exc.strerror or exc}"
        ) from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ControlError(f"control file {os.fspath(path)} is not JSON ({exc})") from None
    value = data.get(key) if isinstance(data, dict) else None
    if not isinstance(value, str):
        raise ControlError(
            f'control file {os.fspath(path)} has no "{key}": "HOST:PORT" entry'
        )
    try:
        return parse_address(value)
    except ValueError as exc:
        raise ControlError(f"control file {os.fspath(path)}: {exc}") from None


# -- the command lines on top (python -m sim_hw.netem_control, sim_hw.emulator_control) --


class UsageError(Exception):
    """A command line that cannot be sent (exit status 2)."""


def add_target_options(
    parser: argparse.ArgumentParser, default: Any, *, file_help: str, timeout_s: float
) -> None:
    """``--address``, ``--control-file``, ``--json``, ``--timeout`` on ``parser``. Put them
    on the main parser and on every subcommand, so that both ``--address A list`` and
    ``list --address A`` work; give the subcommands ``default=SUPPRESS`` so that they
    do not overwrite a value given before the subcommand."""
    parser.add_argument("--address", metavar="HOST:PORT", default=default,
                        help="the control server's address (e.g. 127.0.0.1:7500)")
    parser.add_argument("--control-file", metavar="FILE", default=default, help=file_help)
    parser.add_argument("--json", action="store_true", default=default,
                        help="print the raw JSON reply")
    parser.add_argument("--timeout", metavar="S", type=float, default=default,
                        help=f"seconds to wait for the server (default {timeout_s:g})")


def target_address(
    args: argparse.Namespace, read_file: Callable[[str], tuple[str, int]]
) -> tuple[str, int]:
    """The server's address from ``--address`` or ``--control-file`` (UsageError)."""
    if args.address is not None and args.control_file is not None:
        raise UsageError("give --address or --control-file, not both")
    if args.address is not None:
        try:
            return parse_address(args.address)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if args.control_file is not None:
        return read_file(args.control_file)
    raise UsageError(
        "say where the control server is: --address HOST:PORT or --control-file FILE"
    )


def run_cli(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    build_request: Callable[[argparse.Namespace], JsonObject],
    read_file: Callable[[str], tuple[str, int]],
    timeout_s: float,
    show: Callable[[argparse.Namespace, JsonObject], None],
) -> int:
    """Parse, send one request, print the reply (``show``, or the JSON with ``--json``);
    the exit status: 0 ok, 1 a refused request or an unreachable server, 2 usage."""
    args = parser.parse_args(argv)  # exits 2 on bad usage

    def err(message: str) -> None:
        print(f"{parser.prog}: error: {message}", file=sys.stderr)

    try:
        req = build_request(args)
        address = target_address(args, read_file)
    except UsageError as exc:
        parser.print_usage(sys.stderr)
        err(str(exc))
        return 2
    except ControlError as exc:
        err(str(exc))
        return 1
    try:
        reply = request(address, req, timeout_s=args.timeout or timeout_s)
    except ControlError as exc:
        err(str(exc))
        return 1
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        err(f"cannot reach the control server at {format_address(address)}: {reason}")
        return 1
    if args.json:
        print(json.dumps(reply, indent=2))
    if reply.get("ok") is not True:
        err(str(reply.get("error", "the server refused the request without saying why")))
        return 1
    if not args.json:
        show(args, reply)
    return 0
