"""Writing a ``fleet.toml`` from a :class:`~fleet.config.model.FleetConfig`.

The text names every key with its value, defaults included, so that a file written
for an agent or stored in a recording says all that the run used; keys whose value is
absent (``prefix``, ``room``, an anchor's ``address``, the unused security files) are
left out, which reads back as the same absence. :func:`parse_config` of the text gives
back an equal config, and the same config always gives the same text.
"""

from __future__ import annotations

import tomli_w

from fleet.config.model import FleetConfig

__all__ = ["to_toml"]


def to_toml(cfg: FleetConfig) -> str:
    """A ``fleet.toml`` text for ``cfg``; :func:`parse_config` gives back an equal config."""
    # by_alias: a link's source is the TOML key "from" (from_ in Python)
    data = cfg.model_dump(by_alias=True, exclude_none=True)
    return tomli_w.dumps(data)
