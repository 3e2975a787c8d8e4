"""Property tests of the motor-board framing and messages (firmware_iface.framing,
firmware_iface.motor_messages), plus the worked example of PROTOCOL.md byte for byte."""

from __future__ import annotations

import re
import struct
import zlib
from itertools import combinations, pairwise
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_iface.errors import ProtocolError
from firmware_iface.framing import (
    MAX_BODY_LEN,
    MAX_ENCODED_LEN,
    MAX_FRAME_LEN,
    PROTOCOL_VERSION,
    Frame,
    FrameReader,
    cobs_decode,
    cobs_encode,
    decode,
    encode,
)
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
    MsgType,
    Nack,
    NackCode,
    Setpoint,
    Status,
    TimeSyncRequest,
    TimeSyncResponse,
    encode_message,
    from_frame,
    parse,
    to_frame,
)

PROTOCOL_MD = Path(__file__).resolve().parents[2] / "firmware_iface" / "PROTOCOL.md"

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)
f32 = st.floats(width=32, allow_nan=False)
three_f32 = st.tuples(f32, f32, f32)

MESSAGES: dict[type[Message], st.SearchStrategy[Message]] = {
    Setpoint: st.builds(Setpoint, three_f32),
    Heartbeat: st.just(Heartbeat()),
    Estop: st.builds(Estop, st.sampled_from(EstopAction)),
    Configure: st.builds(Configure, u16, u16),
    InfoRequest: st.just(InfoRequest()),
    TimeSyncRequest: st.builds(TimeSyncRequest, i64, i64),
    EncoderReport: st.builds(EncoderReport, st.tuples(i32, i32, i32), u32),
    Status: st.builds(Status, u16, u16.map(Fault), st.booleans(), st.booleans(), u16),
    Info: st.builds(Info, st.tuples(u8, u8, u8), u32, f32, f32),
    TimeSyncResponse: st.builds(TimeSyncResponse, i64, i64),
    Ack: st.builds(Ack, u16, u8),
    Nack: st.builds(Nack, u16, u8, st.sampled_from(NackCode)),
}
any_message = st.one_of(*MESSAGES.values())
frames = st.builds(Frame, u8, u16, u32, st.binary(max_size=MAX_BODY_LEN), st.just(PROTOCOL_VERSION))


def test_every_message_type_has_a_strategy() -> None:
    assert set(MESSAGES) == set(MESSAGE_TYPES.values())
    assert {cls.TYPE for cls in MESSAGES} == set(MsgType)


# --- round trips -------------------------------------------------------------


@pytest.mark.parametrize("cls", list(MESSAGES), ids=lambda c: c.__name__)
@settings(max_examples=150, deadline=None)
@given(data=st.data(), seq=u16, ts=u32)
def test_message_round_trip(cls: type[Message], data: st.DataObject, seq: int, ts: int) -> None:
    message = data.draw(MESSAGES[cls])
    wire = encode_message(message, seq, ts)
    assert wire.count(0) == 1 and wire[-1] == 0
    assert len(wire) <= MAX_FRAME_LEN
    consumed, frame = decode(wire)
    assert consumed == len(wire)
    assert frame == Frame(cls.TYPE, seq, ts, message.pack(), PROTOCOL_VERSION)
    assert len(frame.body) == BODY_LENGTHS[cls.TYPE]
    assert from_frame(frame) == message
    assert cls.unpack(message.pack()) == message


@settings(max_examples=200, deadline=None)
@given(frame=frames)
def test_frame_round_trip_any_body(frame: Frame) -> None:
    wire = encode(frame)
    assert wire.count(0) == 1 and len(wire) <= MAX_FRAME_LEN
    assert decode(wire) == (len(wire), frame)
    assert decode(memoryview(wire)) == (len(wire), frame)
    assert FrameReader().feed(wire) == [frame]


def test_longest_frame_without_zeros_uses_a_0xff_block() -> None:
    frame = Frame(0x7F, 0x0101, 0x01010101, b"\x55" * MAX_BODY_LEN)
    payload = struct.pack("<BBHI", 1, 0x7F, 0x0101, 0x01010101) + frame.body
    if 0 in struct.pack("<I", zlib.crc32(payload)):
        pytest.skip("this CRC happens to contain a zero byte")
    wire = encode(frame)
    assert wire[0] == 0xFF and len(wire) == MAX_FRAME_LEN
    assert decode(wire) == (len(wire), frame)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=1200))
def test_cobs_round_trip(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(encoded) == data


def test_cobs_known_vectors() -> None:
    # The examples of Cheshire and Baker's paper, as listed on Wikipedia's COBS page.
    vectors = {
        b"\x00": b"\x01\x01",
        b"\x00\x00": b"\x01\x01\x01",
        b"\x00\x11\x00": b"\x01\x02\x11\x01",
        b"\x11\x22\x00\x33": b"\x03\x11\x22\x02\x33",
        b"\x11\x22\x33\x44": b"\x05\x11\x22\x33\x44",
        b"\x11\x00\x00\x00": b"\x02\x11\x01\x01\x01",
        bytes(range(1, 255)): b"\xff" + bytes(range(1, 255)),
        bytes(range(0, 255)): b"\x01\xff" + bytes(range(1, 255)),
        bytes(range(1, 256)): b"\xff" + bytes(range(1, 255)) + b"\x02\xff",
    }
    for raw, enc in vectors.items():
        assert cobs_encode(raw) == enc
        assert cobs_decode(enc) == raw


# --- the worked example of PROTOCOL.md --------------------------------------

EXAMPLE = Setpoint((1.0, -1.0, 0.5))
EXAMPLE_SEQ = 7
EXAMPLE_TS = 123456
EXAMPLE_PAYLOAD = "01 01 07 00 40 e2 01 00 00 00 80 3f 00 00 80 bf 00 00 00 3f 90 99 fc 66"
EXAMPLE_WIRE = "04 01 01 07 04 40 e2 01 01 01 03 80 3f 01 03 80 bf 01 01 06 3f 90 99 fc 66 00"


def test_worked_example_byte_for_byte() -> None:
    wire = encode_message(EXAMPLE, EXAMPLE_SEQ, EXAMPLE_TS)
    assert wire == bytes.fromhex(EXAMPLE_WIRE)
    assert cobs_decode(wire[:-1]) == bytes.fromhex(EXAMPLE_PAYLOAD)
    assert zlib.crc32(bytes.fromhex(EXAMPLE_PAYLOAD)[:-4]) == 0x66FC9990
    consumed, frame = decode(bytes.fromhex(EXAMPLE_WIRE))
    assert consumed == 26 and frame is not None
    assert from_frame(frame) == EXAMPLE


def test_worked_example_is_the_one_in_protocol_md() -> None:
    text = re.sub(r"\s+", " ", PROTOCOL_MD.read_text(encoding="utf-8"))
    assert EXAMPLE_WIRE in text
    assert EXAMPLE_PAYLOAD in text


# --- damage: random bytes, flips, insertions, truncations, concatenations ----


@settings(max_examples=1000, deadline=None)
@given(junk=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 2000), max_size=8))
def test_random_bytes_never_crash_and_yield_nothing(junk: bytes, cuts: list[int]) -> None:
    reader = FrameReader()
    out: list[Frame] = []
    for chunk in _split(junk, cuts):
        out += reader.feed(chunk)
        assert reader.buffered <= MAX_ENCODED_LEN
    assert out == []  # a random 32-bit CRC match is a 2^-32 event per segment
    assert reader.stats.frames == 0
    assert reader.stats.bytes_in == len(junk)
    assert _decode_all(junk) == []


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in pairwise(points)]


def _decode_all(stream: bytes) -> list[Frame]:
    """Drive the pure decode() the way a caller would."""
    out: list[Frame] = []
    view = memoryview(stream)
    while view:
        consumed, frame = decode(view)
        if consumed == 0:
            break
        assert 0 < consumed <= len(view)
        if frame is not None:
            out.append(frame)
        view = view[consumed:]
    return out


# One damage, in positions of the undamaged stream: ("flip", position, bit),
# ("insert", position, bytes) (before that byte) or ("delete", position, count).
Damage = tuple[str, int, int | bytes]
damage = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 7)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.integers(1, 40)),
)


def _place(damages: list[Damage], truncate: int | None, size: int) -> list[Damage]:
    """Wrap positions into the stream and keep a non-overlapping subset, so that
    applying them from the back leaves every position's meaning intact."""
    placed: list[Damage] = []
    for kind, where, arg in damages:
        i = where % (size + 1) if kind == "insert" else where % size
        if kind == "delete":
            arg = min(int(arg), size - i)
        placed.append((kind, i, arg))
    if truncate is not None:
        cut = truncate % (size + 1)
        if cut < size:
            placed.append(("delete", cut, size - cut))
    kept: list[Damage] = []
    free_from = 0
    for kind, i, arg in sorted(placed, key=lambda d: d[1]):
        if i >= free_from:
            kept.append((kind, i, arg))
            free_from = i + (int(arg) if kind == "delete" else 1)
    return kept


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    messages=st.lists(any_message, min_size=1, max_size=30),
    damages=st.lists(damage, max_size=6),
    truncate=st.none() | st.integers(0, 10**6),
    cuts=st.lists(st.integers(0, 2000), max_size=10),
)
def test_damage_loses_only_the_damaged_frames(
    messages: list[Message], damages: list[Damage], truncate: int | None, cuts: list[int]
) -> None:
    sent = [to_frame(m, seq, 1000 * seq) for seq, m in enumerate(messages)]
    wires = [encode(f) for f in sent]
    stream = bytearray(b"".join(wires))  # a concatenation of frames
    owner = [k for k, w in enumerate(wires) for _ in w]  # frame of each byte
    is_delim = [j == len(w) - 1 for w in wires for j in range(len(w))]

    edits = _place(damages, truncate, len(stream))
    touched: set[int] = set()
    for kind, i, arg in edits:
        if kind == "insert":
            if i < len(stream):  # inserting at the very end touches no frame
                touched.add(owner[i])
            continue
        for j in range(i, i + (int(arg) if kind == "delete" else 1)):
            touched.add(owner[j])
            if is_delim[j]:
                touched.add(owner[j] + 1)  # a lost delimiter merges the next frame in
    for kind, i, arg in reversed(edits):
        if kind == "flip":
            stream[i] ^= 1 << int(arg)
        elif kind == "insert":
            assert isinstance(arg, bytes)
            stream[i:i] = arg
        else:
            del stream[i : i + int(arg)]

    reader = FrameReader()
    got: list[Frame] = []
    for chunk in _split(bytes(stream), cuts):
        got += reader.feed(chunk)
        assert reader.buffered <= MAX_ENCODED_LEN
    for out in (got, _decode_all(bytes(stream))):
        # Every frame that comes out is one that was sent, in order, at most once.
        seqs = [f.seq for f in out]
        assert seqs == sorted(set(seqs))
        for f in out:
            assert f.seq < len(sent) and f == sent[f.seq]
        # ... and every frame the damage did not touch comes out.
        missing = set(range(len(sent))) - touched - set(seqs)
        assert not missing, f"untouched frames lost: {sorted(missing)}"
    assert reader.stats.frames == len(got)


@settings(max_examples=400, deadline=None)
@given(
    before=any_message,
    after=any_message,
    garbage=st.binary(min_size=1, max_size=700).map(lambda b: b.replace(b"\x00", b"\x5a")),
    cuts=st.lists(st.integers(0, 1200), max_size=6),
)
def test_garbage_between_frames_is_skipped_and_counted(
    before: Message, after: Message, garbage: bytes, cuts: list[int]
) -> None:
    a, b = to_frame(before, 1, 10), to_frame(after, 2, 20)
    stream = encode(a) + garbage + b"\x00" + encode(b)
    reader = FrameReader()
    got: list[Frame] = []
    for chunk in _split(stream, cuts):
        got += reader.feed(chunk)
    assert got == [a, b]
    assert _decode_all(stream) == [a, b]
    stats = reader.stats
    assert stats.bytes_dropped == len(garbage)
    assert stats.dropped_segments == 1
    assert stats.oversize == (len(garbage) > MAX_ENCODED_LEN)
    assert stats.frames == 2 and stats.bytes_in == len(stream)


def test_idle_delimiters_are_not_garbage() -> None:
    f = to_frame(Heartbeat(), 3, 4)
    reader = FrameReader()
    assert reader.feed(b"\x00\x00" + encode(f) + b"\x00") == [f]
    assert reader.stats.bytes_dropped == 0 and reader.stats.dropped_segments == 0
    assert decode(b"\x00") == (1, None)


def test_oversize_input_is_bounded_and_counted_once() -> None:
    reader = FrameReader()
    run = b"\x11" * 100_000
    for i in range(0, len(run), 999):
        assert reader.feed(run[i : i + 999]) == []
        assert reader.buffered <= MAX_ENCODED_LEN
    f = to_frame(Setpoint((0.0, 1.0, 2.0)), 9, 9)
    assert reader.feed(b"\x00" + encode(f)) == [f]
    assert reader.stats.oversize == 1
    assert reader.stats.bytes_dropped == len(run)
    assert reader.stats.dropped_segments == 1


def test_pure_decode_bounds_oversize_input() -> None:
    assert decode(b"\x11" * MAX_ENCODED_LEN) == (0, None)  # could still be one frame
    assert decode(b"\x11" * 1000) == (1000, None)
    assert decode(memoryview(b"\x11" * 5000)) == (5000, None)
    f = to_frame(Heartbeat(), 1, 1)
    assert _decode_all(b"\x11" * 300 + b"\x00" + encode(f)) == [f]


def test_empty_buffer_needs_more() -> None:
    assert decode(b"") == (0, None)
    wire = encode(to_frame(Heartbeat(), 1, 1))
    for k in range(len(wire)):
        assert decode(wire[:k]) == (0, None)


# --- each rejection is counted under its own name ----------------------------


def _payload_wire(payload: bytes) -> bytes:
    return cobs_encode(payload) + b"\x00"


def _with_crc(data: bytes) -> bytes:
    return data + struct.pack("<I", zlib.crc32(data))


@pytest.mark.parametrize(
    ("wire", "counter"),
    [
        (_payload_wire(_with_crc(b"\x01\x02\x03")), "bad_length"),
        (b"\x05\x01\x00", "bad_cobs"),  # code 5 promises 4 bytes, 1 follows
        (_payload_wire(_with_crc(struct.pack("<BBHI", 2, 1, 0, 0))), "bad_version"),
        (_payload_wire(struct.pack("<BBHI", 1, 1, 0, 0) + b"\xde\xad\xbe\xef"), "bad_crc"),
        (b"\x07" * (MAX_ENCODED_LEN + 1) + b"\x00", "oversize"),
    ],
)
def test_rejections_are_counted(wire: bytes, counter: str) -> None:
    good = to_frame(Heartbeat(), 5, 5)
    reader = FrameReader()
    assert reader.feed(wire + encode(good)) == [good]
    counts = reader.stats.as_dict()
    assert counts[counter] == 1
    assert reader.stats.dropped_segments == 1
    assert reader.stats.bytes_dropped == len(wire) - 1
    if counter == "bad_version":
        assert reader.stats.last_bad_version == 2
    assert decode(wire) == (len(wire), None)


@settings(max_examples=500, deadline=None)
@given(message=any_message, seq=u16, data=st.data())
def test_any_single_bit_flip_is_rejected(message: Message, seq: int, data: st.DataObject) -> None:
    wire = bytearray(encode_message(message, seq, 77))
    i = data.draw(st.integers(0, len(wire) - 2))  # not the delimiter: covered above
    wire[i] ^= 1 << data.draw(st.integers(0, 7))
    reader = FrameReader()
    assert reader.feed(wire) == []
    assert reader.stats.dropped_segments >= 1


# --- encode and message errors ------------------------------------------------


def test_encode_rejects_bad_fields() -> None:
    with pytest.raises(ProtocolError):
        encode(Frame(1, 0, 0, bytes(MAX_BODY_LEN + 1)))
    with pytest.raises(ProtocolError):
        encode(Frame(1, 0x10000, 0, b""))
    with pytest.raises(ProtocolError):
        encode(Frame(1, 0, 2**32, b""))
    with pytest.raises(ProtocolError):
        encode(Frame(256, 0, 0, b""))


def test_unknown_type_and_wrong_lengths_raise_protocol_error() -> None:
    with pytest.raises(ProtocolError, match="unknown message type 0x42"):
        parse(0x42, b"")
    for msg_type, length in BODY_LENGTHS.items():
        for wrong in (length - 1, length + 1):
            if wrong >= 0:
                with pytest.raises(ProtocolError, match="expected"):
                    parse(msg_type, bytes(wrong))


def test_bad_values_raise_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        parse(MsgType.ESTOP, b"\x02")
    with pytest.raises(ProtocolError):
        Configure(70000, 1).pack()
    with pytest.raises(ProtocolError):
        EncoderReport((2**31, 0, 0), 0).pack()


def test_body_lengths_match_protocol_md() -> None:
    expected = {
        MsgType.SETPOINT: 12,
        MsgType.HEARTBEAT: 0,
        MsgType.ESTOP: 1,
        MsgType.CONFIGURE: 4,
        MsgType.INFO_REQUEST: 0,
        MsgType.TIMESYNC_REQUEST: 16,
        MsgType.ENCODER_REPORT: 16,
        MsgType.STATUS: 7,
        MsgType.INFO: 16,
        MsgType.TIMESYNC_RESPONSE: 16,
        MsgType.ACK: 3,
        MsgType.NACK: 4,
    }
    assert dict(BODY_LENGTHS) == expected


def test_status_flags_and_unknown_codes() -> None:
    body = struct.pack("<HHHB", 12_345, 0x0105, 77, 0x03)
    status = Status.unpack(body)
    assert status.battery_v == pytest.approx(12.345)
    assert status.faults == Fault.UNDERVOLTAGE | Fault.OVERCURRENT | Fault(0x100)
    assert status.watchdog_tripped and status.estopped and status.last_command_seq == 77
    assert Status.unpack(struct.pack("<HHHB", 0, 0, 0, 0xFC)).watchdog_tripped is False
    nack = Nack.unpack(struct.pack("<HBB", 9, 0x42, 200))
    assert nack.code == 200 and not isinstance(nack.code, NackCode)
    assert Nack.unpack(struct.pack("<HBB", 9, 0x42, 1)).code is NackCode.UNKNOWN_TYPE


# --- CRC: no error of weight <= 4 goes undetected in the longest v1 frame ----


def test_crc32_detects_every_error_of_weight_up_to_4_over_24_bytes() -> None:
    # Undetected errors are the bit sets whose syndromes XOR to zero. Over 24 bytes
    # of header + body plus 32 CRC bits Koopman's tables give HD = 6; this checks the
    # cheap part (weights 1-4) independently.
    n = 24
    base = zlib.crc32(bytes(n))
    syndromes = [zlib.crc32((1 << b).to_bytes(n, "little")) ^ base for b in range(8 * n)]
    syndromes += [1 << b for b in range(32)]
    assert 0 not in syndromes
    single = set(syndromes)
    assert len(single) == len(syndromes)
    pairs: set[int] = set()
    for x, y in combinations(syndromes, 2):
        s = x ^ y
        assert s not in single  # weight 3
        assert s not in pairs  # weight 4 (two disjoint pairs with the same XOR)
        pairs.add(s)
