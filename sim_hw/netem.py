"""A userspace TCP proxy that delays, jitters, stalls, throttles and cuts a link.

Kernel netem is not available on CI machines, so the emulated fleet puts a
:class:`Proxy` in front of each Zenoh endpoint: a peer connects to the proxy's
port on 127.0.0.1 and the proxy opens one connection to the target for each one
it accepts. Bytes go through per-direction :class:`Impairment` s:

- ``delay_ms``: a fixed delay, applied per chunk read from the socket;
- ``jitter_ms``: a random extra delay within ``[-jitter_ms, +jitter_ms]``, uniform
  or truncated normal (sigma = jitter_ms / 3). A TCP stream has no packets to
  reorder, so release times are kept monotone: a chunk is never delivered before
  the one read ahead of it (a short draw then waits for the previous chunk);
- ``loss``: a TCP stream cannot lose bytes, so a "lost" chunk is held for
  ``stall_ms`` more, as a retransmission would be, and everything behind it waits;
- ``bandwidth``: bytes/s of a bottleneck in front of the delay line.

:meth:`Proxy.cut` stops forwarding (and, with ``drop=True``, resets the live
connections); while cut, new connections are accepted and reset at once.
:meth:`Proxy.restore` resumes: held bytes whose time has come go out at once.
To do all this from another process while a run goes on, :mod:`sim_hw.netem_control`
serves a set of named proxies on a JSON-lines loopback socket, with a CLI on top.

Timing: each direction of each connection has a reader thread that stamps a
chunk's release time and a writer thread that sleeps until exactly that time (a
condition wait with a timeout, not a tick), so on loopback the delivered delay is
the configured one plus a fraction of a millisecond of thread wake-up.

Errors: bad impairments raise :class:`ValueError`; misuse of the life cycle
raises :class:`RuntimeError`; socket errors at :meth:`Proxy.start` propagate as
:class:`OSError`. A failure on one proxied connection only closes that one.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import random
import selectors
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Literal, Self

__all__ = ["Impairment", "Proxy", "ProxyStats", "nonblocking_listener"]

logger = logging.getLogger(__name__)

_NS_PER_MS = 1_000_000
# Largest read per chunk. Small enough that a chunk's delay is close to its bytes'
# delay; with a bandwidth limit chunks are made smaller still (see _chunk_size).
_MAX_CHUNK = 65536
# Bytes one direction may hold before its reader stops reading, so that a slow or
# cut link pushes back on the sender through TCP instead of growing without bound.
_MAX_QUEUED = 4 * 1024 * 1024
# The last stretch of a writer's wait for a chunk's release time (see _write).
_FINAL_WAIT_NS = 1_000_000
_CONNECT_TIMEOUT_S = 2.0
_JOIN_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Impairment:
    """What one direction of the link does to the bytes through it.

    ``bandwidth`` is in bytes/s (None: unlimited). ``loss`` is the probability
    that a chunk is stalled for ``stall_ms`` on top of its delay.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter_dist: Literal["uniform", "normal"] = "uniform"
    loss: float = 0.0
    stall_ms: float = 200.0
    bandwidth: float | None = None

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "stall_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not (0.0 <= self.loss <= 1.0):
            raise ValueError(f"loss must be within [0, 1], got {self.loss!r}")
        if self.jitter_dist not in ("uniform", "normal"):
            raise ValueError(f"jitter_dist must be 'uniform' or 'normal', got {self.jitter_dist!r}")
        if self.bandwidth is not None and not (
            math.isfinite(self.bandwidth) and self.bandwidth > 0.0
        ):
            raise ValueError(f"bandwidth must be finite and > 0 bytes/s, got {self.bandwidth!r}")

    def sample_delay_ns(self, rng: random.Random) -> tuple[int, bool]:
        """One chunk's delay (ns) before ordering and bandwidth, and whether it stalled."""
        delay = self.delay_ms
        if self.jitter_ms > 0.0:
            if self.jitter_dist == "uniform":
                offset = rng.uniform(-self.jitter_ms, self.jitter_ms)
            else:
                sigma = self.jitter_ms / 3.0
                offset = min(self.jitter_ms, max(-self.jitter_ms, rng.gauss(0.0, sigma)))
            delay = max(0.0, delay + offset)
        stalled = self.loss > 0.0 and rng.random() < self.loss
        if stalled:
            delay += self.stall_ms
        return round(delay * _NS_PER_MS), stalled


class _Schedule:
    """Release times of one direction of one connection (no I/O, no locking)."""

    def __init__(self, rng: random.Random) -> None:
        self._rng = rng
        self._last_release_ns = 0
        # When the emulated bottleneck has finished sending what it was given.
        self._link_free_ns = 0

    def release_ns(self, arrival_ns: int, size: int, imp: Impairment) -> tuple[int, bool]:
        """When a chunk of ``size`` bytes read at ``arrival_ns`` is due out."""
        delay_ns, stalled = imp.sample_delay_ns(self._rng)
        sent_ns = arrival_ns
        if imp.bandwidth is not None:
            # The chunk waits for the bottleneck, then takes size/bandwidth to cross it.
            start_ns = max(arrival_ns, self._link_free_ns)
            self._link_free_ns = start_ns + round(size * 1e9 / imp.bandwidth)
            sent_ns = self._link_free_ns
        # Monotone, so that bytes on the stream are never reordered.
        release = max(sent_ns + delay_ns, self._last_release_ns)
        self._last_release_ns = release
        return release, stalled


@dataclass(frozen=True)
class ProxyStats:
    """Counters since :meth:`Proxy.start`; bytes are counted when delivered."""

    bytes_forward: int  # client -> target
    bytes_backward: int  # target -> client
    connections: int  # proxied connections opened
    active: int  # of those, still open
    rejected: int  # accepted while cut, or whose target refused
    stalls_forward: int
    stalls_backward: int


@dataclass
class _Counters:
    bytes: int = 0
    stalls: int = 0


@dataclass
class _Chunk:
    release_ns: int
    data: bytes  # empty: the sender shut its side down (EOF to pass on)


@dataclass
class _Pipe:
    """One direction of one connection: its queue and its schedule."""

    src: socket.socket
    dst: socket.socket
    forward: bool
    schedule: _Schedule
    cond: threading.Condition = field(default_factory=threading.Condition)
    queue: deque[_Chunk] = field(default_factory=deque)
    queued_bytes: int = 0


class _Connection:
    """One accepted client and its connection to the target: four threads."""

    def __init__(
        self, proxy: Proxy, ident: int, client: socket.socket, upstream: socket.socket
    ) -> None:
        self._proxy = proxy
        self.ident = ident
        self._socks = (client, upstream)
        self._lock = threading.Lock()
        self.closed = False
        self._running = 0
        self.pipes = (
            _Pipe(client, upstream, True, _Schedule(random.Random(proxy._rng.getrandbits(64)))),
            _Pipe(upstream, client, False, _Schedule(random.Random(proxy._rng.getrandbits(64)))),
        )
        tag = f"netem-{proxy.port}-c{ident}"
        self.threads: list[threading.Thread] = []
        for pipe in self.pipes:
            way = "fwd" if pipe.forward else "bwd"
            for role, run in (("rx", self._read), ("tx", self._write)):
                self.threads.append(
                    threading.Thread(
                        target=self._run, args=(run, pipe), name=f"{tag}-{way}-{role}", daemon=True
                    )
                )
        self._running = len(self.threads)

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def wake(self) -> None:
        for pipe in self.pipes:
            with pipe.cond:
                pipe.cond.notify_all()

    def abort(self, reset: bool = False) -> None:
        """Tear the connection down; the threads notice and leave."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
        for sock in self._socks:
            if reset:
                # Linger 0: close() then sends RST, as a dropped link would look to TCP.
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            # shutdown() wakes threads blocked in recv()/sendall(); closing here could
            # hand the fd number to another socket under their feet.
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self.wake()

    def _run(self, work: Callable[[_Pipe], None], pipe: _Pipe) -> None:
        try:
            work(pipe)
        except Exception:
            # A bug here must not leave the other three threads waiting forever.
            logger.exception("netem connection %d failed", self.ident)
            self.abort()
        finally:
            self._thread_done()

    def _thread_done(self) -> None:
        with self._lock:
            self._running -= 1
            last = self._running == 0
        if last:
            for sock in self._socks:
                sock.close()
            self._proxy._forget(self)

    def _read(self, pipe: _Pipe) -> None:
        """Read chunks from ``pipe.src``, stamp their release time, queue them."""
        proxy = self._proxy
        while not self.closed:
            imp = proxy._impairment(pipe.forward)
            try:
                data = pipe.src.recv(_chunk_size(imp))
            except OSError:
                self.abort()
                return
            arrival = time.monotonic_ns()
            imp = proxy._impairment(pipe.forward)
            with pipe.cond:
                release, stalled = pipe.schedule.release_ns(arrival, len(data), imp)
                if stalled:
                    proxy._count(pipe.forward, stalls=1)
                pipe.queue.append(_Chunk(release, data))
                pipe.queued_bytes += len(data)
                pipe.cond.notify_all()
                if not data:
                    return
                while pipe.queued_bytes > _MAX_QUEUED and not self.closed:
                    pipe.cond.wait()

    def _write(self, pipe: _Pipe) -> None:
        """Send each queued chunk to ``pipe.dst`` at its release time."""
        proxy = self._proxy
        while True:
            with pipe.cond:
                while True:
                    if self.closed:
                        return
                    if pipe.queue and not proxy._cut:
                        now = time.monotonic_ns()
                        due = pipe.queue[0].release_ns
                        if due <= now:
                            chunk = pipe.queue.popleft()
                            pipe.queued_bytes -= len(chunk.data)
                            pipe.cond.notify_all()
                            break
                        # A long timed wait wakes later the longer it is (0.2 ms
                        # late after 80 ms here), a short one about 0.08 ms: wake
                        # a little before the time, then wait out the rest.
                        left = due - now
                        if left > _FINAL_WAIT_NS:
                            left -= _FINAL_WAIT_NS
                        pipe.cond.wait(left / 1e9)
                    else:
                        pipe.cond.wait()
            try:
                if not chunk.data:
                    pipe.dst.shutdown(socket.SHUT_WR)
                    return
                pipe.dst.sendall(chunk.data)
            except OSError:
                self.abort()
                return
            proxy._count(pipe.forward, nbytes=len(chunk.data))


def _chunk_size(imp: Impairment) -> int:
    if imp.bandwidth is None:
        return _MAX_CHUNK
    # About 2 ms worth of bytes per chunk, so that pacing is smooth, not bursty.
    return max(512, min(_MAX_CHUNK, int(imp.bandwidth / 500)))


def nonblocking_listener(address: tuple[str, int], backlog: int) -> socket.socket:
    """A non-blocking TCP socket listening on ``address`` (IPv6 if the host has a ``:``),
    with SO_REUSEADDR so that a server restarted on a fixed port does not wait out
    TIME_WAIT. ``OSError`` (the port is taken, say) propagates, the socket closed."""
    family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
    listener = socket.socket(family, socket.SOCK_STREAM)
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(address)
        listener.listen(backlog)
        listener.setblocking(False)
    except OSError:
        listener.close()
        raise
    return listener


class Proxy:
    """Forward 127.0.0.1:``port`` to ``target_host``:``target_port`` through impairments.

    ``forward`` applies to bytes from the connecting client to the target,
    ``backward`` to the replies. ``listen_port=0`` picks a free port; read it from
    :attr:`port` after :meth:`start`. ``seed`` makes jitter and loss repeatable.
    """

    def __init__(
        self,
        target_host: str,
        target_port: int,
        *,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        forward: Impairment | None = None,
        backward: Impairment | None = None,
        seed: int | None = None,
    ) -> None:
        self._target = (target_host, target_port)
        self._listen = (listen_host, listen_port)
        self._forward = forward or Impairment()
        self._backward = backward or Impairment()
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._cut = False
        self._counters = (_Counters(), _Counters())  # forward, backward
        self._opened = 0
        self._rejected = 0
        self._conns: set[_Connection] = set()
        self._all_threads: list[threading.Thread] = []
        self._ids = itertools.count(1)
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._acceptor: threading.Thread | None = None
        self._port: int | None = None
        self._started = False
        self._stopped = False

    # ------------------------------------------------------------- lifecycle

    @property
    def port(self) -> int:
        """The port clients connect to (on ``listen_host``)."""
        if self._port is None:
            raise RuntimeError("the proxy has no port before start()")
        return self._port

    @property
    def endpoint(self) -> str:
        """The proxy's address as a Zenoh endpoint, ``tcp/HOST:PORT``."""
        return f"tcp/{self._listen[0]}:{self.port}"

    def start(self) -> Self:
        """Listen and start accepting; returns self."""
        if self._started:
            raise RuntimeError("the proxy was already started (a stopped proxy cannot restart)")
        self._started = True
        listener = nonblocking_listener(self._listen, 64)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._acceptor = threading.Thread(
            target=self._accept_loop, name=f"netem-{self._port}-accept", daemon=True
        )
        self._acceptor.start()
        logger.debug("netem %s -> %s:%d", self.endpoint, *self._target)
        return self

    def stop(self) -> None:
        """Close every socket and join every thread (idempotent)."""
        if not self._started or self._stopped:
            self._stopped = True
            return
        self._stopped = True
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        if self._acceptor is not None:
            self._acceptor.join(_JOIN_TIMEOUT_S)
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        with self._lock:
            conns = list(self._conns)
            threads = list(self._all_threads)
        for conn in conns:
            conn.abort()
        for t in threads:
            t.join(_JOIN_TIMEOUT_S)
            if t.is_alive():
                logger.warning("netem thread %s did not stop", t.name)

    def __enter__(self) -> Self:
        return self if self._started else self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -------------------------------------------------------------- controls

    def set(self, forward: Impairment | None = None, backward: Impairment | None = None) -> None:
        """Change impairments; from the next chunk read (queued chunks keep their times)."""
        with self._lock:
            if forward is not None:
                self._forward = forward
            if backward is not None:
                self._backward = backward

    def cut(self, drop: bool = False) -> None:
        """Stop forwarding; with ``drop``, reset the live connections too.

        Until :meth:`restore`, new connections are accepted and reset at once.
        """
        with self._lock:
            self._cut = True
            conns = list(self._conns)
        if drop:
            for conn in conns:
                conn.abort(reset=True)

    def restore(self) -> None:
        """Forward again and accept new connections; held bytes that are due go at once."""
        with self._lock:
            self._cut = False
            conns = list(self._conns)
        for conn in conns:
            conn.wake()

    def impairments(self) -> tuple[Impairment, Impairment]:
        """The current ``(forward, backward)`` impairments."""
        with self._lock:
            return self._forward, self._backward

    @property
    def is_cut(self) -> bool:
        return self._cut

    def stats(self) -> ProxyStats:
        with self._lock:
            fwd, bwd = self._counters
            return ProxyStats(
                bytes_forward=fwd.bytes,
                bytes_backward=bwd.bytes,
                connections=self._opened,
                active=len(self._conns),
                rejected=self._rejected,
                stalls_forward=fwd.stalls,
                stalls_backward=bwd.stalls,
            )

    # -------------------------------------------------------------- internals

    def _impairment(self, forward: bool) -> Impairment:
        return self._forward if forward else self._backward

    def _count(self, forward: bool, nbytes: int = 0, stalls: int = 0) -> None:
        with self._lock:
            c = self._counters[0 if forward else 1]
            c.bytes += nbytes
            c.stalls += stalls

    def _forget(self, conn: _Connection) -> None:
        with self._lock:
            self._conns.discard(conn)
            live = {t for c in self._conns for t in c.threads}
            self._all_threads = [t for t in self._all_threads if t in live or t.is_alive()]

    def _accept_loop(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._listener, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while True:
                events = sel.select()
                if any(key.fileobj is self._wake_r for key, _ in events):
                    return
                try:
                    client, _ = self._listener.accept()
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    logger.exception("netem %s: accept failed", self.endpoint)
                    return
                self._open(client)

    def _open(self, client: socket.socket) -> None:
        client.setblocking(True)
        if self._cut:
            self._reject(client)
            return
        try:
            upstream = socket.create_connection(self._target, timeout=_CONNECT_TIMEOUT_S)
        except OSError as exc:
            logger.debug("netem %s: target %s:%d: %s", self.endpoint, *self._target, exc)
            self._reject(client)
            return
        upstream.settimeout(None)
        for sock in (client, upstream):
            # Without it Nagle would hold small writes back and add its own delay.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = _Connection(self, next(self._ids), client, upstream)
        with self._lock:
            self._conns.add(conn)
            self._all_threads.extend(conn.threads)
            self._opened += 1
        conn.start()

    def _reject(self, client: socket.socket) -> None:
        # Counted first: the client may look at the counters as soon as it sees the RST.
        with self._lock:
            self._rejected += 1
        with contextlib.suppress(OSError):
            client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        client.close()
