"""The fleet's configuration: pydantic models of ``fleet.toml``.

A ``fleet.toml`` has one required part, the robots, and optional sections::

    [fleet]                 name, key-expression prefix, controller rate, noise range,
                            self_delay = "matched" | "none"
    [gains]                 k1, k2 of the consensus law
    [[robots]]              one table per robot: id, formation offset, start state,
                            motor and uwb devices ("sim" = the emulator)
    [[links]]               one table per directed link: from, to, weight, delay (s),
                            both_ways = true adds the reverse link
    [uwb]                   anchors = [{id, pos = [x, y, z]}, ...]  (at least 3)
    [zenoh]                 mode, connect, listen; security = "none" | "tls" | "usrpwd"
                            with its files (ca, cert, key / password_file, dictionary),
                            acl, operators, routers (fleet.security.acl, docs/security.md)

A section left out takes its defaults, so a file with only ``[[robots]]`` and
``[[links]]`` is complete. ``/work/shared/DESIGN.md`` ("fleet.toml") shows every key.

Every problem with a file becomes one :class:`~fleet.errors.ConfigError` whose
``key`` is a path into the file, counting array entries from 0 as the file lists
them (``robots[0]`` is the first ``[[robots]]`` table, ``links[2].from`` the
``from`` of the third ``[[links]]`` table), and whose ``reason`` says what is wrong
and what to do. Unknown keys, non-finite numbers (TOML's ``nan`` and ``inf``),
strings where numbers belong, unknown or duplicate robot ids, self links and
links given twice are all rejected.

Entry points: :func:`load_config` (a path), :func:`parse_config` (TOML text),
:func:`config_from_dict` (already parsed data) and :func:`to_toml` (the way back).
"""

from __future__ import annotations

import difflib
import math
import os
import re
import string
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal, Self

from pydantic import (
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from fleet.errors import ConfigError

__all__ = [
    "SIM_DEVICE",
    "Anchor",
    "DirectedLink",
    "FleetConfig",
    "FleetSection",
    "Gains",
    "Link",
    "Robot",
    "SafetySection",
    "UwbSection",
    "ZenohSection",
    "config_from_dict",
    "load_config",
    "parse_config",
    "to_toml",
]

SIM_DEVICE = "sim"  # a robot's motor or uwb device that the emulator provides
_ID_RE = re.compile(r"[a-z0-9_-]{1,32}")
_CHUNK_RE = re.compile(r"[A-Za-z0-9_-]+")
_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9-]*/.+")
_BARE_KEY_RE = re.compile(r"[A-Za-z0-9_-]+")
_TOML_AT_RE = re.compile(r"(?P<msg>.*?)\s*\(at line (?P<line>\d+), column (?P<col>\d+)\)\s*", re.S)
_ERROR_TYPE = "fleet_config"
_SHOW_MAX = 60


def _fail(reason: str, *at: str | int) -> PydanticCustomError:
    """A validation error carrying a finished reason and a location below the validator's."""
    return PydanticCustomError(_ERROR_TYPE, "{reason}", {"reason": reason, "at": at})


# -- value types ---------------------------------------------------------------------

Number = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite TOML integer or float (booleans and strings are not numbers)."""
Positive = Annotated[Number, Field(gt=0)]
NonNegative = Annotated[Number, Field(ge=0)]


def _vector_check(n: int, shape: str) -> Callable[[Any], Any]:
    def check(value: Any) -> Any:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise _fail(f"expected an array of {n} numbers {shape}, got {_show(value)}")
        return value

    return check


Vec2 = Annotated[tuple[Number, Number], BeforeValidator(_vector_check(2, "[x, y]"))]
Vec3 = Annotated[tuple[Number, Number, Number], BeforeValidator(_vector_check(3, "[x, y, z]"))]

_MODEL_CONFIG = ConfigDict(extra="forbid", frozen=True)


def _check_id(value: str, what: str) -> str:
    if _ID_RE.fullmatch(value):
        return value
    if not value:
        raise _fail(f"{what} must not be empty")
    if len(value) > 32:
        raise _fail(f"{what} {value!r} has {len(value)} characters; at most 32 are allowed")
    bad = ", ".join(repr(c) for c in dict.fromkeys(value) if not _ID_RE.fullmatch(c))
    hint = f" (e.g. {value.lower()!r})" if _ID_RE.fullmatch(value.lower()) else ""
    raise _fail(
        f"{what} {value!r} contains {bad}; use only lowercase letters a-z, digits 0-9, "
        f"'_' and '-'{hint}, since it becomes part of Zenoh key expressions"
    )


def _check_prefix(value: str) -> str:
    if not value:
        raise _fail("must not be empty; leave prefix out to use fleet/<name>")
    for ch in "*$?#":
        if ch in value:
            raise _fail(
                f"{value!r} contains {ch!r}, which Zenoh reserves for patterns; "
                "use slash-separated chunks of A-Z, a-z, 0-9, '_' and '-'"
            )
    if value.startswith("/") or value.endswith("/"):
        raise _fail(f"{value!r} must not start or end with '/' (e.g. {value.strip('/')!r})")
    for chunk in value.split("/"):
        if not chunk:
            raise _fail(f"{value!r} has an empty chunk ('//'); remove the doubled '/'")
        if not _CHUNK_RE.fullmatch(chunk):
            bad = ", ".join(repr(c) for c in dict.fromkeys(chunk) if not _CHUNK_RE.fullmatch(c))
            raise _fail(
                f"{value!r} contains {bad}; use slash-separated chunks of A-Z, a-z, 0-9, "
                "'_' and '-'"
            )
    return value


def _check_device(value: str) -> str:
    if not value.strip():
        raise _fail('must not be empty; give a serial device, a pyserial URL or "sim"')
    return value


# -- models ---------------------------------------------------------------------------


class FleetSection(BaseModel):
    """``[fleet]``: the fleet's name, key-expression prefix, rate and noise range."""

    model_config = _MODEL_CONFIG

    name: str = "lab"
    prefix: str | None = None
    rate_hz: Annotated[Positive, Field(le=1000)] = 50.0
    noise_bound: Positive = 2.0
    noise_floor: Positive = 1.0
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
            raise _fail(
                f"noise_floor ({self.noise_floor!r}) is greater than noise_bound "
                f"({self.noise_bound!r}); noise_floor must be at most noise_bound",
                "noise_floor",
            )
        return self

    @property
    def key_prefix(self) -> str:
        """The key-expression prefix: ``prefix`` if given, else ``fleet/<name>``."""
        return self.prefix if self.prefix is not None else f"fleet/{self.name}"


class Gains(BaseModel):
    """``[gains]``: the consensus law's position gain k1 and velocity gain k2."""

    model_config = _MODEL_CONFIG

    k1: Positive = 1.0
    k2: Positive = 1.4


class Robot(BaseModel):
    """One ``[[robots]]`` table."""

    model_config = _MODEL_CONFIG

    id: str
    offset: Vec2 = (0.0, 0.0)
    start: Vec2 = (0.0, 0.0)
    start_vel: Vec2 = (0.0, 0.0)
    motor: str = SIM_DEVICE
    uwb: str = SIM_DEVICE

    @field_validator("id")
    @classmethod
    def _id_ok(cls, value: str) -> str:
        return _check_id(value, "robot id")

    @field_validator("motor", "uwb")
    @classmethod
    def _device_ok(cls, value: str) -> str:
        return _check_device(value)


class Link(BaseModel):
    """One ``[[links]]`` table: robot ``to`` uses robot ``from``'s state with this weight."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    from_: str = Field(alias="from")
    to: str
    weight: Positive = 1.0
    delay: NonNegative = 0.0
    both_ways: Annotated[bool, Strict()] = False


class Anchor(BaseModel):
    """One UWB anchor: its id, surveyed position (m) and, optionally, its 16-bit UWB
    address (how a tag names it in its ranges; without it ranges are matched to
    anchors by the position the tag reports)."""

    model_config = _MODEL_CONFIG

    id: str
    pos: Vec3
    address: Annotated[int, Strict(), Field(ge=0, le=0xFFFF)] | None = None

    @field_validator("id")
    @classmethod
    def _id_ok(cls, value: str) -> str:
        if not value.strip():
            raise _fail("anchor id must not be empty")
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
            raise _fail(f"{len(value)} anchor(s) given; at least 3 are needed to locate a tag")
        first: dict[str, int] = {}
        addresses: dict[int, int] = {}
        for i, anchor in enumerate(value):
            if anchor.id in first:
                raise _fail(
                    f"duplicate anchor id {anchor.id!r} (also uwb.anchors[{first[anchor.id]}])",
                    i,
                    "id",
                )
            first[anchor.id] = i
            if anchor.address is not None:
                if anchor.address in addresses:
                    raise _fail(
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
        raise _fail('must not be empty; give a file path, e.g. "certs/{id}.pem"')
    if "\0" in value:
        raise _fail(f"{_show(value)} contains a NUL character; give a file path")
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(value) if f is not None]
        bad = [f for f in fields if f != "id"]
        value.format(id="x")
    except (ValueError, IndexError, KeyError):
        bad = ["?"]
    if bad:
        raise _fail(
            f"{_show(value)} has a placeholder other than {IDENTITY_PLACEHOLDER}; "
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
                raise _fail(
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
                raise _fail(str(err), i) from None
            if name in first:
                raise _fail(f"{name!r} is listed twice (also [{first[name]}]); list it once", i)
            first[name] = i
        return value

    @model_validator(mode="after")
    def _security_consistent(self) -> Self:
        given = self.model_fields_set
        wanted = _KEYS_OF.get(self.security, ())
        for name in _PATH_KEYS:
            if name in given and getattr(self, name) is not None and name not in wanted:
                owner = next(m for m, keys in _KEYS_OF.items() if name in keys)
                raise _fail(
                    f"{name} is for security = {owner!r}, but security is "
                    f"{self.security!r}, so it would be ignored; set security = {owner!r} "
                    f"or remove {name}",
                    name,
                )
        for name in wanted:
            if name != "dictionary" and getattr(self, name) is None:
                raise _fail(
                    f"security = {self.security!r} needs {name}; add {name} = "
                    f"{_EXAMPLE[name]}",
                    name,
                )
        if self.security == "tls":
            for where in ("connect", "listen"):
                for i, endpoint in enumerate(getattr(self, where)):
                    proto = endpoint.split("/", 1)[0]
                    if proto not in _ENCRYPTED_PROTOCOLS:
                        raise _fail(
                            f"{endpoint!r} is not encrypted, and security = 'tls' refuses "
                            f"every other protocol; write 'tls/{endpoint.split('/', 1)[1]}'",
                            where,
                            i,
                        )
        if self.acl and self.security == "none":
            raise _fail(
                "acl = true needs identities Zenoh has checked; set security = 'tls' "
                "(or 'usrpwd'), or remove acl",
                "acl",
            )
        both = set(self.operators) & set(self.routers)
        if both:
            name = sorted(both)[0]
            raise _fail(
                f"{name!r} is both an operator and a router; give each identity one role",
                "routers",
                self.routers.index(name),
            )
        return self


class SafetySection(BaseModel):
    """``[safety]``: the agent's limits and its stop conditions (all on by default).

    ``room`` is the geofence ``[[x_min, y_min], [x_max, y_max]]`` (m); left out, it is the
    anchors' footprint. A robot's centre is kept ``fence_margin`` inside it and centres
    ``min_separation`` apart: the velocity towards a wall or another robot is capped so the
    robot can still brake to zero at ``max_accel`` before reaching the limit.
    ``start_together``: a robot first moves only once every robot of the fleet reports
    itself ready, so that no robot builds up a velocity the held ones do not balance
    (which would leave the whole formation drifting).
    ``arming``: what an agent does with the stability verdict on the delays the fleet
    measures while it runs (:mod:`fleet.runtime.arming`): ``"strict"`` does not start, and
    holds, while the measured delays are outside the margin; ``"warn"`` only logs;
    ``"off"`` (the default) computes nothing.
    """

    model_config = _MODEL_CONFIG

    max_speed: Annotated[Number, Field(gt=0, le=1.2)] = 0.5
    max_accel: Positive = 1.0
    neighbour_stale_s: Positive = 0.5
    uwb_stale_s: Positive = 1.0
    motor_stale_s: Positive = 0.5
    min_separation: NonNegative = 0.3
    fence_margin: NonNegative = 0.25
    room: tuple[Vec2, Vec2] | None = None
    start_together: Annotated[bool, Strict()] = True
    # off by default: each agent computes the whole fleet's verdict, ~0.06 s of CPU per
    # verdict for 4 robots, 0.25 s for 8, 0.9 s for 16 (it grows as n^3)
    arming: Literal["strict", "warn", "off"] = "off"

    @field_validator("room")
    @classmethod
    def _room_ok(cls, value: tuple[Vec2, Vec2] | None) -> tuple[Vec2, Vec2] | None:
        if value is not None:
            (x0, y0), (x1, y1) = value
            if not (x0 < x1 and y0 < y1):
                raise _fail(
                    f"room {_show(value)} is empty; write [[x_min, y_min], [x_max, y_max]] "
                    "with x_min < x_max and y_min < y_max"
                )
        return value


class SurveySection(BaseModel):
    """``[survey]``: how ``fleet ping`` reads its measurements (:mod:`fleet.ops.ping_report`).

    ``delay_estimate``: the one-way delay a link's tau is built on: ``"rtt"`` the whole
    round trip (conservative: covers any asymmetry; the paper's reading), ``"half_rtt"``
    (right on symmetric links only), ``"clock"`` (t4 - t3: only for clocks synchronised
    externally, by chrony or PTP, or one host).
    """

    model_config = _MODEL_CONFIG

    delay_estimate: Literal["rtt", "half_rtt", "clock"] = "rtt"
    samples: Annotated[int, Strict(), Field(ge=1, le=1000)] = 20
    rate_hz: Annotated[Number, Field(gt=0, le=200)] = 25.0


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

    @field_validator("robots")
    @classmethod
    def _some_robots(cls, value: tuple[Robot, ...]) -> tuple[Robot, ...]:
        if not value:
            raise _fail('no robots; add at least one [[robots]] table with an id, e.g. id = "r1"')
        return value

    @model_validator(mode="after")
    def _cross_check(self) -> Self:
        first: dict[str, int] = {}
        for i, robot in enumerate(self.robots):
            if robot.id in first:
                raise _fail(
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
                    raise _fail(
                        f"unknown robot id {rid!r}{hint}; the robots are {_list_ids(ids)}",
                        "links",
                        i,
                        key,
                    )
            if link.from_ == link.to:
                raise _fail(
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
                    raise _fail(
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
            raise _fail(
                f"a fence margin of {margin!r} m leaves nothing of {where} "
                f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}]; make fence_margin smaller"
                + ("" if given else " or give [safety] room"),
                "safety",
                "fence_margin",
            )
        return self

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
        """This config with other gains; bad gains raise :class:`ConfigError`."""
        gains = _validate(Gains, {"k1": float(k1), "k2": float(k2)}, "with_gains", ("gains",))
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


# -- reading ----------------------------------------------------------------------------


def load_config(path: str | os.PathLike[str]) -> FleetConfig:
    """Read and check a ``fleet.toml``; every problem raises one :class:`ConfigError`."""
    source = os.fspath(path)
    try:
        with open(source, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise ConfigError(
            source, "", "no such file; check the path (examples/ has fleet.toml files)"
        ) from None
    except IsADirectoryError:
        raise ConfigError(
            source, "", "is a directory; give the path of a fleet.toml file"
        ) from None
    except PermissionError:
        raise ConfigError(source, "", "permission denied; make the file readable") from None
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            source, "", f"not UTF-8 text (bad byte at offset {exc.start}); save it as UTF-8"
        ) from None
    return parse_config(text, source)


def parse_config(text: str, source: str = "<string>") -> FleetConfig:
    """Parse and check the TOML text of a ``fleet.toml``; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        m = _TOML_AT_RE.fullmatch(message)
        if m is None:
            raise ConfigError(source, "", f"TOML syntax error: {message}") from None
        raise ConfigError(
            source,
            f"line {m['line']}",
            f"TOML syntax error: {m['msg']} (column {m['col']})",
        ) from None
    return config_from_dict(data, source)


def config_from_dict(data: Mapping[str, Any], source: str) -> FleetConfig:
    """Check already-parsed data (as :func:`tomllib.loads` returns it)."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, "", f"expected a table of settings, got {_kind(data)}")
    return _validate(FleetConfig, dict(data), source)


_M = typing.TypeVar("_M", bound=BaseModel)


def _validate(
    model: type[_M], data: dict[str, Any], source: str, prefix: tuple[str | int, ...] = ()
) -> _M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise _convert(exc, model, source, prefix) from None


# -- turning pydantic's errors into ConfigError -------------------------------------------


def _convert(
    exc: ValidationError, model: type[BaseModel], source: str, prefix: tuple[str | int, ...]
) -> ConfigError:
    err = exc.errors(include_url=False)[0]
    loc: tuple[str | int, ...] = tuple(err["loc"])
    ctx = err.get("ctx") or {}
    if err["type"] == _ERROR_TYPE:
        loc += tuple(ctx.get("at", ()))
        reason = str(ctx["reason"])
    else:
        reason = _describe(err["type"], err["msg"], err.get("input"), ctx, loc, model)
    return ConfigError(source, _dotted(prefix + loc), reason)


_HINTS = {
    "weight": "to drop a link, delete its [[links]] table",
    "delay": "delays are in seconds",
    "k1": "gains must be positive",
    "k2": "gains must be positive",
}


def _describe(
    kind: str,
    msg: str,
    value: Any,
    ctx: Mapping[str, Any],
    loc: tuple[str | int, ...],
    model: type[BaseModel],
) -> str:
    last = loc[-1] if loc else ""
    hint = _HINTS.get(last, "") if isinstance(last, str) else ""
    got = f"got {_kind(value)} {_show(value)}"
    if kind == "extra_forbidden":
        parent = _model_at(model, loc[:-1])
        allowed = [f.alias or name for name, f in parent.model_fields.items()] if parent else []
        reason = f"unknown key {str(last)!r}"
        close = difflib.get_close_matches(str(last), allowed, n=1)
        if close:
            reason += f" (did you mean {close[0]!r}?)"
        if allowed:
            reason += f"; the keys allowed here are {', '.join(allowed)}"
        return reason
    if kind == "missing":
        if loc == ("robots",):
            return 'missing; add at least one [[robots]] table with an id, e.g. id = "r1"'
        return f"required key {str(last)!r} is missing; add it"
    if kind in ("float_type", "float_parsing", "int_type"):
        return f"expected a number, {got}"
    if kind == "finite_number":
        return f"must be a finite number, got {_show(value)}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {
            "greater_than": "greater than",
            "greater_than_equal": "at least",
            "less_than": "less than",
            "less_than_equal": "at most",
        }[kind]
        limit = next(iter(ctx.values()), "?")
        if isinstance(limit, float) and limit.is_integer():
            limit = int(limit)
        reason = f"must be {op} {limit}, got {_show(value)}"
        return f"{reason}; {hint}" if hint else reason
    if kind == "string_type":
        return f"expected a string, {got}"
    if kind == "bool_type":
        return f"expected true or false, {got}"
    if kind == "literal_error":
        return f"must be {ctx.get('expected', '?')}, got {_show(value)}"
    if kind in ("tuple_type", "list_type"):
        return f"expected an array, {got}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"expected a table, {got}"
    first_line = msg.splitlines()[0] if msg else kind
    return f"{first_line}, {got}"


def _model_at(root: type[BaseModel], loc: tuple[str | int, ...]) -> type[BaseModel] | None:
    """The model class whose table sits at ``loc`` (array indices skipped), if any."""
    cls: type[BaseModel] | None = root
    for part in loc:
        if isinstance(part, int):
            continue
        if cls is None:
            return None
        fields = {(f.alias or name): f for name, f in cls.model_fields.items()}
        field = fields.get(part)
        if field is None:
            return None
        cls = _model_in(field.annotation)
    return cls


def _model_in(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    origin = typing.get_origin(annotation)
    if origin is Annotated or origin is tuple or origin is types.UnionType:
        for arg in typing.get_args(annotation):
            found = _model_in(arg)
            if found is not None:
                return found
    return None


def _dotted(loc: tuple[str | int, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            name = part if _BARE_KEY_RE.fullmatch(part) else _toml_str(part)
            out += f".{name}" if out else name
    return out


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "an array"
    if isinstance(value, Mapping):
        return "a table"
    return "a date/time" if hasattr(value, "isoformat") else type(value).__name__


def _show(value: Any) -> str:
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = _toml_str(value)
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(_show(v) for v in value) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{k} = {_show(v)}" for k, v in value.items()) + "}"
    else:
        text = str(value)
    return text if len(text) <= _SHOW_MAX else text[: _SHOW_MAX - 3] + "..."


# -- writing ------------------------------------------------------------------------------

_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _toml_str(value: str) -> str:
    out = []
    for ch in value:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_float(value: float) -> str:
    return repr(float(value))


def _toml_floats(values: Sequence[float]) -> str:
    return "[" + ", ".join(_toml_float(v) for v in values) + "]"


def _toml_strs(values: Sequence[str]) -> str:
    return "[" + ", ".join(_toml_str(v) for v in values) + "]"


def to_toml(cfg: FleetConfig) -> str:
    """A ``fleet.toml`` text for ``cfg``; :func:`parse_config` gives back an equal config."""
    f, g = cfg.fleet, cfg.gains
    lines = ["[fleet]", f"name = {_toml_str(f.name)}"]
    if f.prefix is not None:
        lines.append(f"prefix = {_toml_str(f.prefix)}")
    lines += [
        f"rate_hz = {_toml_float(f.rate_hz)}",
        f"noise_bound = {_toml_float(f.noise_bound)}",
        f"noise_floor = {_toml_float(f.noise_floor)}",
        f"self_delay = {_toml_str(f.self_delay)}",
        "",
        "[gains]",
        f"k1 = {_toml_float(g.k1)}",
        f"k2 = {_toml_float(g.k2)}",
    ]
    for r in cfg.robots:
        lines += [
            "",
            "[[robots]]",
            f"id = {_toml_str(r.id)}",
            f"offset = {_toml_floats(r.offset)}",
            f"start = {_toml_floats(r.start)}",
            f"start_vel = {_toml_floats(r.start_vel)}",
            f"motor = {_toml_str(r.motor)}",
            f"uwb = {_toml_str(r.uwb)}",
        ]
    for link in cfg.links:
        lines += [
            "",
            "[[links]]",
            f"from = {_toml_str(link.from_)}",
            f"to = {_toml_str(link.to)}",
            f"weight = {_toml_float(link.weight)}",
            f"delay = {_toml_float(link.delay)}",
            f"both_ways = {'true' if link.both_ways else 'false'}",
        ]
    lines += ["", "[uwb]", "anchors = ["]
    lines += [
        f"    {{id = {_toml_str(a.id)}, pos = {_toml_floats(a.pos)}"
        + ("" if a.address is None else f", address = 0x{a.address:04X}")
        + "},"
        for a in cfg.uwb.anchors
    ]
    z = cfg.zenoh
    lines += [
        "]",
        "",
        "[zenoh]",
        f"mode = {_toml_str(z.mode)}",
        f"connect = {_toml_strs(z.connect)}",
        f"listen = {_toml_strs(z.listen)}",
        f"security = {_toml_str(z.security)}",
    ]
    lines += [
        f"{name} = {_toml_str(value)}"
        for name in _PATH_KEYS
        if (value := getattr(z, name)) is not None
    ]
    lines += [
        f"acl = {'true' if z.acl else 'false'}",
        f"operators = {_toml_strs(z.operators)}",
        f"routers = {_toml_strs(z.routers)}",
    ]
    sf = cfg.safety
    lines += ["", "[safety]"]
    lines += [
        f"{name} = {_toml_float(getattr(sf, name))}"
        for name in SafetySection.model_fields
        if name not in ("room", "start_together", "arming")
    ]
    lines.append(f"start_together = {'true' if sf.start_together else 'false'}")
    lines.append(f"arming = {_toml_str(sf.arming)}")
    if sf.room is not None:
        lines.append(f"room = [{_toml_floats(sf.room[0])}, {_toml_floats(sf.room[1])}]")
    sv = cfg.survey
    lines += [
        "",
        "[survey]",
        f"delay_estimate = {_toml_str(sv.delay_estimate)}",
        f"samples = {sv.samples}",
        f"rate_hz = {_toml_float(sv.rate_hz)}",
    ]
    return "\n".join(lines) + "\n"
