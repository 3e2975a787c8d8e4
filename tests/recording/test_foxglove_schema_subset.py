"""Every JSON schema the recordings and the live view advertise lies in the subset of
JSON Schema that Foxglove (and Lichtblick) read into message definitions.

A channel whose schema is outside it is not read at all: the viewer shows "Failed to
parse channel schema on /fleet/monitor" and its panels wait for a message forever (seen
in Lichtblick 1.x on the live view: a field typed ["number", "null"], an array without
typed items). The rules, as Lichtblick's schema reader applies them: the root and every
nested schema an object with "properties"; each property one "type" of boolean, string
(no contentEncoding but base64), number, integer, object or array, or a "oneOf" of
numeric "const"s (an enumeration); an array's "items" one typed schema, not an array.
The agents' own tick logs (omnifleet.TickInput/TickOutput) are left out: they are for
`fleet replay --check`, and hold arrays of pairs, which the viewers cannot describe.
"""

from __future__ import annotations

from typing import Any

import pytest

from fleet.ops.live_view import SCHEMAS as VIEW_SCHEMAS
from fleet.ops.live_view import without_nulls
from fleet.recording.mcap_layout import SCHEMAS as RECORDING_SCHEMAS

SCALARS = {"boolean", "string", "number", "integer"}
TICK_LOGS = {"omnifleet.TickInput", "omnifleet.TickOutput"}


def problems(schema: dict[str, Any], path: str = "") -> list[str]:
    """What a viewer would refuse in ``schema`` (an object's), by key path."""
    if schema.get("type") != "object":
        return [f"{path or '(root)'}: not an object ({schema.get('type')!r})"]
    out: list[str] = []
    for name, field in (schema.get("properties") or {}).items():
        where = f"{path}.{name}" if path else name
        if "oneOf" in field:
            if not all(isinstance(alt.get("const"), int | float) for alt in field["oneOf"]):
                out.append(f"{where}: oneOf of other than numeric consts")
            continue
        kind = field.get("type")
        if kind == "object":
            out += problems(field, where)
        elif kind == "array":
            items = field.get("items")
            if not isinstance(items, dict):
                out.append(f"{where}: an array without one items schema")
            elif items.get("type") == "object":
                out += problems(items, where + "[]")
            elif not isinstance(items.get("type"), str) or items["type"] not in SCALARS:
                out.append(f"{where}[]: item type {items.get('type')!r}")
            elif items.get("contentEncoding") is not None:
                out.append(f"{where}[]: contentEncoding in an array")
        elif not isinstance(kind, str) or kind not in SCALARS:
            out.append(f"{where}: type {kind!r}")
        elif field.get("contentEncoding") not in (None, "base64"):
            out.append(f"{where}: contentEncoding {field['contentEncoding']!r}")
    return out


@pytest.mark.parametrize("name", sorted(set(RECORDING_SCHEMAS) - TICK_LOGS))
def test_recording_schema_is_readable(name: str) -> None:
    assert problems(RECORDING_SCHEMAS[name]) == []


@pytest.mark.parametrize("name", sorted(VIEW_SCHEMAS))
def test_live_view_schema_is_readable(name: str) -> None:
    assert problems(VIEW_SCHEMAS[name]) == []


def test_the_checker_refuses_what_the_viewers_refused() -> None:
    bad = {"type": "object", "properties": {
        "tau_ms": {"type": ["number", "null"]},
        "arrows": {"type": "array", "maxItems": 0},
        "type": {"enum": [0, 1, 2]},
        "others": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "ok": {"type": "object", "properties": {"x": {"type": "number"}}},
    }}
    assert problems(bad) == [
        "tau_ms: type ['number', 'null']", "arrows: an array without one items schema",
        "type: type None", "others[]: item type 'array'"]
    assert problems({"title": "omnifleet.Any"}) == ["(root): not an object (None)"]


def test_without_nulls_leaves_out_null_keys_only() -> None:
    snap = {"a": None, "b": 0, "c": {"d": None, "e": [1, {"f": None, "g": False}]}}
    assert without_nulls(snap) == {"b": 0, "c": {"e": [1, {"g": False}]}}
