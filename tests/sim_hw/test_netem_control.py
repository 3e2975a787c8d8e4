"""sim_hw.netem_control: the JSON-lines control socket and CLI for netem proxies.

Real sockets on 127.0.0.1 only, ports picked free by the kernel; every server,
proxy and socket a test starts is stopped or closed by the test. The CLI runs as
``python -m sim_hw.netem_control`` in a subprocess against a server in this process.
"""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from tcp_servers import TcpServer
from tcp_servers import echo as tcp_echo

from fleet.ops.launch import free_port
from sim_hw.netem import Impairment, Proxy
from sim_hw.netem_control import (
    MAX_CLIENTS,
    MAX_LINE,
    ControlError,
    ControlServer,
    control,
    parse_address,
    read_control_file,
    write_control_file,
)

LOCALHOST = "127.0.0.1"


@dataclass
class _Fleet:
    echo: TcpServer
    proxies: dict[str, Proxy]
    server: ControlServer

    @property
    def address(self) -> tuple[str, int]:
        return self.server.address


@pytest.fixture
def fleet() -> Iterator[_Fleet]:
    """Two proxied links to one echo server, behind a started control server."""
    echo = TcpServer(tcp_echo)
    proxies: dict[str, Proxy] = {}
    server: ControlServer | None = None
    try:
        for name in ("r1-r2", "r2-r3"):
            proxies[name] = Proxy(LOCALHOST, echo.port).start()
        server = ControlServer(proxies).start()
        yield _Fleet(echo, proxies, server)
    finally:
        if server is not None:
            server.stop()
        for proxy in proxies.values():
            proxy.stop()
        echo.close()


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection((LOCALHOST, port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _roundtrip_ms(sock: socket.socket, payload: bytes) -> float:
    t0 = time.perf_counter()
    sock.sendall(payload)
    got = 0
    while got < len(payload):
        chunk = sock.recv(65536)
        assert chunk, "connection closed during a round trip"
        got += len(chunk)
    return (time.perf_counter() - t0) * 1e3


class _LineClient:
    """One persistent control connection: send a line, read the reply line."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.sock = socket.create_connection(address, timeout=5)
        self._file = self.sock.makefile("rb")

    def send_raw(self, line: bytes) -> dict[str, Any]:
        self.sock.sendall(line)
        reply = self._file.readline()
        assert reply.endswith(b"\n"), f"no reply line to {line[:60]!r}"
        decoded = json.loads(reply)
        assert isinstance(decoded, dict)
        return decoded

    def request(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.send_raw(json.dumps(request).encode() + b"\n")

    def close(self) -> None:
        self._file.close()
        self.sock.close()


@contextlib.contextmanager
def _line_client(address: tuple[str, int]) -> Iterator[_LineClient]:
    client = _LineClient(address)
    try:
        yield client
    finally:
        client.close()


def _cli(*args: str, timeout: float = 20) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim_hw.netem_control", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _control_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("netem_control-")]


# ------------------------------------------------------------------ protocol


@pytest.mark.timeout(20)
def test_list_reports_every_link(fleet: _Fleet) -> None:
    reply = control(fleet.address, {"cmd": "list"})
    assert reply["ok"] is True
    assert set(reply["links"]) == {"r1-r2", "r2-r3"}
    link = reply["links"]["r1-r2"]
    assert link["cut"] is False
    assert link["forward"] == {
        "delay_ms": 0.0,
        "jitter_ms": 0.0,
        "jitter_dist": "uniform",
        "loss": 0.0,
        "stall_ms": 200.0,
        "bandwidth": None,
    }
    assert link["backward"] == link["forward"]
    assert set(link["stats"]) == {
        "bytes_forward",
        "bytes_backward",
        "connections",
        "active",
        "rejected",
        "stalls_forward",
        "stalls_backward",
    }
    assert link["endpoint"] == fleet.proxies["r1-r2"].endpoint


@pytest.mark.timeout(30)
def test_set_changes_the_delay_measured_through_the_proxy(fleet: _Fleet) -> None:
    proxy = fleet.proxies["r1-r2"]
    with _connect(proxy.port) as sock:
        for _ in range(3):  # warm-up: first-use costs
            _roundtrip_ms(sock, b"warm")
        before = [_roundtrip_ms(sock, b"ping") for _ in range(10)]
        assert statistics.median(before) < 10.0

        reply = control(fleet.address, {"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": 30}})
        assert reply["ok"] is True, reply
        assert reply["links"]["r1-r2"]["forward"]["delay_ms"] == 30.0
        assert proxy.impairments()[0].delay_ms == 30.0

        after = [_roundtrip_ms(sock, b"ping") for _ in range(10)]
        assert min(after) >= 30.0  # never early
        assert statistics.median(after) < 30.0 + 15.0

        # Back to no delay: the link is fast again.
        reply = control(fleet.address, {"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": 0}})
        assert reply["ok"] is True, reply
        _roundtrip_ms(sock, b"one chunk may still carry the old delay")
        assert statistics.median(_roundtrip_ms(sock, b"ping") for _ in range(10)) < 10.0


@pytest.mark.timeout(20)
def test_set_keeps_fields_not_given_and_star_means_every_link(fleet: _Fleet) -> None:
    first = Impairment(delay_ms=5.0, jitter_ms=1.0, loss=0.1, bandwidth=1e6)
    fleet.proxies["r1-r2"].set(forward=first)
    reply = control(
        fleet.address,
        {"cmd": "set", "link": "*", "forward": {"delay_ms": 7.5}, "backward": {"loss": 0.25}},
    )
    assert reply["ok"] is True, reply
    assert set(reply["links"]) == {"r1-r2", "r2-r3"}
    assert fleet.proxies["r1-r2"].impairments()[0] == Impairment(
        delay_ms=7.5, jitter_ms=1.0, loss=0.1, bandwidth=1e6
    )
    assert fleet.proxies["r2-r3"].impairments()[0] == Impairment(delay_ms=7.5)
    for proxy in fleet.proxies.values():
        assert proxy.impairments()[1] == Impairment(loss=0.25)
    # null clears the bandwidth limit.
    reply = control(fleet.address, {"cmd": "set", "link": "r1-r2", "forward": {"bandwidth": None}})
    assert reply["links"]["r1-r2"]["forward"]["bandwidth"] is None


@pytest.mark.timeout(20)
def test_cut_stops_the_data_and_restore_resumes_it(fleet: _Fleet) -> None:
    proxy = fleet.proxies["r2-r3"]
    with _connect(proxy.port) as sock:
        assert _roundtrip_ms(sock, b"hello") < 1000
        reply = control(fleet.address, {"cmd": "cut", "link": "r2-r3"})
        assert reply["ok"] is True, reply
        assert reply["links"]["r2-r3"]["cut"] is True
        assert proxy.is_cut and not fleet.proxies["r1-r2"].is_cut
        sock.sendall(b"held")
        sock.settimeout(0.3)
        with pytest.raises(TimeoutError):
            sock.recv(64)
        reply = control(fleet.address, {"cmd": "restore", "link": "r2-r3"})
        assert reply["ok"] is True, reply
        assert reply["links"]["r2-r3"]["cut"] is False
        sock.settimeout(5)
        assert sock.recv(64) == b"held"
        assert _roundtrip_ms(sock, b"again") < 1000


@pytest.mark.timeout(20)
def test_cut_with_drop_resets_the_connections(fleet: _Fleet) -> None:
    with _connect(fleet.proxies["r1-r2"].port) as sock:
        _roundtrip_ms(sock, b"hello")
        reply = control(fleet.address, {"cmd": "cut", "link": "*", "drop": True})
        assert reply["ok"] is True, reply
        assert all(p.is_cut for p in fleet.proxies.values())
        with contextlib.suppress(ConnectionResetError):
            assert sock.recv(64) == b""
    assert control(fleet.address, {"cmd": "restore", "link": "*"})["ok"] is True
    assert not any(p.is_cut for p in fleet.proxies.values())


@pytest.mark.timeout(20)
def test_bad_requests_get_an_error_and_the_server_keeps_serving(fleet: _Fleet) -> None:
    before = fleet.proxies["r1-r2"].impairments()[0]
    bad: list[tuple[bytes, str]] = [
        (b"not json\n", "not JSON"),
        (b"[1, 2]\n", "not a JSON object"),
        (b'{"link": "r1-r2"}\n', "cmd"),
        (b'{"cmd": "explode"}\n', "unknown cmd"),
        (b'{"cmd": "cut", "link": "r9-r9"}\n', "unknown link"),
        (b'{"cmd": "restore"}\n', "link"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": {"delay": 5}}\n', "unknown field"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": "5"}}\n', "number"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": -5}}\n', "delay_ms"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": {"loss": 2}}\n', "loss"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": {"delay_ms": NaN}}\n', "finite"),
        (b'{"cmd": "set", "link": "r1-r2"}\n', "nothing to change"),
        (b'{"cmd": "set", "link": "r1-r2", "forward": 5}\n', "object"),
        (b'{"cmd": "cut", "link": "r1-r2", "drop": "yes"}\n', "drop"),
        (b'{"cmd": "list", "verbose": true}\n', "unknown key"),
        (b"x" * (MAX_LINE + 10) + b"\n", "longer than"),
    ]
    with _line_client(fleet.address) as client:
        for line, expected in bad:
            reply = client.request({"cmd": "list"})  # still serving on this connection
            assert reply["ok"] is True
            reply = client.send_raw(line)
            assert reply["ok"] is False, line[:80]
            assert expected in reply["error"], (line[:80], reply)
            assert "\n" not in reply["error"]
        assert client.request({"cmd": "list"})["ok"] is True
    # Nothing was changed by the bad sets, and new connections are served.
    assert fleet.proxies["r1-r2"].impairments()[0] == before
    assert not fleet.proxies["r1-r2"].is_cut
    assert control(fleet.address, {"cmd": "list"})["ok"] is True


@pytest.mark.timeout(20)
def test_requests_pipelined_on_one_connection_are_answered_in_order(fleet: _Fleet) -> None:
    with _line_client(fleet.address) as client:
        client.sock.sendall(
            b'{"cmd": "cut", "link": "r1-r2"}\n\n{"cmd": "bad"}\n'
            b'{"cmd": "restore", "link": "r1-r2"}\n'
        )
        f = client.sock.makefile("rb")
        replies = [json.loads(f.readline()) for _ in range(3)]
        f.close()
    assert [r["ok"] for r in replies] == [True, False, True]  # the blank line is skipped
    assert replies[0]["links"]["r1-r2"]["cut"] is True
    assert replies[2]["links"]["r1-r2"]["cut"] is False


@pytest.mark.timeout(20)
def test_too_many_clients_are_told_so(fleet: _Fleet) -> None:
    clients = [_LineClient(fleet.address) for _ in range(MAX_CLIENTS)]
    try:
        for client in clients:  # all accepted and served
            assert client.request({"cmd": "list"})["ok"] is True
        with socket.create_connection(fleet.address, timeout=5) as extra:
            reply = json.loads(extra.makefile("rb").readline())
            assert reply["ok"] is False and "too many" in reply["error"]
    finally:
        for client in clients:
            client.close()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:  # the server notices the closed ones
        with contextlib.suppress(ControlError, OSError):
            if control(fleet.address, {"cmd": "list"})["ok"]:
                break
        time.sleep(0.01)
    assert control(fleet.address, {"cmd": "list"})["ok"] is True


@pytest.mark.timeout(20)
def test_stop_is_idempotent_and_leaves_nothing() -> None:
    server = ControlServer({}).start()
    address = server.address
    with _line_client(address) as client:
        assert client.request({"cmd": "list"}) == {"ok": True, "links": {}}
        assert _control_threads() != []
        server.stop()
        server.stop()
        assert _control_threads() == []
    with pytest.raises(ConnectionRefusedError):
        control(address, {"cmd": "list"})
    with pytest.raises(RuntimeError):
        server.start()
    with ControlServer({}) as again:
        assert control(again.address, {"cmd": "list"})["ok"] is True
    assert _control_threads() == []


def test_constructor_rejects_bad_names_and_non_loopback_hosts() -> None:
    with pytest.raises(ValueError, match="loopback"):
        ControlServer({}, host="0.0.0.0")
    with pytest.raises(ValueError, match="link name"):
        ControlServer({"*": Proxy(LOCALHOST, 1)})
    with pytest.raises(RuntimeError):
        _ = ControlServer({}).port


# -------------------------------------------------------------- control file


def test_control_file_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "netem.json"
    write_control_file(path, (LOCALHOST, 7500))
    assert json.loads(path.read_text()) == {"netem_control": "127.0.0.1:7500"}
    assert read_control_file(path) == (LOCALHOST, 7500)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    with pytest.raises(ControlError, match="does not exist"):
        read_control_file(tmp_path / "missing.json")
    path.write_text("{")
    with pytest.raises(ControlError, match="not JSON"):
        read_control_file(path)
    path.write_text('{"other": 1}')
    with pytest.raises(ControlError, match="netem_control"):
        read_control_file(path)
    path.write_text('{"netem_control": "127.0.0.1"}')
    with pytest.raises(ControlError, match="HOST:PORT"):
        read_control_file(path)
    assert parse_address("[::1]:80") == ("::1", 80)
    for bad in ("", "host", "host:", ":80", "host:0", "host:99999", "host:x"):
        with pytest.raises(ValueError):
            parse_address(bad)


# ----------------------------------------------------------------------- CLI


@pytest.mark.timeout(60)
def test_cli_list_cut_restore_set(fleet: _Fleet, tmp_path: Path) -> None:
    control_file = tmp_path / "netem.json"
    write_control_file(control_file, fleet.address)
    where = ["--control-file", str(control_file)]

    result = _cli(*where, "list")
    assert result.returncode == 0, result.stderr
    assert "r1-r2" in result.stdout and "r2-r3" in result.stdout
    assert "LINK" in result.stdout

    result = _cli("cut", "r1-r2", *where)  # options after the subcommand work too
    assert result.returncode == 0, result.stderr
    assert fleet.proxies["r1-r2"].is_cut and not fleet.proxies["r2-r3"].is_cut

    result = _cli("--address", "{}:{}".format(*fleet.address), "--json", "list")
    assert result.returncode == 0, result.stderr
    reply = json.loads(result.stdout)
    assert reply["ok"] is True and reply["links"]["r1-r2"]["cut"] is True

    result = _cli(*where, "restore", "r1-r2")
    assert result.returncode == 0, result.stderr
    assert not fleet.proxies["r1-r2"].is_cut

    result = _cli(*where, "set", "*", "--delay-ms", "12", "--direction", "forward")
    assert result.returncode == 0, result.stderr
    for proxy in fleet.proxies.values():
        assert proxy.impairments()[0].delay_ms == 12.0
        assert proxy.impairments()[1].delay_ms == 0.0

    result = _cli(*where, "set", "r2-r3", "--loss", "0.5", "--bandwidth", "none")
    assert result.returncode == 0, result.stderr
    assert fleet.proxies["r2-r3"].impairments()[1].loss == 0.5


@pytest.mark.timeout(60)
def test_cli_exit_codes(fleet: _Fleet, tmp_path: Path) -> None:
    address = "{}:{}".format(*fleet.address)
    usage_errors = [
        (),  # no subcommand
        ("--address", address, "frobnicate"),
        ("--address", address, "cut"),  # no LINK
        ("--address", address, "set", "r1-r2"),  # nothing to set
        ("--address", address, "set", "r1-r2", "--delay-ms", "soon"),
        ("--address", "no-port", "list"),
        ("list",),  # nowhere to connect
        ("--address", address, "--control-file", str(tmp_path / "x"), "list"),
    ]
    for args in usage_errors:
        result = _cli(*args)
        assert result.returncode == 2, (args, result.stdout, result.stderr)
        assert "Traceback" not in result.stderr
        assert result.stderr.strip(), args

    dead = f"{LOCALHOST}:{free_port()}"
    server_errors = [
        ("--address", dead, "list"),  # unreachable
        ("--address", address, "cut", "r9-r9"),  # unknown link
        ("--address", address, "set", "r1-r2", "--loss", "3"),  # out of range
        ("--control-file", str(tmp_path / "missing.json"), "list"),
    ]
    for args in server_errors:
        result = _cli(*args)
        assert result.returncode == 1, (args, result.stdout, result.stderr)
        assert "Traceback" not in result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1, (args, result.stderr)
    assert not fleet.proxies["r1-r2"].is_cut

    for sub in ((), ("list",), ("set",), ("cut",), ("restore",)):
        result = _cli(*sub, "--help")
        assert result.returncode == 0, (sub, result.stderr)
        assert "usage:" in result.stdout
