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

from pydantic import BaseModel, ValidationError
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
        reason = f"must be {op} {limit}, got {show(value)}"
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
