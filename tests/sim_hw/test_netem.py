"""sim_hw.netem: the userspace TCP proxy that gives emulated links their delay.

Real sockets on loopback only, ports picked free by the kernel. Delays are checked
as "through the proxy minus direct, measured side by side", so that the machine's
own loopback and scheduling cost cancel out and only the proxy's added delay is
compared with the configured one.
"""

from __future__ import annotations

import json
import random
import socket
import statistics
import struct
import threading
import time
from collections.abc import Iterator

import pytest
from tcp_servers import TcpServer, echo

from fleet.ops.launch import free_port
from sim_hw.netem import Impairment, Proxy, _Schedule

pytestmark = pytest.mark.timeout(30)

LOCALHOST = "127.0.0.1"
MS = 1e3


@pytest.fixture
def echo_server() -> Iterator[TcpServer]:
    server = TcpServer(echo)
    try:
        yield server
    finally:
        server.close()


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection((LOCALHOST, port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _closed_by_peer(sock: socket.socket) -> bool:
    """Whether the other end closes or resets ``sock`` (within its timeout)."""
    try:
        return sock.recv(64) == b""
    except ConnectionResetError:
        return True


def _expect_reset(port: int) -> None:
    """Connect (the kernel completes the handshake) and expect the proxy to reset."""
    try:
        sock = socket.create_connection((LOCALHOST, port), timeout=5)
    except ConnectionResetError:
        return
    with sock:
        assert _closed_by_peer(sock)


def _roundtrip(sock: socket.socket, payload: bytes) -> float:
    """Seconds from sending ``payload`` to having all of it back."""
    t0 = time.perf_counter()
    sock.sendall(payload)
    got = 0
    while got < len(payload):
        chunk = sock.recv(65536)
        assert chunk, "connection closed during a round trip"
        got += len(chunk)
    return time.perf_counter() - t0


class Added(list[float]):
    """Per-message RTT through the proxy minus the median direct RTT (ms), and
    :attr:`at_least`: the same minus the *fastest* direct RTT. A proxied message took
    the direct path plus what the proxy added, and the direct path never takes less than
    its fastest, so ``at_least`` never undercounts what the proxy added: "never early"
    is checked on it. The median would let a message that met less scheduling noise than
    the typical direct one (0.1-0.3 ms on a virtual machine) look early."""

    at_least: list[float]


def _added_beside(proxied: list[socket.socket], direct: socket.socket, n: int) -> list[Added]:
    """Each proxy's added delay per message (:class:`Added`), their messages interleaved
    with each other's and with direct ones: a reference proxy with a fixed delay then
    measures, side by side, what this machine's thread wake-ups add to every proxy's
    delay at that moment."""
    through: list[list[float]] = [[] for _ in proxied]
    plain = []
    for i in range(n):
        payload = struct.pack("<I", i) * 4
        for sock, times in zip(proxied, through, strict=True):
            times.append(_roundtrip(sock, payload))
        plain.append(_roundtrip(direct, payload))
    base, floor = statistics.median(plain), min(plain)
    out = []
    for times in through:
        added = Added((t - base) * MS for t in times)
        added.at_least = [(t - floor) * MS for t in times]
        out.append(added)
    return out


def _netem_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("netem-")]


# ------------------------------------------------------------ pure scheduling


def test_impairment_rejects_bad_values() -> None:
    for kwargs in (
        {"delay_ms": -1.0},
        {"jitter_ms": float("nan")},
        {"loss": 1.5},
        {"bandwidth": 0.0},
        {"stall_ms": float("inf")},
    ):
        with pytest.raises(ValueError):
            Impairment(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_schedule_is_monotone_and_within_jitter_bounds(dist: str) -> None:
    imp = Impairment(delay_ms=10.0, jitter_ms=4.0, jitter_dist=dist)  # type: ignore[arg-type]
    rng = random.Random(1)
    raw = [imp.sample_delay_ns(rng)[0] / 1e6 for _ in range(5000)]
    assert min(raw) >= 6.0 and max(raw) <= 14.0
    assert statistics.pstdev(raw) > 0.5  # the jitter is really there
    schedule = _Schedule(random.Random(2))
    # Chunks 1 ms apart with 8 ms of jitter range: many draws would overtake.
    releases = [schedule.release_ns(i * 1_000_000, 10, imp)[0] for i in range(2000)]
    assert releases == sorted(releases)
    assert all(r >= i * 1_000_000 + 6_000_000 for i, r in enumerate(releases))


def test_schedule_bandwidth_serialises_chunks() -> None:
    imp = Impairment(delay_ms=5.0, bandwidth=1000.0)  # 1 byte per ms
    schedule = _Schedule(random.Random(0))
    # Three 100-byte chunks at once leave the bottleneck at 100, 200, 300 ms.
    releases = [schedule.release_ns(0, 100, imp)[0] / 1e6 for _ in range(3)]
    assert releases == pytest.approx([105.0, 205.0, 305.0])


# ------------------------------------------------------------- raw TCP links


REF_MS = 2.0  # the reference proxy's delay in the fixed-delay tests


def _beyond_reference(added: Added, path: Added) -> float:
    """The median added delay less what the reference proxy took beyond its REF_MS."""
    return statistics.median(added) - max(0.0, statistics.median(path) - REF_MS)


def test_fixed_delay_within_1ms(echo_server: TcpServer) -> None:
    proxy = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=20.0))
    # a proxy of 2 ms beside it: what the proxy's own path and this machine's wake-ups
    # from a timed wait cost at the moment, beyond its delay (a quiet VM on a busy host:
    # 1.2-1.6 ms on the median; a proxy that adds nothing does not wait, and missed it)
    bare = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=REF_MS))
    with proxy, bare, _connect(proxy.port) as proxied, _connect(bare.port) as plain, \
            _connect(echo_server.port) as direct:
        _added_beside([proxied, plain], direct, 3)  # warm-up: first-use costs
        added, path = _added_beside([proxied, plain], direct, 50)
        assert _beyond_reference(added, path) == pytest.approx(20.0, abs=1.0)
        assert min(added.at_least) >= 19.9  # never early
        stats = proxy.stats()
        assert stats.bytes_forward == stats.bytes_backward == 53 * 16
        assert stats.connections == stats.active == 1


def test_backward_delay_adds_up(echo_server: TcpServer) -> None:
    proxy = Proxy(
        LOCALHOST,
        echo_server.port,
        forward=Impairment(delay_ms=7.0),
        backward=Impairment(delay_ms=5.0),
    )
    bare = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=REF_MS))  # as above
    with proxy, bare, _connect(proxy.port) as proxied, _connect(bare.port) as plain, \
            _connect(echo_server.port) as direct:
        added, path = _added_beside([proxied, plain], direct, 20)
        assert _beyond_reference(added, path) == pytest.approx(12.0, abs=1.0)
        # set() applies from the next chunk on.
        proxy.set(backward=Impairment())
        added, path = _added_beside([proxied, plain], direct, 20)
        assert _beyond_reference(added, path) == pytest.approx(7.0, abs=1.0)


def test_jitter_bounds_on_the_wire(echo_server: TcpServer) -> None:
    proxy = Proxy(
        LOCALHOST, echo_server.port, forward=Impairment(delay_ms=5.0, jitter_ms=3.0), seed=7
    )
    reference = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=5.0))
    with proxy, reference, _connect(proxy.port) as proxied, \
            _connect(reference.port) as steady, _connect(echo_server.port) as direct:
        added, fixed = _added_beside([proxied, steady], direct, 40)
    # One message in flight at a time, so ordering never clamps a draw: the added
    # delay is the jitter's draw, uniform in 2..8 ms, plus what this machine's thread
    # wake-ups add, which the fixed 5 ms beside it measures. (An idle virtual machine on
    # a busy host woke 2-9 ms late at a wait's p99; a round trip through the proxy waits
    # six times: 12 of 40 samples went past 10 ms, and the fixed 5 ms spread by 3 ms.)
    # A draw plus a wake-up lies past 8 + x ms no more often than a wake-up past x
    # alone, so the 80th percentile of the jittered stays within 8 ms plus the
    # reference's 90th; a proxy that held messages longer than its draws goes past it.
    late = [f - 5.0 for f in fixed]
    q = statistics.quantiles
    print(f"reference's wake-up cost: median {statistics.median(late):.2f}, "
          f"p90 {q(late, n=10)[-1]:.2f} ms; jittered p20 {q(added, n=10)[1]:.2f}, "
          f"p80 {q(added, n=10)[7]:.2f} ms")
    assert min(added.at_least) >= 1.9  # never early
    assert q(added, n=10)[7] <= 8.0 + max(0.0, q(late, n=10)[-1]) + 0.5
    # and the jitter is there: a fifth of the draws lie below 3.2 ms, where a fixed
    # delay of 5 ms never comes (wake-ups only add)
    assert q(added, n=10)[1] <= 4.5 + max(0.0, statistics.median(late))


def test_jitter_keeps_byte_order_and_completeness(echo_server: TcpServer) -> None:
    proxy = Proxy(
        LOCALHOST,
        echo_server.port,
        forward=Impairment(delay_ms=2.0, jitter_ms=3.0),
        backward=Impairment(delay_ms=1.0, jitter_ms=2.0, jitter_dist="normal"),
        seed=3,
    )
    n = 20_000
    expected = b"".join(struct.pack("<I", i) for i in range(n))
    received = bytearray()
    with proxy, _connect(proxy.port) as sock:

        def read_all() -> None:
            while len(received) < len(expected):
                chunk = sock.recv(65536)
                if not chunk:
                    return
                received.extend(chunk)

        reader = threading.Thread(target=read_all)
        reader.start()
        # Many small writes with gaps: many chunks, each with its own jitter draw.
        for start in range(0, len(expected), 400):
            sock.sendall(expected[start : start + 400])
            time.sleep(0.0002)
        reader.join(10)
        assert not reader.is_alive()
    assert bytes(received) == expected


def test_loss_is_a_stall_not_a_gap(echo_server: TcpServer) -> None:
    proxy = Proxy(
        LOCALHOST,
        echo_server.port,
        forward=Impairment(delay_ms=1.0, loss=0.5, stall_ms=20.0),
        seed=11,
    )
    # what a stalled message should take: 21 ms as a fixed delay, side by side, with
    # the same wake-ups (an idle VM on a busy host: a stalled median of 22.4 ms)
    reference = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=21.0))
    with proxy, reference, _connect(proxy.port) as proxied, \
            _connect(reference.port) as steady, _connect(echo_server.port) as direct:
        added, fixed = _added_beside([proxied, steady], direct, 24)
        stalls = proxy.stats().stalls_forward
    assert 0 < stalls < len(added)
    # every stalled message took at least 21 ms; a message not stalled (1 ms) that comes
    # as late met a wake-up 20 ms late, seen here at most once in a run (a threshold
    # halfway, 11 ms, was crossed by one: 16 ms)
    assert stalls <= sum(a >= 20.5 for a in added.at_least) <= stalls + 1
    slow = sorted(added)[-stalls:]
    # a stalled message takes 21 ms and what the wake-ups add, as the reference does
    late = [f - 21.0 for f in fixed]
    upper = 21.0 + max(0.0, statistics.quantiles(late, n=4)[-1]) + 1.0
    print(f"stalled median {statistics.median(slow):.2f} ms, bound 20.5..{upper:.2f}")
    assert 20.5 <= statistics.median(slow) <= upper


def test_bandwidth_limit_is_honoured() -> None:
    done = threading.Event()
    total = 0

    def sink(conn: socket.socket) -> None:
        nonlocal total
        while data := conn.recv(65536):
            total += len(data)
        done.set()

    server = TcpServer(sink)
    size, rate = 100_000, 250_000.0
    try:
        with Proxy(LOCALHOST, server.port, forward=Impairment(bandwidth=rate)) as proxy:
            with _connect(proxy.port) as sock:
                t0 = time.perf_counter()
                sock.sendall(b"\x55" * size)
                sock.shutdown(socket.SHUT_WR)
                assert done.wait(5)
                elapsed = time.perf_counter() - t0
            assert proxy.stats().bytes_forward == size
    finally:
        server.close()
    assert total == size
    assert elapsed == pytest.approx(size / rate, rel=0.15)


def test_cut_holds_traffic_and_restore_resumes(echo_server: TcpServer) -> None:
    with Proxy(LOCALHOST, echo_server.port) as proxy, _connect(proxy.port) as sock:
        _roundtrip(sock, b"hello")
        proxy.cut()
        assert proxy.is_cut
        sock.sendall(b"held")
        sock.settimeout(0.3)
        with pytest.raises(TimeoutError):
            sock.recv(64)
        # A newcomer during the cut is accepted and reset at once.
        _expect_reset(proxy.port)
        assert proxy.stats().rejected == 1
        proxy.restore()
        sock.settimeout(5)
        assert sock.recv(64) == b"held"
        assert _roundtrip(sock, b"again") < 1.0


def test_cut_with_drop_resets_and_restore_accepts_again(echo_server: TcpServer) -> None:
    with Proxy(LOCALHOST, echo_server.port) as proxy:
        with _connect(proxy.port) as sock:
            _roundtrip(sock, b"hello")
            proxy.cut(drop=True)
            assert _closed_by_peer(sock)
        deadline = time.monotonic() + 5
        while proxy.stats().active and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proxy.stats().active == 0
        proxy.restore()
        with _connect(proxy.port) as sock:
            assert _roundtrip(sock, b"back") < 1.0
        assert proxy.stats().connections == 2


def test_stop_leaves_no_thread_and_no_listener(echo_server: TcpServer) -> None:
    proxy = Proxy(LOCALHOST, echo_server.port, forward=Impairment(delay_ms=2000.0)).start()
    port = proxy.port
    sock = _connect(port)
    try:
        sock.sendall(b"queued for two seconds")
        deadline = time.monotonic() + 5
        while len(_netem_threads()) < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(_netem_threads()) == 5  # acceptor + 4 per connection
        t0 = time.monotonic()
        proxy.stop()
        assert time.monotonic() - t0 < 1.0  # does not wait for queued bytes
        proxy.stop()  # idempotent
        assert _netem_threads() == []
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((LOCALHOST, port), timeout=2).close()
        with pytest.raises(RuntimeError):
            proxy.start()
    finally:
        sock.close()


def test_unreachable_target_rejects_the_client() -> None:
    with socket.socket() as probe:
        probe.bind((LOCALHOST, 0))
        dead_port = probe.getsockname()[1]  # nothing listens once closed
    with Proxy(LOCALHOST, dead_port) as proxy:
        _expect_reset(proxy.port)
        assert proxy.stats().rejected == 1
        assert proxy.stats().connections == 0


# ------------------------------------------------------------------- Zenoh


def _zenoh_config(listen: list[str], connect: list[str]) -> object:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    # Either scouting would let the peers find each other's own endpoints and
    # connect around the proxy.
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def test_zenoh_pubsub_through_proxy_gets_the_configured_delay() -> None:
    zenoh = pytest.importorskip("zenoh")
    delay = 30.0
    port_a = free_port()
    sessions: list[object] = []
    slow = Proxy(
        LOCALHOST,
        port_a,
        forward=Impairment(delay_ms=delay),
        backward=Impairment(delay_ms=delay),
    )
    # the reference waits too (REF_MS on the way A -> B): a timed wait's late wake-up is then in
    # both (a quiet VM on a busy host: the slow one's median 1.2 ms over, against none)
    plain = Proxy(LOCALHOST, port_a, backward=Impairment(delay_ms=REF_MS))
    latencies: dict[str, list[float]] = {"plain": [], "slow": []}
    got_one = {name: threading.Event() for name in latencies}
    try:
        a = zenoh.open(_zenoh_config([f"tcp/{LOCALHOST}:{port_a}"], []))
        sessions.append(a)
        for name, proxy in (("plain", plain), ("slow", slow)):
            proxy.start()
            b = zenoh.open(_zenoh_config([], [proxy.endpoint]))
            sessions.append(b)

            def on_sample(sample: object, name: str = name) -> None:
                now = time.perf_counter_ns()
                sent, measured = struct.unpack("<q?", sample.payload.to_bytes())  # type: ignore[attr-defined]
                if measured:
                    latencies[name].append((now - sent) / 1e6)
                got_one[name].set()

            b.declare_subscriber("netem/test/lat", on_sample)
        pub = a.declare_publisher("netem/test/lat")
        # Until both subscriptions have reached A (through their proxies), publish
        # unmeasured probes.
        deadline = time.monotonic() + 10
        while not all(e.is_set() for e in got_one.values()):
            assert time.monotonic() < deadline, "subscribers never matched"
            pub.put(struct.pack("<q?", time.perf_counter_ns(), False))
            time.sleep(0.02)
        n = 40
        for _ in range(n):
            pub.put(struct.pack("<q?", time.perf_counter_ns(), True))
            time.sleep(0.01)
        deadline = time.monotonic() + 5
        while len(latencies["slow"]) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(latencies["plain"]) == len(latencies["slow"]) == n
        added = (statistics.median(latencies["slow"]) - statistics.median(latencies["plain"])
                 + REF_MS)
        assert added == pytest.approx(delay, abs=1.0)
        # Each B's session went through its own proxy, and only through it.
        assert slow.stats().connections == plain.stats().connections == 1
        assert slow.stats().bytes_backward > 0
    finally:
        for session in reversed(sessions):
            session.close()  # type: ignore[attr-defined]
        slow.stop()
        plain.stop()
    assert _netem_threads() == []
