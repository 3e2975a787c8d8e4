"""Reading a ``fleet.toml``: from a path, from TOML text, or from already parsed data.

Every problem, from a missing file to a link between unknown robots, raises one
:class:`~fleet.errors.ConfigError` naming the file, the key and what to do.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping
from typing import Any

from fleet.config.model import FleetConfig
from fleet.config.translate import kind_of, validate
from fleet.errors import ConfigError

__all__ = ["config_from_dict", "load_config", "parse_config"]

# tomllib ends its messages with the place: "Invalid value (at line 3, column 7)"
_TOML_AT_RE = re.compile(r"(?P<msg>.*?)\s*\(at line (?P<line>\d+), column (?P<col>\d+)\)\s*", re.S)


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
        raise ConfigError(source, "", f"expected a table of settings, got {kind_of(data)}")
    return validate(FleetConfig, dict(data), source)
