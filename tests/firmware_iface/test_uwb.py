"""UWB tag: TLV codec, multilateration, and the client against the emulated tag over a pty."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface.errors import (
    DeviceError,
    DeviceTimeoutError,
    FirmwareError,
    ProtocolError,
    UwbError,
)
from firmware_iface.multilateration import (
    MultilaterationError,
    multilaterate,
    multilaterate_report,
)
from firmware_iface.uwb import UwbPoller, UwbTag
from firmware_iface.uwb_tlv import (
    AnchorRange,
    ErrorCode,
    LocationReport,
    Position,
    TlvType,
    UpdateRate,
    decode_response,
    decode_tlv,
    encode_loc_get,
    encode_loc_get_response,
    encode_pos_get,
    encode_pos_get_response,
    encode_status,
    encode_upd_rate_get,
    encode_upd_rate_get_response,
    encode_upd_rate_set,
    location_from,
    position_from,
    update_rate_from,
)
from sim_hw.uwb_tag import AnswerFaults, EmulatedUwbTag, corrupt_answer

ROOM = ((0.0, 0.0, 2.0), (4.0, 0.0, 2.0), (4.0, 5.0, 2.0), (0.0, 5.0, 2.0))
TRUE = (1.3, 2.7, 0.3)

# ----------------------------------------------------------------- codec, bytes


def test_requests_are_the_guides_bytes() -> None:
    assert encode_pos_get() == bytes.fromhex("02 00")
    assert encode_loc_get() == bytes.fromhex("0C 00")
    assert encode_upd_rate_get() == bytes.fromhex("04 00")
    # The guide's dwm_upd_rate_set example: 1 s moving, 2 s stationary.
    assert encode_upd_rate_set(1.0, 2.0) == bytes.fromhex("03 04 0A 00 14 00")


def test_upd_rate_get_answer_from_the_guide() -> None:
    wire = bytes.fromhex("40 01 00 45 04 0A 00 16 00")
    consumed, response = decode_response(TlvType.CMD_UR_GET, wire)
    assert consumed == 9 and response is not None and response.status == 0
    assert update_rate_from(response) == UpdateRate(1.0, 2.2)
    assert encode_upd_rate_get_response(10, 22) == wire


def test_pos_get_answer_byte_exact() -> None:
    # Built by hand from the layout: x = 2635 mm, y = 1055 mm, z = -12 mm, quality 100.
    wire = bytes.fromhex("40 01 00 41 0D 4B 0A 00 00 1F 04 00 00 F4 FF FF FF 64")
    consumed, response = decode_response(TlvType.CMD_POS_GET, wire + b"\x99")
    assert consumed == 18 and response is not None
    assert position_from(response) == Position(2.635, 1.055, -0.012, 100)
    assert encode_pos_get_response(Position(2.635, 1.055, -0.012, 100)) == wire


def test_loc_get_tag_mode_byte_exact() -> None:
    wire = bytes.fromhex(
        "40 01 00"
        "41 0D E8 03 00 00 D0 07 00 00 2C 01 00 00 5A"  # (1.0, 2.0, 0.3) q 90
        "49 29 02"  # two anchors, 1 + 2 * 20 bytes
        "01 A0 C4 09 00 00 64 00 00 00 00 00 00 00 00 D0 07 00 00 64"  # 0xA001 2.5 m
        "02 A0 10 0E 00 00 50 A0 0F 00 00 00 00 00 00 D0 07 00 00 64"  # 0xA002 3.6 m
    )
    consumed, response = decode_response(TlvType.CMD_LOC_GET, wire)
    assert consumed == len(wire) and response is not None
    report = location_from(response)
    assert report.position == Position(1.0, 2.0, 0.3, 90)
    assert report.ranges == (
        AnchorRange(0xA001, 2.5, 100, Position(0.0, 0.0, 2.0, 100)),
        AnchorRange(0xA002, 3.6, 80, Position(4.0, 0.0, 2.0, 100)),
    )
    assert encode_loc_get_response(report) == wire


def test_loc_get_anchor_mode_and_without_position() -> None:
    entry = (0x0123456789ABCDEF).to_bytes(8, "little") + (1500).to_bytes(4, "little") + b"\x32"
    wire = encode_status(0) + bytes((0x48, 14, 1)) + entry
    _, response = decode_response(TlvType.CMD_LOC_GET, wire)
    assert response is not None
    assert location_from(response) == LocationReport(
        None, (AnchorRange(0x0123456789ABCDEF, 1.5, 50, None),)
    )


def test_error_status_ends_the_answer() -> None:
    consumed, response = decode_response(TlvType.CMD_POS_GET, bytes.fromhex("40 01 03 41"))
    assert consumed == 3 and response is not None
    assert response.status == ErrorCode.INVALID_PARAMETER and response.tlvs == ()


@pytest.mark.parametrize(
    ("command", "wire"),
    [
        (TlvType.CMD_POS_GET, "41 0D"),  # no status first
        (TlvType.CMD_POS_GET, "40 02 00 00"),  # status of the wrong length
        (TlvType.CMD_POS_GET, "40 01 00 41 0C" + " 00" * 12),  # short position
        (TlvType.CMD_POS_GET, "40 01 00 45 04 01 00 01 00"),  # not a position
        (TlvType.CMD_LOC_GET, "40 01 00 49 02 02 00"),  # count 2, no entries
        (TlvType.CMD_LOC_GET, "40 01 00 41 0D" + " 00" * 13 + " 41 0D"),  # two positions
    ],
)
def test_malformed_answers_raise_protocol_error(command: int, wire: str) -> None:
    with pytest.raises(ProtocolError):
        _, response = decode_response(command, bytes.fromhex(wire))
        if response is not None:
            location_from(response)


def test_update_rate_limits() -> None:
    for bad in ((0.0, 1.0), (1.0, 60.1), (-1.0, 1.0)):
        with pytest.raises(ValueError, match="outside"):
            encode_upd_rate_set(*bad)
    assert encode_upd_rate_set(0.1, 60.0) == bytes.fromhex("03 04 01 00 58 02")


# ------------------------------------------------------------ codec, properties

_mm = st.integers(-(2**31), 2**31 - 1)
_positions = st.builds(
    lambda x, y, z, q: Position(x / 1000, y / 1000, z / 1000, q), _mm, _mm, _mm, st.integers(0, 255)
)
_tag_ranges = st.builds(
    AnchorRange,
    st.integers(0, 0xFFFF),
    st.integers(0, 2**32 - 1).map(lambda mm: mm / 1000),
    st.integers(0, 255),
    _positions,
)
_reports = st.builds(
    LocationReport, st.one_of(st.none(), _positions), st.lists(_tag_ranges, max_size=12).map(tuple)
)


@given(_reports)
def test_loc_get_round_trip_and_incremental(report: LocationReport) -> None:
    wire = encode_loc_get_response(report)
    # Every proper prefix asks for more bytes; the whole answer decodes exactly.
    for cut in range(len(wire)):
        assert decode_response(TlvType.CMD_LOC_GET, wire[:cut]) == (0, None)
    consumed, response = decode_response(TlvType.CMD_LOC_GET, wire + b"\x40\x01\x00")
    assert consumed == len(wire) and response is not None
    assert location_from(response) == report


@given(_positions)
def test_pos_get_round_trip(position: Position) -> None:
    _, response = decode_response(TlvType.CMD_POS_GET, encode_pos_get_response(position))
    assert response is not None and position_from(response) == position


@settings(max_examples=300)
@given(st.sampled_from(list(TlvType)), st.binary(max_size=64))
def test_garbage_only_ever_raises_protocol_error(command: int, wire: bytes) -> None:
    try:
        consumed, response = decode_response(command, wire)
    except ProtocolError:
        return
    assert (consumed == 0) == (response is None)
    assert consumed <= len(wire)
    assert decode_tlv(wire)[0] <= len(wire)


# -------------------------------------------------------------- multilateration


def _ranges(anchors: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(anchors - p, axis=1))


@pytest.mark.parametrize(
    ("anchors", "known_z"),
    [
        (ROOM, False),  # coplanar ceiling: the solution below is taken
        (ROOM, True),
        (ROOM[:3], False),  # exactly three anchors
        (ROOM[:3], True),
        ((*ROOM, (2.0, 2.5, 0.1), (1.0, 4.0, 1.2)), False),  # full 3-D geometry
    ],
)
def test_noise_free_ranges_are_solved_exactly(
    anchors: tuple[tuple[float, float, float], ...], known_z: bool
) -> None:
    a = np.array(anchors)
    rng = np.random.default_rng(7)
    for _ in range(50):
        p = np.array([rng.uniform(-1, 5), rng.uniform(-1, 6), rng.uniform(0.0, 1.5)])
        fix = multilaterate(a, _ranges(a, p), z=float(p[2]) if known_z else None)
        assert np.max(np.abs(np.array(fix.position) - p)) < 1e-9
        assert fix.residual_rms_m < 1e-9 and fix.dropped == ()


@pytest.mark.parametrize("known_z", [True, False])
def test_seven_cm_noise_gives_a_bounded_error(known_z: bool) -> None:
    a = np.array(ROOM)
    errors = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        p = np.array([rng.uniform(0.5, 3.5), rng.uniform(0.5, 4.5), 0.3])
        r = _ranges(a, p) + rng.normal(0.0, 0.07, 4)
        fix = multilaterate(a, r, z=0.3 if known_z else None)
        errors.append(float(np.hypot(*(np.array(fix.position) - p)[:2])))
    # About one sigma horizontally with this geometry (measured: median 0.07, 95 % 0.14).
    assert np.median(errors) < 0.1
    assert np.percentile(errors, 95) < 0.2
    assert max(errors) < 0.35


def test_one_nlos_outlier_is_dropped() -> None:
    a = np.array([(0, 0, 2.5), (4, 0, 2.0), (4, 5, 2.6), (0, 5, 1.8), (2, 0, 0.3), (2, 5, 0.5)])
    with_rejection, without, right = [], [], 0
    for seed in range(100):
        rng = np.random.default_rng(seed)
        p = np.array([rng.uniform(0.5, 3.5), rng.uniform(0.5, 4.5), rng.uniform(0.2, 1.0)])
        r = _ranges(a, p) + rng.normal(0.0, 0.07, 6)
        k = int(rng.integers(6))
        r[k] += rng.uniform(0.3, 1.0)
        fix = multilaterate(a, r)
        right += fix.dropped == (k,)
        assert fix.dropped == () or fix.residuals_m[fix.dropped[0]] > 0
        with_rejection.append(np.linalg.norm(np.array(fix.position) - p))
        plain = multilaterate(a, r, outlier_rms_m=None)
        without.append(np.linalg.norm(np.array(plain.position) - p))
    assert right >= 80
    assert np.median(with_rejection) < 0.5 * np.median(without)
    # Exact ranges plus one biased range: the outlier goes, the rest is exact.
    p = np.array([1.0, 1.0, 0.5])
    r = _ranges(a, p)
    r[3] += 0.6
    fix = multilaterate(a, r)
    assert fix.dropped == (3,) and fix.used == (0, 1, 2, 4, 5)
    assert np.allclose(fix.position, p, atol=1e-9)
    assert fix.residuals_m[3] == pytest.approx(0.6)


def test_known_height_drops_an_outlier_with_four_anchors() -> None:
    a = np.array(ROOM)
    p = np.array([1.0, 3.5, 0.3])
    r = _ranges(a, p)
    r[2] += 0.8
    fix = multilaterate(a, r, z=0.3)
    assert fix.dropped == (2,)
    assert np.allclose(fix.position, p, atol=1e-9)


def test_too_few_or_degenerate_anchors_are_rejected() -> None:
    with pytest.raises(MultilaterationError, match="at least 3 anchors"):
        multilaterate(ROOM[:2], [1.0, 2.0])
    with pytest.raises(MultilaterationError, match="collinear"):
        multilaterate([(0, 0, 2), (1, 0, 2), (2, 0, 2)], [1.0, 1.0, 1.5])
    with pytest.raises(MultilaterationError, match="3 ranges"):
        multilaterate(ROOM, [1.0, 2.0, 3.0])
    with pytest.raises(MultilaterationError, match="negative"):
        multilaterate(ROOM, [1.0, 2.0, 3.0, -1.0])
    err = MultilaterationError("x")
    assert isinstance(err, FirmwareError) and isinstance(err, ValueError)


def test_multilaterate_report_uses_the_reported_anchor_positions() -> None:
    p = np.array(TRUE)
    ranges = tuple(
        AnchorRange(0xA000 + i, float(np.linalg.norm(np.array(xyz) - p)), 100, Position(*xyz, 100))
        for i, xyz in enumerate(ROOM)
    )
    fix = multilaterate_report(LocationReport(None, ranges), z=0.3)
    assert np.allclose(fix.position, p, atol=1e-9)
    with pytest.raises(MultilaterationError, match="no anchor position"):
        multilaterate_report(LocationReport(None, (AnchorRange(1, 1.0, 1, None),) * 3))


# ------------------------------------------------------------ end to end, pty


@pytest.fixture
def emulated() -> Iterator[EmulatedUwbTag]:
    threads_before = set(threading.enumerate())
    tag = EmulatedUwbTag(lambda: TRUE, ROOM, seed=3)
    tag.start()
    path = tag.path
    try:
        yield tag
    finally:
        tag.stop()
    assert not os.path.lexists(path) and not os.path.exists(os.path.dirname(path))
    assert not [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]


@pytest.fixture
def client(emulated: EmulatedUwbTag) -> Iterator[UwbTag]:
    tag = UwbTag(emulated.path, timeout_s=0.3)
    try:
        yield tag
    finally:
        tag.close()


def test_positions_and_ranges_within_the_noise(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    truth = np.array(TRUE)
    for _ in range(3):
        report = client.loc_get()
        assert report.position is not None and 0 <= report.position.quality <= 100
        position = np.array([report.position.x_m, report.position.y_m, report.position.z_m])
        assert np.hypot(*(position - truth)[:2]) < 0.35
        assert abs(position[2] - truth[2]) < 0.6
        assert len(report.ranges) == 4
        assert {r.address for r in report.ranges} == {0xA000, 0xA001, 0xA002, 0xA003}
        for r in report.ranges:
            assert r.anchor is not None
            anchor = np.array([r.anchor.x_m, r.anchor.y_m, r.anchor.z_m])
            assert abs(r.distance_m - np.linalg.norm(anchor - truth)) < 5 * 0.07
        # The host can solve from the reported ranges, better with the known height.
        fix = multilaterate_report(report, z=TRUE[2])
        assert np.hypot(*(np.array(fix.position) - truth)[:2]) < 0.35
        time.sleep(0.11)  # let the tag make its next measurement
    position_only = client.pos_get()
    assert abs(position_only.x_m - TRUE[0]) < 0.35


def test_requests_faster_than_the_update_rate_get_the_last_position(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    first = client.pos_get()
    measured = emulated.measurements
    assert client.pos_get() == first
    assert emulated.measurements == measured
    time.sleep(0.12)
    client.pos_get()
    assert emulated.measurements == measured + 1


def test_update_rate_get_and_set(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)
    client.set_update_rate(0.5, 5.0)
    assert client.get_update_rate() == UpdateRate(0.5, 5.0)
    # Out of range on the wire: the tag refuses with "invalid parameter".
    response = client.request(TlvType.CMD_UR_SET, bytes.fromhex("00 00 0A 00"))
    assert response.status == ErrorCode.INVALID_PARAMETER
    assert client.get_update_rate() == UpdateRate(0.5, 5.0)
    with pytest.raises(ValueError):
        client.set_update_rate(0.05, 1.0)


def test_unknown_command_gets_error_code_1(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    response = client.request(0x7E)
    assert response.status == ErrorCode.UNKNOWN_COMMAND and response.tlvs == ()
    assert client.pos_get() is not None  # the line is still in step


def test_tag_error_raises_uwb_error() -> None:
    def broken() -> tuple[float, float, float]:
        raise RuntimeError("world model crashed")

    with EmulatedUwbTag(broken, ROOM) as emu, UwbTag(emu.path) as tag:
        with pytest.raises(UwbError, match="internal error") as info:
            tag.pos_get()
        assert info.value.code == ErrorCode.INTERNAL
        assert emu.path in str(info.value)


def test_frozen_tag_times_out_naming_the_port(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    client.pos_get()
    emulated.freeze()
    started = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match="no complete answer to dwm_pos_get") as info:
        client.pos_get()
    assert 0.25 < time.monotonic() - started < 1.0
    assert emulated.path in str(info.value)
    emulated.thaw()
    assert client.pos_get() is not None


def test_unplug_and_replug(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    client.pos_get()
    emulated.unplug()
    assert emulated.pty_path is None
    with pytest.raises(DeviceError) as info:
        client.pos_get()
    assert emulated.path in str(info.value)
    with pytest.raises(DeviceError, match="cannot open"):
        client.pos_get()  # still unplugged: the path is gone
    emulated.replug()
    assert emulated.pty_path is not None  # a new pty (the kernel may reuse the number)
    assert client.pos_get() is not None
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)


def test_poll_yields_timestamped_readings_at_the_rate(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    started = time.monotonic_ns()
    readings = list(client.poll(20.0, ranges=True, count=6))
    elapsed = (time.monotonic_ns() - started) / 1e9
    stamps = [r.t_ns for r in readings]
    assert len(readings) == 6 and stamps == sorted(stamps) and stamps[0] >= started
    assert 0.2 <= elapsed < 0.6
    assert all(len(r.ranges) == 4 and r.position is not None for r in readings)


def test_poller_thread_rides_through_an_unplug(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    with UwbPoller(client, 20.0) as poller:
        assert poller.wait_next(1.0) is not None
        emulated.unplug()
        deadline = time.monotonic() + 1.0
        while poller.last_error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert isinstance(poller.last_error, DeviceError)
        emulated.replug()
        assert poller.wait_next(1.0) is not None
        assert poller.wait_next(1.0) is not None and poller.last_error is None


def test_nlos_ranges_are_long_and_seeded_tags_agree() -> None:
    def source() -> tuple[float, float, float]:
        return TRUE

    truth = np.linalg.norm(np.array(ROOM) - np.array(TRUE), axis=1)
    biased = EmulatedUwbTag(source, ROOM, sigma_m=0.0, nlos_probability=1.0, seed=5)
    report = biased.measure()
    for r in report.ranges:
        assert 0.3 - 1e-3 <= r.distance_m - truth[r.address - 0xA000] <= 1.0 + 1e-3
    a, b, c = (EmulatedUwbTag(source, ROOM, nlos_probability=0.2, seed=s) for s in (9, 9, 10))
    seq_a = [a.measure() for _ in range(5)]
    assert seq_a == [b.measure() for _ in range(5)]
    assert seq_a != [c.measure() for _ in range(5)]
    with pytest.raises(RuntimeError, match="before start"):
        _ = a.path  # never started: no pty, no temporary directory


def test_client_works_on_a_pyserial_url() -> None:
    # loop:// echoes the request back: not an answer, and said so at once.
    with UwbTag("loop://", timeout_s=0.5) as tag:
        started = time.monotonic()
        with pytest.raises(ProtocolError, match="status"):
            tag.pos_get()
        assert time.monotonic() - started < 0.25
    with pytest.raises(DeviceError, match="/nonexistent/tty"):
        UwbTag("/nonexistent/tty")


# ------------------------------------------------------- byte faults on the pty
#
# DWM1001 TLV answers carry no sequence number and no checksum, so the client cannot
# tell a late answer to an earlier request from the answer to the current one when
# both are to the same command. What it does instead (UwbTag._exchange): it flushes
# its input before every request, so anything that arrived after a timeout and before
# the next request is thrown away; and when it refuses a broken answer it first reads
# on until the line has been quiet for one read slice (20 ms), so the rest of that
# answer is not taken as the start of the next one.

_FAILURES = (DeviceTimeoutError, ProtocolError, UwbError)


def _until(predicate: Callable[[], bool], timeout_s: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True


def _near(position: Position | None, truth: tuple[float, float, float]) -> bool:
    """Within the tag's 7 cm noise (the bounds of the plain pty test above)."""
    assert position is not None
    return (
        float(np.hypot(position.x_m - truth[0], position.y_m - truth[1])) < 0.35
        and abs(position.z_m - truth[2]) < 0.6
    )


def _ranges_near(report: LocationReport, truth: tuple[float, float, float]) -> bool:
    return len(report.ranges) == 4 and all(
        r.anchor is not None
        and abs(r.distance_m - float(np.linalg.norm(np.array(ROOM[r.address - 0xA000]) - truth)))
        < 5 * 0.07
        for r in report.ranges
    )


def test_corrupted_answers_are_never_valid_answers() -> None:
    position = Position(1.3, 2.7, 0.3, 90)
    tag_range = AnchorRange(0xA000, 2.5, 99, Position(0.0, 0.0, 2.0, 100))
    answers = {
        TlvType.CMD_POS_GET: [encode_pos_get_response(position), encode_status(2)],
        TlvType.CMD_UR_GET: [encode_upd_rate_get_response(1, 10)],
        TlvType.CMD_UR_SET: [encode_status(0), encode_status(3)],
        TlvType.CMD_LOC_GET: [
            encode_loc_get_response(LocationReport(position, (tag_range,) * 4)),
            encode_loc_get_response(LocationReport(None, (tag_range,))),
            encode_loc_get_response(LocationReport(position, ())),  # 0x49 with count 0
            encode_loc_get_response(LocationReport(None, (AnchorRange(7, 1.0, 50),))),
        ],
    }
    for command, wires in answers.items():
        for wire in wires:
            bad = corrupt_answer(wire)
            assert sum(a != b for a, b in zip(bad, wire, strict=True)) == 1  # one byte
            with pytest.raises(ProtocolError):
                decode_response(command, bad)
    with pytest.raises(ValueError, match="whole TLV"):
        corrupt_answer(b"\x40\x01")
    for bad_args in ({"split": 0}, {"drop_every": -1}, {"delay_s": -0.1}, {"split_gap_s": -1.0}):
        with pytest.raises(ValueError):
            AnswerFaults(**bad_args)


def test_dropped_answer_times_out_and_the_next_request_works(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    emulated.answer_faults = AnswerFaults(drop_every=2)
    assert _near(client.pos_get(), TRUE)
    with pytest.raises(DeviceTimeoutError, match="no complete answer to dwm_pos_get"):
        client.pos_get()
    assert _near(client.pos_get(), TRUE)
    assert emulated.answers_dropped == 1
    emulated.answer_faults = AnswerFaults()
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)
    report = client.loc_get()
    assert _near(report.position, TRUE) and _ranges_near(report, TRUE)


def test_late_answer_after_a_timeout_is_flushed_not_taken_for_the_next() -> None:
    truth = [*TRUE]
    threads_before = set(threading.enumerate())
    with (
        EmulatedUwbTag(lambda: (truth[0], truth[1], truth[2]), ROOM, seed=3) as emu,
        UwbTag(emu.path, timeout_s=0.3) as tag,
    ):
        emu.answer_faults = AnswerFaults(delay_s=0.45, commands=frozenset({TlvType.CMD_POS_GET}))
        written = emu.bytes_written
        with pytest.raises(DeviceTimeoutError):
            tag.pos_get()
        # The robot moves 2 m; the late answer on its way still has the old position.
        truth[0] += 2.0
        emu.answer_faults = AnswerFaults()
        assert _until(lambda: emu.bytes_written == written + 18)  # the late answer is in
        # ... unread, in the client's input buffer. The next request must not see it:
        moved = (truth[0], truth[1], truth[2])
        assert _near(tag.pos_get(), moved)
        assert tag.get_update_rate() == UpdateRate(0.1, 1.0)
        assert _near(tag.pos_get(), moved)
    assert not [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]


def test_late_answer_landing_in_the_next_exchange_is_refused_not_misread(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    # The flush cannot help with bytes that arrive after it. For the same command
    # nothing on the wire tells the two answers apart (the client would return the
    # older position); for a different command the decoder refuses the answer.
    emulated.answer_faults = AnswerFaults(delay_s=0.5, commands=frozenset({TlvType.CMD_POS_GET}))
    started = time.monotonic()
    with pytest.raises(DeviceTimeoutError):
        client.pos_get()
    assert time.monotonic() - started < 0.45  # so the late answer is still to come
    with pytest.raises(ProtocolError, match="unexpected TLV type 0x41"):
        client.get_update_rate()  # the late pos_get answer arrives during this one
    emulated.answer_faults = AnswerFaults()
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)
    assert _near(client.pos_get(), TRUE)


@pytest.mark.parametrize(("split", "gap_s"), [(1, 0.0), (3, 0.005)])
def test_corrupted_answers_are_refused_never_wrong(
    emulated: EmulatedUwbTag, client: UwbTag, split: int, gap_s: float
) -> None:
    emulated.answer_faults = AnswerFaults(corrupt_every=2, split=split, split_gap_s=gap_s)
    failures = 0
    for i in range(12):
        try:
            if i % 3 == 0:
                assert _near(client.pos_get(), TRUE)
            elif i % 3 == 1:
                report = client.loc_get()
                assert _near(report.position, TRUE) and _ranges_near(report, TRUE)
            else:
                assert client.get_update_rate() == UpdateRate(0.1, 1.0)
        except _FAILURES:
            failures += 1
    # Every corrupted answer was refused, and only those: the rest of a refused split
    # answer did not spoil the request after it.
    assert emulated.answers_corrupted == 6
    assert failures == 6
    emulated.answer_faults = AnswerFaults()
    assert _near(client.pos_get(), TRUE)


def test_split_answers_are_reassembled(emulated: EmulatedUwbTag, client: UwbTag) -> None:
    # A slow update rate keeps one measurement, so split and whole answers must agree.
    client.set_update_rate(2.0, 2.0)
    whole_pos, whole_loc = client.pos_get(), client.loc_get()
    for split, gap_s in ((3, 0.005), (18, 0.001)):
        emulated.answer_faults = AnswerFaults(split=split, split_gap_s=gap_s)
        started = time.monotonic()
        assert client.pos_get() == whole_pos
        assert time.monotonic() - started >= (split - 1) * gap_s
        assert client.loc_get() == whole_loc
        assert client.get_update_rate() == UpdateRate(2.0, 2.0)
    client.set_update_rate(0.1, 1.0)  # a status-only answer, split too
    emulated.answer_faults = AnswerFaults()
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)


def test_a_late_answer_after_a_timeout_is_not_taken_for_the_next_one(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    # The answer comes 50 ms after the client gave up, while the next request is
    # already being made: without the wait for a quiet line it is read as that answer.
    emulated.answer_faults = AnswerFaults(delay_s=client.timeout_s + 0.05)
    with pytest.raises(DeviceTimeoutError, match="dwm_upd_rate_get"):
        client.get_update_rate()
    emulated.answer_faults = AnswerFaults()
    assert _near(client.pos_get(), TRUE)
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)


def test_delayed_answers_work_within_the_timeout_and_time_out_beyond(
    emulated: EmulatedUwbTag, client: UwbTag
) -> None:
    emulated.answer_faults = AnswerFaults(delay_s=0.1)
    started = time.monotonic()
    assert _near(client.pos_get(), TRUE)
    assert 0.1 <= time.monotonic() - started < 0.3
    assert client.get_update_rate() == UpdateRate(0.1, 1.0)
    emulated.answer_faults = AnswerFaults(delay_s=0.4)
    written = emulated.bytes_written
    with pytest.raises(DeviceTimeoutError, match="dwm_upd_rate_get"):
        client.get_update_rate()
    emulated.answer_faults = AnswerFaults()
    assert _until(lambda: emulated.bytes_written == written + 9)
    assert _near(client.pos_get(), TRUE)
