"""Wire messages of the fleet: State and Ping, as msgpack maps.

The layout is the public contract of ``docs/reference.md`` ("Wire messages"),
decodable by any stock msgpack library::

    State       {"id": str, "seq": int, "t_ns": int, "pos": [x, y], "vel": [vx, vy]}
                metres and m/s; t_ns = the sender's clock, ns since the Unix epoch
    PingQuery   {"t1_ns": int}                          the asker's send time
    PingReply   {"t1_ns": int, "t2_ns": int, "t3_ns": int}
                t1 echoed; t2, t3 = the replier's receive and send times

A ping may carry ``"pad": bytes`` (``fleet ping --size``: a payload as large as the
fleet's real messages), which the reply echoes, so both directions carry it.

Keys not listed are ignored on decoding, because docs/reference.md allows new keys to
be added ("a listed key never changes meaning"); an old agent must keep reading a newer
sender's States. There is no version field, since docs/reference.md defines none.

Inside the process messages are frozen, slotted dataclasses (cheap to build in the
control loop); :func:`encode_state` and friends pack them with msgpack. Bytes from
the network are checked once, at the boundary, by :func:`decode_state` and friends
with pydantic (strict types, finite floats, ids matching ``[a-z0-9_-]{1,32}``,
integers in the int64 range, a bounded payload size), which return the same
dataclasses.

Errors::

    FleetError
     +-- WireError    a payload (or key expression) that breaks the wire contract;
                      ``reason`` is one :class:`Reason`, so drops can be counted

Timestamps are *not* checked against the receiver's clock: robots without NTP
disagree by seconds (the reason DESIGN.md says not to rely on Zenoh's clock), so a
"future" ``t_ns`` is legal; clock offsets are estimated from pings
(:func:`ping_delay_offset_ns`). Ordering per sender is :class:`SeqFilter`'s job.

Key expressions (docs/reference.md, "Key expressions"): :func:`state_key`,
:func:`ping_key`, :func:`survey_key`, :func:`diag_key`, :func:`alive_key`,
:func:`verdict_key`, :func:`all_states_key`, :func:`all_verdicts_key` and
:func:`robot_of_key`. The verdict's message is :mod:`fleet.net.verdict`.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Set
from dataclasses import dataclass
from typing import Annotated, Final, TypeVar

import msgpack
from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StringConstraints,
    ValidationError,
)

from fleet.errors import FleetError

__all__ = [
    "MAX_MESSAGE_BYTES",
    "PingQuery",
    "PingReply",
    "Reason",
    "SeqFilter",
    "SeqVerdict",
    "State",
    "WireError",
    "alive_key",
    "all_states_key",
    "all_verdicts_key",
    "decode_ping_query",
    "decode_ping_reply",
    "decode_state",
    "diag_key",
    "encode_ping_query",
    "encode_ping_reply",
    "encode_state",
    "ping_delay_offset_ns",
    "ping_key",
    "pose_key",
    "robot_of_key",
    "state_key",
    "state_of_sender",
    "survey_key",
    "verdict_key",
]

MAX_MESSAGE_BYTES: Final = 4096
"""Largest payload decoded. A State is about 70 bytes; the rest is room for the keys
later versions may add. Checked before unpacking, which also bounds every string, array
and nesting depth inside, so a hostile payload cannot make the decoder allocate."""

_INT64_MAX: Final = 2**63 - 1  # int64 ns reach the year 2262; seq never wraps in practice
_ID_PATTERN: Final = r"^[a-z0-9_-]{1,32}$"
_ID_RE: Final = re.compile(r"[a-z0-9_-]{1,32}")
_KEY_SUFFIXES: Final = ("state", "pose", "ping", "survey", "diag", "alive", "verdict")


class Reason(enum.StrEnum):
    """Why a payload was rejected: short, stable strings to count drops by."""

    TOO_LARGE = "too_large"  # more than the size limit, not unpacked at all
    MSGPACK = "msgpack"  # not one well-formed msgpack object
    NOT_MAP = "not_map"  # well-formed, but the top level is not a map
    MISSING_KEY = "missing_key"  # a required key is absent
    WRONG_TYPE = "wrong_type"  # a value of the wrong type or shape (e.g. pos of 3)
    NON_FINITE = "non_finite"  # NaN or +-inf where a number belongs
    OUT_OF_RANGE = "out_of_range"  # an integer below 0 or above int64
    BAD_ID = "bad_id"  # an id not matching [a-z0-9_-]{1,32}
    UNKNOWN_ROBOT = "unknown_robot"  # a valid id that is not in the fleet
    INCONSISTENT = "inconsistent"  # well-typed values that contradict each other


class WireError(FleetError):
    """A payload or key expression that breaks the wire contract.

    ``reason`` is a :class:`Reason` (a ``str``), ``key`` the offending map key or
    path (``"pos[1]"``; empty when the whole payload is at fault), and ``str()`` is
    one line: ``<message>: <reason>[ at <key>]: <detail>``.
    """

    def __init__(self, message: str, reason: Reason, key: str = "", detail: str = "") -> None:
        self.message = message
        self.reason = reason
        self.key = key
        self.detail = detail
        where = f" at {key}" if key else ""
        tail = f": {detail}" if detail else ""
        super().__init__(f"{message}: {reason}{where}{tail}")


# -- messages (plain data, no behaviour) ---------------------------------------------------


@dataclass(frozen=True, slots=True)
class State:
    """One robot's estimated state, as published on ``<prefix>/<id>/state``."""

    id: str
    seq: int  # per-sender counter; see SeqFilter for order and restarts
    t_ns: int  # sender's clock, ns since the Unix epoch
    pos: tuple[float, float]  # m
    vel: tuple[float, float]  # m/s
    # Optional on the wire (absent = True): the sender could drive, nothing of its own
    # holds it. Agents start moving together once every robot of the fleet is ready.
    ready: bool = True
    # Optional (absent = 0, none): when the sender starts, or started, to move, on its
    # own clock; the fleet agrees on the earliest so that everyone starts together.
    go_ns: int = 0


@dataclass(frozen=True, slots=True)
class PingQuery:
    """The payload of a get on ``<prefix>/<id>/ping``."""

    t1_ns: int  # asker's clock when sending
    pad: bytes = b""  # padding to a payload size; echoed in the reply


@dataclass(frozen=True, slots=True)
class PingReply:
    """The replier's answer: ``t1`` echoed, its own receive (t2) and send (t3) times."""

    t1_ns: int
    t2_ns: int
    t3_ns: int
    pad: bytes = b""


# -- encoding (hot path: no pydantic) ------------------------------------------------------


def encode_state(state: State) -> bytes:
    """Pack a State; a non-finite number raises :class:`WireError` (``non_finite``).

    Checked here because every receiver would drop such a message anyway, and the
    sender is the one that can report its diverged estimator.
    """
    x, y = state.pos
    vx, vy = state.vel
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)):
        raise WireError("state", Reason.NON_FINITE, "", f"pos={state.pos!r} vel={state.vel!r}")
    # float() so that an int coordinate still goes out as a msgpack float64
    packed: bytes = msgpack.packb(
        {
            "id": state.id,
            "seq": state.seq,
            "t_ns": state.t_ns,
            "pos": [float(x), float(y)],
            "vel": [float(vx), float(vy)],
            "ready": bool(state.ready),
            "go_ns": state.go_ns,
        }
    )
    return packed


def encode_ping_query(query: PingQuery) -> bytes:
    """Pack a ping query."""
    body: dict[str, object] = {"t1_ns": query.t1_ns}
    if query.pad:
        body["pad"] = query.pad
    packed: bytes = msgpack.packb(body)
    return packed


def encode_ping_reply(reply: PingReply) -> bytes:
    """Pack a ping reply."""
    body: dict[str, object] = {"t1_ns": reply.t1_ns, "t2_ns": reply.t2_ns, "t3_ns": reply.t3_ns}
    if reply.pad:
        body["pad"] = reply.pad
    packed: bytes = msgpack.packb(body)
    return packed


# -- decoding (boundary: pydantic) --------------------------------------------------------

_Id = Annotated[str, Strict(), StringConstraints(max_length=32, pattern=_ID_PATTERN)]
# Strict: bools and strings are not numbers. Ints are accepted for floats, because
# some stock encoders (JavaScript's, for one) write 1.0 as the integer 1.
_Real = Annotated[float, Strict(), AllowInfNan(False)]
_Count = Annotated[int, Strict(), Field(ge=0, le=_INT64_MAX)]
_Vec2 = tuple[_Real, _Real]

_WIRE_CONFIG = ConfigDict(extra="ignore", frozen=True)


class _StateWire(BaseModel):
    model_config = _WIRE_CONFIG
    id: _Id
    seq: _Count
    t_ns: _Count
    pos: _Vec2
    vel: _Vec2
    ready: Annotated[bool, Strict()] = True
    go_ns: _Count = 0


class _PingQueryWire(BaseModel):
    model_config = _WIRE_CONFIG
    t1_ns: _Count
    pad: Annotated[bytes, Strict()] = b""


class _PingReplyWire(BaseModel):
    model_config = _WIRE_CONFIG
    t1_ns: _Count
    t2_ns: _Count
    t3_ns: _Count
    pad: Annotated[bytes, Strict()] = b""


_REASONS: Final = {
    "missing": Reason.MISSING_KEY,
    "finite_number": Reason.NON_FINITE,
    "greater_than_equal": Reason.OUT_OF_RANGE,
    "less_than_equal": Reason.OUT_OF_RANGE,
    "string_pattern_mismatch": Reason.BAD_ID,
    "string_too_long": Reason.BAD_ID,
}

_W = TypeVar("_W", bound=BaseModel)


def _decode(data: bytes | bytearray | memoryview, model: type[_W], message: str) -> _W:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(message, Reason.TOO_LARGE, "", f"{len(data)} > {MAX_MESSAGE_BYTES} bytes")
    try:
        # use_list=False: arrays as tuples (hashable, immutable); strict_map_key
        # (the default) refuses non-string keys; raw=False demands valid UTF-8.
        # unpackb is pure, so anything it raises (ExtraData, StackError, Unicode-,
        # Value-, TypeError...) means the bytes are bad, never a bug of ours.
        obj = msgpack.unpackb(data, raw=False, use_list=False)
    except Exception as exc:
        raise WireError(message, Reason.MSGPACK, "", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise WireError(message, Reason.NOT_MAP, "", f"top level is {type(obj).__name__}")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        err = exc.errors(include_url=False, include_input=False)[0]
        loc = err["loc"]
        reason = _REASONS.get(err["type"], Reason.WRONG_TYPE)
        if reason is Reason.MISSING_KEY and len(loc) > 1:
            reason = Reason.WRONG_TYPE  # a short array (pos of 1), not an absent key
        raise WireError(message, reason, _path(loc), err["type"]) from None


def _path(loc: tuple[int | str, ...]) -> str:
    return "".join(
        f"[{p}]" if isinstance(p, int) else (f".{p}" if i else p) for i, p in enumerate(loc)
    )


def _count_ok(value: object) -> bool:
    return type(value) is int and 0 <= value <= _INT64_MAX


def _real(value: object) -> float | None:
    """A finite float from a float or an int (not a bool), else None."""
    if type(value) is float:
        return value if math.isfinite(value) else None
    if type(value) is int:
        return float(value)
    return None


def _state_fast(obj: dict[str, object], sender: str | None = None) -> State | None:
    """The State of a map that plainly passes :class:`_StateWire` (exact types, in range,
    finite), built without pydantic; None for anything else, which pydantic then judges
    and names. It accepts a subset of what the model accepts, with the same values.
    ``sender``: a valid id the State's must equal (it then needs no other check).

    Why: a receiver decodes every in-neighbour's State and every pose on a Zenoh thread
    that has just woken up, where the decode measured 36 us (p50) against 4 us in a warm
    loop; pydantic-core's validation is most of the code that runs."""
    rid = obj.get("id")
    pos = obj.get("pos")
    vel = obj.get("vel")
    seq = obj.get("seq")
    t_ns = obj.get("t_ns")
    ready = obj.get("ready", True)
    go_ns = obj.get("go_ns", 0)
    if not (
        (
            rid == sender
            if sender is not None
            else type(rid) is str and _ID_RE.fullmatch(rid) is not None
        )
        and _count_ok(seq)
        and _count_ok(t_ns)
        and _count_ok(go_ns)
        and type(ready) is bool
        and type(pos) is tuple
        and len(pos) == 2
        and type(vel) is tuple
        and len(vel) == 2
    ):
        return None
    x, y, vx, vy = _real(pos[0]), _real(pos[1]), _real(vel[0]), _real(vel[1])
    if x is None or y is None or vx is None or vy is None:
        return None
    assert isinstance(rid, str)
    assert isinstance(seq, int) and isinstance(t_ns, int) and isinstance(go_ns, int)
    return State(rid, seq, t_ns, (x, y), (vx, vy), ready=ready, go_ns=go_ns)


def state_of_sender(data: bytes | bytearray | memoryview, sender: str) -> State | None:
    """The State in ``data`` if it is a plainly valid one of robot ``sender`` (a valid id
    the caller has checked), else None: then :func:`decode_state` says what is wrong.

    Why: on a subscription to one sender's key the sender is known, so the checks that
    find it (the key's parsing, the id's pattern, the fleet's ids) need not run on the
    Zenoh thread that has just woken up, where each line of Python is slow (the key check
    and the decode measured 26 and 34 us p50 there, 90 us the whole callback)."""
    obj = _plain_map(data)
    return None if obj is None else _state_fast(obj, sender)


def _plain_map(data: bytes | bytearray | memoryview) -> dict[str, object] | None:
    """``data`` unpacked, if it is a msgpack map of at most :data:`MAX_MESSAGE_BYTES`;
    None for anything else (which :func:`_decode` then names)."""
    if len(data) > MAX_MESSAGE_BYTES:
        return None
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=False)
    except Exception:
        return None
    return obj if type(obj) is dict else None


def decode_state(data: bytes | bytearray | memoryview, known_ids: Set[str] | None = None) -> State:
    """Check and unpack a State; any problem raises one :class:`WireError`.

    ``known_ids``: the fleet's robot ids; a State from any other id raises
    ``unknown_robot``. ``None`` accepts every well-formed id (for recorders).
    """
    obj = _plain_map(data)
    fast = None if obj is None else _state_fast(obj)
    if fast is not None:
        if known_ids is not None and fast.id not in known_ids:
            raise WireError("state", Reason.UNKNOWN_ROBOT, "id", repr(fast.id))
        return fast
    m = _decode(data, _StateWire, "state")
    if known_ids is not None and m.id not in known_ids:
        raise WireError("state", Reason.UNKNOWN_ROBOT, "id", repr(m.id))
    return State(
        id=m.id,
        seq=m.seq,
        t_ns=m.t_ns,
        pos=(float(m.pos[0]), float(m.pos[1])),
        vel=(float(m.vel[0]), float(m.vel[1])),
        ready=m.ready,
        go_ns=m.go_ns,
    )


def decode_ping_query(data: bytes | bytearray | memoryview) -> PingQuery:
    """Check and unpack a ping query."""
    m = _decode(data, _PingQueryWire, "ping query")
    return PingQuery(t1_ns=m.t1_ns, pad=m.pad)


def decode_ping_reply(data: bytes | bytearray | memoryview) -> PingReply:
    """Check and unpack a ping reply; ``t3 < t2`` (sent before received) is
    ``inconsistent``, since it would give a negative processing time."""
    m = _decode(data, _PingReplyWire, "ping reply")
    if m.t3_ns < m.t2_ns:
        raise WireError("ping reply", Reason.INCONSISTENT, "t3_ns", "t3_ns < t2_ns")
    return PingReply(t1_ns=m.t1_ns, t2_ns=m.t2_ns, t3_ns=m.t3_ns, pad=m.pad)


def ping_delay_offset_ns(reply: PingReply, t4_ns: int) -> tuple[float, float]:
    """One-way delay and clock offset (replier minus asker), in ns, as NTP computes
    them: delay = ((t4-t1)-(t3-t2))/2, offset = ((t2-t1)+(t3-t4))/2.

    ``t4_ns`` is the asker's clock on receiving the reply; the caller checks that
    ``reply.t1_ns`` is the query it sent.
    """
    t1, t2, t3 = reply.t1_ns, reply.t2_ns, reply.t3_ns
    return ((t4_ns - t1) - (t3 - t2)) / 2, ((t2 - t1) + (t3 - t4_ns)) / 2


# -- ordering per sender ------------------------------------------------------------------


class SeqVerdict(enum.StrEnum):
    """What :meth:`SeqFilter.check` made of a message."""

    FIRST = "first"  # first message seen from this sender
    NEWER = "newer"  # seq above the last accepted one (gaps are losses, fine)
    RESTART = "restart"  # seq went down but t_ns went up: the sender restarted
    RESYNC = "resync"  # accepted after too many drops in a row (see SeqFilter)
    DUPLICATE = "duplicate"  # same seq as the last accepted one
    OLD = "old"  # seq below the last accepted one, not a restart

    @property
    def accepted(self) -> bool:
        return self not in (SeqVerdict.DUPLICATE, SeqVerdict.OLD)


class SeqFilter:
    """Drops old and duplicate messages per sender, and follows sender restarts.

    The rule, for a message ``(seq, t_ns)`` from a sender whose last accepted
    message was ``(last_seq, last_t)`` and whose current run (epoch) began with an
    accepted message stamped ``epoch_t``:

    - ``t_ns < epoch_t``: dropped (``old``): a straggler from before a restart,
      whatever its seq.
    - ``seq > last_seq``: accepted (``newer``); missing seqs were lost, not late.
    - ``seq == last_seq``: dropped (``duplicate``).
    - ``seq < last_seq`` and ``t_ns > last_t``: accepted (``restart``), and a new
      epoch begins. A late message was sent *before* the last one, so its ``t_ns``
      is older on the sender's own clock; a lower seq with a newer stamp is a
      counter that began again. No "far below" margin is needed, since the stamp
      decides, and a restart after a short run loses nothing. Only the sender's
      clock is compared, never the receiver's, so unsynchronised clocks do not
      matter.
    - otherwise: dropped (``old``).

    A sender whose clock steps back (NTP correcting it, before or after a
    restart) would be dropped until its seq and stamp pass the old ones, possibly
    for hours. So after ``resync_after`` drops in a row from one sender, the next
    message is accepted (``resync``) and begins a new epoch. At 50 Hz the default
    is one second. Seqs are int64 on the wire and never wrap in practice.

    Not thread-safe: use one per consumer (the control loop), or lock around it.
    """

    def __init__(self, resync_after: int = 50) -> None:
        if resync_after < 1:
            raise ValueError(f"resync_after must be >= 1, got {resync_after}")
        self.resync_after = resync_after
        self._last: dict[str, tuple[int, int]] = {}
        self._drops: dict[str, int] = {}
        self._epoch_t: dict[str, int] = {}

    def check(self, sender: str, seq: int, t_ns: int) -> SeqVerdict:
        """Judge one message and, if it is accepted, remember it."""
        last = self._last.get(sender)
        new_epoch = True
        if last is None:
            verdict = SeqVerdict.FIRST
        else:
            last_seq, last_t = last
            epoch_t = self._epoch_t[sender]
            if t_ns >= epoch_t and seq > last_seq:
                verdict, new_epoch = SeqVerdict.NEWER, False
            elif t_ns >= epoch_t and seq < last_seq and t_ns > last_t:
                verdict = SeqVerdict.RESTART
            elif self._drops[sender] >= self.resync_after:
                verdict = SeqVerdict.RESYNC
            else:
                self._drops[sender] += 1
                return SeqVerdict.DUPLICATE if seq == last_seq else SeqVerdict.OLD
        self._last[sender] = (seq, t_ns)
        self._drops[sender] = 0
        if new_epoch:
            self._epoch_t[sender] = t_ns
        return verdict

    def check_state(self, state: State) -> SeqVerdict:
        """:meth:`check` for a decoded State."""
        return self.check(state.id, state.seq, state.t_ns)

    def last(self, sender: str) -> tuple[int, int] | None:
        """``(seq, t_ns)`` of the last accepted message from ``sender``, if any."""
        return self._last.get(sender)

    def forget(self, sender: str) -> None:
        """Drop what is known of ``sender`` (e.g. when its liveliness token goes)."""
        self._last.pop(sender, None)
        self._drops.pop(sender, None)
        self._epoch_t.pop(sender, None)

    def reset(self) -> None:
        """Forget every sender."""
        self._last.clear()
        self._drops.clear()
        self._epoch_t.clear()


# -- key expressions ----------------------------------------------------------------------


def _robot_key(prefix: str, robot_id: str, suffix: str) -> str:
    if not _ID_RE.fullmatch(robot_id):
        raise WireError("key", Reason.BAD_ID, "", repr(robot_id))
    return f"{prefix}/{robot_id}/{suffix}"


def state_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/state``: where a robot publishes its States."""
    return _robot_key(prefix, robot_id, "state")


def pose_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/pose``: a robot's States again, at about 10 Hz, for everyone."""
    return _robot_key(prefix, robot_id, "pose")


def ping_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/ping``: the robot's ping queryable."""
    return _robot_key(prefix, robot_id, "ping")


def survey_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/survey``: the robot's link-survey queryable."""
    return _robot_key(prefix, robot_id, "survey")


def diag_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/diag``: the robot's diagnostics."""
    return _robot_key(prefix, robot_id, "diag")


def alive_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/alive``: the robot's liveliness token."""
    return _robot_key(prefix, robot_id, "alive")


def verdict_key(prefix: str, robot_id: str) -> str:
    """``<prefix>/<id>/verdict``: the fleet's delay-margin verdict, sent by the agent the
    fleet elected to compute it (:mod:`fleet.net.verdict`)."""
    return _robot_key(prefix, robot_id, "verdict")


def all_verdicts_key(prefix: str) -> str:
    """``<prefix>/*/verdict``: every agent reads the verdict of whichever robot sends it."""
    return f"{prefix}/*/verdict"


def all_states_key(prefix: str) -> str:
    """``<prefix>/*/state``: subscribes to every robot's States."""
    return f"{prefix}/*/state"


def robot_of_key(prefix: str, key: str) -> tuple[str, str] | None:
    """``(robot_id, suffix)`` of a per-robot key under ``prefix``, else ``None``.

    Lets a subscriber check that a State's ``id`` matches the key it came on.
    """
    head = prefix + "/"
    if not key.startswith(head):
        return None
    parts = key[len(head) :].split("/")
    if len(parts) != 2 or parts[1] not in _KEY_SUFFIXES or not _ID_RE.fullmatch(parts[0]):
        return None
    return parts[0], parts[1]
