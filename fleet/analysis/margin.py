"""The stability verdict for measured delays: ``fleet analyze`` with each link's
configured delay replaced by what was measured on it.

``fleet ping`` (survey delays), ``fleet demo`` (the ages the controllers saw),
``fleet monitor`` and the agents' arming check (the fleet's diag) all judge measured
delays the same way, with :func:`analyze_measured`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fleet.analysis.analyze import analyze
from fleet.config import FleetConfig, Link

__all__ = ["VERDICT_KEYS", "analyze_measured", "with_delays"]

VERDICT_KEYS = ("stable", "rightmost_real", "delay_scale_margin")
"""The keys of the ``delays`` verdict that the measured-delay reports carry."""


def with_delays(cfg: FleetConfig, delays: Mapping[tuple[str, str], float]) -> FleetConfig:
    """``cfg`` with the delay of each directed link ``(from, to)`` in ``delays``
    replaced (links not in ``delays`` keep their configured delay)."""
    links = tuple(
        Link.model_validate(
            {
                "from": d.source,
                "to": d.target,
                "weight": d.weight,
                "delay": float(delays.get((d.source, d.target), d.delay)),
            }
        )
        for d in cfg.directed_links()
    )
    return cfg.model_copy(update={"links": links})


def analyze_measured(cfg: FleetConfig, delays: Mapping[tuple[str, str], float]) -> dict[str, Any]:
    """The full ``fleet analyze`` report of ``cfg`` with the measured ``delays``.

    On the ideal model still: what is measured (an age at use, a survey's one-way delay
    plus a period) already holds the wait for the receiver's tick that the as-built model
    adds itself, and each agent's arming check runs this every second."""
    return analyze(with_delays(cfg, delays), plant="ideal")
