"""Qorvo/Decawave DWM1001 UART TLV API: the frames, their encoding and decoding.

The DWM1001 "generic" UART API (PANS firmware, *DWM1001 Firmware API Guide*) is a
plain sequence of TLVs: one type byte, one length byte, ``length`` value bytes. A
request is a single TLV; a response is a status TLV (``0x40 0x01 code``) followed,
on success, by the command's data TLVs. Integers are little-endian. There is no
start byte and no CRC, so a reader cannot resynchronise inside a stream: it must
know from the command how many TLVs the answer has, and it relies on flushing the
line before each request and on timeouts.

Layouts used here (value bytes after type and length):

======================  ==========  ============================================
TLV                     type, len   value
======================  ==========  ============================================
``dwm_pos_get`` req     0x02, 0     --
``dwm_upd_rate_set``    0x03, 4     u16 active, u16 stationary (units of 100 ms)
``dwm_upd_rate_get``    0x04, 0     --
``dwm_loc_get`` req     0x0C, 0     --
status                  0x40, 1     u8 code (:class:`ErrorCode`)
position                0x41, 13    i32 x, i32 y, i32 z (mm), u8 quality (%)
update rate             0x45, 4     u16 active, u16 stationary (100 ms)
ranges, anchor mode     0x48, 1+13n u8 n, then n x {u64 address, u32 mm, u8 qf}
ranges, tag mode        0x49, 1+20n u8 n, then n x {u16 address, u32 mm, u8 qf,
                                    13-byte anchor position}
======================  ==========  ============================================

Responses: ``pos_get`` = status + 0x41 (18 bytes); ``upd_rate_get`` = status + 0x45
(9 bytes); ``upd_rate_set`` = status (3 bytes); ``loc_get`` = status, 0x41, then
0x49 (tag) or 0x48 (anchor). Any non-zero status ends the response.

How sure: the status codes 0-5, the 0x41 and 0x45 layouts and the upd_rate
request/response bytes are as the guide (and Qorvo's later PANS documentation)
give them. The 0x49 per-anchor order (address, distance, quality, position) is as
Decawave's own host-side ``dwm_api.c`` reads it. The 0x48 entry with an 8-byte
address is taken from that same file and not checked against a real anchor. The
decoder accepts a ``loc_get`` answer without the 0x41 TLV (no position yet), which
the guide's C API allows (``pos_available``) but its UART examples never show.

This module is the codec alone (no port): :mod:`firmware_iface.uwb` is the host client
that speaks it, :mod:`sim_hw.uwb_tag` the emulated tag that answers it. Bytes that do
not follow the layouts above raise :class:`~firmware_iface.errors.ProtocolError`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Final

from firmware_iface.errors import ProtocolError

__all__ = [
    "ANCHOR_RANGE_ENTRY_LEN",
    "MAX_VALUE_LEN",
    "POSITION_LEN",
    "RATE_MAX_UNITS",
    "RATE_MIN_UNITS",
    "RATE_UNIT_S",
    "TAG_RANGE_ENTRY_LEN",
    "AnchorRange",
    "ErrorCode",
    "LocationReport",
    "Position",
    "Response",
    "Tlv",
    "TlvType",
    "UpdateRate",
    "decode_position",
    "decode_response",
    "decode_tlv",
    "encode_loc_get",
    "encode_loc_get_response",
    "encode_pos_get",
    "encode_pos_get_response",
    "encode_position",
    "encode_status",
    "encode_tlv",
    "encode_upd_rate_get",
    "encode_upd_rate_get_response",
    "encode_upd_rate_set",
    "error_text",
    "location_from",
    "position_from",
    "update_rate_from",
]

MAX_VALUE_LEN: Final = 255
POSITION_LEN: Final = 13
TAG_RANGE_ENTRY_LEN: Final = 2 + 4 + 1 + POSITION_LEN
ANCHOR_RANGE_ENTRY_LEN: Final = 8 + 4 + 1
# The guide: update rates are multiples of 100 ms, from 100 ms up to one minute.
RATE_UNIT_S: Final = 0.1
RATE_MIN_UNITS: Final = 1
RATE_MAX_UNITS: Final = 600

_POS = struct.Struct("<iiiB")
_RATE = struct.Struct("<HH")
_TAG_ENTRY = struct.Struct("<HIB")
_ANCHOR_ENTRY = struct.Struct("<QIB")


class TlvType(IntEnum):
    """TLV type bytes of the commands and answers this module speaks."""

    CMD_POS_SET = 0x01
    CMD_POS_GET = 0x02
    CMD_UR_SET = 0x03
    CMD_UR_GET = 0x04
    CMD_LOC_GET = 0x0C
    RET_VAL = 0x40
    POS_XYZ = 0x41
    UR = 0x45
    RNG_AN_DIST = 0x48
    RNG_AN_POS_DIST = 0x49


class ErrorCode(IntEnum):
    """Codes of the status TLV (0x40)."""

    OK = 0
    UNKNOWN_COMMAND = 1  # or a broken TLV frame
    INTERNAL = 2
    INVALID_PARAMETER = 3
    BUSY = 4
    NOT_PERMITTED = 5


_ERROR_TEXT: Final = {
    ErrorCode.OK: "ok",
    ErrorCode.UNKNOWN_COMMAND: "unknown command or broken TLV frame",
    ErrorCode.INTERNAL: "internal error",
    ErrorCode.INVALID_PARAMETER: "invalid parameter",
    ErrorCode.BUSY: "busy",
    ErrorCode.NOT_PERMITTED: "operation not permitted",
}


def error_text(code: int) -> str:
    """Human description of a status code (unknown codes included)."""
    try:
        return _ERROR_TEXT[ErrorCode(code)]
    except ValueError:
        return f"undocumented error code {code}"


@dataclass(frozen=True, slots=True)
class Tlv:
    """One type-length-value item; ``len(value)`` is its length byte."""

    type: int
    value: bytes


@dataclass(frozen=True, slots=True)
class Position:
    """A position in metres (the wire carries whole millimetres) and its quality, 0-100 %."""

    x_m: float
    y_m: float
    z_m: float
    quality: int


@dataclass(frozen=True, slots=True)
class AnchorRange:
    """A measured distance to one anchor; ``anchor`` is the anchor's position (tag mode only)."""

    address: int
    distance_m: float
    quality: int
    anchor: Position | None = None


@dataclass(frozen=True, slots=True)
class LocationReport:
    """The answer to ``dwm_loc_get``."""

    position: Position | None
    ranges: tuple[AnchorRange, ...]


@dataclass(frozen=True, slots=True)
class UpdateRate:
    """Position update intervals (s) when moving and when stationary."""

    active_s: float
    stationary_s: float


@dataclass(frozen=True, slots=True)
class Response:
    """A complete answer: the status code and the data TLVs after the status TLV."""

    command: int
    status: int
    tlvs: tuple[Tlv, ...]


# --------------------------------------------------------------------------- codec


def encode_tlv(tlv_type: int, value: bytes = b"") -> bytes:
    """One TLV on the wire."""
    if not 0 <= tlv_type <= 0xFF:
        raise ValueError(f"TLV type {tlv_type} does not fit a byte")
    if len(value) > MAX_VALUE_LEN:
        raise ValueError(f"TLV value of {len(value)} bytes exceeds {MAX_VALUE_LEN}")
    return bytes((tlv_type, len(value))) + bytes(value)


def decode_tlv(buffer: bytes | bytearray | memoryview, offset: int = 0) -> tuple[int, Tlv | None]:
    """Decode one TLV at ``offset``: ``(consumed, tlv)``, or ``(0, None)`` if more bytes are due."""
    available = len(buffer) - offset
    if available < 2:
        return 0, None
    length = buffer[offset + 1]
    if available < 2 + length:
        return 0, None
    value = bytes(buffer[offset + 2 : offset + 2 + length])
    return 2 + length, Tlv(buffer[offset], value)


def _mm(metres: float, what: str) -> int:
    mm = round(metres * 1000.0)
    if not -(2**31) <= mm < 2**31:
        raise ValueError(f"{what} = {metres} m does not fit an int32 of millimetres")
    return mm


def encode_position(position: Position) -> bytes:
    """The 13-byte position value (x, y, z in mm, quality)."""
    if not 0 <= position.quality <= 0xFF:
        raise ValueError(f"quality {position.quality} does not fit a byte")
    return _POS.pack(
        _mm(position.x_m, "x"),
        _mm(position.y_m, "y"),
        _mm(position.z_m, "z"),
        position.quality,
    )


def decode_position(value: bytes) -> Position:
    """Parse a 13-byte position value."""
    if len(value) != POSITION_LEN:
        raise ProtocolError(f"position value has {len(value)} bytes, expected {POSITION_LEN}")
    x, y, z, quality = _POS.unpack(value)
    return Position(x / 1000.0, y / 1000.0, z / 1000.0, quality)


def _rate_units(seconds: float, what: str) -> int:
    units = round(seconds / RATE_UNIT_S)
    if not RATE_MIN_UNITS <= units <= RATE_MAX_UNITS:
        raise ValueError(
            f"{what} update interval {seconds} s is outside "
            f"{RATE_MIN_UNITS * RATE_UNIT_S:.1f}..{RATE_MAX_UNITS * RATE_UNIT_S:.0f} s"
        )
    return units


def encode_pos_get() -> bytes:
    """``dwm_pos_get`` request: ``02 00``."""
    return encode_tlv(TlvType.CMD_POS_GET)


def encode_loc_get() -> bytes:
    """``dwm_loc_get`` request: ``0C 00``."""
    return encode_tlv(TlvType.CMD_LOC_GET)


def encode_upd_rate_get() -> bytes:
    """``dwm_upd_rate_get`` request: ``04 00``."""
    return encode_tlv(TlvType.CMD_UR_GET)


def encode_upd_rate_set(active_s: float, stationary_s: float) -> bytes:
    """``dwm_upd_rate_set`` request; intervals are rounded to 100 ms and must be 0.1..60 s."""
    value = _RATE.pack(_rate_units(active_s, "active"), _rate_units(stationary_s, "stationary"))
    return encode_tlv(TlvType.CMD_UR_SET, value)


def encode_status(code: int) -> bytes:
    """The status TLV ``40 01 code``."""
    return encode_tlv(TlvType.RET_VAL, bytes((code,)))


def encode_pos_get_response(position: Position) -> bytes:
    """A successful ``dwm_pos_get`` answer (18 bytes)."""
    return encode_status(ErrorCode.OK) + encode_tlv(TlvType.POS_XYZ, encode_position(position))


def encode_upd_rate_get_response(active_units: int, stationary_units: int) -> bytes:
    """A successful ``dwm_upd_rate_get`` answer (9 bytes); rates in units of 100 ms."""
    return encode_status(ErrorCode.OK) + encode_tlv(
        TlvType.UR, _RATE.pack(active_units, stationary_units)
    )


def encode_loc_get_response(report: LocationReport) -> bytes:
    """A successful ``dwm_loc_get`` answer.

    Tag mode (0x49) when every range carries its anchor's position, anchor mode (0x48)
    when none does; a mix is not something a DWM1001 sends.
    """
    out = encode_status(ErrorCode.OK)
    if report.position is not None:
        out += encode_tlv(TlvType.POS_XYZ, encode_position(report.position))
    with_pos = [r.anchor is not None for r in report.ranges]
    tag_mode = all(with_pos)
    if any(with_pos) and not tag_mode:
        raise ValueError("either every range has an anchor position (tag) or none (anchor)")
    value = bytearray((len(report.ranges),))
    for r in report.ranges:
        mm = round(r.distance_m * 1000.0)
        if not 0 <= mm < 2**32:
            raise ValueError(f"distance {r.distance_m} m does not fit a u32 of millimetres")
        if tag_mode:
            assert r.anchor is not None
            value += _TAG_ENTRY.pack(r.address, mm, r.quality) + encode_position(r.anchor)
        else:
            value += _ANCHOR_ENTRY.pack(r.address, mm, r.quality)
    kind = TlvType.RNG_AN_POS_DIST if tag_mode else TlvType.RNG_AN_DIST
    return out + encode_tlv(kind, bytes(value))


def _more_tlvs_expected(command: int, data: list[Tlv]) -> bool:
    """After an OK status, whether the answer to ``command`` continues past ``data``."""
    if command in (TlvType.CMD_POS_GET, TlvType.CMD_UR_GET):
        return not data
    if command == TlvType.CMD_LOC_GET:
        return not data or data[-1].type == TlvType.POS_XYZ
    # Setters, and anything this module does not model, answer with the status alone.
    return False


_EXPECTED_NEXT: Final[dict[int, tuple[int, ...]]] = {
    TlvType.CMD_POS_GET: (TlvType.POS_XYZ,),
    TlvType.CMD_UR_GET: (TlvType.UR,),
    TlvType.CMD_LOC_GET: (TlvType.POS_XYZ, TlvType.RNG_AN_POS_DIST, TlvType.RNG_AN_DIST),
}


def _check_type(command: int, index: int, tlv_type: int) -> None:
    allowed = _EXPECTED_NEXT.get(command, ())
    if index == 1 and command == TlvType.CMD_LOC_GET:
        allowed = (TlvType.RNG_AN_POS_DIST, TlvType.RNG_AN_DIST)
    if tlv_type not in allowed:
        raise ProtocolError(
            f"unexpected TLV type 0x{tlv_type:02X} in the answer to command 0x{command:02X}"
        )


def _check_length(tlv: Tlv) -> None:
    if tlv.type == TlvType.POS_XYZ and len(tlv.value) != POSITION_LEN:
        raise ProtocolError(f"position TLV of length {len(tlv.value)}, expected {POSITION_LEN}")
    if tlv.type == TlvType.UR and len(tlv.value) != _RATE.size:
        raise ProtocolError(f"update-rate TLV of length {len(tlv.value)}, expected {_RATE.size}")


def decode_response(
    command: int, buffer: bytes | bytearray | memoryview
) -> tuple[int, Response | None]:
    """Decode the answer to ``command`` from the start of ``buffer``.

    Returns ``(consumed, response)``, or ``(0, None)`` while bytes are missing.
    Raises :class:`ProtocolError` as soon as the bytes cannot be that answer.
    """
    consumed, status_tlv = decode_tlv(buffer)
    if status_tlv is None:
        # Judge the type byte early: a stray byte should fail fast, not time out.
        if len(buffer) >= 1 and buffer[0] != TlvType.RET_VAL:
            raise ProtocolError(f"answer starts with 0x{buffer[0]:02X}, expected 0x40 (status)")
        return 0, None
    if status_tlv.type != TlvType.RET_VAL or len(status_tlv.value) != 1:
        raise ProtocolError(
            f"answer starts with TLV 0x{status_tlv.type:02X} of length "
            f"{len(status_tlv.value)}, expected the status TLV 40 01"
        )
    status = status_tlv.value[0]
    data: list[Tlv] = []
    while status == ErrorCode.OK and _more_tlvs_expected(command, data):
        if len(buffer) > consumed:
            # Judge each type byte as soon as it arrives, as for the status above.
            _check_type(command, len(data), buffer[consumed])
        n, tlv = decode_tlv(buffer, consumed)
        if tlv is None:
            return 0, None
        _check_length(tlv)
        data.append(tlv)
        consumed += n
    return consumed, Response(command, status, tuple(data))


def _find(response: Response, *types: int) -> Tlv | None:
    return next((t for t in response.tlvs if t.type in types), None)


def position_from(response: Response) -> Position:
    """The position of a ``dwm_pos_get`` answer."""
    tlv = _find(response, TlvType.POS_XYZ)
    if tlv is None:
        raise ProtocolError("answer has no position TLV (0x41)")
    return decode_position(tlv.value)


def update_rate_from(response: Response) -> UpdateRate:
    """The rates of a ``dwm_upd_rate_get`` answer."""
    tlv = _find(response, TlvType.UR)
    if tlv is None:
        raise ProtocolError("answer has no update-rate TLV (0x45)")
    active, stationary = _RATE.unpack(tlv.value)
    # Divide rather than multiply by 0.1 so that 22 units is exactly the float 2.2.
    return UpdateRate(active / 10, stationary / 10)


def _decode_ranges(tlv: Tlv) -> tuple[AnchorRange, ...]:
    value = tlv.value
    if not value:
        raise ProtocolError(f"ranges TLV 0x{tlv.type:02X} has no count byte")
    count = value[0]
    entry = TAG_RANGE_ENTRY_LEN if tlv.type == TlvType.RNG_AN_POS_DIST else ANCHOR_RANGE_ENTRY_LEN
    if len(value) != 1 + count * entry:
        raise ProtocolError(
            f"ranges TLV 0x{tlv.type:02X} of length {len(value)} for {count} entries, "
            f"expected {1 + count * entry}"
        )
    out: list[AnchorRange] = []
    for i in range(count):
        at = 1 + i * entry
        if tlv.type == TlvType.RNG_AN_POS_DIST:
            address, mm, quality = _TAG_ENTRY.unpack_from(value, at)
            anchor = decode_position(value[at + _TAG_ENTRY.size : at + entry])
            out.append(AnchorRange(address, mm / 1000.0, quality, anchor))
        else:
            address, mm, quality = _ANCHOR_ENTRY.unpack_from(value, at)
            out.append(AnchorRange(address, mm / 1000.0, quality, None))
    return tuple(out)


def location_from(response: Response) -> LocationReport:
    """The position (if any) and ranges of a ``dwm_loc_get`` answer."""
    pos = _find(response, TlvType.POS_XYZ)
    rng = _find(response, TlvType.RNG_AN_POS_DIST, TlvType.RNG_AN_DIST)
    if rng is None:
        raise ProtocolError("answer has no ranges TLV (0x49 or 0x48)")
    position = decode_position(pos.value) if pos is not None else None
    return LocationReport(position, _decode_ranges(rng))
