"""The pydantic models of ``fleet.toml``: one per section, and :class:`FleetConfig`.

A ``fleet.toml`` has one required part, the robots, and optional sections::

    [fleet]                 name, key-expression prefix, controller rate, noise range,
                            self_delay = "matched" | "none"
    [gains]                 k1, k2 of the consensus law, k3 its velocity damping
    [[robots]]              one table per robot: id, formation offset, start state,
                            motor and uwb devices ("sim" = the emulator)
    [[links]]               one table per directed link: from, to, weight, delay (s),
                            both_ways = true adds the reverse link
    [uwb]                   anchors = [{id, pos = [x, y, z]}, ...]  (at least 3)
    [zenoh]                 mode, connect, listen; security = "none" | "tls" | "usrpwd"
                            with its files (ca, cert, key / password_file, dictionary),
                            acl, operators, routers (fleet.security.acl, docs/security.md)
    [safety]                the agent's limits, geofence and stop conditions
    [survey]                how fleet ping measures the links
    [plant]                 the robot as built, for the verdict: actuator lag and dead
                            time, the estimator; a robot's ``plant = {...}`` overrides it

A section left out takes its defaults, so a file with only ``[[robots]]`` and
``[[links]]`` is complete. ``docs/reference.md`` ("fleet.toml") lists every key with
its type, unit, default and range.

Each model checks its own keys (types, ranges, ids usable in Zenoh key expressions);
the numbers the analysis and the simulator compute with (gains, weights, delays,
positions, rates, the noise) have physical ranges (the constants under "physical
ranges" below), so that a value no robot could have is refused at load, naming its key
and range, instead of overflowing in the analysis;
:class:`FleetConfig` checks across sections (robot ids unique, links between known
robots, no self links, no link given twice, a geofence left by the fence margin).
Every model forbids unknown keys and is frozen. A validator's complaint is raised with
:func:`~fleet.config.translate.fail`, so that its reason reaches the user as written.
"""

from __future__ import annotations

import difflib
import math
import re
import string
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal, Self

from pydantic import (
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from fleet.config.translate import fail, show, validate
from fleet.errors import ConfigError

__all__ = [
    "IDENTITY_PLACEHOLDER",
    "SIM_DEVICE",
    "Anchor",
    "DirectedLink",
    "FleetConfig",
    "FleetSection",
    "Gains",
    "Link",
    "PlantOverride",
    "PlantSection",
    "Robot",
    "SafetySection",
    "Security",
    "SurveySection",
    "UwbSection",
    "ZenohSection",
]

SIM_DEVICE = "sim"  # a robot's motor or uwb device that the emulator provides
_ID_RE = re.compile(r"[a-z0-9_-]{1,32}")
_CHUNK_RE = re.compile(r"[A-Za-z0-9_-]+")
_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9-]*/.+")


# -- value types ---------------------------------------------------------------------

Number = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite TOML integer or float (booleans and strings are not numbers)."""
Positive = Annotated[Number, Field(gt=0)]
NonNegative = Annotated[Number, Field(ge=0)]


def _vector_check(n: int, shape: str) -> Callable[[Any], Any]:
    def check(value: Any) -> Any:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise fail(f"expected an array of {n} numbers {shape}, got {show(value)}")
        return value

    return check


# -- physical ranges -------------------------------------------------------------------
# A value no robot could have is refused here, at load, with its key and range (exit
# 2), rather than met deep inside the analysis or the simulator: k1 = 1e308 overflowed
# the as-built model ("internal error: OverflowError"), a delay of 1e300 s hung the
# analysis, 1e5 s asked the simulator for gigabytes. Each bound is far outside what a
# robot of this kind (under 1.2 m/s, in a room) meets, and small enough that every
# product the verdict and the simulator form stays finite and cheap.

GAIN_MAX: Final = 1e3
"""k1 (1/s²), k2 (1/s) and a link's weight: at most 1000. The gains a fleet uses are
near 1 (the paper: 1 and 1.4); a gain of 1000 asks for 1000 m/s² per metre of
formation error, beyond any drive, and the gain search (4x around the gains) stays
finite."""
DELAY_MAX_S: Final = 10.0
"""A link's delay: at most 10 s. The paper's links are under 0.25 s, a neighbour's
State is stale after ``neighbour_stale_s`` (0.5 s); a 10 s link is not one a fleet can
keep a formation over, and the simulator's history for it stays small."""
COORD_MAX_M: Final = 1e3
"""Positions (formation offsets, starts, anchors, the room): within ±1000 m of the
origin, the scale of a building; the UWB anchors cover tens of metres."""
START_SPEED_MAX: Final = 10.0
"""A simulated start velocity: within ±10 m/s per axis, above ``[safety] max_speed``'s
1.2 m/s cap but below anything a wheeled robot reaches."""
NOISE_MAX: Final = 100.0
"""zeta, the noise's coupling gain (``noise_floor``, ``noise_bound``): at most 100
times the nominal gain (the paper's noise: at most 2)."""
RATE_MIN_HZ: Final = 1.0
"""``[fleet] rate_hz`` and ``[survey] rate_hz``: at least 1 Hz. Below it a neighbour's
State is stale (``neighbour_stale_s``, 0.5 s) between any two steps, and a rate of
1e-300 Hz overflowed the analysis and the sampled simulation (a period of 1e300 s)."""

Gain = Annotated[Number, Field(gt=0, le=GAIN_MAX)]
Damping = Annotated[Number, Field(ge=0, le=GAIN_MAX)]
Coord = Annotated[Number, Field(ge=-COORD_MAX_M, le=COORD_MAX_M)]
Speed = Annotated[Number, Field(ge=-START_SPEED_MAX, le=START_SPEED_MAX)]
Point2 = Annotated[tuple[Coord, Coord], BeforeValidator(_vector_check(2, "[x, y]"))]
"""An [x, y] position (m), each coordinate within ±:data:`COORD_MAX_M`."""
Point3 = Annotated[tuple[Coord, Coord, Coord], BeforeValidator(_vector_check(3, "[x, y, z]"))]
Velocity2 = Annotated[tuple[Speed, Speed], BeforeValidator(_vector_check(2, "[x, y]"))]

_MODEL_CONFIG = ConfigDict(extra="forbid", frozen=True)


def _check_id(value: str, what: str) -> str:
    if _ID_RE.fullmatch(value):
        return value
    if not value:
        raise fail(f"{what} must not be empty")
    if len(value) > 32:
        raise fail(f"{what} {value!r} has {len(value)} characters; at most 32 are allowed")
    bad = ", ".join(repr(c) for c in dict.fromkeys(value) if not _ID_RE.fullmatch(c))
    hint = f" (e.g. {value.lower()!r})" if _ID_RE.fullmatch(value.lower()) else ""
    raise fail(
        f"{what} {value!r} contains {bad}; use only lowercase letters a-z, digits 0-9, "
        f"'_' and '-'{hint}, since it becomes part of Zenoh key expressions"
    )


def _check_prefix(value: str) -> str:
    if not value:
        raise fail("must not be empty; leave prefix out to use fleet/<name>")
    for ch in "*$?#":
        if ch in value:
            raise fail(
                f"{value!r} contains {ch!r}, which Zenoh reserves for patterns; "
                "use slash-separated chunks of A-Z, a-z, 0-9, '_' and '-'"
            )
    if value.startswith("/") or value.endswith("/"):
        raise fail(f"{value!r} must not start or end with '/' (e.g. {value.strip('/')!r})")
    for chunk in value.split("/"):
        if not chunk:
            raise fail(f"{value!r} has an empty chunk ('//'); remove the doubled '/'")
        if not _CHUNK_RE.fullmatch(chunk):
            bad = ", ".join(repr(c) for c in dict.fromkeys(chunk) if not _CHUNK_RE.fullmatch(c))
            raise fail(
                f"{value!r} contains {bad}; use slash-separated chunks of A-Z, a-z, 0-9, "
                "'_' and '-'"
            )
    return value


def _check_device(value: str) -> str:
    if not value.strip():
        raise fail('must not be empty; give a serial device, a pyserial URL or "sim"')
    return value


# -- models ---------------------------------------------------------------------------


class FleetSection(BaseModel):
    """``[fleet]``: the fleet's name, key-expression prefix, rate and noise range.

    ``rate_hz`` is in [1, 1000] Hz; ``noise_floor`` and ``noise_bound`` (zeta's range)
    in (0, 100] (see :data:`RATE_MIN_HZ`, :data:`NOISE_MAX`).
    """

    model_config = _MODEL_CONFIG

    name: str = "lab"
    prefix: str | None = None
    rate_hz: Annotated[Number, Field(ge=RATE_MIN_HZ, le=1000)] = 50.0
    noise_bound: Annotated[Positive, Field(le=NOISE_MAX)] = 2.0
    noise_floor: Annotated[Positive, Field(le=NOISE_MAX)] = 1.0
    self_delay: Literal["matched", "none"] = "matched"

    @field_validator("name")
    @classmethod
    def _name_ok(cls, value: str) -> str:
        return _check_id(value, "fleet name")

    @field_validator("prefix")
    @classmethod
    def _prefix_ok(cls, value: str | None) -> str | None:
        return None if value is None else _check_prefix(value)

    @model_validator(mode="after")
    def _noise_range(self) -> Self:
        if self.noise_floor > self.noise_bound:
            raise fail(
                f"noise_floor ({self.noise_floor!r}) is greater than noise_bound "
                f"({self.noise_bound!r}); noise_floor must be at most noise_bound",
                "noise_floor",
            )
        return self

    @property
    def key_prefix(self) -> str:
        """The key-expression prefix: ``prefix`` if given, else ``fleet/<name>``."""
        return self.prefix if self.prefix is not None else f"fleet/{self.name}"


K3_DEFAULT: Final = 1.0
"""``[gains] k3``'s default (1/s): the formation stays where it formed
(:mod:`fleet.control.controller`; docs/analysis.md, "Holding the place")."""


class Gains(BaseModel):
    """``[gains]``: the consensus law's position gain k1 (1/s²) and velocity gain k2
    (1/s), each in (0, 1000] (:data:`GAIN_MAX`), and the absolute velocity damping k3
    (1/s) in [0, 1000]: ``u_i`` gets ``-k3 v_i``, the robot's own estimated velocity, so
    that the common velocity the consensus leaves free decays and the formation holds
    its place. ``k3 = 0`` is the paper's law."""

    model_config = _MODEL_CONFIG

    k1: Gain = 1.0
    k2: Gain = 1.4
    k3: Damping = K3_DEFAULT


class _SearchGains(BaseModel):
    """Gains as :meth:`FleetConfig.with_gains` takes them: finite and positive only."""

    model_config = _MODEL_CONFIG

    k1: Positive
    k2: Positive


class PlantSection(BaseModel):
    """``[plant]``: the loop between the law's ``u`` and the robot's motion, as the
    as-built verdict models it (:mod:`fleet.analysis.loop_model`).

    The controller runs at ``[fleet] rate_hz`` and integrates ``u`` into a velocity
    command (limited by ``[safety] max_speed`` and ``max_accel``), held until the next
    tick. The wheels follow it after ``dead_time_s`` with a first-order lag of
    ``actuator_tau_s`` (the emulator's motor: 0.05 s, no dead time; ``fleet identify``
    measures a real board's). ``estimator``: ``"kalman"`` models the agent's filter
    exactly from its gains and its measurements' rates (the encoder velocity every tick,
    a UWB fix every ``uwb_period_s``, taken as the nearest whole number of control
    periods: the fixes' gain is small, so their exact phase hardly matters); ``"exact"``
    assumes the robot knows its true position and velocity (an external motion capture).
    """

    model_config = _MODEL_CONFIG

    actuator_tau_s: Annotated[Number, Field(ge=0, le=2.0)] = 0.05
    dead_time_s: Annotated[Number, Field(ge=0, le=1.0)] = 0.0
    estimator: Literal["kalman", "exact"] = "kalman"
    uwb_period_s: Annotated[Number, Field(gt=0, le=10.0)] = 0.1


class PlantOverride(BaseModel):
    """A robot's ``plant = {...}``: the ``[plant]`` keys it sets differently."""

    model_config = _MODEL_CONFIG

    actuator_tau_s: Annotated[Number, Field(ge=0, le=2.0)] | None = None
    dead_time_s: Annotated[Number, Field(ge=0, le=1.0)] | None = None
    estimator: Literal["kalman", "exact"] | None = None
    uwb_period_s: Annotated[Number, Field(gt=0, le=10.0)] | None = None


class Robot(BaseModel):
    """One ``[[robots]]`` table: ``offset`` and ``start`` (m) each coordinate within
    ±1000 (:data:`COORD_MAX_M`), ``start_vel`` (m/s) within ±10 (:data:`START_SPEED_MAX`)."""

    model_config = _MODEL_CONFIG

    id: str
    offset: Point2 = (0.0, 0.0)
    start: Point2 = (0.0, 0.0)
    start_vel: Velocity2 = (0.0, 0.0)
    motor: str = SIM_DEVICE
    uwb: str = SIM_DEVICE
    plant: PlantOverride | None = None

    @field_validator("id")
    @classmethod
    def _id_ok(cls, value: str) -> str:
        return _check_id(value, "robot id")

    @field_validator("motor", "uwb")
    @classmethod
    def _device_ok(cls, value: str) -> str:
        return _check_device(value)


class Link(BaseModel):
    """One ``[[links]]`` table: robot ``to`` uses robot ``from``'s state with this weight.

    ``weight`` is in (0, 1000] (:data:`GAIN_MAX`: it multiplies the gains), ``delay`` in
    [0, 10] s (:data:`DELAY_MAX_S`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    from_: str = Field(alias="from")
    to: str
    weight: Gain = 1.0
    delay: Annotated[NonNegative, Field(le=DELAY_MAX_S)] = 0.0
    both_ways: Annotated[bool, Strict()] = False


class Anchor(BaseModel):
    """One UWB anchor: its id, surveyed position (m, each coordinate within ±1000) and,
    optionally, its 16-bit UWB address (how a tag names it in its ranges; without it
    ranges are matched to anchors by the position the tag reports)."""

    model_config = _MODEL_CONFIG

    id: str
    pos: Point3
    address: Annotated[int, Strict(), Field(ge=0, le=0xFFFF)] | None = None

    @field_validator("id")
    @classmethod
    def _id_ok(cls, value: str) -> str:
        if not value.strip():
            raise fail("anchor id must not be empty")
        return value


_DEFAULT_ANCHORS = (
    Anchor(id="a1", pos=(0.0, 0.0, 2.0)),
    Anchor(id="a2", pos=(4.0, 0.0, 2.0)),
    Anchor(id="a3", pos=(4.0, 5.0, 2.0)),
    Anchor(id="a4", pos=(0.0, 5.0, 2.0)),
)


class UwbSection(BaseModel):
    """``[uwb]``: the anchors (default: the corners of a 4 m x 5 m room, 2 m up)."""

    model_config = _MODEL_CONFIG

    anchors: tuple[Anchor, ...] = _DEFAULT_ANCHORS

    @field_validator("anchors")
    @classmethod
    def _anchors_ok(cls, value: tuple[Anchor, ...]) -> tuple[Anchor, ...]:
        if len(value) < 3:
            raise fail(f"{len(value)} anchor(s) given; at least 3 are needed to locate a tag")
        first: dict[str, int] = {}
        addresses: dict[int, int] = {}
        for i, anchor in enumerate(value):
            if anchor.id in first:
                raise fail(
                    f"duplicate anchor id {anchor.id!r} (also uwb.anchors[{first[anchor.id]}])",
                    i,
                    "id",
                )
            first[anchor.id] = i
            if anchor.address is not None:
                if anchor.address in addresses:
                    raise fail(
                        f"duplicate anchor address 0x{anchor.address:04X} "
                        f"(also uwb.anchors[{addresses[anchor.address]}])",
                        i,
                        "address",
                    )
                addresses[anchor.address] = i
        return value


Security = Literal["none", "tls", "usrpwd"]
"""``[zenoh] security``: how a session proves who it is (see :class:`ZenohSection`)."""

IDENTITY_PLACEHOLDER = "{id}"
_PATH_KEYS: Final = ("ca", "cert", "key", "password_file", "dictionary")
_KEYS_OF: Final[dict[str, tuple[str, ...]]] = {
    "tls": ("ca", "cert", "key"),
    "usrpwd": ("password_file", "dictionary"),
}
_EXAMPLE: Final = {
    "ca": '"certs/ca.pem"',
    "cert": '"certs/{id}.pem"',
    "key": '"certs/{id}.key"',
    "password_file": '"secrets/{id}.pw"',
}
_ENCRYPTED_PROTOCOLS: Final = ("tls", "quic")


def _check_path_pattern(value: str) -> str:
    """A file path in which ``{id}`` stands for the session's identity (a robot id, an
    operator's or router's name), so that one fleet.toml serves every robot."""
    if not value.strip():
        raise fail('must not be empty; give a file path, e.g. "certs/{id}.pem"')
    if "\0" in value:
        raise fail(f"{show(value)} contains a NUL character; give a file path")
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(value) if f is not None]
        bad = [f for f in fields if f != "id"]
        value.format(id="x")
    except (ValueError, IndexError, KeyError):
        bad = ["?"]
    if bad:
        raise fail(
            f"{show(value)} has a placeholder other than {IDENTITY_PLACEHOLDER}; "
            "write {id} for the robot id (or operator name), and {{ }} for literal braces"
        )
    return value


class ZenohSection(BaseModel):
    """``[zenoh]``: how agents and tools join; empty lists mean the embedded defaults.

    ``security`` says how a session proves who it is, and so what Zenoh's access
    control (``acl``) can tell apart:

    - ``"none"`` (the default): anyone who reaches an endpoint joins. The agents' own
      checks (a State's id must be the robot its key names, fleet ids only, seq order)
      are all that stands between a stranger and the controllers.
    - ``"tls"``: TLS with mutual authentication. Every session presents the certificate
      ``cert`` with its key ``key`` and accepts only peers whose certificate the fleet
      CA ``ca`` signed (``fleet certs``); every endpoint must be ``tls/`` (or
      ``quic/``), and other protocols are refused, so nothing of the fleet travels in
      clear. The certificate's common name is the identity the ACL matches.
    - ``"usrpwd"``: Zenoh's user/password authentication, without PKI. A session logs
      in as its identity with the password in ``password_file``; a session that
      accepts connections checks them against ``dictionary`` (``user:password``
      lines) and refuses everyone without one. Only the accepting side learns who
      connected, and the traffic is not encrypted.

    ``ca``, ``cert``, ``key``, ``password_file`` and ``dictionary`` are paths, relative
    ones to the working directory, in which ``{id}`` stands for the session's identity
    (``cert = "certs/{id}.pem"``), so one fleet.toml serves every robot.

    ``acl = true`` puts every session (every router, under ``usrpwd``) under the access
    control that :mod:`fleet.security.acl` generates from the robots and links. ``operators``
    are the identities of tools that survey and record (the first is the identity a
    tool's session uses unless given one); ``routers`` those trusted to relay
    everything under the prefix (the first is a router session's identity).
    """

    model_config = _MODEL_CONFIG

    mode: Literal["peer", "client", "router"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    security: Security = "none"
    ca: str | None = None
    cert: str | None = None
    key: str | None = None
    password_file: str | None = None
    dictionary: str | None = None
    acl: Annotated[bool, Strict()] = False
    operators: tuple[str, ...] = ()
    routers: tuple[str, ...] = ()

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints_ok(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for i, endpoint in enumerate(value):
            if not _ENDPOINT_RE.fullmatch(endpoint):
                raise fail(
                    f"{endpoint!r} is not a Zenoh endpoint; write <protocol>/<address>, "
                    "e.g. 'tcp/127.0.0.1:7447'",
                    i,
                )
        return value

    @field_validator(*_PATH_KEYS)
    @classmethod
    def _path_ok(cls, value: str | None) -> str | None:
        return None if value is None else _check_path_pattern(value)

    @field_validator("operators", "routers")
    @classmethod
    def _names_ok(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        first: dict[str, int] = {}
        for i, name in enumerate(value):
            try:
                _check_id(name, "identity")
            except PydanticCustomError as err:
                raise fail(str(err), i) from None
            if name in first:
                raise fail(f"{name!r} is listed twice (also [{first[name]}]); list it once", i)
            first[name] = i
        return value

    @model_validator(mode="after")
    def _security_consistent(self) -> Self:
        given = self.model_fields_set
        wanted = _KEYS_OF.get(self.security, ())
        for name in _PATH_KEYS:
            if name in given and getattr(self, name) is not None and name not in wanted:
                owner = next(m for m, keys in _KEYS_OF.items() if name in keys)
                raise fail(
                    f"{name} is for security = {owner!r}, but security is "
                    f"{self.security!r}, so it would be ignored; set security = {owner!r} "
                    f"or remove {name}",
                    name,
                )
        for name in wanted:
            if name != "dictionary" and getattr(self, name) is None:
                raise fail(
                    f"security = {self.security!r} needs {name}; add {name} = "
                    f"{_EXAMPLE[name]}",
                    name,
                )
        if self.security == "tls":
            for where in ("connect", "listen"):
                for i, endpoint in enumerate(getattr(self, where)):
                    proto = endpoint.split("/", 1)[0]
                    if proto not in _ENCRYPTED_PROTOCOLS:
                        raise fail(
                            f"{endpoint!r} is not encrypted, and security = 'tls' refuses "
                            f"every other protocol; write 'tls/{endpoint.split('/', 1)[1]}'",
                            where,
                            i,
                        )
        if self.acl and self.security == "none":
            raise fail(
                "acl = true needs identities Zenoh has checked; set security = 'tls' "
                "(or 'usrpwd'), or remove acl",
                "acl",
            )
        both = set(self.operators) & set(self.routers)
        if both:
            name = sorted(both)[0]
            raise fail(
                f"{name!r} is both an operator and a router; give each identity one role",
                "routers",
                self.routers.index(name),
            )
        return self


class SafetySection(BaseModel):
    """``[safety]``: the agent's limits and its stop conditions (all on by default).

    ``room`` is the geofence ``[[x_min, y_min], [x_max, y_max]]`` (m, each coordinate
    within ±1000); left out, it is the anchors' footprint. A robot's centre is kept
    ``fence_margin`` inside it and centres ``min_separation`` apart: the velocity towards
    a wall or another robot is capped so the robot can still brake to zero at
    ``max_accel`` before reaching the limit.
    ``start_together``: a robot first moves only once every robot of the fleet reports
    itself ready, so that no robot builds up a velocity the held ones do not balance
    (which would leave the whole formation drifting).
    ``arming``: what an agent does with the stability verdict on the delays the fleet
    measures while it runs (:mod:`fleet.runtime.arming`): ``"strict"`` does not start, and
    holds, while the fleet's delays are outside the margin or no fresh verdict is heard (the
    default); ``"warn"`` only logs; ``"off"`` computes nothing.
    """

    model_config = _MODEL_CONFIG

    max_speed: Annotated[Number, Field(gt=0, le=1.2)] = 0.5
    max_accel: Positive = 1.0
    neighbour_stale_s: Positive = 0.5
    uwb_stale_s: Positive = 1.0
    motor_stale_s: Positive = 0.5
    min_separation: NonNegative = 0.3
    fence_margin: NonNegative = 0.25
    room: tuple[Point2, Point2] | None = None
    start_together: Annotated[bool, Strict()] = True
    # strict by default: one agent computes the fleet's verdict and sends it to the others
    # (fleet.runtime.arming), so a fleet outside its margin is held, not left oscillating
    arming: Literal["strict", "warn", "off"] = "strict"

    @field_validator("room")
    @classmethod
    def _room_ok(cls, value: tuple[Point2, Point2] | None) -> tuple[Point2, Point2] | None:
        if value is not None:
            (x0, y0), (x1, y1) = value
            if not (x0 < x1 and y0 < y1):
                raise fail(
                    f"room {show(value)} is empty; write [[x_min, y_min], [x_max, y_max]] "
                    "with x_min < x_max and y_min < y_max"
                )
        return value


class SurveySection(BaseModel):
    """``[survey]``: how ``fleet ping`` reads its measurements (:mod:`fleet.ops.ping_report`).

    ``delay_estimate``: the one-way delay the verdict judges: ``"half_rtt"`` (the
    default: the NTP estimate, right on symmetric links, off by half the asymmetry
    otherwise), ``"rtt"`` the whole round trip (covers any asymmetry, but doubles a
    symmetric link: it judges the paper's safe physical experiment unsafe), ``"clock"``
    (t4 - t3: only for clocks synchronised externally, by chrony or PTP, or one host).
    """

    model_config = _MODEL_CONFIG

    delay_estimate: Literal["rtt", "half_rtt", "clock"] = "half_rtt"
    samples: Annotated[int, Strict(), Field(ge=1, le=1000)] = 20
    rate_hz: Annotated[Number, Field(ge=RATE_MIN_HZ, le=200)] = 25.0


@dataclass(frozen=True, slots=True)
class DirectedLink:
    """One directed link after ``both_ways`` expansion: ``target`` uses ``source``'s state."""

    source: str
    target: str
    weight: float
    delay: float


def _list_ids(ids: Sequence[str], limit: int = 12) -> str:
    if len(ids) <= limit:
        return ", ".join(ids)
    return ", ".join(ids[: limit - 1]) + f", ..., {ids[-1]} ({len(ids)} robots)"


class FleetConfig(BaseModel):
    """A whole ``fleet.toml``, checked across sections."""

    model_config = _MODEL_CONFIG

    fleet: FleetSection = Field(default_factory=FleetSection)
    gains: Gains = Field(default_factory=Gains)
    robots: tuple[Robot, ...]
    links: tuple[Link, ...] = ()
    uwb: UwbSection = Field(default_factory=UwbSection)
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    safety: SafetySection = Field(default_factory=SafetySection)
    survey: SurveySection = Field(default_factory=SurveySection)
    plant: PlantSection = Field(default_factory=PlantSection)

    @field_validator("robots")
    @classmethod
    def _some_robots(cls, value: tuple[Robot, ...]) -> tuple[Robot, ...]:
        if not value:
            raise fail('no robots; add at least one [[robots]] table with an id, e.g. id = "r1"')
        return value

    @model_validator(mode="after")
    def _cross_check(self) -> Self:
        first: dict[str, int] = {}
        for i, robot in enumerate(self.robots):
            if robot.id in first:
                raise fail(
                    f"duplicate robot id {robot.id!r} (also robots[{first[robot.id]}])",
                    "robots",
                    i,
                    "id",
                )
            first[robot.id] = i
        ids = list(first)
        seen: dict[tuple[str, str], str] = {}
        for i, link in enumerate(self.links):
            for key, rid in (("from", link.from_), ("to", link.to)):
                if rid not in first:
                    close = difflib.get_close_matches(rid, ids, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                    raise fail(
                        f"unknown robot id {rid!r}{hint}; the robots are {_list_ids(ids)}",
                        "links",
                        i,
                        key,
                    )
            if link.from_ == link.to:
                raise fail(
                    f"link from robot {link.to!r} to itself; a robot always uses its own "
                    "state, so remove this link",
                    "links",
                    i,
                    "to",
                )
            pairs = [((link.from_, link.to), f"links[{i}]")]
            if link.both_ways:
                pairs.append(((link.to, link.from_), f"links[{i}] with both_ways = true"))
            for pair, origin in pairs:
                if pair in seen:
                    raise fail(
                        f"duplicate link {pair[0]} -> {pair[1]} (also {seen[pair]}); "
                        "give each directed link once",
                        "links",
                        i,
                    )
                seen[pair] = origin
        (x0, y0), (x1, y1) = self.room
        margin = self.safety.fence_margin
        if not (x1 - x0 > 2 * margin and y1 - y0 > 2 * margin):
            given = self.safety.room is not None
            where = "the [safety] room" if given else "the anchors' footprint"
            raise fail(
                f"a fence margin of {margin!r} m leaves nothing of {where} "
                f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}]; make fence_margin smaller"
                + ("" if given else " or give [safety] room"),
                "safety",
                "fence_margin",
            )
        return self

    def plant_of(self, robot_id: str) -> PlantSection:
        """Robot ``robot_id``'s plant: ``[plant]`` with the robot's own ``plant`` keys."""
        robot = next(r for r in self.robots if r.id == robot_id)
        if robot.plant is None:
            return self.plant
        own = robot.plant.model_dump(exclude_none=True)
        return self.plant.model_copy(update=own)

    @property
    def room(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The geofence: ``safety.room``, or the anchors' footprint when not given."""
        if self.safety.room is not None:
            (x0, y0), (x1, y1) = self.safety.room
            return (x0, y0), (x1, y1)
        xs = [a.pos[0] for a in self.uwb.anchors]
        ys = [a.pos[1] for a in self.uwb.anchors]
        return (min(xs), min(ys)), (max(xs), max(ys))

    @property
    def robot_ids(self) -> tuple[str, ...]:
        """The robot ids in config order."""
        return tuple(robot.id for robot in self.robots)

    @property
    def index(self) -> dict[str, int]:
        """Robot id -> its position in :attr:`robot_ids` (a fresh dict each call)."""
        return {robot.id: i for i, robot in enumerate(self.robots)}

    @property
    def key_prefix(self) -> str:
        """The fleet's key-expression prefix (see :attr:`FleetSection.key_prefix`)."""
        return self.fleet.key_prefix

    def directed_links(self) -> tuple[DirectedLink, ...]:
        """Every directed link in config order, each ``both_ways`` link followed by its reverse."""
        out: list[DirectedLink] = []
        for link in self.links:
            out.append(DirectedLink(link.from_, link.to, link.weight, link.delay))
            if link.both_ways:
                out.append(DirectedLink(link.to, link.from_, link.weight, link.delay))
        return tuple(out)

    def with_gains(self, k1: float, k2: float) -> FleetConfig:
        """This config with other gains k1, k2 (k3 kept); gains that are not finite and
        positive raise :class:`ConfigError`. Gains above a file's :data:`GAIN_MAX` are let through:
        the gain search (:mod:`fleet.analysis.gain_design`) steps up to 4x around the
        configured gains, and a step past the ceiling is a candidate it judges, not a
        file a user wrote."""
        data = {"k1": float(k1), "k2": float(k2)}
        validate(_SearchGains, data, "with_gains", ("gains",))
        # the damping k3 is not searched: it stays as configured
        gains = Gains.model_construct(None, **data, k3=self.gains.k3)
        return self.model_copy(update={"gains": gains})

    def scaled_delays(self, s: float) -> FleetConfig:
        """This config with every link delay multiplied by ``s`` (finite, >= 0)."""
        s = float(s)
        if not (math.isfinite(s) and s >= 0):
            raise ConfigError("scaled_delays", "s", f"must be a finite number >= 0, got {s!r}")
        links = []
        for i, link in enumerate(self.links):
            delay = link.delay * s
            if not math.isfinite(delay):
                raise ConfigError(
                    "scaled_delays", f"links[{i}].delay", f"{link.delay!r} * {s!r} overflows"
                )
            links.append(link.model_copy(update={"delay": delay}))
        return self.model_copy(update={"links": tuple(links)})
