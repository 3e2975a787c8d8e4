"""The fleet's delay-margin verdict on the wire: ``<prefix>/<id>/verdict``.

One agent of the fleet, the elected one (:mod:`fleet.runtime.arming`), judges the whole
fleet's delays on the loop as built and sends the result once a second, and at once
when it changes; every agent with ``[safety] arming`` other than ``"off"`` reads it. A
msgpack map (docs/reference.md, "Verdict")::

    {"id": "r1", "seq": n, "t_ns": ..., "basis": "measured", "stable": true,
     "delay_scale_margin": 1.27, "rightmost_real": -0.41, "computed_by": "r1",
     "age_s": 3.2, "verdicts": 4, "delays": [["r1", "r2", 88.0], ...],
     "missing": [["r3", "r4"], ...]}

``id`` is the sender (the key's robot), ``computed_by`` the agent whose worker computed
the verdict (another robot's for a while after a takeover, when the new elected agent
sends on the verdict it heard last until its own is due), ``age_s`` how long before
sending it was computed (a duration on the computer's own clock, so no clock offset is
needed to read it). ``basis`` says what was judged: ``"configured"`` (the fleet file's
delays, at start-up before every link is measured) or ``"measured"`` (each link's age
at use from the agents' diag, less half a period: the transport delay
:func:`fleet.analysis.margin.transport_delays` makes of it). ``delays`` are the
transport delays judged, per link, in ms; ``stable`` is null while a link is unmeasured
(``missing``) or before the first verdict. ``verdicts`` counts the verdicts the sender
computed.

A verdict is larger than a State (a row per link), so it has its own size limit,
:data:`MAX_VERDICT_BYTES`: room for about 10,000 links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Final, Literal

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

from fleet.net.messages import Reason, WireError

__all__ = [
    "MAX_VERDICT_BYTES",
    "Basis",
    "FleetVerdict",
    "decode_verdict",
    "encode_verdict",
]

MAX_VERDICT_BYTES: Final = 262_144

Basis = Literal["configured", "measured"]


@dataclass(frozen=True, slots=True)
class FleetVerdict:
    """One verdict message (module doc); ``delays`` in seconds inside the process."""

    id: str
    seq: int
    t_ns: int
    basis: Basis
    stable: bool | None
    delay_scale_margin: float | None
    rightmost_real: float | None
    computed_by: str
    age_s: float
    verdicts: int
    delays: tuple[tuple[str, str, float], ...]  # (from, to, transport delay s)
    missing: tuple[tuple[str, str], ...]


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def encode_verdict(v: FleetVerdict) -> bytes:
    """Pack a verdict (a non-finite margin or root goes out as null)."""
    packed: bytes = msgpack.packb(
        {
            "id": v.id,
            "seq": v.seq,
            "t_ns": v.t_ns,
            "basis": v.basis,
            "stable": v.stable,
            "delay_scale_margin": _finite_or_none(v.delay_scale_margin),
            "rightmost_real": _finite_or_none(v.rightmost_real),
            "computed_by": v.computed_by,
            "age_s": round(max(0.0, float(v.age_s)), 3),
            "verdicts": v.verdicts,
            "delays": [[a, b, round(float(d) * 1e3, 3)] for a, b, d in v.delays],
            "missing": [[a, b] for a, b in v.missing],
        }
    )
    return packed


_Id = Annotated[str, Strict(), StringConstraints(max_length=32, pattern=r"^[a-z0-9_-]{1,32}$")]
_Real = Annotated[float, Strict(), AllowInfNan(False)]
_Count = Annotated[int, Strict(), Field(ge=0, le=2**63 - 1)]
_Ms = Annotated[float, Strict(), AllowInfNan(False), Field(ge=0.0, le=3.6e6)]


class _VerdictWire(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    id: _Id
    seq: _Count
    t_ns: _Count
    basis: Literal["configured", "measured"]
    stable: Annotated[bool, Strict()] | None
    delay_scale_margin: Annotated[_Real, Field(ge=0.0)] | None = None
    rightmost_real: _Real | None = None
    computed_by: _Id
    age_s: Annotated[_Real, Field(ge=0.0)] = 0.0
    verdicts: _Count = 0
    delays: tuple[tuple[_Id, _Id, _Ms], ...] = ()
    missing: tuple[tuple[_Id, _Id], ...] = ()


def decode_verdict(data: bytes | bytearray | memoryview) -> FleetVerdict:
    """A verdict from the wire, or :class:`~fleet.net.messages.WireError` naming the
    fault (its ``reason`` counts the drop)."""
    what = "verdict"
    if len(data) > MAX_VERDICT_BYTES:
        raise WireError(what, Reason.TOO_LARGE, "", f"{len(data)} > {MAX_VERDICT_BYTES} bytes")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=False)
    except Exception as exc:  # unpackb is pure: whatever it raises means bad bytes
        raise WireError(what, Reason.MSGPACK, "", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise WireError(what, Reason.NOT_MAP, "", f"top level is {type(obj).__name__}")
    try:
        w = _VerdictWire.model_validate(obj)
    except ValidationError as exc:
        err = exc.errors(include_url=False, include_input=False)[0]
        reason = Reason.MISSING_KEY if err["type"] == "missing" else Reason.WRONG_TYPE
        if err["type"] == "finite_number":
            reason = Reason.NON_FINITE
        where = ".".join(str(p) for p in err["loc"])
        raise WireError(what, reason, where, err["type"]) from None
    if w.stable is not None and w.missing:
        raise WireError(what, Reason.INCONSISTENT, "missing",
                        "a verdict with unmeasured links cannot be stable or not")
    return FleetVerdict(
        id=w.id,
        seq=w.seq,
        t_ns=w.t_ns,
        basis=w.basis,
        stable=w.stable,
        delay_scale_margin=w.delay_scale_margin,
        rightmost_real=w.rightmost_real,
        computed_by=w.computed_by,
        age_s=w.age_s,
        verdicts=w.verdicts,
        delays=tuple((a, b, d / 1e3) for a, b, d in w.delays),
        missing=w.missing,
    )
