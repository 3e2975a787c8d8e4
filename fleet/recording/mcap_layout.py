"""The layout of the fleet's MCAP files: topics, encodings, schemas, metadata names.

Two kinds of file share it:

* a fleet recording (``fleet record``, :mod:`fleet.recording.recorder`), everything heard under
  the fleet prefix;
* an agent's own log (``fleet agent --log``, :mod:`fleet.recording.agent_log`), every control
  tick's inputs and outputs.

Fleet recording, per Zenoh key ``K`` heard (``<prefix>/<id>/state|pose|diag``, or any
other key under the prefix)::

    topic K          message encoding "json", the payload decoded and re-encoded as
                     JSON, with a jsonschema schema (Foxglove plots json channels;
                     msgpack ones open only in its raw-message view)
    topic raw/K      message encoding "msgpack", no schema: the exact bytes from the
                     wire, which replay publishes again, so nothing is lost in
                     translation
    /poses           foxglove.PosesInFrame: every robot's latest position, 10 Hz
    /tf              foxglove.FrameTransforms: world -> <id> for every robot, 10 Hz,
                     so Foxglove's 3D panel draws the formation
    /alive           liveliness: {"id", "alive"} when a robot's token comes or goes

The live view (``fleet demo/monitor --foxglove``, ``fleet.ops.live_view``) publishes
the same ``/poses``, ``/tf`` and per-key json topics to Foxglove over WebSocket, built
by the same functions here, so that one Foxglove layout opens both.

``log_time`` is the receive time at the recorder (ns since the epoch: its wall clock at
start, moved on by its monotonic clock, so a wall-clock step is no jump in the file);
``publish_time`` the sender's ``t_ns`` where the message has one (else log_time);
``sequence`` the sender's ``seq`` (0 without one).

Metadata records (MCAP's string -> string maps): ``fleet`` (the fleet.toml, robot ids,
prefix), ``gains``, ``laplacian`` and, at the end of each file, ``measured_delays`` and
``recorder`` (counts and drops); values that are not strings are JSON.

Agent log, for robot ``<id>``::

    agent/<id>/input     json, schema omnifleet.TickInput: time, own estimate, heading,
                         the neighbour States used (on the robot's clock), the other
                         robots' predicted positions, the hold reason of the sensing side
    agent/<id>/output    json, schema omnifleet.TickOutput: driving, reason, the law's
                         acceleration, the velocity command, guard actions, wheel speeds

with ``sequence`` = the tick number in both, and the metadata ``agent`` (fleet.toml,
robot id, the motor board's geometry): what ``fleet replay --check`` needs to run the
same controller again. JSON floats are Python's repr, which reads back to the same
float64, so a check can ask for bit-identical outputs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, Final

__all__ = [
    "ALIVE_TOPIC",
    "JSON",
    "MSGPACK",
    "POSES_PERIOD_S",
    "POSES_TOPIC",
    "POSE_FRESH_S",
    "RAW_PREFIX",
    "SCHEMAS",
    "TF_TOPIC",
    "WORLD_FRAME",
    "agent_topics",
    "foxglove_time",
    "frame_transforms",
    "json_bytes",
    "jsonable",
    "poses_in_frame",
    "schema_for_key",
]

JSON: Final = "json"
MSGPACK: Final = "msgpack"
JSONSCHEMA: Final = "jsonschema"
RAW_PREFIX: Final = "raw/"
POSES_TOPIC: Final = "/poses"
TF_TOPIC: Final = "/tf"
ALIVE_TOPIC: Final = "/alive"
WORLD_FRAME: Final = "world"
POSES_PERIOD_S: Final = 0.1  # /poses and /tf: 10 Hz
POSE_FRESH_S: Final = 1.0  # a robot unheard for longer is left out of /poses and /tf

_NUM: Final = {"type": "number"}
_INT: Final = {"type": "integer"}
_PAIR: Final = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_TIME: Final = {
    "type": "object",
    "properties": {"sec": _INT, "nsec": _INT},
    "required": ["sec", "nsec"],
}
_VECTOR3: Final = {
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
    "required": ["x", "y", "z"],
}
_QUATERNION: Final = {
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
    "required": ["x", "y", "z", "w"],
}
_NULLABLE_NUM: Final = {"type": ["number", "null"]}

SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    "omnifleet.State": {
        "title": "omnifleet.State",
        "description": "A robot's estimated state (DESIGN.md wire format); metres, m/s, "
        "t_ns on the sender's clock",
        "type": "object",
        "properties": {
            "id": {"type": "string"},
            "seq": _INT,
            "t_ns": _INT,
            "pos": _PAIR,
            "vel": _PAIR,
            "ready": {"type": "boolean"},
            "go_ns": _INT,
        },
        "required": ["id", "seq", "t_ns", "pos", "vel"],
    },
    "omnifleet.Diag": {
        "title": "omnifleet.Diag",
        "description": "An agent's diagnostics once a second (fleet.net.diag)",
        "type": "object",
        "properties": {
            "id": {"type": "string"},
            "seq": _INT,
            "t_ns": _INT,
            "loop": {"type": "object"},
            "neighbours": {"type": "object"},
            "safety": {"type": "object"},
        },
        "required": ["id"],
    },
    "omnifleet.Any": {
        "title": "omnifleet.Any",
        "description": "Anything else published under the fleet prefix, as decoded (a "
        "payload that is not a map as {\"value\": payload})",
        # an object, for Foxglove: it reads no channel whose schema has no "type" (the
        # message's fields are then read by path, not from this schema)
        "type": "object",
    },
    "omnifleet.Liveliness": {
        "title": "omnifleet.Liveliness",
        "type": "object",
        "properties": {"id": {"type": "string"}, "alive": {"type": "boolean"}},
        "required": ["id", "alive"],
    },
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame",
        "description": "An array of timestamped poses in a named coordinate frame",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "poses": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
                    "required": ["position", "orientation"],
                },
            },
        },
        "required": ["timestamp", "frame_id", "poses"],
    },
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms",
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {
            "transforms": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "parent_frame_id": {"type": "string"},
                        "child_frame_id": {"type": "string"},
                        "translation": _VECTOR3,
                        "rotation": _QUATERNION,
                    },
                    "required": [
                        "timestamp", "parent_frame_id", "child_frame_id", "translation",
                        "rotation",
                    ],
                },
            }
        },
        "required": ["transforms"],
    },
    "omnifleet.TickInput": {
        "title": "omnifleet.TickInput",
        "description": "One control tick's inputs (fleet.control.control_step.TickInput); t and "
        "neighbour times in s on the robot's monotonic clock",
        "type": "object",
        "properties": {
            "tick": _INT,
            "t": _NUM,
            "est": {"type": ["array", "null"], "items": _NUM, "minItems": 4, "maxItems": 4},
            "heading": _NUM,
            "neighbours": {
                "type": "object",
                "additionalProperties": {
                    "type": "array", "items": _NUM, "minItems": 5, "maxItems": 5,
                },
            },
            "others": {"type": "array", "items": _PAIR},
            "hold": {"type": "string"},
        },
        "required": ["tick", "t", "est", "heading", "neighbours", "others", "hold"],
    },
    "omnifleet.TickOutput": {
        "title": "omnifleet.TickOutput",
        "description": "One control tick's outputs (fleet.control.control_step.TickOutput)",
        "type": "object",
        "properties": {
            "tick": _INT,
            "driving": {"type": "boolean"},
            "reason": {"type": "string"},
            "u_law": {"type": ["array", "null"], "items": _NUM},
            "u": {"type": ["array", "null"], "items": _NUM},
            "v_cmd": {"type": ["array", "null"], "items": _NUM},
            "used": {"type": "array", "items": {"type": "string"}},
            "clamped": {"type": "array", "items": {"type": "string"}},
            "guard": {"type": "array", "items": {"type": "string"}},
            "nearest_m": _NULLABLE_NUM,
            "v": _PAIR,
            "omega": _NUM,
            "wheels": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
        },
        "required": ["tick", "driving", "reason", "v", "omega", "wheels"],
    },
}


def schema_for_key(key: str) -> str:
    """The schema name of the json channel of Zenoh key ``key``."""
    last = key.rsplit("/", 1)[-1]
    if last in ("state", "pose"):
        return "omnifleet.State"
    if last == "diag":
        return "omnifleet.Diag"
    return "omnifleet.Any"


def agent_topics(robot_id: str) -> tuple[str, str]:
    """The input and output topics of robot ``robot_id``'s agent log."""
    return f"agent/{robot_id}/input", f"agent/{robot_id}/output"


def foxglove_time(t_ns: int) -> dict[str, int]:
    """``t_ns`` (ns since the epoch) as Foxglove's ``{"sec", "nsec"}``."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


_IDENTITY: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def poses_in_frame(t_ns: int, positions: Sequence[tuple[float, float]]) -> dict[str, Any]:
    """The ``/poses`` message (``foxglove.PosesInFrame`` in :data:`WORLD_FRAME`): one pose
    per robot at ``positions`` (x, y in m, z = 0, no rotation: the State has no heading,
    and the agents hold theirs at 0)."""
    return {
        "timestamp": foxglove_time(t_ns),
        "frame_id": WORLD_FRAME,
        "poses": [
            {"position": {"x": x, "y": y, "z": 0.0}, "orientation": dict(_IDENTITY)}
            for x, y in positions
        ],
    }


def frame_transforms(t_ns: int, positions: Mapping[str, tuple[float, float]]) -> dict[str, Any]:
    """The ``/tf`` message (``foxglove.FrameTransforms``): ``world -> <id>`` for every
    robot of ``positions`` (id -> x, y), so that a 3D panel follows each robot's frame."""
    stamp = foxglove_time(t_ns)
    return {
        "transforms": [
            {
                "timestamp": dict(stamp),
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": rid,
                "translation": {"x": x, "y": y, "z": 0.0},
                "rotation": dict(_IDENTITY),
            }
            for rid, (x, y) in positions.items()
        ]
    }


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def jsonable(obj: Any) -> Any:
    """``obj`` with what JSON cannot hold replaced: bytes as hex strings, non-finite
    floats as null, non-string map keys as strings (a hostile payload may carry any)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, bytes | bytearray | memoryview):
        return bytes(obj).hex()
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    return str(obj)


def json_bytes(obj: Any) -> bytes:
    """Compact JSON of ``obj``; falls back to :func:`jsonable` for what JSON cannot hold."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError):
        return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False).encode()
