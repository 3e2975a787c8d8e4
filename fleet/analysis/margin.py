"""The stability verdict for measured delays: ``fleet analyze`` with each link's
configured delay replaced by what was measured on it.

Every tool judges the loop the same way, on one kind of input: each link's *transport
delay* (publish to receipt), as ``fleet analyze`` takes the configured one. The as-built
model adds the rest itself (the wait for the receiver's tick, the hold, the wheels, the
estimator: :mod:`fleet.analysis.asbuilt`). What the tools measure is converted to it:

* ``one_way``: a survey's one-way estimate (``fleet ping``): already a transport delay;
* ``age_at_use``: how old a State was when the receiver's controller used it, averaged
  over a second (the agents' diag; ``fleet demo``'s summary, ``fleet monitor``): the
  transport delay plus the wait for the receiver's next tick, which over the tick phases
  averages half a period, so the transport delay is the age less ``T / 2``.

The report's ``delay_input`` names which one was used. The agents' own arming check
(:mod:`fleet.runtime.arming`) still judges its effective delays on the continuous model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from fleet.analysis.analyze import PlantModel, analyze
from fleet.config import FleetConfig, Link

__all__ = ["VERDICT_KEYS", "DelayInput", "analyze_measured", "transport_delays", "with_delays"]

VERDICT_KEYS = ("stable", "rightmost_real", "delay_scale_margin")
"""The keys of the ``delays`` verdict that the measured-delay reports carry."""

DelayInput = Literal["configured", "one_way", "age_at_use"]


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


def transport_delays(cfg: FleetConfig, measured: Mapping[tuple[str, str], float],
                     kind: DelayInput) -> dict[tuple[str, str], float]:
    """Each link's transport delay (s) from what was measured on it (module doc)."""
    if kind == "age_at_use":
        half = 0.5 / cfg.fleet.rate_hz
        return {k: max(0.0, float(a) - half) for k, a in measured.items()}
    return {k: float(d) for k, d in measured.items()}


def analyze_measured(
    cfg: FleetConfig,
    measured: Mapping[tuple[str, str], float],
    kind: DelayInput,
    plant: PlantModel = "as_built",
    margin_cap: float | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """The full ``fleet analyze`` report of ``cfg`` with each measured link's delay
    replaced by its transport delay (:func:`transport_delays`); ``delay_input`` says
    which measurement it was, ``link_delays`` holds the delays judged (``workers``: as
    :func:`fleet.analysis.analyze.analyze` takes them)."""
    delays = transport_delays(cfg, measured, kind)
    report = analyze(with_delays(cfg, delays), plant=plant, margin_cap=margin_cap,
                     workers=workers)
    report["delay_input"] = kind
    report["link_delays"] = [
        {"from": src, "to": dst, "delay_s": round(d, 6)} for (src, dst), d in delays.items()
    ]
    return report
