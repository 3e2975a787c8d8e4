"""Host client of the omniwheel motor board (``PROTOCOL.md`` next to this file).

:class:`MotorBoard` opens a serial device or any pyserial URL (``/dev/ttyUSB0``, a
pty, ``loop://``, ``socket://host:port``) and runs a reader thread that feeds a
:class:`~firmware_iface.framing.FrameReader`. What the board sends on its own
(ENCODER_REPORT, STATUS, the NACK of a refused SETPOINT) is kept as the latest of
each kind, put in a bounded queue (oldest dropped first) and handed to an optional
callback, each wrapped in :class:`Received` with the host receive time
(``time.monotonic_ns()``) and the board timestamp unwrapped to 64 bits.

Requests (:meth:`~MotorBoard.configure`, :meth:`~MotorBoard.info`,
:meth:`~MotorBoard.estop`, :meth:`~MotorBoard.time_sync`,
:meth:`~MotorBoard.heartbeat`) are serialised, one outstanding at a time, and matched
as section 4 says: ACK and NACK by the echoed ``seq``, INFO and STATUS by type,
TIMESYNC_RESPONSE by ``ts1``. Each attempt waits ``timeout_s``; a timed-out attempt,
or a NACK ``BUSY``, is retried ``retries`` times with a new ``seq``; an ACK or NACK
that echoes an earlier attempt's ``seq`` of the same request still answers it. A request
given a :class:`~firmware_iface.patience.Patience` retries instead with growing timeouts
until its total is spent, and rides through a port being reopened meanwhile: for a board
that answers late (booting, or an emulator on a busy computer), and for the e-stop,
which must not hang on the one short reply it may have just missed.
:meth:`~MotorBoard.set_wheel_speeds` is fire-and-forget: the board only answers a
refused setpoint (see :meth:`~MotorBoard.nack_for`).

If the device vanishes (a read or write fails), the reader closes the port and
reopens the same URL with exponential backoff; :attr:`~MotorBoard.connected` and
:attr:`~MotorBoard.reconnects` tell what happened. While disconnected, sending
raises :class:`DeviceError`.

Exceptions (all from :mod:`firmware_iface.errors`)::

    FirmwareError
     +-- DeviceError          the port cannot be opened, vanished, or the client is closed
     +-- DeviceTimeoutError   no answer to a request after every retry
     +-- MotorNackError       the board refused a request (``.code``, a NackCode or int)
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Any, Final, Generic, Self, TypeVar, cast

import serial

from firmware_iface.errors import (
    PORT_ERRORS,
    DeviceError,
    DeviceTimeoutError,
    MotorNackError,
    ProtocolError,
)
from firmware_iface.framing import Frame, FrameReader, FrameStats, encode
from firmware_iface.motor_messages import (
    Ack,
    Configure,
    EncoderReport,
    Estop,
    EstopAction,
    Heartbeat,
    Info,
    InfoRequest,
    Message,
    MsgType,
    Nack,
    NackCode,
    Setpoint,
    Status,
    TimeSyncRequest,
    TimeSyncResponse,
    from_frame,
)
from firmware_iface.patience import AttemptClock, Patience
from firmware_iface.threads import ThreadRunner, stop_all

__all__ = ["BAUDRATE", "MotorBoard", "Received", "TimeSync"]

_log = logging.getLogger(__name__)

BAUDRATE: Final = 1_000_000
# How long the reader blocks on a port without a file descriptor (loop://, socket://);
# it bounds how long close() waits for it. Ports with one are woken at once.
_READ_SLICE_S: Final = 0.05
_U32_SPAN: Final = 1 << 32
_U32_HALF: Final = 1 << 31
_NACKS_KEPT: Final = 256

M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class Received(Generic[M]):
    """A message from the board with when it was sent and when it arrived."""

    message: M
    seq: int
    board_time_us: int  # the header timestamp, unwrapped to 64 bits
    host_ns: int  # time.monotonic_ns() when the frame was decoded


@dataclass(frozen=True)
class TimeSync:
    """One TIMESYNC exchange (PROTOCOL.md section 6); host times are monotonic_ns."""

    board_minus_host_ns: int
    round_trip_ns: int
    board_ns: int  # tc1: the board clock when the request arrived
    host_ns: int  # t4: when the response arrived


@dataclass
class _Pending:
    reply_type: int | None
    ts1: int | None = None
    seq: int = -1
    reply: Received[Message] | None = None
    # every attempt's seq: a late ACK of an earlier attempt answers the request too
    seqs: set[int] = field(default_factory=set)


class MotorBoard:
    """One motor board on ``url``; thread-safe, a context manager.

    ``heartbeat_s`` starts a thread that sends a HEARTBEAT that often (keep it well
    under the board's watchdog period). ``on_report`` is called on the reader thread
    for every board-initiated message; keep it short.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = BAUDRATE,
        timeout_s: float = 0.05,
        retries: int = 2,
        heartbeat_s: float | None = None,
        reconnect: bool = True,
        backoff_s: tuple[float, float] = (0.01, 0.5),
        queue_size: int = 1024,
        on_report: Callable[[Received[Message]], None] | None = None,
        first_seq: int = 0,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if heartbeat_s is not None and not heartbeat_s > 0:
            raise ValueError(f"heartbeat_s must be positive or None, got {heartbeat_s}")
        if not 0 < backoff_s[0] <= backoff_s[1]:
            raise ValueError(f"backoff_s must be (min, max) with 0 < min <= max, got {backoff_s}")
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.retries = retries
        self.heartbeat_s = heartbeat_s
        self.reconnect = reconnect
        self.backoff_s = backoff_s
        self._on_report = on_report

        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._request_lock = threading.Lock()
        self._closed = threading.Event()
        self._t0_ns = time.monotonic_ns()
        self._seq = first_seq & 0xFFFF
        self._frames = FrameReader()

        # Guarded by _cond.
        self._connected = False
        self._reconnects = 0
        self._pending: _Pending | None = None
        self._encoder: Received[EncoderReport] | None = None
        self._status: Received[Status] | None = None
        self._nacks: collections.OrderedDict[int, Received[Nack]] = collections.OrderedDict()
        self._queue: collections.deque[Received[Message]] = collections.deque(maxlen=queue_size)
        self.queue_overflows = 0
        self.bad_messages = 0  # CRC fine but not a message this host understands
        self.lost_frames = 0  # gaps in the board's sequence numbers
        self.late_replies = 0  # ACK/NACK for a request no longer waited for
        self._last_board_seq: int | None = None
        self._last_raw_us: int | None = None
        self._epoch_us = 0

        self._port: Any = self._open()
        self._connected = True
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        # Both stop on _closed, which the requests' waits watch too.
        self._threads = [
            ThreadRunner(
                f"motor-rx {url}",
                self._read_loop,
                stop_event=self._closed,
                wake=self._wake_reader,
                what=f"{url}: motor board reader",
                logger=_log,
            )
        ]
        if heartbeat_s is not None:
            self._threads.append(
                ThreadRunner(
                    f"motor-hb {url}",
                    self._heartbeat_loop,
                    stop_event=self._closed,
                    what=f"{url}: motor board heartbeat",
                    logger=_log,
                )
            )
        for runner in self._threads:
            runner.start()

    # ------------------------------------------------------------- lifecycle

    def _open(self) -> Any:
        try:
            port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=_READ_SLICE_S, write_timeout=0.5
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(
                f"{self.url}: cannot open the motor board ({exc}); is it plugged in?"
            ) from exc
        # Bytes queued before we looked belong to no request of ours and are stale.
        with contextlib.suppress(*PORT_ERRORS):
            port.reset_input_buffer()
        _log.debug("%s: opened", self.url)
        return port

    def close(self) -> None:
        """Stop every thread and close the port (idempotent); re-raises a thread's crash
        once the port is closed."""
        if self._closed.is_set():
            return
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        try:
            stop_all(self._threads, 2.0)
        finally:
            with self._write_lock:
                port, self._port = self._port, None
            self._close_port(port)
            with self._cond:
                self._connected = False
            for fd in (self._wake_r, self._wake_w):
                os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _close_port(self, port: Any) -> None:
        if port is None:
            return
        try:
            port.close()
        except PORT_ERRORS:
            _log.debug("%s: error while closing a vanished port", self.url, exc_info=True)

    # ------------------------------------------------------------ properties

    @property
    def connected(self) -> bool:
        """Whether the port is open now (False while the reader waits to reopen it)."""
        with self._cond:
            return self._connected

    @property
    def reconnects(self) -> int:
        """How many times the port was reopened after it vanished."""
        with self._cond:
            return self._reconnects

    @property
    def frame_stats(self) -> FrameStats:
        """A copy of the frame reader's counters (dropped segments by reason)."""
        with self._cond:
            return replace(self._frames.stats)

    @property
    def encoder(self) -> Received[EncoderReport] | None:
        """The latest ENCODER_REPORT, or None before the first."""
        with self._cond:
            return self._encoder

    @property
    def status(self) -> Received[Status] | None:
        """The latest STATUS, or None before the first."""
        with self._cond:
            return self._status

    def wait_connected(self, timeout_s: float) -> bool:
        with self._cond:
            return (
                self._cond.wait_for(lambda: self._connected or self._closed.is_set(), timeout_s)
                and not self._closed.is_set()
            )

    def get_report(self, timeout_s: float | None = None) -> Received[Message] | None:
        """The oldest queued board-initiated message, waiting up to ``timeout_s``."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._queue), timeout_s):
                return None
            return self._queue.popleft()

    def drain_reports(self) -> list[Received[Message]]:
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def wait_status(
        self,
        predicate: Callable[[Status], bool] = lambda _: True,
        timeout_s: float = 1.0,
        *,
        after_ns: int | None = None,
    ) -> Received[Status] | None:
        """The latest STATUS once it satisfies ``predicate`` (and arrived after
        ``after_ns``, a monotonic_ns), or None after ``timeout_s``."""

        def ready() -> bool:
            s = self._status
            return (
                s is not None
                and (after_ns is None or s.host_ns > after_ns)
                and predicate(s.message)
            )

        with self._cond:
            return self._status if self._cond.wait_for(ready, timeout_s) else None

    def wait_encoder(
        self, timeout_s: float = 1.0, *, after_ns: int | None = None
    ) -> Received[EncoderReport] | None:
        """The latest ENCODER_REPORT received after ``after_ns`` (monotonic_ns)."""

        def ready() -> bool:
            e = self._encoder
            return e is not None and (after_ns is None or e.host_ns > after_ns)

        with self._cond:
            return self._encoder if self._cond.wait_for(ready, timeout_s) else None

    def nack_for(self, seq: int, timeout_s: float = 0.0) -> Nack | None:
        """The NACK the board sent for the frame we sent with ``seq`` outside a
        request (a SETPOINT, a raw frame), waiting up to ``timeout_s``."""
        with self._cond:
            if not self._cond.wait_for(lambda: seq in self._nacks, timeout_s):
                return None
            return self._nacks[seq].message

    # ---------------------------------------------------------------- sending

    def send(self, message: Message) -> int:
        """Send one message without waiting for anything; returns its ``seq``."""
        return self._send_frame(message.TYPE, message.pack())

    def send_raw(self, msg_type: int, body: bytes) -> int:
        """Send any type and body (for tests of the board's refusals); returns ``seq``."""
        return self._send_frame(msg_type, body)

    def _send_frame(self, msg_type: int, body: bytes, pending: _Pending | None = None) -> int:
        with self._write_lock:
            port = self._port
            if port is None:
                raise DeviceError(
                    f"{self.url}: the motor board is not connected"
                    + ("; the client is closed" if self._closed.is_set() else "; reconnecting")
                )
            seq = self._seq
            self._seq = (seq + 1) & 0xFFFF
            stamp = ((time.monotonic_ns() - self._t0_ns) // 1000) % _U32_SPAN
            data = encode(Frame(msg_type, seq, stamp, body))
            if pending is not None:
                # Before the write: the reply may be decoded before write() returns.
                with self._cond:
                    pending.seq = seq
                    pending.seqs.add(seq)
                    self._pending = pending
            try:
                _write(port, data)
            except PORT_ERRORS as exc:
                self._wake_reader()
                raise DeviceError(
                    f"{self.url}: writing {_type_name(msg_type)} failed ({exc}); "
                    "the board may have been unplugged"
                ) from exc
        return seq

    def _wake_reader(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def set_wheel_speeds(self, w0: float, w1: float, w2: float) -> int:
        """Command wheel speeds (rad/s); fire-and-forget, returns the SETPOINT's ``seq``."""
        speeds = (float(w0), float(w1), float(w2))
        if not all(math.isfinite(w) for w in speeds):
            raise ValueError(f"wheel speeds must be finite, got {speeds}")
        return self.send(Setpoint(speeds))

    def request(
        self,
        make: Callable[[], Message],
        reply_type: int | None,
        *,
        ts1: bool = False,
        patience: Patience | None = None,
    ) -> Received[Message]:
        """Send ``make()`` and wait for its reply: an ACK/NACK echoing its ``seq``, or a
        message of ``reply_type``. Retries with a fresh message and ``seq``: ``retries``
        times at ``timeout_s``, or with ``patience`` as long as it says (module doc)."""
        if patience is not None:
            return self._request_patiently(make, reply_type, ts1, patience)
        name = "request"
        with self._request_lock:
            attempts = 1 + self.retries
            for attempt in range(attempts):
                message = make()
                name = message.TYPE.name
                pending = _Pending(reply_type)
                if ts1 and isinstance(message, TimeSyncRequest):
                    pending.ts1 = message.ts1
                reply = self._attempt(message, pending, self.timeout_s)
                if reply is None:
                    if self._closed.is_set():
                        raise DeviceError(f"{self.url}: the client was closed during {name}")
                    _log.debug("%s: %s attempt %d timed out", self.url, name, attempt + 1)
                    continue
                nack = reply.message
                if isinstance(nack, Nack):
                    if nack.code == NackCode.BUSY and attempt + 1 < attempts:
                        continue
                    raise MotorNackError(
                        f"{self.url}: the board refused {name}: {_code_name(nack.code)}",
                        int(nack.code),
                    )
                return reply
        raise DeviceTimeoutError(
            f"{self.url}: no reply to {name} within {self.timeout_s:.3f} s "
            f"({attempts} attempts); is the board powered and connected?"
        )

    def _request_patiently(
        self, make: Callable[[], Message], reply_type: int | None, ts1: bool, patience: Patience
    ) -> Received[Message]:
        """:meth:`request` with growing timeouts (:mod:`firmware_iface.patience`). One
        pending request over every attempt, so a reply to any of them is taken, also one
        that arrives between two."""
        name = "request"
        clock = patience.clock(self.timeout_s)
        pending = _Pending(reply_type)
        unsent = ""
        with self._request_lock:
            try:
                for timeout in clock:
                    message = make()
                    name = message.TYPE.name
                    if ts1 and isinstance(message, TimeSyncRequest):
                        pending.ts1 = message.ts1
                    try:
                        self._send_frame(message.TYPE, message.pack(), pending)
                    except DeviceError as exc:
                        if self._closed.is_set():
                            raise
                        # reopening (unplugged, replugged): wait for the port, try again
                        unsent = str(exc)
                        self._wait_connected(clock, timeout)
                        continue
                    reply = self._wait_reply(pending, clock, timeout)
                    if reply is None:
                        if self._closed.is_set():
                            raise DeviceError(f"{self.url}: the client was closed during {name}")
                        continue
                    nack = reply.message
                    if isinstance(nack, Nack):
                        if nack.code == NackCode.BUSY:
                            pending.reply = None
                            continue
                        raise MotorNackError(
                            f"{self.url}: the board refused {name}: {_code_name(nack.code)}",
                            int(nack.code),
                        )
                    return reply
            finally:
                with self._cond:
                    self._pending = None
        what = "stopped waiting (asked to stop) for" if clock.cancelled else "no reply to"
        raise DeviceTimeoutError(
            f"{self.url}: {what} {name} after {clock.describe()}"
            + (f" (the port was away: {unsent})" if unsent and not pending.seqs else "")
            + ". Is the board powered and connected, or the computer too busy to serve it?"
        )

    def _wait_reply(
        self, pending: _Pending, clock: AttemptClock, timeout_s: float
    ) -> Received[Message] | None:
        cancel = clock.patience.cancel
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if pending.reply is not None or self._closed.is_set():
                    return pending.reply
                left = end - time.monotonic()
                if left <= 0 or (cancel is not None and cancel.is_set()):
                    return None
                # a slice, so that a cancel (which does not notify us) is seen soon
                self._cond.wait(min(left, 0.1) if cancel is not None else left)

    def _wait_connected(self, clock: AttemptClock, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not clock.cancelled:
            if self.wait_connected(min(0.1, max(0.0, end - time.monotonic()))):
                return

    def _attempt(
        self, message: Message, pending: _Pending, timeout_s: float
    ) -> Received[Message] | None:
        try:
            self._send_frame(message.TYPE, message.pack(), pending)
            with self._cond:
                self._cond.wait_for(
                    lambda: pending.reply is not None or self._closed.is_set(), timeout_s
                )
        finally:
            with self._cond:
                self._pending = None
        return pending.reply

    def configure(
        self, watchdog_ms: int, encoder_rate_hz: int, *, patience: Patience | None = None
    ) -> None:
        """Set the watchdog period and the encoder report rate (0 = no reports)."""
        self.request(lambda: Configure(watchdog_ms, encoder_rate_hz), MsgType.ACK,
                     patience=patience)

    def info(self, *, patience: Patience | None = None) -> Info:
        reply = self.request(InfoRequest, MsgType.INFO, patience=patience).message
        assert isinstance(reply, Info)
        return reply

    def estop(self, engage: bool, *, patience: Patience | None = None) -> None:
        """Engage (or release) the e-stop, waiting for the board's ACK; with
        ``patience`` the ESTOP frame is sent again at every attempt until one is
        acknowledged or the total is spent."""
        action = EstopAction.ENGAGE if engage else EstopAction.RELEASE
        self.request(lambda: Estop(action), MsgType.ACK, patience=patience)

    def heartbeat(self, *, patience: Patience | None = None) -> Status:
        """Feed the watchdog and wait for the STATUS it asks for."""
        reply = self.request(Heartbeat, MsgType.STATUS, patience=patience).message
        assert isinstance(reply, Status)
        return reply

    def time_sync(self) -> TimeSync:
        """One TIMESYNC exchange against ``time.monotonic_ns()``."""
        reply = self.request(
            lambda: TimeSyncRequest(0, time.monotonic_ns()), MsgType.TIMESYNC_RESPONSE, ts1=True
        )
        response = reply.message
        assert isinstance(response, TimeSyncResponse)
        t1, t4 = response.ts1, reply.host_ns
        return TimeSync(
            board_minus_host_ns=response.tc1 - (t1 + t4) // 2,
            round_trip_ns=t4 - t1,
            board_ns=response.tc1,
            host_ns=t4,
        )

    # ---------------------------------------------------------------- reader

    def _read_loop(self) -> None:
        backoff = self.backoff_s[0]
        while not self._closed.is_set():
            port = self._port
            if port is None:
                if not self.reconnect:
                    self._closed.wait()
                    return
                try:
                    port = self._open()
                except DeviceError as exc:
                    _log.debug("%s", exc)
                    if self._closed.wait(backoff):
                        return
                    backoff = min(2.0 * backoff, self.backoff_s[1])
                    continue
                backoff = self.backoff_s[0]
                with self._write_lock:
                    if self._closed.is_set():
                        self._close_port(port)
                        return
                    self._port = port
                with self._cond:
                    self._frames.reset()
                    self._last_board_seq = None
                    self._connected = True
                    self._reconnects += 1
                    self._cond.notify_all()
                _log.info("%s: reconnected", self.url)
                continue
            try:
                data = self._read(port)
            except PORT_ERRORS as exc:
                if self._closed.is_set():
                    return
                _log.info("%s: the motor board vanished (%s); reopening", self.url, exc)
                with self._write_lock:
                    self._port = None
                self._close_port(port)
                with self._cond:
                    self._connected = False
                    self._cond.notify_all()
                continue
            if data:
                self._on_bytes(data)

    def _read(self, port: Any) -> bytes:
        fd = getattr(port, "fd", None)
        if isinstance(fd, int):
            # Straight to the fd: pyserial's read() costs far more than the pty itself.
            readable, _, _ = select.select([fd, self._wake_r], [], [], 1.0)
            if self._wake_r in readable:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 64)
            if fd not in readable:
                return b""
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return b""
            if not data:
                raise OSError(errno.EIO, "end of file on the device")
            return data
        chunk: bytes = port.read(max(1, port.in_waiting))
        return chunk

    def _on_bytes(self, data: bytes) -> None:
        host_ns = time.monotonic_ns()
        frames = self._frames.feed(data)
        if not frames:
            return
        handed: list[Received[Message]] = []
        with self._cond:
            for frame in frames:
                rec = self._receive(frame, host_ns)
                if rec is not None:
                    handed.append(rec)
            self._cond.notify_all()
        if self._on_report is not None:
            for rec in handed:
                try:
                    self._on_report(rec)
                except Exception:  # a user callback must not kill the reader
                    _log.exception("%s: on_report callback failed", self.url)

    def _receive(self, frame: Frame, host_ns: int) -> Received[Message] | None:
        """Dispatch one frame (caller holds _cond); returns it if board-initiated."""
        try:
            message = from_frame(frame)
        except ProtocolError as exc:
            self.bad_messages += 1
            _log.debug("%s: dropped a frame: %s", self.url, exc)
            return None
        self._count_gap(frame.seq)
        raw = frame.timestamp_us
        if self._last_raw_us is not None and self._last_raw_us - raw > _U32_HALF:
            self._epoch_us += _U32_SPAN
        self._last_raw_us = raw
        rec: Received[Message] = Received(message, frame.seq, self._epoch_us + raw, host_ns)
        pending = self._pending
        if isinstance(message, Ack | Nack):
            if (
                pending is not None
                and pending.reply is None
                and (message.acked_seq == pending.seq or message.acked_seq in pending.seqs)
            ):
                pending.reply = rec
                return None
            if isinstance(message, Ack):
                self.late_replies += 1
                return None
            self._nacks[message.acked_seq] = cast("Received[Nack]", rec)
            while len(self._nacks) > _NACKS_KEPT:
                self._nacks.popitem(last=False)
            return self._enqueue(rec)
        if (
            pending is not None
            and pending.reply is None
            and pending.reply_type == message.TYPE
            and (pending.ts1 is None or getattr(message, "ts1", None) == pending.ts1)
        ):
            pending.reply = rec
        if isinstance(message, EncoderReport):
            self._encoder = cast("Received[EncoderReport]", rec)
            return self._enqueue(rec)
        if isinstance(message, Status):
            self._status = cast("Received[Status]", rec)
            return self._enqueue(rec)
        if message.TYPE < 0x80:
            self.bad_messages += 1  # a host-to-board type coming from the board
        return None

    def _enqueue(self, rec: Received[Message]) -> Received[Message]:
        if len(self._queue) == self._queue.maxlen:
            self.queue_overflows += 1
        self._queue.append(rec)
        return rec

    def _count_gap(self, seq: int) -> None:
        last = self._last_board_seq
        if last is not None:
            gap = (seq - last - 1) & 0xFFFF
            if gap < 0x8000:
                self.lost_frames += gap
        self._last_board_seq = seq

    # ------------------------------------------------------------- heartbeat

    def _heartbeat_loop(self) -> None:
        assert self.heartbeat_s is not None
        while not self._closed.wait(self.heartbeat_s):
            # While reconnecting sending fails; the reader brings the port back.
            with contextlib.suppress(DeviceError):
                self.send(Heartbeat())


def _write(port: Any, data: bytes) -> None:
    """``port.write(data)``, straight to the file descriptor when the port has one: a
    frame is a few dozen bytes and the device takes them at once, while pyserial's
    write() adds a select() and its timeout bookkeeping to every call (the control loop
    sends a SETPOINT every period). A full output buffer falls back to pyserial, which
    waits for room up to its write timeout."""
    fd = getattr(port, "fd", None)
    if isinstance(fd, int):
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        if n == len(data):
            return
        data = data[n:]
    port.write(data)


def _type_name(msg_type: int) -> str:
    try:
        return MsgType(msg_type).name
    except ValueError:
        return f"type 0x{msg_type:02x}"


def _code_name(code: int) -> str:
    try:
        return NackCode(code).name
    except ValueError:
        return f"code {code}"
