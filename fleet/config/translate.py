"""pydantic's validation errors as one :class:`~fleet.errors.ConfigError` naming the key.

The models' validators raise :func:`fail` with a finished reason (and, where the fault
lies deeper than the validated field, the rest of its location); every other pydantic
error is described here from its type. :func:`validate` checks data against a model
and raises the first error found as a ``ConfigError`` whose ``key`` is a dotted path
into the file, array entries counted from 0 (``links[2].from``).
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Mapping
from typing import Annotated, Any

import annotated_types
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from fleet.errors import ConfigError

__all__ = ["fail", "kind_of", "show", "validate"]

_ERROR_TYPE = "fleet_config"
_SHOW_MAX = 60
_BARE_KEY_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def fail(reason: str, *at: str | int) -> PydanticCustomError:
    """A validation error carrying a finished reason and a location below the validator's."""
    return PydanticCustomError(_ERROR_TYPE, "{reason}", {"reason": reason, "at": at})


_M = typing.TypeVar("_M", bound=BaseModel)


def validate(
    model: type[_M], data: dict[str, Any], source: str, prefix: tuple[str | int, ...] = ()
) -> _M:
    """``data`` checked as ``model``; the first problem raises one :class:`ConfigError`
    from ``source`` at ``prefix`` + the problem's location."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise _convert(exc, model, source, prefix) from None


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


# Why a bound is there, by key and by the side that was crossed ("low", "high"): the
# message then says what to do, not only what is allowed.
_METRES = "positions are in metres (1500 mm is 1.5)"
_GAINS_HIGH = "no robot accelerates that hard; the paper's gains are near 1"
_ZETA_HIGH = "zeta is the noise's gain on the coupling; the paper's is at most 2"
_HINTS: dict[tuple[str, str], str] = {
    ("weight", "low"): "to drop a link, delete its [[links]] table",
    ("weight", "high"): "weights multiply the gains; scale them down together",
    ("delay", "low"): "delays are in seconds",
    ("delay", "high"): "delays are in seconds (50 ms is 0.05)",
    ("k1", "low"): "gains must be positive",
    ("k2", "low"): "gains must be positive",
    ("k1", "high"): _GAINS_HIGH,
    ("k2", "high"): _GAINS_HIGH,
    ("rate_hz", "low"): "rates are in Hz, per second",
    ("noise_bound", "high"): _ZETA_HIGH,
    ("noise_floor", "high"): _ZETA_HIGH,
    ("start_vel", "low"): "velocities are in m/s; a robot's are capped at [safety] max_speed",
    ("start_vel", "high"): "velocities are in m/s; a robot's are capped at [safety] max_speed",
    **{(key, side): _METRES for key in ("offset", "start", "pos", "room")
       for side in ("low", "high")},
}
# The unit a range is in, for the keys whose name does not end in it (_s, _hz)
_UNITS = {
    "k1": "1/s²", "k2": "1/s", "delay": "s", "offset": "m", "start": "m", "pos": "m",
    "room": "m", "start_vel": "m/s", "max_speed": "m/s", "max_accel": "m/s²",
    "min_separation": "m", "fence_margin": "m",
}
_BOUND_KINDS = {
    "greater_than": ("greater than", "low"),
    "greater_than_equal": ("at least", "low"),
    "less_than": ("less than", "high"),
    "less_than_equal": ("at most", "high"),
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
    got = f"got {kind_of(value)} {show(value)}"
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
        return f"must be a finite number, got {show(value)}"
    if kind in _BOUND_KINDS:
        op, side = _BOUND_KINDS[kind]
        limit = next(iter(ctx.values()), "?")
        reason = f"must be {op} {_number(limit)}, got {show(value)}"
        # the key, or the [x, y] array a coordinate belongs to
        name = next((p for p in reversed(loc) if isinstance(p, str)), "")
        interval = _interval(_bounds_at(model, loc))
        if interval:
            unit = _UNITS.get(name) or ("s" if name.endswith("_s") else
                                        "Hz" if name.endswith("_hz") else "")
            reason += f" (allowed: {interval}{' ' + unit if unit else ''})"
        hint = _HINTS.get((name, side), "")
        return f"{reason}; {hint}" if hint else reason
    if kind == "string_type":
        return f"expected a string, {got}"
    if kind == "bool_type":
        return f"expected true or false, {got}"
    if kind == "literal_error":
        return f"must be {ctx.get('expected', '?')}, got {show(value)}"
    if kind in ("tuple_type", "list_type"):
        return f"expected an array, {got}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"expected a table, {got}"
    first_line = msg.splitlines()[0] if msg else kind
    return f"{first_line}, {got}"


def _number(value: Any) -> Any:
    """A limit as a message writes it: ``1000``, not ``1000.0``."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return int(value)
    return value


def _interval(bounds: dict[str, float]) -> str:
    """``(0, 1000]`` from both bounds of a range; "" unless it has both."""
    low = next((k for k in ("gt", "ge") if k in bounds), None)
    high = next((k for k in ("lt", "le") if k in bounds), None)
    if low is None or high is None:
        return ""
    return (
        f"{'(' if low == 'gt' else '['}{_number(bounds[low])}, "
        f"{_number(bounds[high])}{')' if high == 'lt' else ']'}"
    )


def _bounds_at(root: type[BaseModel], loc: tuple[str | int, ...]) -> dict[str, float]:
    """The bounds (``gt``, ``ge``, ``lt``, ``le``) of the number at ``loc`` under
    ``root``: a model's field, or an entry of a fixed-length array (``start[1]``)."""
    cls: type[BaseModel] | None = root
    annotation: Any = None
    metadata: list[Any] = []
    for part in loc:
        if isinstance(part, str):
            if cls is None:
                return {}
            fields = {(f.alias or name): f for name, f in cls.model_fields.items()}
            field = fields.get(part)
            if field is None:
                return {}
            annotation, metadata = field.annotation, list(field.metadata)
        else:
            inner, _ = _unwrap(annotation)
            args = typing.get_args(inner) if typing.get_origin(inner) is tuple else ()
            if not args:
                return {}
            item = args[0] if len(args) == 2 and args[1] is Ellipsis else (
                args[part] if 0 <= part < len(args) else None)
            if item is None:
                return {}
            annotation, metadata = item, []
        inner, _ = _unwrap(annotation)
        cls = inner if isinstance(inner, type) and issubclass(inner, BaseModel) else None
    _, more = _unwrap(annotation)
    found: dict[str, float] = {}
    for m in [*metadata, *more]:
        for part in m.metadata if isinstance(m, FieldInfo) else [m]:
            for kind in (annotated_types.Gt, annotated_types.Ge, annotated_types.Lt,
                         annotated_types.Le):
                if isinstance(part, kind):
                    name = kind.__name__.lower()
                    found[name] = getattr(part, name)
    return found


def _unwrap(annotation: Any) -> tuple[Any, list[Any]]:
    """``annotation`` without ``Annotated`` and ``| None``, and the metadata met."""
    meta: list[Any] = []
    while True:
        origin = typing.get_origin(annotation)
        if origin is Annotated:
            annotation, *more = typing.get_args(annotation)
            meta += more
        elif origin is types.UnionType or origin is typing.Union:
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation, meta
            annotation = args[0]
        else:
            return annotation, meta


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
            name = part if part and _BARE_KEY_CHARS.issuperset(part) else _quote(part)
            out += f".{name}" if out else name
    return out


def kind_of(value: Any) -> str:
    """What ``value`` is, in TOML's words (``"an integer"``, ``"a table"``)."""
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


def show(value: Any) -> str:
    """``value`` as a message quotes it: TOML-like, on one line, at most 60 characters."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = _quote(value)
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(show(v) for v in value) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{k} = {show(v)}" for k, v in value.items()) + "}"
    else:
        text = str(value)
    return text if len(text) <= _SHOW_MAX else text[: _SHOW_MAX - 3] + "..."


_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _quote(value: str) -> str:
    """``value`` as a TOML basic string, so that a message shows control characters."""
    out = []
    for ch in value:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
