"""``--foxglove``: the running fleet, live, in Foxglove (``fleet demo``, ``fleet monitor``).

:class:`LiveView` runs the Foxglove SDK's WebSocket server (``foxglove.start_server`` of
the ``foxglove-sdk`` package; clients speak the SDK's subprotocol ``foxglove.sdk.v1``, the
Foxglove WebSocket protocol's messages) on a :class:`~fleet.ops.monitor.FleetMonitor`,
and publishes what the monitor hears. Every channel is ``json`` with a ``jsonschema``
schema, as in the recordings, so that Foxglove's panels decode it and one layout
(``examples/foxglove_layout.json``) opens a live fleet and a recording alike:

=========================  ===========================  =========  ===============================
topic                      schema                       rate       what
=========================  ===========================  =========  ===============================
``/poses``                 ``foxglove.PosesInFrame``    10 Hz      every robot's latest position
``/tf``                    ``foxglove.FrameTransforms`` 10 Hz      ``world -> <id>`` per robot
``<prefix>/<id>/pose``     ``omnifleet.State``          as sent    each robot's State, as it comes
``<prefix>/<id>/diag``     ``omnifleet.Diag``           1 Hz       the agent's diag (link ages,
                                                                   safety state, hold reason)
``/scene``                 ``foxglove.SceneUpdate``     10 Hz      the room, the fence, robots,
                                                                   formation targets, links
``/fleet/monitor``         ``omnifleet.MonitorSnapshot`` 1 Hz      the monitor's snapshot: the
                                                                   verdict, each link's tau, age
                                                                   at use, delay and share, the
                                                                   formation error, every robot's
                                                                   safety state and hold reason
=========================  ===========================  =========  ===============================

``/poses``, ``/tf`` and the per-robot topics are the recordings' layout, built by the same
functions (:mod:`fleet.recording.mcap_layout`): the same topics, frames and JSON. The poses
are the agents' 10 Hz poses (dead-reckoned: 4-10 a second each), not their full-rate
States, as the monitor takes them.

The scene, in frame ``world``: the room (``[safety] room`` or the anchors' footprint) and
the fence inside it (``fence_margin``) as lines; each robot a disc of diameter
``min_separation`` (two discs touch at the separation limit), green while driving, yellow
on hold (labelled with the hold reason), grey while silent or stale; its formation
target, a faint disc at its offset from the fleet's current centre (the mean of
``x_j - F_j`` over the robots seen: where the formation would put it now), with a line to
it; each directed link a line from sender to receiver, moved 4 cm to its right so that
the two directions of a pair show apart, coloured by the monitor's rule
(:func:`~fleet.ops.monitor.colour_of` of the link's share of the margin: green, yellow,
red, grey while unmeasured) and labelled with its tau.

The server never slows the fleet:

* it takes its data from the monitor's own subscriptions (the poses and the diags),
  through taps that only append to a bounded queue on Zenoh's thread; when this view's
  thread falls behind, the oldest are dropped and counted (``tap_drops``);
* one thread publishes (10 Hz); nothing is built for a channel that no client
  subscribes to, so a view nobody watches costs a wake-up;
* the SDK keeps at most ``backlog`` messages per client (:func:`backlog_for`: a second
  of them) and drops the oldest when a client does not read (its
  ``message_backlog_size``): a log call never waits for a client. The kernel's send
  buffer would otherwise come before that queue (Linux grows it to megabytes: a client
  that stopped reading for 10 s found 90 % of them waiting), so the server's sockets
  keep at most :data:`UNSENT_LIMIT_BYTES` unsent (``TCP_NOTSENT_LOWAT``,
  :mod:`fleet.net.unsent_limit`) and the rest waits where the SDK can drop it;
* in ``fleet demo`` the view's own monitor judges at nice 10 (:data:`VERDICT_NICE`,
  :meth:`LiveView.on_bus`), moved ages every 5 s (:data:`VIEW_VERDICT_EVERY_S`): the
  as-built verdict, about 0.4 s of CPU each time and by far the view's largest cost,
  takes the CPU the fleet leaves first;
* the agents are other processes: what the view costs them is this process's CPU on
  the same cores, measured (``tools/bench/bench_live_view.py``).

Security: the server has no authentication and no TLS. It binds to loopback unless
told otherwise; :func:`exposure_note` is the one line the commands print when it
does not.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import logging
import math
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final, Self

import foxglove
import numpy as np
from foxglove.websocket import ChannelView, Client, ServerListener

from firmware_iface.threads import ThreadRunner
from fleet.config import FleetConfig
from fleet.control.safety import Fence
from fleet.errors import FleetError
from fleet.net.bus import Bus
from fleet.net.diag import RingStats
from fleet.net.messages import State
from fleet.net.unsent_limit import limit_unsent
from fleet.ops.monitor import STALE_S, FleetMonitor
from fleet.recording.mcap_layout import (
    JSON,
    POSE_FRESH_S,
    POSES_PERIOD_S,
    POSES_TOPIC,
    TF_TOPIC,
    WORLD_FRAME,
    foxglove_time,
    frame_transforms,
    json_bytes,
    poses_in_frame,
    schema_bytes,
    schema_for_key,
)
from fleet.runtime.loop import POSE_RATE_HZ

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "MONITOR_TOPIC",
    "SCENE_TOPIC",
    "SCHEMAS",
    "LiveView",
    "SceneGeometry",
    "backlog_for",
    "check_listen",
    "exposure_note",
    "is_loopback",
    "scene_update",
    "url_of",
    "view_snapshot",
    "without_nulls",
]

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 8765
SCENE_TOPIC: Final = "/scene"
MONITOR_TOPIC: Final = "/fleet/monitor"
JSONSCHEMA: Final = "jsonschema"
TAP_QUEUE: Final = 4096  # poses and diags waiting for the view's thread
SNAPSHOT_EVERY_S: Final = 1.0
# a few of this view's messages (a scene is ~5 KB): a slow client is behind by about the
# SDK's backlog, a second, not by what the kernel would hold
UNSENT_LIMIT_BYTES: Final = 16 * 1024
VERDICT_NICE: Final = 10  # CFS weight 110 against a nice-0 task's 1024
# the demo's view judges moved ages every 5 s, not every second: judged every second
# (some link's mean age moves by 1 ms almost every second) its verdicts took 0.52-0.75
# cores of a quiet 2-core machine
VIEW_VERDICT_EVERY_S: Final = 5.0
LINK_SHIFT_M: Final = 0.04  # a link's line, moved to its right: both directions show
DYNAMIC_LIFETIME_S: Final = 2  # an entity not sent again for this long disappears
_WORK_WINDOW: Final = 600  # ticks of the view's own timing kept for stats()

_COLOURS: Final[dict[str, tuple[float, float, float, float]]] = {
    "green": (0.18, 0.75, 0.25, 1.0),
    "yellow": (0.95, 0.75, 0.1, 1.0),
    "red": (0.9, 0.15, 0.15, 1.0),
    "unknown": (0.6, 0.6, 0.6, 1.0),
}
_STATE_COLOUR: Final = {"driving": "green", "hold": "yellow"}
_ROOM_RGBA: Final = (0.55, 0.55, 0.6, 1.0)
_FENCE_RGBA: Final = (0.95, 0.5, 0.1, 1.0)
_TARGET_ALPHA: Final = 0.3


# -- addresses -----------------------------------------------------------------------------


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or a name) is this machine's loopback only."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if host.lower() == "localhost":
        return True
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False  # the server will say it cannot listen there
    return bool(infos) and all(
        ipaddress.ip_address(info[4][0]).is_loopback for info in infos
    )


def url_of(host: str, port: int) -> str:
    """The ``ws://`` address a Foxglove client connects to."""
    shown = f"[{host}]" if ":" in host else host
    return f"ws://{shown}:{port}"


def exposure_note(host: str, port: int) -> str | None:
    """The one line to print when the server binds beyond loopback; None on loopback."""
    if is_loopback(host):
        return None
    return (f"the Foxglove view listens on {url_of(host, port)}, beyond this machine: "
            "anyone who reaches that address can watch the fleet (no authentication, no TLS)")


def check_listen(host: str, port: int) -> None:
    """Raise :class:`FleetError` now if nothing can listen on ``host:port`` (a port in
    use, an unknown host), so that a command fails before it starts a fleet."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise FleetError(f"--foxglove {host}:{port}: unknown host ({exc.strerror}); "
                         "give an address of this machine, e.g. 127.0.0.1") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise FleetError(f"--foxglove {host}:{port}: cannot listen ({exc.strerror}); "
                             "give a free port, e.g. --foxglove 8766") from None


# -- schemas -------------------------------------------------------------------------------

_NUM: Final = {"type": "number"}
_INT: Final = {"type": "integer"}
_STR: Final = {"type": "string"}
_BOOL: Final = {"type": "boolean"}
# Foxglove reads a JSON schema into its message definitions (for message paths, plots and
# tables) and accepts a subset of JSON Schema only: one "type" per field (no ["number",
# "null"]), arrays with typed "items" (no arrays of arrays), enumerations of integers as
# "oneOf" of numeric "const"s; a channel whose schema is outside it is not read at all
# (Lichtblick: "Failed to parse channel schema on /fleet/monitor"). So the schemas here
# stay inside that subset, and what may be null is not sent: :func:`without_nulls`
# drops those keys, and the schemas list them as optional (not "required").
class _Optional(dict[str, Any]):
    """A property :func:`_obj` leaves out of "required" (the view omits it when null)."""


def _opt(schema: Mapping[str, Any]) -> _Optional:
    return _Optional(schema)


def _obj(props: Mapping[str, Any]) -> dict[str, Any]:
    return {"type": "object", "properties": {k: dict(v) for k, v in props.items()},
            "required": [k for k, v in props.items() if not isinstance(v, _Optional)]}


def _array(items: Mapping[str, Any], **bounds: int) -> dict[str, Any]:
    return {"type": "array", "items": dict(items), **{f"{k}Items": v for k, v in bounds.items()}}


def _enum_int(**names: int) -> dict[str, Any]:
    return {"type": "integer", "oneOf": [{"title": k, "const": v} for k, v in names.items()]}


def view_snapshot(snap: Mapping[str, Any]) -> dict[str, Any]:
    """The monitor's snapshot as the view sends it: without its nulls, and with
    ``robot_rows``, the ``robots`` map as a list of rows that carry their ``id`` (a
    Foxglove table shows a row per element of a list, a map as one row of objects)."""
    out: dict[str, Any] = without_nulls(dict(snap))
    out["robot_rows"] = [{"id": rid, **row} for rid, row in out.get("robots", {}).items()]
    return out


def without_nulls(obj: Any) -> Any:
    """``obj`` with every map's null values left out (recursively): the schemas here
    cannot say "a number or null", so a null is sent as an absent key."""
    if isinstance(obj, dict):
        return {k: without_nulls(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [without_nulls(v) for v in obj]
    return obj


_OPT_NUM: Final = _opt(_NUM)
_OPT_STR: Final = _opt(_STR)
_OPT_BOOL: Final = _opt(_BOOL)
_TIME: Final = _obj({"sec": _INT, "nsec": _INT})
_XYZ: Final = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_POSE: Final = _obj({"position": _XYZ, "orientation": _obj(
    {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})})
_RGBA: Final = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_NONE: Final = _array({"type": "object"}, max=0)  # primitives this view never sends

# The part of foxglove.SceneUpdate this view sends (the official schema has more
# primitives, arrows to models: here always empty arrays).
_SCENE_SCHEMA: Final = {
    "title": "foxglove.SceneUpdate",
    "description": "The room, fence, robots, formation targets and links (fleet.ops.live_view)",
    **_obj({
        "deletions": _array(_obj({"timestamp": _TIME,
                                  "type": _enum_int(MATCHING_ID=0, ALL=1), "id": _STR})),
        "entities": _array(_obj({
            "timestamp": _TIME,
            "frame_id": _STR,
            "id": _STR,
            "lifetime": _TIME,
            "frame_locked": _BOOL,
            "metadata": _array(_obj({"key": _STR, "value": _STR})),
            "arrows": _NONE,
            "cubes": _NONE,
            "spheres": _NONE,
            "cylinders": _array(_obj({
                "pose": _POSE, "size": _XYZ, "bottom_scale": _NUM, "top_scale": _NUM,
                "color": _RGBA})),
            "lines": _array(_obj({
                "type": _enum_int(LINE_STRIP=0, LINE_LOOP=1, LINE_LIST=2),
                "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL,
                "points": _array(_XYZ), "color": _RGBA, "colors": _array(_RGBA),
                "indices": _array(_INT)})),
            "triangles": _NONE,
            "texts": _array(_obj({
                "pose": _POSE, "billboard": _BOOL, "font_size": _NUM,
                "scale_invariant": _BOOL, "color": _RGBA, "text": _STR})),
            "models": _NONE,
        })),
    }),
}

_COLOUR: Final = {"type": "string", "enum": ["green", "yellow", "red", "unknown"]}
_LINK: Final = _obj({
    "from": _STR, "to": _STR, "configured_s": _NUM, "tau_ms": _OPT_NUM, "age_ms": _OPT_NUM,
    "delay_ms": _OPT_NUM, "share": _OPT_NUM, "uniform_share": _OPT_NUM,
    "colour_share": _OPT_NUM, "colour": _COLOUR,
})
_PAIR: Final = _opt(_array(_NUM, min=2, max=2))
_ROBOT: Final = _obj({
    "pos": _PAIR, "vel": _PAIR,
    "state": {"type": "string", "enum": ["driving", "hold", "silent", "stale"]},
    "reason": _STR, "why": _OPT_STR, "drove": _OPT_BOOL, "safety_stops": _opt(_INT),
    "arming": _opt({"type": "object"}),
    "jitter_p99_ms": _OPT_NUM, "processing_p99_ms": _OPT_NUM,
    "diag_age_s": _OPT_NUM, "pose_age_s": _OPT_NUM,
})
_MONITOR_SCHEMA: Final = {
    "title": "omnifleet.MonitorSnapshot",
    "description": "fleet monitor's snapshot once a second (fleet.ops.monitor.FleetMonitor"
    ".snapshot, its null values left out): the verdict on the measured delays, every "
    "link's tau, age at use, delay and share of the margin, the formation error, every "
    "robot's safety state",
    **_obj({
        "fleet": _STR, "prefix": _STR, "t_ns": _INT, "uptime_s": _NUM,
        # a map by robot id: Foxglove reads its values by path (robots.r1.state)
        "robots": {"type": "object", "additionalProperties": _ROBOT},
        "robot_rows": _array({**_ROBOT, "properties": {"id": _STR, **_ROBOT["properties"]},
                              "required": ["id", *_ROBOT["required"]]}),
        "links": _array(_LINK),
        "formation": _obj({"error_m": _OPT_NUM, "velocity_spread_mps": _OPT_NUM,
                           "missing": _array(_STR)}),
        "verdict": _obj({
            "stable": _OPT_BOOL, "delay_input": _STR, "plant": _STR,
            "delay_scale_margin": _OPT_NUM, "share": _OPT_NUM, "exact_tau_max": _OPT_NUM,
            "rightmost_real": _OPT_NUM, "colour": _STR,
            "unmeasured": _array(_STR), "reason": _STR,
            "age_s": _OPT_NUM, "verdicts": _INT,
            "judged": _opt(_array(_obj({"from": _STR, "to": _STR, "age_ms": _NUM})))}),
        "silent": _array(_STR),
        "unmeasured": _array(_STR),
        "drops": {"type": "object", "additionalProperties": _INT},
    }),
}

# The schemas of this view's own topics; the others are mcap_layout's (the recordings').
SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    "foxglove.SceneUpdate": _SCENE_SCHEMA,
    "omnifleet.MonitorSnapshot": _MONITOR_SCHEMA,
}


def backlog_for(robots: int) -> int:
    """Messages the SDK keeps for one client before it drops the oldest: one second of
    this view at most (/poses, /tf and /scene at 10 Hz, up to 10 poses and a diag per
    robot, the snapshot), so that a client that falls behind is at most about a second
    behind (and what its socket buffers hold), never more."""
    return int(3 / POSES_PERIOD_S + robots * (POSE_RATE_HZ + 1) + 1)


def _schema(name: str) -> foxglove.Schema:
    data = json_bytes(SCHEMAS[name]) if name in SCHEMAS else schema_bytes(name)
    return foxglove.Schema(name=name, encoding=JSONSCHEMA, data=data)


# -- the scene -----------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneGeometry:
    """What of a fleet's config the scene draws: the room, the fence, the discs' size,
    each robot's formation offset and the directed links."""

    room: tuple[tuple[float, float], tuple[float, float]]
    fence: tuple[tuple[float, float], tuple[float, float]]
    diameter_m: float
    offsets: dict[str, tuple[float, float]]
    links: tuple[tuple[str, str], ...]

    @classmethod
    def of(cls, cfg: FleetConfig) -> SceneGeometry:
        fence = Fence.from_room(cfg.room, cfg.safety.fence_margin)
        return cls(
            room=cfg.room,
            fence=(fence.lo, fence.hi),
            diameter_m=cfg.safety.min_separation,
            offsets={r.id: (float(r.offset[0]), float(r.offset[1])) for r in cfg.robots},
            links=tuple((d.source, d.target) for d in cfg.directed_links()),
        )


def _rgba(c: tuple[float, float, float, float], alpha: float | None = None) -> dict[str, float]:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3] if alpha is None else alpha}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _line(points: Sequence[tuple[float, float, float]], rgba: dict[str, float],
          thickness: float, kind: int = 0) -> dict[str, Any]:
    return {"type": kind, "pose": _pose(), "thickness": thickness, "scale_invariant": False,
            "points": [{"x": x, "y": y, "z": z} for x, y, z in points], "color": rgba,
            "colors": [], "indices": []}


def _disc(x: float, y: float, d: float, height: float, rgba: dict[str, float]) -> dict[str, Any]:
    return {"pose": _pose(x, y, height / 2), "size": {"x": d, "y": d, "z": height},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": rgba}


def _text(x: float, y: float, z: float, text: str, rgba: dict[str, float],
          size: float = 14.0) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size,
            "scale_invariant": True, "color": rgba, "text": text}


def _entity(t_ns: int, eid: str, lifetime_s: int, **parts: list[dict[str, Any]]
            ) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": foxglove_time(t_ns), "frame_id": WORLD_FRAME, "id": eid,
        "lifetime": {"sec": lifetime_s, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        e[kind] = parts.get(kind, [])
    return e


def _box(corners: tuple[tuple[float, float], tuple[float, float]]
         ) -> list[tuple[float, float, float]]:
    (x0, y0), (x1, y1) = corners
    return [(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)]


def scene_update(
    t_ns: int,
    geo: SceneGeometry,
    positions: Mapping[str, tuple[float, float]],
    snapshot: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """The ``/scene`` message (module doc) for robots at ``positions`` (id -> x, y; the
    robots left out are not drawn), their states and the links' colours from the
    monitor's ``snapshot`` (None before the first: everything grey)."""
    robots: Mapping[str, Any] = snapshot["robots"] if snapshot else {}
    links = {(lk["from"], lk["to"]): lk for lk in snapshot["links"]} if snapshot else {}
    d = geo.diameter_m
    ents = [
        _entity(t_ns, "room", 0, lines=[_line(_box(geo.room), _rgba(_ROOM_RGBA), 0.03, 1)]),
        _entity(t_ns, "fence", 0, lines=[_line(_box(geo.fence), _rgba(_FENCE_RGBA), 0.015, 1)]),
    ]
    for rid, (x, y) in positions.items():
        r = robots.get(rid, {})
        state = r.get("state", "silent")
        colour = _COLOURS[_STATE_COLOUR.get(state, "unknown")]
        label = rid if state == "driving" else (
            f"{rid}: hold: {r.get('reason') or '?'}" if state == "hold" else f"{rid}: {state}")
        ents.append(_entity(
            t_ns, f"robot/{rid}", DYNAMIC_LIFETIME_S,
            cylinders=[_disc(x, y, d, 0.12, _rgba(colour))],
            texts=[_text(x, y, 0.3, label, _rgba(colour))],
        ))
    seen = [r for r in positions if r in geo.offsets]
    if seen:
        # where the formation would put each robot now: its offset from the fleet's
        # current centre (the mean of x_j - F_j over the robots seen)
        cx = float(np.mean([positions[r][0] - geo.offsets[r][0] for r in seen]))
        cy = float(np.mean([positions[r][1] - geo.offsets[r][1] for r in seen]))
        grey = _rgba(_COLOURS["unknown"], 0.8)
        for rid in seen:
            tx, ty = cx + geo.offsets[rid][0], cy + geo.offsets[rid][1]
            x, y = positions[rid]
            ents.append(_entity(
                t_ns, f"target/{rid}", DYNAMIC_LIFETIME_S,
                cylinders=[_disc(tx, ty, d, 0.01, _rgba(_COLOURS["unknown"], _TARGET_ALPHA))],
                lines=[_line([(x, y, 0.005), (tx, ty, 0.005)], grey, 0.008)],
            ))
    for src, dst in geo.links:
        if src not in positions or dst not in positions:
            continue
        (x0, y0), (x1, y1) = positions[src], positions[dst]
        length = math.hypot(x1 - x0, y1 - y0)
        # to the right of src -> dst, so that dst -> src lies on the other side
        nx, ny = ((y1 - y0) / length, -(x1 - x0) / length) if length > 1e-9 else (0.0, 0.0)
        sx, sy = nx * LINK_SHIFT_M, ny * LINK_SHIFT_M
        lk = links.get((src, dst), {})
        rgba = _rgba(_COLOURS.get(lk.get("colour", "unknown"), _COLOURS["unknown"]))
        tau = lk.get("tau_ms")
        label = f"{src}->{dst} " + (f"{tau:.0f} ms" if isinstance(tau, int | float)
                                    else "unmeasured")
        ents.append(_entity(
            t_ns, f"link/{src}->{dst}", DYNAMIC_LIFETIME_S,
            lines=[_line([(x0 + sx, y0 + sy, 0.02), (x1 + sx, y1 + sy, 0.02)], rgba, 0.02)],
            texts=[_text(x0 + 0.6 * (x1 - x0) + 3 * sx, y0 + 0.6 * (y1 - y0) + 3 * sy, 0.05,
                         label, rgba, 11.0)],
        ))
    return {"deletions": [], "entities": ents}


# -- the server ----------------------------------------------------------------------------


@dataclass
class _Counts:
    published: dict[str, int] = field(default_factory=dict)
    tap_drops: int = 0
    ticks: int = 0
    late_ticks: int = 0  # a tick that began more than a period after its due time


class _Subscriptions(ServerListener):
    """The SDK's server listener: how many clients subscribe to each topic (called on the
    server's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_topic: dict[str, int] = {}
        self.clients_seen: set[int] = set()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.by_topic[channel.topic] = self.by_topic.get(channel.topic, 0) + 1
            self.clients_seen.add(int(client.id))

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.by_topic[channel.topic] = max(0, self.by_topic.get(channel.topic, 0) - 1)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in self.by_topic.items() if v}


class LiveView:
    """The Foxglove WebSocket server publishing a running fleet (module doc).

    ``LiveView(monitor, host, port).start()`` taps ``monitor`` (already started, or
    started by the caller) and serves on ``host:port`` (port 0: any free port, see
    :attr:`port`); :meth:`stop` ends the thread and the server (also as a context
    manager). :meth:`on_bus` makes the monitor too, on a bus already open (the demo's),
    and stops it with the view.
    """

    def __init__(
        self,
        monitor: FleetMonitor,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        backlog: int | None = None,
        rate_hz: float = 1.0 / POSES_PERIOD_S,
        owns_monitor: bool = False,
    ) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port {port} is not in 0-65535")
        self.monitor = monitor
        self.cfg = monitor.cfg
        self.host = host
        self._port = port
        self.backlog = backlog if backlog is not None else backlog_for(len(monitor.ids))
        self.period_s = 1.0 / rate_hz
        self._owns_monitor = owns_monitor
        self.geometry = SceneGeometry.of(self.cfg)
        self._queue: collections.deque[tuple[int, State | tuple[str, Mapping[str, Any]]]] = (
            collections.deque(maxlen=TAP_QUEUE))
        self._latest: dict[str, tuple[State, float]] = {}
        self._snapshot: dict[str, Any] | None = None
        self._counts = _Counts()
        self._work = RingStats(_WORK_WINDOW)
        self._subs = _Subscriptions()
        self._lock = threading.Lock()
        self._server: Any = None
        self._context: foxglove.Context | None = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._unsent_limited = 0
        self._runner = ThreadRunner("fleet-live-view", self._run, what="live view thread",
                                    logger=log)

    @classmethod
    def on_bus(cls, cfg: FleetConfig, bus: Bus, host: str = DEFAULT_HOST,
               port: int = DEFAULT_PORT) -> LiveView:
        """A view with a monitor of its own on ``bus`` (open; the caller closes it), its
        verdict thread niced (:data:`VERDICT_NICE`) and judging moved ages every
        :data:`VIEW_VERDICT_EVERY_S`: in ``fleet demo`` it shares the computer with the
        fleet, and the as-built verdict is ~0.4 s of CPU each time the ages move."""
        monitor = FleetMonitor(cfg, bus=bus, verdict_nice=VERDICT_NICE,
                               verdict_every_s=VIEW_VERDICT_EVERY_S)
        return cls(monitor, host, port, owns_monitor=True)

    # -- lifecycle ---------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The port the server listens on (the one given, or the one picked for 0)."""
        return int(self._server.port) if self._server is not None else self._port

    @property
    def url(self) -> str:
        return url_of(self.host, self.port)

    def start(self) -> Self:
        """Start the server, tap the monitor (starting it if it is this view's) and start
        the publishing thread; a port that cannot be had is a :class:`FleetError`."""
        # kept: the SDK's channels and server belong to it, and it ends with this object
        self._context = context = foxglove.Context()
        prefix = self.cfg.key_prefix
        topics = {POSES_TOPIC: "foxglove.PosesInFrame", TF_TOPIC: "foxglove.FrameTransforms",
                  SCENE_TOPIC: "foxglove.SceneUpdate", MONITOR_TOPIC: "omnifleet.MonitorSnapshot"}
        for rid in self.cfg.robot_ids:
            for kind in ("pose", "diag"):
                key = f"{prefix}/{rid}/{kind}"
                topics[key] = schema_for_key(key)
        for topic, schema in topics.items():
            self._channels[topic] = foxglove.Channel(
                topic, schema=_schema(schema), message_encoding=JSON, context=context)
        try:
            self._server = foxglove.start_server(
                name=f"omnifleet {self.cfg.fleet.name}", host=self.host, port=self._port,
                context=context, message_backlog_size=self.backlog,
                server_listener=self._subs)
        except RuntimeError as exc:
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise FleetError(f"--foxglove {self.host}:{self._port}: cannot listen ({reason}); "
                             "give a free port, e.g. --foxglove 8766") from None
        # the listening socket: each connection it accepts inherits the limit
        self._limit_unsent()
        try:
            if self._owns_monitor:
                self.monitor.start()
            self.monitor.pose_taps.append(self._on_pose)
            self.monitor.diag_taps.append(self._on_diag)
            self._runner.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Untap the monitor, end the thread (re-raising its crash) and the server; stop
        the monitor if it is this view's."""
        with contextlib.suppress(ValueError):
            self.monitor.pose_taps.remove(self._on_pose)
        with contextlib.suppress(ValueError):
            self.monitor.diag_taps.remove(self._on_diag)
        try:
            self._runner.stop(10.0)
        finally:
            server, self._server = self._server, None
            if server is not None:
                self._port = int(server.port)
                server.stop()
            if self._owns_monitor:
                self.monitor.stop()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- taps (Zenoh's threads: append and return) -------------------------------------

    def _tap(self, item: State | tuple[str, Mapping[str, Any]]) -> None:
        if len(self._queue) == TAP_QUEUE:
            self._counts.tap_drops += 1  # the deque drops the oldest
        self._queue.append((time.time_ns(), item))

    def _on_pose(self, state: State) -> None:
        self._tap(state)

    def _on_diag(self, robot: str, diag: Mapping[str, Any]) -> None:
        self._tap((robot, diag))

    # -- publishing (the view's thread) ------------------------------------------------

    def _log(self, topic: str, obj: Any, t_ns: int) -> None:
        self._channels[topic].log(json_bytes(obj), log_time=t_ns)
        published = self._counts.published
        published[topic] = published.get(topic, 0) + 1

    def _wanted(self, topic: str) -> bool:
        return self._channels[topic].has_sinks()

    def _drain(self) -> None:
        prefix = self.cfg.key_prefix
        while self._queue:
            rx_ns, item = self._queue.popleft()
            if isinstance(item, State):
                self._latest[item.id] = (item, time.monotonic())
                topic = f"{prefix}/{item.id}/pose"
                if self._wanted(topic):
                    self._log(topic, {"id": item.id, "seq": item.seq, "t_ns": item.t_ns,
                                      "pos": list(item.pos), "vel": list(item.vel),
                                      "ready": item.ready, "go_ns": item.go_ns}, rx_ns)
            else:
                robot, diag = item
                topic = f"{prefix}/{robot}/diag"
                if self._wanted(topic):
                    self._log(topic, diag, rx_ns)

    def _publish_fast(self) -> None:
        now = time.monotonic()
        fresh = {r: (s.pos[0], s.pos[1]) for r, (s, rx) in sorted(self._latest.items())
                 if now - rx <= POSE_FRESH_S}
        t_ns = time.time_ns()
        if fresh and self._wanted(POSES_TOPIC):
            self._log(POSES_TOPIC, poses_in_frame(t_ns, list(fresh.values())), t_ns)
        if fresh and self._wanted(TF_TOPIC):
            self._log(TF_TOPIC, frame_transforms(t_ns, fresh), t_ns)
        if self._wanted(SCENE_TOPIC):
            # a robot is drawn while its pose is younger than the monitor's STALE_S (grey
            # once the monitor calls it stale), so that one that fell silent stays in view
            shown = {r: (s.pos[0], s.pos[1]) for r, (s, rx) in sorted(self._latest.items())
                     if now - rx <= STALE_S}
            self._log(SCENE_TOPIC, scene_update(t_ns, self.geometry, shown, self._snapshot),
                      t_ns)

    def _limit_unsent(self) -> None:
        # also every second (_publish_snapshot), for a connection accepted before the
        # listener had the limit; the count says whether this platform has it at all
        n = limit_unsent(self.port, UNSENT_LIMIT_BYTES) if self._server is not None else 0
        with self._lock:
            self._unsent_limited = n

    def _publish_snapshot(self) -> None:
        self._limit_unsent()
        snap = self.monitor.snapshot()
        self._snapshot = snap
        if self._wanted(MONITOR_TOPIC):
            self._log(MONITOR_TOPIC, view_snapshot(snap), time.time_ns())

    def _run(self) -> None:
        period = self.period_s
        due = time.monotonic()
        next_snapshot = due
        while not self._runner.stop_event.wait(max(0.0, due - time.monotonic())):
            began = time.monotonic()
            if began - due > period:
                self._counts.late_ticks += 1
            due = max(due + period, began)  # keep the grid; skip what was missed
            try:
                self._drain()
                if began >= next_snapshot:
                    next_snapshot = max(next_snapshot + SNAPSHOT_EVERY_S, began)
                    self._publish_snapshot()
                self._publish_fast()
            except Exception:  # a bad message must not end the view
                log.exception("live view tick")
            with self._lock:
                self._counts.ticks += 1
                self._work.add(time.monotonic() - began)

    # -- what it did -------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Counts (messages published per topic, taps dropped, ticks and late ticks), the
        thread's work per tick (ms: p50, p99, max over the last 600 ticks), the clients'
        subscriptions per topic and how many clients ever subscribed."""
        with self._lock:
            work = self._work.values()
            counts = self._counts
            out: dict[str, Any] = {
                "published": dict(counts.published),
                "tap_drops": counts.tap_drops,
                "ticks": counts.ticks,
                "late_ticks": counts.late_ticks,
                "unsent_limit": {"bytes": UNSENT_LIMIT_BYTES, "sockets": self._unsent_limited},
            }
        p50, p99 = (np.percentile(work, [50, 99]) * 1e3) if work.size else (math.nan,) * 2
        out["work_ms"] = {"p50": float(p50), "p99": float(p99),
                          "max": float(work.max() * 1e3) if work.size else math.nan}
        out["subscriptions"] = self._subs.snapshot()
        out["clients_seen"] = len(self._subs.clients_seen)
        return out
