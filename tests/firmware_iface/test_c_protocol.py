"""Cross-checks of the C99 firmware header (firmware_iface/c/omnifleet_motor.h) against the
Python implementation (firmware_iface.framing, firmware_iface.motor_messages).

firmware_iface/c/test_vectors.c is compiled with the system C compiler, strictly
(``-std=c99 -Wall -Wextra -Werror -pedantic``), once more with the bitwise CRC, and once
with AddressSanitizer and UBSan where the compiler supports them; every test runs against
each build. The line formats the tests speak are described at the top of test_vectors.c.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import struct
import subprocess
import zlib
from collections.abc import Sequence
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_iface.errors import ProtocolError
from firmware_iface.framing import (
    MAX_BODY_LEN,
    MAX_ENCODED_LEN,
    MAX_FRAME_LEN,
    Frame,
    FrameReader,
    cobs_decode,
    cobs_encode,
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
    Nack,
    NackCode,
    Setpoint,
    Status,
    TimeSyncRequest,
    TimeSyncResponse,
    encode_message,
    parse,
)

C_DIR = Path(__file__).resolve().parents[2] / "firmware_iface" / "c"
PROTOCOL_MD = C_DIR.parent / "PROTOCOL.md"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
SANITIZE = ["-O2", "-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
# Sanitizer reports go to stderr and fail the run; leak checking is off because it
# needs ptrace, which containers often forbid, and the library never allocates.
RUN_ENV = {
    **os.environ,
    "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=0:halt_on_error=1",
    "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
}
TIMEOUT_S = 20

COUNTERS: tuple[str, ...] = (
    "frames",
    "bytes_dropped",
    "oversize",
    "bad_cobs",
    "bad_length",
    "bad_crc",
    "bad_version",
)


def _compiler() -> str | None:
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _compile(cc: str, out: Path, flags: Sequence[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [cc, *STRICT, *flags, "-I", str(C_DIR), str(C_DIR / "test_vectors.c"), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture(scope="module", params=["strict", "bitwise-crc", "asan-ubsan"])
def tv(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of one build of test_vectors."""
    cc = _compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH: C header not tested")
    build: str = request.param
    flags = {"strict": ["-O0"], "bitwise-crc": ["-O2", "-DOMF_CRC_BITWISE"]}.get(build, SANITIZE)
    out = tmp_path_factory.mktemp(build) / "test_vectors"
    result = _compile(cc, out, flags)
    if result.returncode != 0:
        if build == "asan-ubsan" and "sanitize" in result.stderr:
            pytest.skip(f"{cc} cannot build with sanitizers: {result.stderr.strip()[:200]}")
        pytest.fail(f"{build} build failed:\n{result.stderr}")
    if build == "asan-ubsan":
        probe = subprocess.run(
            [str(out), "selftest"], capture_output=True, text=True, timeout=TIMEOUT_S, env=RUN_ENV
        )
        if probe.returncode != 0:
            pytest.skip(f"sanitized binary does not run here: {probe.stderr.strip()[:200]}")
    return out


def run(tv: Path, mode: str, lines: Sequence[str]) -> list[str]:
    """Feed ``lines`` to one test_vectors run; it answers exactly one line per line."""
    proc = subprocess.run(
        [str(tv), mode],
        input="".join(f"{line}\n" for line in lines),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=RUN_ENV,
        check=False,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    out = proc.stdout.splitlines()
    assert len(out) == len(lines)
    return out


# --- Python side of the text format -------------------------------------------


def _bits(x: float) -> str:
    (u,) = struct.unpack("<I", struct.pack("<f", x))
    return f"0x{u:08x}"


def msg_text(m: Message) -> str:
    """The message as test_vectors.c prints and reads it."""
    name = type(m).TYPE.name
    match m:
        case Setpoint():
            fields = [_bits(w) for w in m.wheel_speeds]
        case Heartbeat() | InfoRequest():
            fields = []
        case Estop():
            fields = [str(int(m.action))]
        case Configure():
            fields = [str(m.watchdog_ms), str(m.encoder_rate_hz)]
        case TimeSyncRequest() | TimeSyncResponse():
            fields = [str(m.tc1), str(m.ts1)]
        case EncoderReport():
            fields = [*map(str, m.ticks), str(m.sample_time_us)]
        case Status():
            flags = (int(m.watchdog_tripped), int(m.estopped))
            fields = [
                str(m.battery_mv),
                str(int(m.faults)),
                str(m.last_command_seq),
                *map(str, flags),
            ]
        case Info():
            fields = [*map(str, m.firmware_version), str(m.ticks_per_rev)]
            fields += [_bits(m.wheel_radius_m), _bits(m.base_radius_m)]
        case Ack():
            fields = [str(m.acked_seq), str(m.acked_type)]
        case Nack():
            fields = [str(m.acked_seq), str(m.acked_type), str(int(m.code))]
        case _:
            raise AssertionError(f"no text format for {m!r}")
    return " ".join([name, *fields])


def expected_code(msg_type: int, body: bytes) -> str:
    """What the C message layer must print for a frame, following motor_messages.parse."""
    if msg_type not in MESSAGE_TYPES:
        return "!UNKNOWN_TYPE"
    if len(body) != BODY_LENGTHS[msg_type]:
        return "!BAD_LENGTH"
    try:
        return msg_text(parse(msg_type, body))
    except ProtocolError:
        return "!BAD_VALUE"


def c_frames(line: str) -> tuple[list[list[str]], dict[str, int]]:
    """Split a decode output line into frame records and the counters."""
    *records, counters = line.split(" ; ")
    stats = {k: int(v) for k, v in (w.split("=") for w in counters.split())}
    return [r.split(" ", 6) for r in records], stats


def py_stats(stream: bytes) -> tuple[list[Frame], dict[str, int]]:
    reader = FrameReader()
    frames = reader.feed(stream)
    s = reader.stats
    stats = {k: getattr(s, k) for k in COUNTERS}
    if s.last_bad_version is not None:
        stats["last_bad_version"] = s.last_bad_version
    return frames, stats


# --- strategies -------------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)
# NaN is left out: its payload is not preserved by every f32 -> f64 conversion.
f32 = st.floats(width=32, allow_nan=False)
MESSAGES: dict[type[Message], st.SearchStrategy[Message]] = {
    Setpoint: st.builds(Setpoint, st.tuples(f32, f32, f32)),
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
    Nack: st.builds(Nack, u16, u8, st.sampled_from(NackCode) | u8),
}
any_message = st.one_of(*MESSAGES.values())
headed = st.tuples(any_message, u16, u32)


def test_every_message_type_is_covered() -> None:
    assert set(MESSAGES) == set(MESSAGE_TYPES.values())


def _edge_messages(rng: random.Random) -> list[Message]:
    """Seeded extremes and random values of every field of every type."""
    f_edges = [0.0, -0.0, 1.0, -1.0, float("inf"), float("-inf"), 1e-45, 3.4028235e38, 1e-40]

    def f() -> float:
        if rng.random() < 0.5:
            return rng.choice(f_edges)
        (x,) = struct.unpack("<f", struct.pack("<f", rng.uniform(-1e6, 1e6)))
        return float(x)

    def i(lo: int, hi: int) -> int:
        return (
            rng.choice([lo, hi, 0, rng.randint(lo, hi)]) if lo <= 0 <= hi else rng.randint(lo, hi)
        )

    out: list[Message] = []
    for _ in range(40):
        out += [
            Setpoint((f(), f(), f())),
            Heartbeat(),
            Estop(rng.choice(list(EstopAction))),
            Configure(i(0, 0xFFFF), i(0, 0xFFFF)),
            InfoRequest(),
            TimeSyncRequest(i(-(2**63), 2**63 - 1), i(-(2**63), 2**63 - 1)),
            EncoderReport(
                (i(-(2**31), 2**31 - 1), i(-(2**31), 2**31 - 1), i(-1, 1)), i(0, 2**32 - 1)
            ),
            Status(
                i(0, 0xFFFF),
                Fault(i(0, 0xFFFF)),
                rng.random() < 0.5,
                rng.random() < 0.5,
                i(0, 0xFFFF),
            ),
            Info((i(0, 255), i(0, 255), i(0, 255)), i(0, 2**32 - 1), f(), f()),
            TimeSyncResponse(i(-(2**63), 2**63 - 1), i(-(2**63), 2**63 - 1)),
            Ack(i(0, 0xFFFF), i(0, 255)),
            Nack(i(0, 0xFFFF), i(0, 255), i(0, 255)),
        ]
    return out


# --- both directions, every message type --------------------------------------


def _check_both_ways(tv: Path, items: Sequence[tuple[Message, int, int]]) -> None:
    wires = [encode_message(m, seq, ts) for m, seq, ts in items]
    # C encodes -> byte-identical to Python (and so decodes to the same message).
    c_wires = run(tv, "encode", [f"{seq} {ts} {msg_text(m)}" for m, seq, ts in items])
    assert c_wires == [w.hex() for w in wires]
    # Python encodes -> C decodes to the same fields and re-encodes the same bytes;
    # one frame per line, then all of them as one stream.
    lines = [w.hex() for w in wires] + ["".join(w.hex() for w in wires)]
    out = run(tv, "decode", lines)
    expected = [
        [
            "1",
            str(type(m).TYPE.value),
            str(seq),
            str(ts),
            m.pack().hex() or "-",
            w.hex(),
            msg_text(m),
        ]
        for (m, seq, ts), w in zip(items, wires, strict=True)
    ]
    for line, exp in zip(out, expected, strict=False):
        records, stats = c_frames(line)
        assert records == [exp]
        assert stats == {**dict.fromkeys(COUNTERS, 0), "frames": 1}
    records, stats = c_frames(out[-1])
    assert records == expected and stats["frames"] == len(items)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=st.lists(headed, min_size=1, max_size=40))
def test_messages_cross_check_hypothesis(tv: Path, items: list[tuple[Message, int, int]]) -> None:
    _check_both_ways(tv, items)


def test_messages_cross_check_seeded_extremes(tv: Path) -> None:
    rng = random.Random(20240611)
    messages = _edge_messages(rng)
    items = [
        (m, rng.choice([0, 0xFFFF, rng.randint(0, 0xFFFF)]), rng.randint(0, 2**32 - 1))
        for m in messages
    ]
    _check_both_ways(tv, items)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frames=st.lists(
        st.builds(Frame, u8, u16, u32, st.binary(max_size=MAX_BODY_LEN), st.just(1)),
        min_size=1,
        max_size=20,
    )
)
def test_raw_frames_any_type_and_body(tv: Path, frames: list[Frame]) -> None:
    wires = [encode(f) for f in frames]
    raw = [f"RAW {f.msg_type} {f.seq} {f.timestamp_us} {f.body.hex() or '-'}" for f in frames]
    assert run(tv, "encode", raw) == [w.hex() for w in wires]
    for f, line in zip(frames, run(tv, "decode", [w.hex() for w in wires]), strict=True):
        records, stats = c_frames(line)
        assert stats["frames"] == 1
        ((ver, typ, seq, ts, body, _reenc, text),) = records
        assert (int(ver), int(typ), int(seq), int(ts)) == (1, f.msg_type, f.seq, f.timestamp_us)
        assert body == (f.body.hex() or "-")
        assert text == expected_code(f.msg_type, f.body)


def test_message_layer_refusals(tv: Path) -> None:
    cases = {
        Frame(0x07, 1, 2, b""): "!UNKNOWN_TYPE",
        Frame(0x83, 1, 2, b"\x01"): "!UNKNOWN_TYPE",
        Frame(0x01, 1, 2, bytes(11)): "!BAD_LENGTH",
        Frame(0x02, 1, 2, b"\x00"): "!BAD_LENGTH",
        Frame(0x03, 1, 2, b"\x02"): "!BAD_VALUE",
        Frame(0x03, 1, 2, b"\x01"): "ESTOP 1",
        # reserved STATUS flag bits and INFO's reserved byte are ignored on receipt
        Frame(0x82, 1, 2, bytes.fromhex("1027000005007f")): "STATUS 10000 0 5 1 1",
        Frame(
            0x85, 1, 2, bytes.fromhex("010203ff") + bytes(12)
        ): "INFO 1 2 3 0 0x00000000 0x00000000",
    }
    out = run(tv, "decode", [encode(f).hex() for f in cases])
    for (frame, want), line in zip(cases.items(), out, strict=True):
        ((*_, text),) = c_frames(line)[0]
        assert text == want == expected_code(frame.msg_type, frame.body)


def test_longest_frame_uses_a_0xff_block(tv: Path) -> None:
    for fill in range(1, 256):
        frame = Frame(0x7F, 0x0101, 0x01010101, bytes([fill]) * MAX_BODY_LEN)
        wire = encode(frame)
        if wire[0] == 0xFF:
            break
    else:
        pytest.fail("no zero-free CRC found")
    assert len(wire) == MAX_FRAME_LEN
    line = f"RAW 127 257 16843009 {frame.body.hex()}"
    assert run(tv, "encode", [line, line.replace("RAW 127", "RAW 1") + "00"]) == [
        wire.hex(),
        "!BAD_LENGTH",
    ]
    records, stats = c_frames(run(tv, "decode", [wire.hex()])[0])
    assert stats["frames"] == 1 and records[0][4] == frame.body.hex()


# --- the worked example of PROTOCOL.md ----------------------------------------

EXAMPLE_WIRE = "04 01 01 07 04 40 e2 01 01 01 03 80 3f 01 03 80 bf 01 01 06 3f 90 99 fc 66 00"


def test_worked_example(tv: Path) -> None:
    assert EXAMPLE_WIRE in re.sub(r"\s+", " ", PROTOCOL_MD.read_text(encoding="utf-8"))
    wire = bytes.fromhex(EXAMPLE_WIRE).hex()
    assert run(tv, "encode", ["7 123456 SETPOINT 0x3f800000 0xbf800000 0x3f000000"]) == [wire]
    records, stats = c_frames(run(tv, "decode", [wire])[0])
    assert records == [
        [
            "1",
            "1",
            "7",
            "123456",
            "0000803f000080bf0000003f",
            wire,
            "SETPOINT 0x3f800000 0xbf800000 0x3f000000",
        ]
    ]
    assert stats["frames"] == 1


def test_selftest_crc_check_value_and_footprint(tv: Path) -> None:
    proc = subprocess.run(
        [str(tv), "selftest"], capture_output=True, text=True, timeout=TIMEOUT_S, env=RUN_ENV
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    (line,) = proc.stdout.splitlines()
    info = dict(w.split("=") for w in line.split())
    assert info["crc_check"] == "0xcbf43926"  # CRC-32/ISO-HDLC of "123456789"
    assert info["crc_table_bytes"] in {"0", "1024"}
    # a receive buffer of MAX_PAYLOAD_LEN plus a few words of state, nothing more
    assert int(info["sizeof_decoder"]) <= MAX_ENCODED_LEN + 80


# --- COBS ---------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(blobs=st.lists(st.binary(max_size=1200), min_size=1, max_size=20))
def test_cobs_both_ways(tv: Path, blobs: list[bytes]) -> None:
    encoded = [cobs_encode(b) for b in blobs]
    assert run(tv, "cobs", [f"E {b.hex() or '-'}" for b in blobs]) == [e.hex() for e in encoded]
    assert run(tv, "cobs", [f"D {e.hex()}" for e in encoded]) == [b.hex() or "-" for b in blobs]


@settings(max_examples=25, deadline=None)
@given(blobs=st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=20))
def test_cobs_decode_of_garbage_agrees(tv: Path, blobs: list[bytes]) -> None:
    # Zero-free input only: a framer never hands COBS a zero, and on a zero inside a
    # block framing.cobs_decode copies it through while the C decoder refuses it.
    blobs = [b.replace(b"\x00", b"\x01") for b in blobs]
    expected = []
    for b in blobs:
        try:
            expected.append(cobs_decode(b).hex() or "-")
        except ProtocolError:
            expected.append("!BAD_VALUE")
    assert run(tv, "cobs", [f"D {b.hex()}" for b in blobs]) == expected


def test_cobs_decode_refuses_zero_bytes(tv: Path) -> None:
    assert run(tv, "cobs", ["D 00", "D 030001", "D 0101"]) == ["!BAD_VALUE", "!BAD_VALUE", "00"]


# --- damaged streams: same frames out, same counters ---------------------------


def _with_crc(data: bytes) -> bytes:
    return data + struct.pack("<I", zlib.crc32(data))


GOOD = encode_message(Heartbeat(), 5, 5)
REJECTS = {
    "bad_length": cobs_encode(_with_crc(b"\x01\x02\x03")) + b"\x00",
    "bad_cobs": b"\x05\x01\x00",
    "bad_version": cobs_encode(_with_crc(struct.pack("<BBHI", 2, 1, 0, 0))) + b"\x00",
    "bad_crc": cobs_encode(struct.pack("<BBHI", 1, 1, 0, 0) + b"\xde\xad\xbe\xef") + b"\x00",
    "oversize": b"\x07" * (MAX_ENCODED_LEN + 1) + b"\x00",
}


def test_each_rejection_counted_like_python(tv: Path) -> None:
    streams = [wire + GOOD for wire in REJECTS.values()]
    streams += [b"\x00\x00" + GOOD + b"\x00", b"\x11" * 5000 + b"\x00" + GOOD, b""]
    for stream, line in zip(
        streams, run(tv, "decode", [s.hex() or "-" for s in streams]), strict=True
    ):
        records, stats = c_frames(line)
        frames, want = py_stats(stream)
        assert stats == want
        assert [int(r[2]) for r in records] == [f.seq for f in frames]
    for (name, _), line in zip(
        REJECTS.items(), run(tv, "decode", [s.hex() for s in streams[:5]]), strict=True
    ):
        _, stats = c_frames(line)
        assert stats[name] == 1 and stats["frames"] == 1
        if name == "bad_version":
            assert stats["last_bad_version"] == 2


Damage = tuple[str, int, int | bytes]
damage = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 7)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.binary(min_size=1, max_size=300)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.integers(1, 40)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
)


def _damage(stream: bytes, damages: list[Damage]) -> bytes:
    out = bytearray(stream)
    for kind, where, arg in damages:
        if not out:
            break
        i = where % len(out)
        if kind == "flip":
            out[i] ^= 1 << int(arg)
        elif kind == "insert":
            assert isinstance(arg, bytes)
            out[i:i] = arg
        elif kind == "delete":
            del out[i : i + int(arg)]
        else:
            del out[i:]
    return bytes(out)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    streams=st.lists(
        st.tuples(st.lists(headed, min_size=1, max_size=12), st.lists(damage, max_size=5)),
        min_size=1,
        max_size=10,
    )
)
def test_damaged_streams_match_python(
    tv: Path, streams: list[tuple[list[tuple[Message, int, int]], list[Damage]]]
) -> None:
    data = [
        _damage(b"".join(encode_message(m, seq, ts) for m, seq, ts in items), damages)
        for items, damages in streams
    ]
    for stream, line in zip(data, run(tv, "decode", [d.hex() or "-" for d in data]), strict=True):
        records, stats = c_frames(line)
        frames, want = py_stats(stream)
        assert stats == want
        got = [
            (int(r[1]), int(r[2]), int(r[3]), bytes.fromhex(r[4].replace("-", ""))) for r in records
        ]
        assert got == [(f.msg_type, f.seq, f.timestamp_us, f.body) for f in frames]


# --- watchdog and e-stop (PROTOCOL.md section 5) ---------------------------------

# Each word is answered "<result>/<STATUS flags>" (bit 0 watchdog_tripped, bit 1 estopped);
# "!" marks a change of STATUS the board must report at once.
WATCHDOG_SCENARIOS = {
    "after reset the board is tripped until its first SETPOINT": (
        "poll=0 poll=100000 hb=10 poll=20 sp=30 poll=31",
        "tripped/1 tripped/1 OK/1 tripped/1 OK!/0 run/0",
    ),
    "default period 250 ms: trips once 250 ms pass without a feed": (
        "sp=5 poll=6 poll=254 poll=255 poll=256",
        "OK!/0 run/0 run/0 trip/1 tripped/1",
    ),
    "a heartbeat feeds the watchdog without changing the setpoint": (
        "sp=0 hb=200 poll=400 poll=450",
        "OK!/0 OK/0 run/0 trip/1",
    ),
    "a heartbeat after a trip neither clears the flag nor restarts": (
        "sp=0 poll=300 hb=310 poll=320 poll=2000 sp=2010 poll=2011",
        "OK!/0 trip/1 OK/1 tripped/1 tripped/1 OK!/0 run/0",
    ),
    "watchdog_ms 0 to 9 is BAD_VALUE, 10 to 65535 accepted": (
        "period=0 period=9 period=10 period=65535 init=9 sp=0 poll=249 poll=250",
        "BAD_VALUE/1 BAD_VALUE/1 OK/1 OK/1 BAD_VALUE/1 OK!/0 run/0 trip/1",
    ),
    "the shortest period, 10 ms": (
        "period=10 sp=100 poll=109 poll=110",
        "OK/1 OK!/0 run/0 trip/1",
    ),
    "the longest period, 65535 ms": (
        "period=65535 sp=0 poll=65534 poll=65535",
        "OK/1 OK!/0 run/0 trip/1",
    ),
    "the u32 millisecond clock wraps without a false trip": (
        "period=100 sp=4294967250 poll=4294967295 poll=53 poll=54",
        "OK/1 OK!/0 run/0 run/0 trip/1",
    ),
    "a kick newer than the poll's clock reading is not a 49-day gap": (
        "sp=1000 poll=999 sp=1001",
        "OK!/0 run/0 OK/0",
    ),
    "a refused (non-finite) setpoint does not feed the watchdog": (
        "sp=0 spnan=200 poll=250",
        "OK!/0 BAD_VALUE/0 trip/1",
    ),
    "e-stop: always ACKed, setpoints refused, heartbeats still feed": (
        "sp=0 estop=1 estop=1 sp=10 hb=200 poll=300 poll=450",
        "OK!/0 OK!/2 OK/2 ESTOPPED/2 OK/2 run/2 trip/3",
    ),
    "release: clears estopped; the next SETPOINT moves again": (
        "estop=1 estop=0 estop=0 sp=5 poll=6",
        "OK!/3 OK!/1 OK/1 OK!/0 run/0",
    ),
    "release refused with FAULT while a driving fault is set": (
        "estop=1 faults=4 estop=0 faults=128 estop=0",
        "OK!/3 OK/3 FAULT/3 OK/3 OK!/1",
    ),
    "an ESTOP action other than 0 or 1 is BAD_VALUE": (
        "estop=2 estop=255",
        "BAD_VALUE/1 BAD_VALUE/1",
    ),
}


@pytest.mark.parametrize("name", list(WATCHDOG_SCENARIOS))
def test_watchdog_scenarios(tv: Path, name: str) -> None:
    scenario, expected = WATCHDOG_SCENARIOS[name]
    assert run(tv, "watchdog", [scenario]) == [expected]
