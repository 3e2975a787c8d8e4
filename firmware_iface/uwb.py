"""Qorvo/Decawave DWM1001 tag over UART: a pyserial client of its TLV API.

:class:`UwbTag` sends one request at a time and reads the answer with the codec of
:mod:`firmware_iface.uwb_tlv` (which documents the frames): the API has no start byte
and no CRC, so a reader cannot resynchronise inside a stream; it knows from the command
how many TLVs the answer has, and relies on flushing the line before each request and
on timeouts. :class:`UwbPoller` polls a tag on a thread of its own.
:meth:`UwbTag.wait_ready` waits for a tag that answers late (a busy computer, a tag
still starting) with growing timeouts up to a total (:mod:`firmware_iface.patience`).

Exceptions (all from :mod:`firmware_iface.errors`)::

    FirmwareError
     +-- DeviceError     the port cannot be opened or vanished
     +-- DeviceTimeoutError   no complete answer within the request timeout
     +-- ProtocolError   bytes that do not follow the TLV layouts
     +-- UwbError        the tag answered with a non-zero status (``.code``)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Self

import serial

from firmware_iface.errors import (
    PORT_ERRORS,
    DeviceError,
    DeviceTimeoutError,
    FirmwareError,
    ProtocolError,
    UwbError,
)
from firmware_iface.patience import Patience
from firmware_iface.threads import ThreadRunner
from firmware_iface.uwb_tlv import (
    AnchorRange,
    ErrorCode,
    LocationReport,
    Position,
    Response,
    TlvType,
    UpdateRate,
    decode_response,
    encode_tlv,
    encode_upd_rate_set,
    error_text,
    location_from,
    position_from,
    update_rate_from,
)

__all__ = ["BAUDRATE", "Reading", "UwbPoller", "UwbTag"]

_log = logging.getLogger(__name__)

BAUDRATE: Final = 115200


@dataclass(frozen=True, slots=True)
class Reading:
    """One polled answer, stamped with ``time.monotonic_ns()`` when it had fully arrived."""

    t_ns: int
    position: Position | None
    ranges: tuple[AnchorRange, ...] = ()


_COMMAND_NAMES: Final[dict[int, str]] = {
    TlvType.CMD_POS_GET: "dwm_pos_get",
    TlvType.CMD_UR_SET: "dwm_upd_rate_set",
    TlvType.CMD_UR_GET: "dwm_upd_rate_get",
    TlvType.CMD_LOC_GET: "dwm_loc_get",
}

# pyserial's per-read timeout; the request deadline is checked between reads, so this
# only bounds how late a timeout or close() is noticed.
_READ_SLICE_S: Final = 0.02
# After a timed-out request its answer may still come. The next request waits for the
# line to stay quiet this long first: a flush alone misses bytes still in the driver's
# queue (a pty hands written bytes to the reader a few milliseconds later under load).
_QUIET_AFTER_TIMEOUT_S: Final = 0.1


def _command_name(command: int) -> str:
    return _COMMAND_NAMES.get(command, f"command 0x{command:02X}")


def _discard_rest(port: Any, deadline: float, quiet_s: float = _READ_SLICE_S) -> None:
    """Read and drop bytes until ``quiet_s`` passes without any (or ``deadline``).

    A bad answer is refused at its first bad byte while the rest of it may still be on
    the way; with no start byte to resynchronise on, that rest would otherwise arrive
    after the next request's flush and be read as the start of the next answer.
    """
    quiet_until = time.monotonic() + quiet_s
    while (now := time.monotonic()) < deadline and now < quiet_until:
        if port.read(max(1, port.in_waiting)):
            quiet_until = time.monotonic() + quiet_s


class UwbTag:
    """A DWM1001 tag on a serial port or pyserial URL (``/dev/ttyACM0``, a pty, ``socket://``).

    Thread-safe: requests are serialised, so a poller and other callers may share it.
    If the device disappears, the failing call raises :class:`DeviceError` and the next
    call tries to open the port again, so a replugged tag (same path) is picked up.
    """

    def __init__(self, url: str, *, timeout_s: float = 0.3, open_now: bool = True) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self.url = url
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._serial: Any = None
        self._closed = threading.Event()
        self._answer_may_be_late = False
        if open_now:
            with self._lock:
                self._open()

    # -- lifecycle

    def _open(self) -> Any:
        if self._serial is None:
            try:
                self._serial = serial.serial_for_url(
                    self.url,
                    baudrate=BAUDRATE,
                    timeout=_READ_SLICE_S,
                    write_timeout=self.timeout_s,
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                raise DeviceError(
                    f"{self.url}: cannot open the UWB tag ({exc}); is it plugged in?"
                ) from exc
            _log.debug("%s: opened", self.url)
        return self._serial

    def _drop(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except PORT_ERRORS:
                _log.debug("%s: error while closing a vanished port", self.url, exc_info=True)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called (unlike a vanished port, this is final)."""
        return self._closed.is_set()

    @property
    def is_open(self) -> bool:
        """Whether the port is currently open (it reopens on the next request if not)."""
        return self._serial is not None

    def close(self) -> None:
        """Close the port and end any :meth:`poll` loop; further requests raise DeviceError."""
        self._closed.set()
        with self._lock:
            self._drop()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- requests

    def request(
        self, command: int, value: bytes = b"", *, timeout_s: float | None = None
    ) -> Response:
        """Send one TLV request and return the decoded answer, whatever its status;
        ``timeout_s`` overrides the client's for this request."""
        frame = encode_tlv(command, value)
        with self._lock:
            if self._closed.is_set():
                raise DeviceError(f"{self.url}: the UWB tag client is closed")
            port = self._open()
            try:
                return self._exchange(port, command, frame, timeout_s or self.timeout_s)
            except PORT_ERRORS as exc:
                if isinstance(exc, serial.SerialTimeoutException):
                    raise DeviceTimeoutError(
                        f"{self.url}: could not send {_command_name(command)} within "
                        f"{self.timeout_s:.2f} s; is the tag still reading its UART?"
                    ) from exc
                self._drop()
                raise DeviceError(
                    f"{self.url}: the UWB tag disappeared during {_command_name(command)}: "
                    f"{exc}; check the cable"
                ) from exc

    def _exchange(self, port: Any, command: int, frame: bytes, timeout_s: float) -> Response:
        # A late answer to an earlier, timed-out request would be misread as this one's.
        if self._answer_may_be_late:
            _discard_rest(port, time.monotonic() + timeout_s, _QUIET_AFTER_TIMEOUT_S)
            self._answer_may_be_late = False
        port.reset_input_buffer()
        port.write(frame)
        deadline = time.monotonic() + timeout_s
        buffer = bytearray()
        while True:
            try:
                _, response = decode_response(command, buffer)
            except ProtocolError as exc:
                _discard_rest(port, deadline)
                raise ProtocolError(
                    f"{self.url}: bad answer to {_command_name(command)}: {exc} "
                    f"(bytes {buffer.hex(' ')})"
                ) from exc
            if response is not None:
                return response
            if time.monotonic() >= deadline:
                self._answer_may_be_late = True
                got = f"{len(buffer)} byte(s) {buffer.hex(' ')}" if buffer else "nothing"
                raise DeviceTimeoutError(
                    f"{self.url}: no complete answer to {_command_name(command)} within "
                    f"{timeout_s:.2f} s (got {got}); is the tag powered and in "
                    "UART generic (TLV) mode?"
                )
            buffer += port.read(max(1, port.in_waiting))

    def _checked(self, command: int, value: bytes = b"") -> Response:
        response = self.request(command, value)
        if response.status != ErrorCode.OK:
            raise UwbError(
                f"{self.url}: the tag refused {_command_name(command)}: "
                f"code {response.status} ({error_text(response.status)})",
                response.status,
            )
        return response

    def pos_get(self) -> Position:
        """The tag's last computed position."""
        return position_from(self._checked(TlvType.CMD_POS_GET))

    def wait_ready(self, patience: Patience) -> Position | None:
        """Ask for the position until the tag answers, with growing timeouts up to
        ``patience.total_s`` (:mod:`firmware_iface.patience`): the position, or None when
        the tag answered without one (an error status: it has no fix yet). A port that
        cannot be opened yet, a garbled or a missing answer are tried again;
        :class:`DeviceTimeoutError` (naming the port, the attempts and what to check)
        once the total is spent or the wait cancelled."""
        clock = patience.clock(self.timeout_s)
        last: FirmwareError | None = None
        for timeout in clock:
            started = time.monotonic()
            try:
                response = self.request(TlvType.CMD_POS_GET, timeout_s=timeout)
            except (DeviceTimeoutError, ProtocolError) as exc:
                last = exc
                continue
            except DeviceError as exc:
                if self._closed.is_set():
                    raise
                last = exc  # not there (yet): wait this attempt out, then open it again
                clock.wait(self._closed, timeout - (time.monotonic() - started))
                continue
            if response.status != ErrorCode.OK:
                return None
            return position_from(response)
        what = "stopped waiting (asked to stop) for" if clock.cancelled else "no answer from"
        raise DeviceTimeoutError(
            f"{self.url}: {what} the UWB tag after {clock.describe()}"
            + ("" if last is None else f" (last: {str(last).removeprefix(self.url + ': ')})")
            + ". Is the tag powered, in UART generic (TLV) mode, or the computer too busy "
            "to serve it?"
        )

    def loc_get(self) -> LocationReport:
        """The tag's last position and the ranges it was computed from."""
        return location_from(self._checked(TlvType.CMD_LOC_GET))

    def set_update_rate(self, active_s: float, stationary_s: float) -> None:
        """Set the update intervals (rounded to 100 ms; 0.1..60 s). The tag writes flash."""
        frame = encode_upd_rate_set(active_s, stationary_s)
        self._checked(frame[0], frame[2:])

    def get_update_rate(self) -> UpdateRate:
        """The update intervals (s) when moving and when stationary."""
        return update_rate_from(self._checked(TlvType.CMD_UR_GET))

    # -- polling

    def poll(
        self, rate_hz: float, *, ranges: bool = False, count: int | None = None
    ) -> Iterator[Reading]:
        """Yield a :class:`Reading` ``rate_hz`` times a second until :meth:`close` (or ``count``).

        Ticks are on a fixed grid; a tick missed because a request was slow is skipped
        rather than caught up in a burst. Errors propagate and end the iterator; use
        :class:`UwbPoller` for a loop that rides through an unplugged tag.
        """
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        period_ns = round(1e9 / rate_hz)
        next_ns = time.monotonic_ns()
        done = 0
        while not self._closed.is_set() and (count is None or done < count):
            try:
                if ranges:
                    report = self.loc_get()
                    reading = Reading(time.monotonic_ns(), report.position, report.ranges)
                else:
                    reading = Reading(time.monotonic_ns(), self.pos_get())
            except DeviceError:
                if self._closed.is_set():
                    return  # close() from another thread ends the loop quietly
                raise
            yield reading
            done += 1
            now = time.monotonic_ns()
            next_ns += period_ns
            if next_ns <= now:
                next_ns += ((now - next_ns) // period_ns + 1) * period_ns
            if self._closed.wait((next_ns - now) / 1e9):
                return


def _error_kind(exc: Exception) -> str:
    if isinstance(exc, DeviceTimeoutError):
        return "timeout"
    if isinstance(exc, ProtocolError):
        return "protocol"
    if isinstance(exc, UwbError):
        return "tag"
    return "device"


class UwbPoller:
    """A daemon thread polling a :class:`UwbTag`; keeps going through errors, keeps the latest.

    ``latest()`` gives the newest reading, ``wait_next(timeout)`` blocks for a fresh one,
    ``last_error`` holds the most recent failure (cleared by the next success), and
    ``errors`` counts the failed polls by kind (``timeout``, ``protocol``, ``device``,
    ``tag``: the tag answered with an error status). A failure is logged when its kind
    differs from the last poll's, and at most every ``LOG_EVERY_S`` while it repeats
    with good polls in between, so a tag garbling every other answer is seen, not a
    line per poll.
    """

    LOG_EVERY_S = 10.0

    def __init__(self, tag: UwbTag, rate_hz: float, *, ranges: bool = False) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.tag = tag
        self.rate_hz = rate_hz
        self.ranges = ranges
        self.last_error: Exception | None = None
        self.errors: dict[str, int] = {}
        self._logged: dict[str, float] = {}
        self._latest: Reading | None = None
        self._cond = threading.Condition()
        self._runner = ThreadRunner(
            f"uwb-poll {tag.url}", self._run, what=f"{tag.url}: UWB poller", logger=_log
        )

    def start(self) -> Self:
        self._runner.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop polling and join the thread (within ``timeout_s``); re-raise its crash."""
        self._runner.stop(timeout_s)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def latest(self) -> Reading | None:
        with self._cond:
            return self._latest

    def wait_next(self, timeout_s: float) -> Reading | None:
        """The next reading newer than the current one, or None after ``timeout_s``."""
        with self._cond:
            before = self._latest
            self._cond.wait_for(lambda: self._latest is not before, timeout_s)
            return self._latest if self._latest is not before else None

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        stop = self._runner.stop_event
        while not stop.is_set():
            started = time.monotonic()
            try:
                if self.ranges:
                    report = self.tag.loc_get()
                    reading = Reading(time.monotonic_ns(), report.position, report.ranges)
                else:
                    reading = Reading(time.monotonic_ns(), self.tag.pos_get())
            except (DeviceError, DeviceTimeoutError, ProtocolError, UwbError) as exc:
                if self.tag.closed:
                    return
                kind = _error_kind(exc)
                self.errors[kind] = self.errors.get(kind, 0) + 1
                if (
                    type(exc) is not type(self.last_error)
                    and started - self._logged.get(kind, -math.inf) >= self.LOG_EVERY_S
                ):
                    self._logged[kind] = started
                    _log.warning("%s (%d %s errors so far)", exc, self.errors[kind], kind)
                self.last_error = exc
            else:
                self.last_error = None
                with self._cond:
                    self._latest = reading
                    self._cond.notify_all()
            stop.wait(max(0.0, period - (time.monotonic() - started)))
