"""An emulated Qorvo/Decawave DWM1001 tag behind a real pseudo-terminal.

The tag answers the UART generic (TLV) API byte for byte as
:mod:`firmware_iface.uwb_tlv` documents it: ``dwm_pos_get``, ``dwm_loc_get`` (tag mode,
0x49 with anchor positions), ``dwm_upd_rate_set`` and ``dwm_upd_rate_get``; any
other command gets the status TLV with code 1.

Measurements: ranges to the configured anchors are the true distances from the
caller's position source plus Gaussian noise (sigma 0.07 m by default, the paper's
7 cm) and, with probability ``nlos_probability`` per range, a positive
non-line-of-sight bias drawn uniformly from ``nlos_bias_m``. Like the real tag,
it reports at most four ranges (the nearest anchors) and computes its position
itself, here by :func:`firmware_iface.multilateration.multilaterate` in 3-D with
the solution below the anchors. A new measurement is made only when the update
interval has passed since the last one (0.1 s at the fastest, so at most 10 Hz);
a request in between gets the last one again, as the real tag does.

Choices of this emulator, not of the guide: the position quality is
``100 - 400 * residual RMS (m)`` clipped to 0..100; range quality is 85..100 for a
clear line of sight and 40..79 for a biased range; a known command with a value of
the wrong length gets code 3 (invalid parameter); an incomplete frame followed by
``frame_gap_s`` of silence is dropped and answered with code 1 (broken frame). The
default rates (0.1 s moving, 1 s stationary) are this emulator's; a factory tag
may differ.

Determinism: with the same seed and the same sequence of true positions, the
sequence of measurements is the same; which request sees which measurement
depends on wall-clock timing.

Fault hooks: :attr:`EmulatedUwbTag.answer_faults` (drop, corrupt, split or delay
the bytes of answers, see :class:`AnswerFaults`), :meth:`freeze`/:meth:`thaw` (the
tag keeps reading but never answers), :meth:`unplug` (the pty closes and the device
path disappears), :meth:`replug` (a new pty; the stable symlink :attr:`path` is
re-pointed to it).
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from firmware_iface.multilateration import multilaterate
from firmware_iface.uwb_tlv import (
    RATE_MAX_UNITS,
    RATE_MIN_UNITS,
    AnchorRange,
    ErrorCode,
    LocationReport,
    Position,
    Tlv,
    TlvType,
    decode_tlv,
    encode_loc_get_response,
    encode_pos_get_response,
    encode_status,
    encode_upd_rate_get_response,
)
from sim_hw.pty_device import ByteFaults, PtyDevice, PtyNames

__all__ = ["AnswerFaults", "EmulatedUwbTag", "PositionSource", "corrupt_answer"]

_log = logging.getLogger(__name__)

PositionSource = Callable[[], tuple[float, float, float]]

MAX_REPORTED_RANGES: Final = 4  # the PANS tag ranges to (and reports) four anchors
# 0x49 carries 1 + 20 bytes per anchor in a 255-byte TLV value.
_MAX_ENCODABLE_RANGES: Final = 12
_STATIONARY_M: Final = 0.01


def corrupt_answer(data: bytes) -> bytes:
    """``data`` (a well-formed answer) with bit 7 of its last TLV's type byte flipped."""
    at, last = 0, 0
    while at < len(data):
        consumed, tlv = decode_tlv(data, at)
        if tlv is None:
            raise ValueError(f"not a whole TLV sequence: {data.hex(' ')}")
        last, at = at, at + consumed
    out = bytearray(data)
    out[last] ^= 0x80
    return bytes(out)


@dataclass(frozen=True)
class AnswerFaults(ByteFaults):
    """What the tag's write path does to its answers; the default does nothing.

    Answers are counted from when the faults were set, over the answers to
    ``commands`` only (request type bytes, e.g. ``{TlvType.CMD_POS_GET}``; all answers
    if None, including the code-1 answer to a broken frame): every ``drop_every``-th
    is not sent, every ``corrupt_every``-th has one bit flipped (see below). Each
    answer sent is written in ``split`` pieces ``split_gap_s`` apart, the first
    ``delay_s`` after the request was read; order is always kept, so an answer behind
    a delayed one waits for it, as bytes on a UART do.

    Corruption flips bit 7 of the type byte of the answer's last TLV (the status TLV
    of a status-only answer, else the data TLV: 0x41, 0x45, 0x49 or 0x48 become 0xC1,
    0xC5, 0xC9, 0xC8). No answer has a TLV type at or above 0x80, so by construction
    the result is never a valid answer, and a client that checks type bytes must
    refuse it. Value bytes are never touched: TLV has no checksum, so a flipped
    coordinate bit would be a valid answer with a wrong position that no client
    could detect.
    """

    commands: frozenset[int] | None = None

    def _covers(self, key: int | None) -> bool:
        return self.commands is None or key in self.commands

    _corrupt = staticmethod(corrupt_answer)


class EmulatedUwbTag(PtyDevice[AnswerFaults]):
    """One emulated tag; ``path`` is the device path a client opens (a stable symlink)."""

    _names = PtyNames("tag", "uwb-tag", "omnifleet-uwb-", "answers")

    def __init__(
        self,
        position_source: PositionSource,
        anchors: Sequence[Sequence[float]],
        *,
        addresses: Sequence[int] | None = None,
        sigma_m: float = 0.07,
        nlos_probability: float = 0.0,
        nlos_bias_m: tuple[float, float] = (0.3, 1.0),
        seed: int = 0,
        max_ranges: int = MAX_REPORTED_RANGES,
        active_rate_units: int = 1,
        stationary_rate_units: int = 10,
        stationary_detection: bool = False,
        frame_gap_s: float = 0.1,
        link_dir: str | os.PathLike[str] | None = None,
        name: str = "uwb",
    ) -> None:
        self._anchors = np.asarray(anchors, dtype=np.float64)
        if self._anchors.ndim != 2 or self._anchors.shape[1] != 3 or len(self._anchors) < 3:
            raise ValueError(f"need at least 3 anchors as (x, y, z), got {anchors!r}")
        n = len(self._anchors)
        self._addresses = (
            tuple(addresses) if addresses is not None else tuple(0xA000 + i for i in range(n))
        )
        if len(self._addresses) != n or not all(0 <= a <= 0xFFFF for a in self._addresses):
            raise ValueError("need one 16-bit UWB address per anchor")
        if not 0.0 <= nlos_probability <= 1.0:
            raise ValueError(f"nlos_probability must be in [0, 1], got {nlos_probability}")
        if sigma_m < 0 or nlos_bias_m[0] < 0 or nlos_bias_m[1] < nlos_bias_m[0]:
            raise ValueError("sigma_m must be >= 0 and nlos_bias_m an increasing (lo, hi) >= 0")
        if not 3 <= max_ranges <= _MAX_ENCODABLE_RANGES:
            raise ValueError(f"max_ranges must be 3..{_MAX_ENCODABLE_RANGES}, got {max_ranges}")
        for units in (active_rate_units, stationary_rate_units):
            if not RATE_MIN_UNITS <= units <= RATE_MAX_UNITS:
                raise ValueError(f"update rate {units} x 100 ms is outside 1..600")
        # What the tag sends of its anchors, whole millimetres, worked out once.
        self._anchors_mm = np.round(self._anchors * 1000.0) / 1000.0
        self._anchor_positions = tuple(
            Position(float(x), float(y), float(z), 100) for x, y, z in self._anchors_mm
        )
        # The temporary directory is made in start(), so a tag used only through
        # measure() leaves nothing behind.
        super().__init__(name, link_dir, AnswerFaults())
        self._source = position_source
        self.sigma_m = sigma_m
        self.nlos_probability = nlos_probability
        self.nlos_bias_m = nlos_bias_m
        self.max_ranges = max_ranges
        self.stationary_detection = stationary_detection
        self.frame_gap_s = frame_gap_s
        self._rng = np.random.default_rng(seed)
        self._rate_units = [active_rate_units, stationary_rate_units]
        self._report: LocationReport | None = None
        self._report_t = 0.0
        self._last_true: npt.NDArray[np.float64] | None = None
        self._stationary = False
        # Request bytes not yet a whole TLV, and when the last byte came (monotonic ns).
        self._buffer = bytearray()
        self._last_byte_ns = 0
        self.requests = 0
        self.measurements = 0
        self.answers_sent = self.answers_dropped = self.answers_corrupted = 0
        self.bytes_written = 0

    # ------------------------------------------------------------ fault hooks

    @property
    def answer_faults(self) -> AnswerFaults:
        return self._byte_faults

    @answer_faults.setter
    def answer_faults(self, faults: AnswerFaults) -> None:
        """Takes effect from the next answer; the count starts again (bytes queued stay)."""
        self._set_byte_faults(faults)

    def freeze(self) -> None:
        """Stop answering (requests are still read and thrown away)."""
        self._frozen.set()

    def thaw(self) -> None:
        """Answer again after :meth:`freeze`."""
        self._frozen.clear()

    # -------------------------------------------------------------- serving

    def _deadlines_ns(self) -> list[int]:
        return [self._last_byte_ns + int(self.frame_gap_s * 1e9)] if self._buffer else []

    def _on_input(self, chunk: bytes | None) -> None:
        if chunk is not None:
            self._buffer += chunk
            self._last_byte_ns = time.monotonic_ns()
            self._serve(self._buffer)
        elif self._buffer and time.monotonic_ns() - self._last_byte_ns >= self.frame_gap_s * 1e9:
            _log.debug("%s: dropped incomplete frame %s", self.path, self._buffer.hex(" "))
            self._buffer.clear()
            self._send(encode_status(ErrorCode.UNKNOWN_COMMAND), None)

    def _reset_input(self) -> None:
        self._buffer.clear()

    def _serve(self, buffer: bytearray) -> None:
        while True:
            consumed, tlv = decode_tlv(buffer)
            if tlv is None:
                return
            del buffer[:consumed]
            self.requests += 1
            if self._frozen.is_set():
                continue
            self._send(self.answer(tlv), tlv.type)

    def _send(self, data: bytes, command: int | None) -> None:
        """Queue one answer to ``command`` (None: to a broken frame) through the faults."""
        if self._master is None or self._frozen.is_set():
            return
        self._send_bytes(data, command)

    def _write(self, data: bytes) -> int:
        written = super()._write(data)
        self.bytes_written += written
        return written

    # ------------------------------------------------------------ behaviour

    def answer(self, request: Tlv) -> bytes:
        """The bytes the tag sends back for one request TLV."""
        command, value = request.type, request.value
        expected_lengths: dict[int, int] = {
            TlvType.CMD_POS_GET: 0,
            TlvType.CMD_LOC_GET: 0,
            TlvType.CMD_UR_GET: 0,
            TlvType.CMD_UR_SET: 4,
        }
        expected_len = expected_lengths.get(command)
        if expected_len is None:
            return encode_status(ErrorCode.UNKNOWN_COMMAND)
        if len(value) != expected_len:
            return encode_status(ErrorCode.INVALID_PARAMETER)
        if command == TlvType.CMD_UR_SET:
            active, stationary = struct.unpack("<HH", value)
            if not all(RATE_MIN_UNITS <= u <= RATE_MAX_UNITS for u in (active, stationary)):
                return encode_status(ErrorCode.INVALID_PARAMETER)
            with self._lock:
                self._rate_units = [active, stationary]
            return encode_status(ErrorCode.OK)
        if command == TlvType.CMD_UR_GET:
            with self._lock:
                active, stationary = self._rate_units
            return encode_upd_rate_get_response(active, stationary)
        try:
            report = self._current()
        except Exception:  # the world model is not ours; a failure must not kill the tag
            _log.exception("%s: position source failed", self._name)
            return encode_status(ErrorCode.INTERNAL)
        if command == TlvType.CMD_POS_GET:
            if report.position is None:
                return encode_status(ErrorCode.INTERNAL)
            return encode_pos_get_response(report.position)
        return encode_loc_get_response(report)

    def _current(self) -> LocationReport:
        with self._lock:
            units = self._rate_units[1 if self._stationary else 0]
            due = self._report is None or time.monotonic() - self._report_t >= units * 0.1
        return self.measure() if due else self._cached()

    def _cached(self) -> LocationReport:
        with self._lock:
            assert self._report is not None
            return self._report

    def measure(self) -> LocationReport:
        """Make a new measurement now (the serving thread calls this when one is due)."""
        true = np.asarray(self._source(), dtype=np.float64).reshape(3)
        distances = np.linalg.norm(self._anchors - true, axis=1)
        n = len(distances)
        with self._lock:
            # Every anchor draws its numbers whether reported or not, so the stream of
            # draws does not depend on which anchors happen to be nearest.
            noise = self._rng.normal(0.0, self.sigma_m, n)
            nlos = self._rng.random(n) < self.nlos_probability
            bias = self._rng.uniform(self.nlos_bias_m[0], self.nlos_bias_m[1], n)
            los_q = self._rng.integers(85, 101, n)
            nlos_q = self._rng.integers(40, 80, n)
        measured = np.maximum(distances + noise + np.where(nlos, bias, 0.0), 0.0)
        chosen = np.argsort(distances, kind="stable")[: self.max_ranges]
        # The tag sends whole millimetres; solve from what it sends.
        measured_mm = np.round(measured * 1000.0) / 1000.0
        fix = multilaterate(self._anchors_mm[chosen], measured_mm[chosen], below_anchors=True)
        quality = min(max(round(100.0 - 400.0 * fix.residual_rms_m), 0), 100)
        distance_m = measured_mm.tolist()
        range_q = np.where(nlos, nlos_q, los_q).tolist()
        ranges = tuple(
            AnchorRange(
                address=self._addresses[i],
                distance_m=distance_m[i],
                quality=range_q[i],
                anchor=self._anchor_positions[i],
            )
            for i in chosen.tolist()
        )
        report = LocationReport(Position(*fix.position, quality=quality), ranges)
        with self._lock:
            if self._last_true is not None and self.stationary_detection:
                self._stationary = bool(np.linalg.norm(true - self._last_true) < _STATIONARY_M)
            self._last_true = true
            self._report = report
            self._report_t = time.monotonic()
            self.measurements += 1
        return report
