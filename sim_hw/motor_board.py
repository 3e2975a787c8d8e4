"""An emulated omniwheel motor board behind a real pseudo-terminal.

The board speaks ``firmware_iface/PROTOCOL.md`` version 1 byte for byte: frames are
decoded with :class:`~firmware_iface.framing.FrameReader` and answered in arrival
order from one serving thread, which owns every piece of board state, so no
request handler needs a lock. Physics comes from a :class:`~sim_hw.world.World`:
accepted setpoints go to :meth:`World.set_wheel_setpoints`, stops to
:meth:`World.stop`, and encoder reports read :meth:`World.encoder_counts`.

Behaviour, as the protocol asks: SETPOINT is not acknowledged (only NACKed when
refused: ``BAD_VALUE`` for a non-finite speed or one above the board's limit,
``ESTOPPED`` while the e-stop is engaged); HEARTBEAT is answered by STATUS; ESTOP and
CONFIGURE by ACK or NACK; INFO_REQUEST by INFO; TIMESYNC_REQUEST by
TIMESYNC_RESPONSE with the board clock at the request's arrival. Unknown types (and
board-to-host types sent to the board) get NACK ``UNKNOWN_TYPE``, a wrong body length
``BAD_LENGTH``. STATUS is also sent when ``watchdog_tripped``, ``estopped`` or the
fault bits change, and at least every ``status_period_s``. The board starts tripped,
as after a reset. Timestamps are the board's own clock: µs since :meth:`start`
(plus ``clock_start_us``, to bring the u32 wrap near).

Choices of this emulator, where the protocol leaves room: a change of
``last_command_seq`` alone does not trigger a STATUS (it would turn every setpoint
into a STATUS); setpoints refused with a NACK do not feed the watchdog; the
``RX_ERRORS`` bit is set when the board's frame reader dropped segments since the
previous STATUS; releasing the e-stop is refused (NACK ``FAULT``) while any of
:data:`DRIVE_INHIBITING_FAULTS` is set.

Fault hooks for tests: :attr:`EmulatedMotorBoard.output_faults` (drop, corrupt,
split or delay outgoing frames, see :class:`OutputFaults`), :meth:`freeze` /
:meth:`thaw` (a hung firmware: input is read and thrown away, nothing is sent, no
timer runs), :meth:`unplug` / :meth:`replug` (the pty goes away; a new one is made
and the stable symlink :attr:`path` is re-pointed; the board itself keeps running,
so its watchdog trips while unplugged), :meth:`set_faults` (fault bits),
:attr:`busy_configures` (answer the next N CONFIGUREs with ``BUSY``),
:meth:`reverse_encoders` (an encoder wired backwards, its A and B channels swapped:
it counts down while its wheel turns forwards, from the count it had, as a real
counter would after a re-wiring; the wheel itself still turns as commanded).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

from firmware_iface.errors import ProtocolError
from firmware_iface.framing import Frame, FrameReader, FrameStats
from firmware_iface.motor_messages import (
    BODY_LENGTHS,
    MESSAGE_TYPES,
    Ack,
    Configure,
    EncoderReport,
    Estop,
    EstopAction,
    Fault,
    Heartbeat,
    Info,
    InfoRequest,
    Message,
    Nack,
    NackCode,
    Setpoint,
    Status,
    TimeSyncRequest,
    TimeSyncResponse,
    encode_message,
    from_frame,
)
from sim_hw.pty_device import ByteFaults, PtyDevice, PtyNames
from sim_hw.world import World

__all__ = ["DRIVE_INHIBITING_FAULTS", "EmulatedMotorBoard", "OutputFaults"]

_log = logging.getLogger(__name__)

DRIVE_INHIBITING_FAULTS: Final = (
    Fault.UNDERVOLTAGE
    | Fault.OVERVOLTAGE
    | Fault.OVERCURRENT
    | Fault.OVERTEMPERATURE
    | Fault.DRIVER
)
WATCHDOG_MS_RANGE: Final = (10, 0xFFFF)
ENCODER_RATE_MAX_HZ: Final = 1000
DEFAULT_WATCHDOG_MS: Final = 250
_U32: Final = 0xFFFFFFFF
_I32_HALF: Final = 1 << 31
_FIRST_BOARD_TYPE: Final = 0x80


def _int32(value: int) -> int:
    """``value`` wrapped to a signed 32-bit counter, as the board's counters wrap."""
    return (value + _I32_HALF) % (2 * _I32_HALF) - _I32_HALF


def _corrupt(data: bytes) -> bytes:
    # The middle byte is inside the COBS data; flipping one bit there breaks the CRC.
    out = bytearray(data)
    i = (len(out) - 1) // 2
    flipped = out[i] ^ 0x01
    out[i] = flipped if flipped else out[i] ^ 0x02
    return bytes(out)


@dataclass(frozen=True)
class OutputFaults(ByteFaults):
    """What the board's write path does to outgoing frames; the default does nothing.

    Frames are counted from when the faults were set, over ``types`` only (all types
    if None): every ``drop_every``-th is not sent, every ``corrupt_every``-th has one
    byte altered (never into a 0x00, so the delimiters stay where they were and the
    receiver must catch it by COBS or CRC). Each frame sent is written in ``split``
    pieces ``split_gap_s`` apart, the first ``delay_s`` after it was built; order is
    always kept.
    """

    types: frozenset[int] | None = None

    def _covers(self, key: int | None) -> bool:
        return self.types is None or key in self.types

    _corrupt = staticmethod(_corrupt)


class EmulatedMotorBoard(PtyDevice[OutputFaults]):
    """Motor board ``index`` of ``world``; clients open :attr:`path` (a stable symlink)."""

    _names = PtyNames("motor board", "motor-board", "omnifleet-motor-", "frames")

    def __init__(
        self,
        world: World,
        index: int,
        *,
        firmware_version: tuple[int, int, int] = (1, 0, 0),
        battery_mv: int = 12_600,
        max_wheel_speed_rad_s: float | None = None,
        status_period_s: float = 0.4,
        first_seq: int = 0,
        clock_start_us: int = 0,
        link_dir: str | os.PathLike[str] | None = None,
        name: str | None = None,
    ) -> None:
        if not 0 <= index < world.n_robots:
            raise IndexError(f"robot index {index} out of range for {world.n_robots} robots")
        if not 0.0 < status_period_s <= 0.5:
            # PROTOCOL.md section 2: STATUS at least at 2 Hz.
            raise ValueError(f"status_period_s must be in (0, 0.5], got {status_period_s}")
        self.world = world
        self.index = index
        self.firmware_version = firmware_version
        self.battery_mv = battery_mv
        self.max_wheel_speed_rad_s = (
            world.config.wheel_speed_limit_rad_s
            if max_wheel_speed_rad_s is None
            else max_wheel_speed_rad_s
        )
        self.status_period_s = status_period_s
        self.busy_configures = 0
        # A board clock that starts near 2**32 lets tests see the u32 wrap soon.
        self._clock_start_ns = clock_start_us * 1000
        self._seq = first_seq & 0xFFFF
        super().__init__(name if name is not None else f"motor{index}", link_dir, OutputFaults())

        # Board state: touched only by the serving thread once started.
        self._t0_ns = time.monotonic_ns()
        self._rx = FrameReader()
        self._watchdog_ms = DEFAULT_WATCHDOG_MS
        self._encoder_rate_hz = 0
        self._tripped = True
        self._estopped = False
        self._faults = Fault.NONE
        self._last_command_seq = 0
        self._last_feed_ns = 0
        self._encoder_due_ns = 0
        self._status_due_ns = 0
        self._rx_dropped_at_status = 0
        # reversed encoders: report = sign * true + offset (int32 arithmetic), the offset
        # chosen at each change so that the count goes on from where it was
        self._reversed: frozenset[int] = frozenset()
        self._tick_offsets = [0, 0, 0]
        # The last setpoint accepted from the chunk being handled (see _apply_setpoint).
        self._pending_speeds: tuple[float, float, float] | None = None

        self.frames_sent = self.frames_dropped = self.frames_corrupted = 0
        self.frames_received = 0

    # ------------------------------------------------------------- lifecycle

    def _on_start(self) -> None:
        # start() resets the board clock.
        now = time.monotonic_ns()
        self._t0_ns = now
        self._last_feed_ns = now
        self._status_due_ns = now
        # After reset the wheels are stopped until the first setpoint (PROTOCOL.md 5).
        self._stop_wheels()

    # ------------------------------------------------------- state for tests

    def board_ns(self) -> int:
        """The board clock: ns since :meth:`start` (plus ``clock_start_us``)."""
        return time.monotonic_ns() - self._t0_ns + self._clock_start_ns

    @property
    def watchdog_tripped(self) -> bool:
        return self._tripped

    @property
    def estopped(self) -> bool:
        return self._estopped

    @property
    def last_command_seq(self) -> int:
        return self._last_command_seq

    @property
    def watchdog_ms(self) -> int:
        return self._watchdog_ms

    @property
    def encoder_rate_hz(self) -> int:
        return self._encoder_rate_hz

    @property
    def rx_stats(self) -> FrameStats:
        """What the board's own frame reader counted (a live object)."""
        return self._rx.stats

    @property
    def output_faults(self) -> OutputFaults:
        return self._byte_faults

    @output_faults.setter
    def output_faults(self, faults: OutputFaults) -> None:
        self._set_byte_faults(faults)

    # ------------------------------------------------------------ fault hooks

    def freeze(self) -> None:
        """Hang the firmware: read and discard input, send nothing, run no timer."""
        self._control("freeze")

    def thaw(self) -> None:
        """Resume after :meth:`freeze` (the watchdog trips at once if it has run out)."""
        self._control("thaw")

    def set_faults(self, faults: Fault) -> None:
        """Set the STATUS fault bits (a STATUS goes out if they changed)."""
        self._control("faults", Fault(faults))

    def reverse_encoders(self, wheels: Iterable[int]) -> None:
        """Report the encoders of ``wheels`` (0, 1, 2) reversed, the others the right way
        round (an empty ``wheels`` restores every one). A wheel's count goes on from its
        value at the change, without a jump."""
        chosen = frozenset(int(w) for w in wheels)
        if not chosen <= {0, 1, 2}:
            raise ValueError(f"wheels must be among 0, 1, 2, got {sorted(chosen)}")
        self._control("reverse", chosen)

    @property
    def reversed_encoders(self) -> frozenset[int]:
        """The wheels whose encoders count backwards (:meth:`reverse_encoders`)."""
        return self._reversed

    # -------------------------------------------------------------- serving

    def _run(self) -> None:
        try:
            self._serve_forever()
        except Exception:  # a crashed board must say why; the thread has no other outlet
            _log.exception("%s: emulated motor board stopped by an error", self._name)

    def _on_input(self, chunk: bytes | None) -> None:
        arrival_ns = time.monotonic_ns()
        if chunk and not self._frozen.is_set():
            for frame in self._rx.feed(chunk):
                self.frames_received += 1
                self._handle(frame, arrival_ns)
            self._apply_setpoint()
        if not self._frozen.is_set():
            self._tick(time.monotonic_ns())

    def _reset_input(self) -> None:
        self._rx.reset()

    def _on_op(self, op: str, arg: object) -> None:
        if op == "freeze":
            self._frozen.set()
            self._out.clear()
        elif op == "thaw" and self._frozen.is_set():
            self._frozen.clear()
            now = time.monotonic_ns()
            self._encoder_due_ns = now
            self._status_due_ns = now
        elif op == "faults":
            assert isinstance(arg, Fault)
            changed = arg != self._faults
            self._faults = arg
            if changed and not self._frozen.is_set():
                self._send_status()
        elif op == "reverse":
            assert isinstance(arg, frozenset)
            true = self.world.encoder_ticks(self.index)
            for k in range(3):
                if (k in arg) != (k in self._reversed):
                    now = self._reported_tick(k, int(true[k]))
                    sign = -1 if k in arg else 1
                    self._tick_offsets[k] = _int32(now - sign * int(true[k]))
            self._reversed = arg

    def _deadlines_ns(self) -> list[int]:
        deadlines: list[int] = []
        if not self._frozen.is_set():
            deadlines.append(self._status_due_ns)
            if self._encoder_rate_hz:
                deadlines.append(self._encoder_due_ns)
            if not self._tripped:
                deadlines.append(self._last_feed_ns + self._watchdog_ms * 1_000_000)
        return deadlines

    def _tick(self, now_ns: int) -> None:
        if not self._tripped and now_ns - self._last_feed_ns >= self._watchdog_ms * 1_000_000:
            self._stop_wheels()
            self._tripped = True
            _log.debug("%s: watchdog tripped", self._name)
            self._send_status()
        if self._encoder_rate_hz and now_ns >= self._encoder_due_ns:
            self._send_encoder_report()
            period_ns = 1_000_000_000 // self._encoder_rate_hz
            self._encoder_due_ns += period_ns
            if self._encoder_due_ns <= now_ns:
                # Far behind (a stalled thread): skip the backlog rather than burst.
                self._encoder_due_ns = now_ns + period_ns
        if now_ns >= self._status_due_ns:
            self._send_status()

    # ------------------------------------------------------------ requests

    def _handle(self, frame: Frame, arrival_ns: int) -> None:
        msg_type = frame.msg_type
        if msg_type not in MESSAGE_TYPES or msg_type >= _FIRST_BOARD_TYPE:
            self._nack(frame, NackCode.UNKNOWN_TYPE)
            return
        if len(frame.body) != BODY_LENGTHS[msg_type]:
            self._nack(frame, NackCode.BAD_LENGTH)
            return
        try:
            message = from_frame(frame)
        except ProtocolError:
            self._nack(frame, NackCode.BAD_VALUE)
            return
        if isinstance(message, Setpoint):
            self._on_setpoint(frame, message, arrival_ns)
        elif isinstance(message, Heartbeat):
            self._last_feed_ns = arrival_ns
            self._send_status()
        elif isinstance(message, Estop):
            self._on_estop(frame, message)
        elif isinstance(message, Configure):
            self._on_configure(frame, message, arrival_ns)
        elif isinstance(message, InfoRequest):
            cfg = self.world.config
            self._emit(
                Info(self.firmware_version, cfg.ticks_per_rev, cfg.wheel_radius_m, cfg.wheel_base_m)
            )
        elif isinstance(message, TimeSyncRequest):
            tc1 = arrival_ns - self._t0_ns + self._clock_start_ns
            self._emit(TimeSyncResponse(tc1, message.ts1))

    def _on_setpoint(self, frame: Frame, message: Setpoint, arrival_ns: int) -> None:
        speeds = message.wheel_speeds
        if self._estopped:
            self._nack(frame, NackCode.ESTOPPED)
            return
        limit = self.max_wheel_speed_rad_s
        w0, w1, w2 = speeds
        if not (
            math.isfinite(w0) and math.isfinite(w1) and math.isfinite(w2)
            and abs(w0) <= limit and abs(w1) <= limit and abs(w2) <= limit
        ):
            self._nack(frame, NackCode.BAD_VALUE)
            return
        self._pending_speeds = speeds
        self._last_feed_ns = arrival_ns
        self._last_command_seq = frame.seq
        if self._tripped:
            self._tripped = False
            self._send_status()

    def _apply_setpoint(self) -> None:
        """Give the world the chunk's last accepted setpoint.

        The world does not step while one chunk of input is handled (the loop steps it
        between turns), so of several setpoints read at once only the last can move the
        robot: the others are answered and feed the watchdog, but are not worked through
        the limits for nothing. That matters most to a loop that fell behind, whose
        ptys hold many setpoints each. An e-stop in the chunk cancels what came before it,
        and anything the board sends applies the pending one first (:meth:`_emit`).
        """
        speeds = self._pending_speeds
        if speeds is not None:
            self._pending_speeds = None
            self.world.set_wheel_setpoints(self.index, *speeds)

    def _stop_wheels(self) -> None:
        self._pending_speeds = None
        self.world.stop(self.index)

    def _on_estop(self, frame: Frame, message: Estop) -> None:
        if message.action == EstopAction.ENGAGE:
            self._stop_wheels()
            changed = not self._estopped
            self._estopped = True
        else:
            if self._faults & DRIVE_INHIBITING_FAULTS:
                self._nack(frame, NackCode.FAULT)
                return
            changed = self._estopped
            self._estopped = False
        self._ack(frame)
        if changed:
            self._send_status()

    def _on_configure(self, frame: Frame, message: Configure, now_ns: int) -> None:
        lo, hi = WATCHDOG_MS_RANGE
        if not lo <= message.watchdog_ms <= hi or message.encoder_rate_hz > ENCODER_RATE_MAX_HZ:
            self._nack(frame, NackCode.BAD_VALUE)
            return
        if self.busy_configures > 0:
            self.busy_configures -= 1
            self._nack(frame, NackCode.BUSY)
            return
        self._watchdog_ms = message.watchdog_ms
        if message.encoder_rate_hz != self._encoder_rate_hz:
            self._encoder_rate_hz = message.encoder_rate_hz
            self._encoder_due_ns = now_ns
        self._ack(frame)

    # ---------------------------------------------------------------- output

    def _ack(self, frame: Frame) -> None:
        self._emit(Ack(frame.seq, frame.msg_type))

    def _nack(self, frame: Frame, code: NackCode) -> None:
        self._emit(Nack(frame.seq, frame.msg_type, code))

    def _send_status(self) -> None:
        dropped = self._rx.stats.dropped_segments
        faults = self._faults
        if dropped != self._rx_dropped_at_status:
            faults |= Fault.RX_ERRORS
            self._rx_dropped_at_status = dropped
        self._emit(
            Status(self.battery_mv, faults, self._tripped, self._estopped, self._last_command_seq)
        )
        self._status_due_ns = time.monotonic_ns() + int(self.status_period_s * 1e9)

    def _send_encoder_report(self) -> None:
        ticks = self.world.encoder_counts(self.index)
        sample_us = self._now_us()
        if self._reversed or any(self._tick_offsets):
            out = tuple(self._reported_tick(k, ticks[k]) for k in range(3))
            self._emit(EncoderReport((out[0], out[1], out[2]), sample_us))
            return
        self._emit(EncoderReport(ticks, sample_us))

    def _reported_tick(self, wheel: int, true: int) -> int:
        sign = -1 if wheel in self._reversed else 1
        return _int32(sign * true + self._tick_offsets[wheel])

    def _now_us(self) -> int:
        return (self.board_ns() // 1000) & _U32

    def _emit(self, message: Message) -> None:
        # Whatever the board says follows the setpoints before it, as it did one by one:
        # a client that hears the STATUS of a first setpoint finds the world driven.
        self._apply_setpoint()
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        self._send_bytes(encode_message(message, seq, self._now_us()), message.TYPE)

    def _log_label(self) -> str:
        return self._name
