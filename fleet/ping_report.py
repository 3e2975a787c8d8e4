"""From survey timestamps to per-link delays tau_ij and the stability verdict.

For the link j -> i (i uses j's States), robot i's survey holds PING exchanges
``(t1, t2, t3, t4)`` with j: t1, t4 on i's clock, t2, t3 on j's. Per exchange

    rtt    = (t4 - t1) - (t3 - t2)          network round trip (j's turnaround removed)
    offset = ((t2 - t1) + (t3 - t4)) / 2    j's clock minus i's (NTP)
    back   = t4 - t3                        j -> i one way, true only on shared clocks

and the one-way delay used for the verdict depends on ``delay_estimate``:

* ``"rtt"``: the whole RTT (the default: the paper's conservative reading of its PING
  figures; it covers any asymmetry, since neither direction can exceed the round trip);
* ``"half_rtt"``: RTT / 2, the NTP estimate: right on a symmetric link, off by half the
  asymmetry otherwise, and without shared clocks nothing can tell (the asymmetry hides
  in the clock offset);
* ``"clock"``: t4 - t3, for fleets whose clocks are synchronised externally (chrony,
  PTP, or one host): each direction's own delay. A negative delay either way means the
  clocks are not synchronised, and is refused (:data:`CLOCK_SLACK_MS`).

The worst (largest) sample is taken, as the paper takes the maximum delay. Then

    tau_ij = one-way delay + sampling period of j (1 / rate_hz) + processing time of i

The sampling term is the paper's missing one: j publishes once a period and i's
control step is not in phase with it, so the newest State i can use is up to one
period older than its transport delay. The processing term is i's control step,
from sensing to the wheel command (the p99 over its timing window), the paper's
tau_b. The paper itself used ``max ping + processing`` (``paper_tau_s``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from fleet.config import FleetConfig
from fleet.margin import analyze_measured
from fleet.survey import LinkSamples, SurveyAnswer, SurveyError

__all__ = [
    "CLOCK_SLACK_MS",
    "DelayEstimate",
    "link_report",
    "missing_links",
    "ping_report",
]

DelayEstimate = Literal["rtt", "half_rtt", "clock"]

CLOCK_SLACK_MS = 0.05
"""In ``"clock"`` mode a one-way delay below minus this is an error: the clocks are not
synchronised. That is the only sign of it the timestamps give: an offset smaller than
the link's delay goes unnoticed (the NTP offset cannot tell, since on an asymmetric link
it reads half the asymmetry even between perfect clocks)."""


def _stats(a: np.ndarray) -> dict[str, float]:
    return {
        "min": round(float(a.min()), 4),
        "median": round(float(np.median(a)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


def link_report(
    link: LinkSamples,
    mode: DelayEstimate,
    sampling_ms: float,
    processing_ms: float,
    configured_delay_s: float | None = None,
) -> dict[str, Any]:
    """One link's row of ``fleet ping --json`` (``links``). ``link.times`` must not be
    empty."""
    t = np.array(link.times, dtype=np.int64)
    t1, t2, t3, t4 = t[:, 0], t[:, 1], t[:, 2], t[:, 3]
    rtt = ((t4 - t1) - (t3 - t2)) / 1e6
    offset = ((t2 - t1) + (t3 - t4)) / 2e6
    back = (t4 - t3) / 1e6
    forward = (t2 - t1) / 1e6
    best = int(np.argmin(rtt))  # NTP: the least-delayed exchange gives the best offset
    if mode == "clock":
        one_way, delay = back, float(back.max())
    elif mode == "half_rtt":
        one_way, delay = rtt / 2.0, float(rtt.max()) / 2.0
    else:
        one_way, delay = rtt / 2.0, float(rtt.max())
    tau_ms = delay + sampling_ms + processing_ms
    return {
        "from": link.source,
        "to": link.target,
        "samples": int(t.shape[0]),
        "lost": link.lost,
        "rtt_ms": _stats(rtt),
        "one_way_stats_ms": _stats(one_way),
        "forward_ms": _stats(forward) if mode == "clock" else None,
        "offset_ms": round(float(offset[best]), 4),
        "one_way_ms": round(delay, 4),
        "sampling_ms": round(sampling_ms, 4),
        "processing_ms": round(processing_ms, 4),
        "tau_s": round(tau_ms / 1e3, 6),
        "paper_tau_s": round((float(rtt.max()) + processing_ms) / 1e3, 6),
        "age_at_use_max_ms": link.age_max_ms,
        "configured_delay_s": configured_delay_s,
    }


def ping_report(
    cfg: FleetConfig,
    answers: Mapping[str, SurveyAnswer],
    mode: DelayEstimate,
) -> dict[str, Any]:
    """``fleet ping --json``: every configured link's measurement and the verdict.

    Every robot with an in-link must have answered, and every link must have at least
    one sample (the caller reports which did not: :func:`missing_links`).
    """
    warnings: list[str] = []
    links: list[dict[str, Any]] = []
    sampling_ms = 1e3 / cfg.fleet.rate_hz
    for d in cfg.directed_links():
        answer = answers[d.target]
        proc = answer.processing_ms.get("p99")
        if proc is None:
            warnings.append(
                f"{d.target} has no step time yet (its loop has not run): processing taken as 0"
            )
            proc = 0.0
        row = link_report(answer.links[d.source], mode, sampling_ms, float(proc), d.delay)
        if mode == "clock":
            worst = min(row["one_way_stats_ms"]["min"], row["forward_ms"]["min"])
            if worst < -CLOCK_SLACK_MS:
                raise SurveyError(
                    f"{d.source}->{d.target}: a negative one-way delay ({worst:.1f} ms) with "
                    "--delay-estimate clock: the clocks are not synchronised (NTP reads "
                    f"{row['offset_ms']:.1f} ms between them); synchronise them or use "
                    "--delay-estimate rtt or half_rtt"
                )
        links.append(row)
    measured = {(row["from"], row["to"]): float(row["tau_s"]) for row in links}
    report = analyze_measured(cfg, measured)
    paper_taus = [row["paper_tau_s"] for row in links]
    paper_tau_max = report["paper_tau_max"]
    delays = report["delays"]
    return {
        "robots": list(cfg.robot_ids),
        "delay_estimate": mode,
        "gains": report["gains"],
        "links": links,
        "paper_tau_max": paper_tau_max,
        "paper_verdict": None
        if paper_tau_max is None
        else bool(max(paper_taus, default=0.0) < paper_tau_max),
        "exact_tau_max": report["exact_tau_max"],
        "stable": delays["stable"],
        "delay_scale_margin": delays["delay_scale_margin"],
        "rightmost_real": delays["rightmost_real"],
        "spanning_tree": report["spanning_tree"],
        "warnings": warnings,
    }


def missing_links(cfg: FleetConfig, answers: Mapping[str, SurveyAnswer]) -> list[str]:
    """The configured links the answers do not measure (no sample at all), as
    ``"j->i: why"``."""
    out = []
    for d in cfg.directed_links():
        answer = answers.get(d.target)
        if answer is None:
            continue  # the robot's own failure is reported instead
        got = answer.links.get(d.source)
        if got is None:
            out.append(f"{d.source}->{d.target}: {d.target} did not survey {d.source}")
        elif not got.times:
            out.append(
                f"{d.source}->{d.target}: all {got.lost} pings from {d.target} to "
                f"{d.source} were lost"
            )
    return out
