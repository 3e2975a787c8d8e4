"""Wire messages: round trips, every hostile payload, seq filtering, key expressions."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.errors import FleetError
from fleet.net.messages import (
    MAX_MESSAGE_BYTES,
    PingQuery,
    PingReply,
    Reason,
    SeqFilter,
    SeqVerdict,
    State,
    WireError,
    alive_key,
    all_states_key,
    decode_ping_query,
    decode_ping_reply,
    decode_state,
    diag_key,
    encode_ping_query,
    encode_ping_reply,
    encode_state,
    ping_delay_offset_ns,
    ping_key,
    robot_of_key,
    state_key,
    state_of_sender,
    survey_key,
)

INT64_MAX = 2**63 - 1
KNOWN = frozenset({"r1", "r2"})

ids = st.from_regex(r"[a-z0-9_-]{1,32}", fullmatch=True)
counts = st.integers(0, INT64_MAX)
reals = st.floats(allow_nan=False, allow_infinity=False)
vec2 = st.tuples(reals, reals)
states = st.builds(
    State, id=ids, seq=counts, t_ns=counts, pos=vec2, vel=vec2, ready=st.booleans(), go_ns=counts
)


def good() -> dict[str, Any]:
    return {
        "id": "r1",
        "seq": 7,
        "t_ns": 1_700_000_000_000_000_000,
        "pos": [1.0, 2.0],
        "vel": [0.5, -0.25],
    }


def reason_of(payload: bytes, known: frozenset[str] | None = KNOWN) -> Reason:
    with pytest.raises(WireError) as info:
        decode_state(payload, known)
    return info.value.reason


def pack(obj: Any) -> bytes:
    data: bytes = msgpack.packb(obj)
    return data


# -- round trips and layout ---------------------------------------------------------------


@given(states)
def test_state_round_trip(state: State) -> None:
    assert decode_state(encode_state(state)) == state


@given(counts, counts, counts)
def test_ping_round_trip(t1: int, t2: int, t3: int) -> None:
    assert decode_ping_query(encode_ping_query(PingQuery(t1))) == PingQuery(t1)
    t2, t3 = min(t2, t3), max(t2, t3)
    reply = PingReply(t1, t2, t3)
    assert decode_ping_reply(encode_ping_reply(reply)) == reply


def test_layout_is_the_design_one() -> None:
    state = State("r1", 7, 123, (1.0, 2.0), (0.5, -0.25))
    raw = msgpack.unpackb(encode_state(state))
    design = {"id": "r1", "seq": 7, "t_ns": 123, "pos": [1.0, 2.0], "vel": [0.5, -0.25]}
    # DESIGN.md's keys keep their meaning; "ready" is an added key, optional on decode.
    assert raw == {**design, "ready": True, "go_ns": 0}
    assert decode_state(msgpack.packb(design)) == state
    held = State("r1", 7, 123, (1.0, 2.0), (0.5, -0.25), ready=False)
    assert msgpack.unpackb(encode_state(held))["ready"] is False
    assert decode_state(encode_state(held)) == held
    assert msgpack.unpackb(encode_ping_query(PingQuery(5))) == {"t1_ns": 5}
    assert msgpack.unpackb(encode_ping_reply(PingReply(5, 6, 7))) == {
        "t1_ns": 5,
        "t2_ns": 6,
        "t3_ns": 7,
    }


def test_int_coordinates_go_out_as_floats_and_are_accepted_in() -> None:
    # another stock encoder may write 1.0 as 1; we write float64 whatever we are given
    payload = encode_state(State("r1", 0, 0, (1, 2), (0, 0)))
    assert all(isinstance(v, float) for v in msgpack.unpackb(payload)["pos"])
    msg = {**good(), "pos": [1, 2]}
    decoded = decode_state(pack(msg), KNOWN)
    assert decoded.pos == (1.0, 2.0) and isinstance(decoded.pos[0], float)


def test_extra_keys_are_ignored() -> None:
    # DESIGN.md: "More keys may be added; these never change meaning."
    msg = {**good(), "cov": [[1.0, 0.0], [0.0, 1.0]], "v": 2}
    assert decode_state(pack(msg), KNOWN) == decode_state(pack(good()), KNOWN)


def test_future_timestamps_are_legal() -> None:
    # robots without NTP: a sender's clock may be far ahead of ours
    msg = {**good(), "t_ns": INT64_MAX}
    assert decode_state(pack(msg), KNOWN).t_ns == INT64_MAX


def test_unknown_robot_only_when_a_set_is_given() -> None:
    msg = pack({**good(), "id": "r9"})
    assert reason_of(msg) is Reason.UNKNOWN_ROBOT
    assert decode_state(msg, None).id == "r9"


# -- hostile payloads ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        b"\x85\xa2id",
        pack(good()) + b"\x00",
        b"\x81\xa1\xff\x00",
        b"\x81\x01\x02",
        b"\x81\x91\x01\x02",
    ],
    ids=["empty", "reserved-byte", "truncated", "trailing", "bad-utf8", "int-key", "array-key"],
)
def test_malformed_msgpack(payload: bytes) -> None:
    assert reason_of(payload) is Reason.MSGPACK


@pytest.mark.parametrize("obj", [[1, 2], 3, "state", None, True, b"\x81"])
def test_top_level_not_a_map(obj: Any) -> None:
    assert reason_of(pack(obj)) is Reason.NOT_MAP


@pytest.mark.parametrize("key", ["id", "seq", "t_ns", "pos", "vel"])
def test_missing_key(key: str) -> None:
    msg = good()
    del msg[key]
    with pytest.raises(WireError) as info:
        decode_state(pack(msg), KNOWN)
    assert info.value.reason is Reason.MISSING_KEY and info.value.key == key


def test_bytes_key_is_not_a_str_key() -> None:
    msg: dict[Any, Any] = good()
    msg[b"id"] = msg.pop("id").encode()
    assert reason_of(msgpack.packb(msg, use_bin_type=True)) is Reason.MISSING_KEY


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("id", 1),
        ("id", b"r1"),
        ("id", None),
        ("seq", 1.0),
        ("seq", True),
        ("seq", "7"),
        ("t_ns", 1.5),
        ("t_ns", None),
        ("pos", [1.0]),
        ("pos", [1.0, 2.0, 3.0]),
        ("pos", 1.0),
        ("pos", {"x": 1.0}),
        ("pos", [True, 1.0]),
        ("pos", ["1", 1.0]),
        ("vel", [None, 0.0]),
        ("vel", []),
        ("pos", msgpack.ExtType(5, b"x")),
    ],
)
def test_wrong_type(key: str, value: Any) -> None:
    assert reason_of(pack({**good(), key: value})) is Reason.WRONG_TYPE


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("key", "index"), [("pos", 0), ("pos", 1), ("vel", 0), ("vel", 1)])
def test_non_finite(key: str, index: int, bad: float) -> None:
    vec = [0.0, 0.0]
    vec[index] = bad
    with pytest.raises(WireError) as info:
        decode_state(pack({**good(), key: vec}), KNOWN)
    assert info.value.reason is Reason.NON_FINITE and info.value.key == f"{key}[{index}]"


def test_encoding_non_finite_is_refused() -> None:
    with pytest.raises(WireError) as info:
        encode_state(State("r1", 0, 0, (math.nan, 0.0), (0.0, 0.0)))
    assert info.value.reason is Reason.NON_FINITE


@pytest.mark.parametrize(
    ("key", "value"), [("seq", -1), ("t_ns", -1), ("seq", 2**63), ("t_ns", 2**64 - 1)]
)
def test_out_of_range(key: str, value: int) -> None:
    assert reason_of(pack({**good(), key: value})) is Reason.OUT_OF_RANGE


@pytest.mark.parametrize("bad", ["", "R1", "r 1", "r1\n", "r/1", "r*", "a" * 33, "é"])
def test_bad_id(bad: str) -> None:
    assert reason_of(pack({**good(), "id": bad}), None) is Reason.BAD_ID


def test_huge_payloads() -> None:
    big = pack({**good(), "pad": "x" * MAX_MESSAGE_BYTES})
    assert reason_of(big) is Reason.TOO_LARGE
    assert reason_of(b"\x00" * (MAX_MESSAGE_BYTES + 1)) is Reason.TOO_LARGE
    # a map header claiming 2**32-1 entries in a few bytes must not allocate them
    assert reason_of(b"\xdf\xff\xff\xff\xff") is Reason.MSGPACK
    # nesting as deep as the size limit allows stays a plain msgpack error
    assert reason_of(b"\x91" * (MAX_MESSAGE_BYTES - 1) + b"\x00") in (
        Reason.MSGPACK,
        Reason.NOT_MAP,
    )


def test_ping_hostile() -> None:
    with pytest.raises(WireError) as info:
        decode_ping_query(pack({"t1": 1}))
    assert info.value.reason is Reason.MISSING_KEY
    with pytest.raises(WireError) as info:
        decode_ping_reply(pack({"t1_ns": 1, "t2_ns": 5, "t3_ns": 4}))
    assert info.value.reason is Reason.INCONSISTENT
    with pytest.raises(WireError) as info:
        decode_ping_reply(pack({"t1_ns": 1, "t2_ns": 2.0, "t3_ns": 4}))
    assert info.value.reason is Reason.WRONG_TYPE


def test_wire_error_is_a_fleet_error_with_one_line() -> None:
    with pytest.raises(FleetError) as info:
        decode_state(pack({**good(), "pos": [0.0, math.nan]}), KNOWN)
    assert str(info.value) == "state: non_finite at pos[1]: finite_number"


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_wire_error(data: bytes) -> None:
    for decode in (lambda d: decode_state(d, KNOWN), decode_ping_query, decode_ping_reply):
        with contextlib.suppress(WireError):
            decode(data)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=40)
    | st.binary(max_size=10),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(["id", "seq", "t_ns", "pos", "vel", "x"]), inner, max_size=6
        )
    ),
    max_leaves=12,
)


@settings(max_examples=300)
@given(msgpack_values)
def test_random_msgpack_raise_only_wire_error(obj: Any) -> None:
    with contextlib.suppress(WireError):
        decode_state(pack(obj), KNOWN)


# -- seq filter ---------------------------------------------------------------------------


def test_seq_filter_in_order_with_gaps() -> None:
    f = SeqFilter()
    assert f.check("r1", 5, 100) is SeqVerdict.FIRST
    assert f.check("r1", 6, 110) is SeqVerdict.NEWER
    assert f.check("r1", 9, 140) is SeqVerdict.NEWER  # 7, 8 lost
    assert f.last("r1") == (9, 140)


def test_seq_filter_drops_old_and_duplicate() -> None:
    f = SeqFilter()
    f.check("r1", 5, 100)
    assert f.check("r1", 5, 100) is SeqVerdict.DUPLICATE
    assert f.check("r1", 4, 90) is SeqVerdict.OLD  # late: sent before seq 5
    assert not SeqVerdict.OLD.accepted and not SeqVerdict.DUPLICATE.accepted
    assert f.last("r1") == (5, 100)


def test_seq_filter_senders_are_independent() -> None:
    f = SeqFilter()
    f.check("r1", 100, 100)
    assert f.check("r2", 1, 1) is SeqVerdict.FIRST
    assert f.check_state(State("r2", 2, 2, (0.0, 0.0), (0.0, 0.0))) is SeqVerdict.NEWER


def test_seq_filter_restart() -> None:
    f = SeqFilter()
    f.check("r1", 1000, 5_000)
    assert f.check("r1", 0, 6_000) is SeqVerdict.RESTART  # counter reset, clock went on
    assert f.check("r1", 1, 6_020) is SeqVerdict.NEWER
    assert f.check("r1", 999, 4_990) is SeqVerdict.OLD  # a straggler from before
    assert f.check("r1", 1001, 5_010) is SeqVerdict.OLD  # even with a higher seq
    assert f.check("r1", 2, 6_040) is SeqVerdict.NEWER


def test_seq_filter_resync_after_clock_stepped_back() -> None:
    f = SeqFilter(resync_after=3)
    f.check("r1", 1000, 5_000)
    verdicts = [f.check("r1", s, 1_000 + s) for s in range(5)]
    assert verdicts == [SeqVerdict.OLD] * 3 + [SeqVerdict.RESYNC, SeqVerdict.NEWER]


def test_seq_filter_forget_and_reset() -> None:
    f = SeqFilter()
    f.check("r1", 10, 10)
    f.forget("r1")
    assert f.check("r1", 1, 1) is SeqVerdict.FIRST
    f.reset()
    assert f.last("r1") is None
    with pytest.raises(ValueError):
        SeqFilter(resync_after=0)


@given(st.lists(st.tuples(st.integers(0, 50), st.integers(0, 50)), max_size=60))
def test_seq_filter_never_accepts_duplicate_of_last(msgs: list[tuple[int, int]]) -> None:
    f = SeqFilter(resync_after=10**6)
    for seq, t in msgs:
        before = f.last("r1")
        verdict = f.check("r1", seq, t)
        if before is not None and verdict.accepted:
            # accepted only if the seq went up, or the sender's clock did (restart)
            assert seq > before[0] or t > before[1]


# -- ping maths and keys ------------------------------------------------------------------


def test_ping_delay_and_offset() -> None:
    # replier's clock 1000 ns ahead, 50 ns each way, 10 ns processing
    reply = PingReply(t1_ns=0, t2_ns=1050, t3_ns=1060)
    assert ping_delay_offset_ns(reply, t4_ns=110) == (50.0, 1000.0)


def test_keys() -> None:
    p = "fleet/lab"
    assert state_key(p, "r1") == "fleet/lab/r1/state"
    assert ping_key(p, "r1") == "fleet/lab/r1/ping"
    assert survey_key(p, "r1") == "fleet/lab/r1/survey"
    assert diag_key(p, "r1") == "fleet/lab/r1/diag"
    assert alive_key(p, "r1") == "fleet/lab/r1/alive"
    assert all_states_key(p) == "fleet/lab/*/state"
    assert robot_of_key(p, "fleet/lab/r1/state") == ("r1", "state")
    for bad in [
        "fleet/lab/r1",
        "fleet/lab/R1/state",
        "fleet/other/r1/state",
        "fleet/lab/r1/state/x",
        "fleet/lab/r1/cmd",
    ]:
        assert robot_of_key(p, bad) is None
    with pytest.raises(WireError) as info:
        state_key(p, "R1")
    assert info.value.reason is Reason.BAD_ID


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["id", "seq", "t_ns", "pos", "vel", "ready", "go_ns", "x"]),
        st.one_of(
            st.integers(min_value=-(2**63), max_value=2**64 - 1),
            st.floats(allow_nan=True, allow_infinity=True),
            st.booleans(),
            st.text(alphabet="ab1_-Z\n", max_size=34),
            st.lists(
                st.one_of(st.floats(), st.integers(-5, 5), st.booleans(), st.text(max_size=2)),
                max_size=3,
            ),
        ),
    )
)
def test_fast_state_decode_agrees_with_the_model(obj: dict[str, Any]) -> None:
    """decode_state's pydantic-free path accepts nothing the model rejects, and gives
    the same State for what both accept."""
    from fleet.net.messages import _decode, _StateWire

    data = msgpack.packb(obj)
    try:
        m = _decode(data, _StateWire, "state")
    except WireError:
        m = None
    try:
        got: State | None = decode_state(data)
    except WireError:
        got = None
    if m is None:
        assert got is None
    else:
        assert got == State(
            m.id, m.seq, m.t_ns, (float(m.pos[0]), float(m.pos[1])),
            (float(m.vel[0]), float(m.vel[1])), ready=m.ready, go_ns=m.go_ns,
        )


_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**63), 2**63), st.booleans()
)


_near_valid_state = st.fixed_dictionaries(
    {
        "id": st.sampled_from(["r1", "a_-9", "R1", "r1\n", "x" * 32, "x" * 33, ""]),
        "seq": st.one_of(st.integers(-1, 2**63), st.booleans()),
        "t_ns": st.integers(-1, 2**63),
        "pos": st.lists(_num, min_size=1, max_size=3),
        "vel": st.lists(_num, min_size=2, max_size=2),
    },
    optional={"ready": st.one_of(st.booleans(), st.integers(0, 1)), "go_ns": _num},
)


@settings(max_examples=300, deadline=None)
@given(_near_valid_state)
def test_fast_state_decode_agrees_on_near_valid_states(obj: dict[str, Any]) -> None:
    test_fast_state_decode_agrees_with_the_model.hypothesis.inner_test(obj)  # type: ignore[attr-defined]


@settings(max_examples=300, deadline=None)
@given(_near_valid_state)
def test_the_sender_bound_decode_gives_only_what_decode_state_gives(obj: dict[str, Any]) -> None:
    """state_of_sender (the Bus's path for a sender's own key) accepts nothing that
    decode_state rejects or gives another robot's id for; what it refuses, the Bus hands
    to decode_state, which names the problem."""
    data = msgpack.packb(obj)
    got = state_of_sender(data, "r1")
    if got is not None:
        assert got == decode_state(data, {"r1"})
        assert got.id == "r1"


def test_the_sender_bound_decode_takes_a_plain_state_and_nothing_else() -> None:
    state = State("r1", 7, 123, (1.0, 2.0), (0.1, -0.2), ready=False, go_ns=5)
    data = encode_state(state)
    assert state_of_sender(data, "r1") == state
    assert state_of_sender(data, "r2") is None  # another robot's State on r2's key
    assert state_of_sender(b"\xc1", "r1") is None  # not msgpack
    assert state_of_sender(msgpack.packb([1, 2]), "r1") is None
    nan_pos = msgpack.packb({**msgpack.unpackb(data), "pos": [math.nan, 0.0]})
    assert state_of_sender(nan_pos, "r1") is None
    assert state_of_sender(b"\x90" * (MAX_MESSAGE_BYTES + 1), "r1") is None
