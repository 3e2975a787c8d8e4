"""From one link's PING timestamps to its delay tau_ij.

For the link j -> i (i uses j's States), robot i's survey holds PING exchanges
``(t1, t2, t3, t4)`` with j: t1, t4 on i's clock, t2, t3 on j's. Per exchange

    rtt    = (t4 - t1) - (t3 - t2)          network round trip (j's turnaround removed)
    offset = ((t2 - t1) + (t3 - t4)) / 2    j's clock minus i's (NTP)
    back   = t4 - t3                        j -> i one way, true only on shared clocks

and the one-way delay used for the verdict depends on ``delay_estimate``:

* ``"half_rtt"``: RTT / 2, the NTP estimate (the default): right on a symmetric link,
  off by half the asymmetry otherwise, and without shared clocks nothing can tell (the
  asymmetry hides in the clock offset);
* ``"rtt"``: the whole RTT (the paper's conservative reading of its PING figures; it
  covers any asymmetry, since neither direction can exceed the round trip, but doubles
  a symmetric link);
* ``"clock"``: t4 - t3, for fleets whose clocks are synchronised externally (chrony,
  PTP, or one host): each direction's own delay. A negative delay either way means the
  clocks are not synchronised, and is refused (:data:`CLOCK_SLACK_MS`).

The samples' mean is taken: the statistic the agents' arming, ``fleet monitor`` and the
demo's summary judge (the mean age at use), so that the tools judge one fleet alike. The
paper took the maximum; a survey's worst sample is the surveying machine's worst moment
as much as the link's (a loaded 2-core machine held two of 40 samples 40 ms late; one
such sample took the default demo's verdict from x1.31 to x0.93, unsafe). The worst is
still reported (``rtt_ms.max``, ``paper_tau_s``). Then

    tau_ij = one-way delay + sampling period of j (1 / rate_hz) + processing time of i

(the effective delay of the paper's continuous model; the verdict itself takes the
one-way delay, :mod:`fleet.analysis.margin`, and adds the wait for the tick in its model)

The sampling term is the paper's missing one: j publishes once a period and i's
control step is not in phase with it, so the newest State i can use is up to one
period older than its transport delay. The processing term is i's control step,
from sensing to the wheel command (the p99 over its timing window), the paper's
tau_b. The paper itself used ``max ping + processing`` (``paper_tau_s``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from fleet.net.bus import PingTimes

__all__ = ["CLOCK_SLACK_MS", "DelayEstimate", "LinkSamples", "link_report"]


@dataclass(frozen=True)
class LinkSamples:
    """One in-link's survey, as its receiver measured it."""

    source: str  # the in-neighbour j (pinged)
    target: str  # the surveying robot i
    times: tuple[PingTimes, ...]
    lost: int
    age_ms: float | None  # mean age at use of j's States in i's loop, last second
    age_max_ms: float | None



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
        "mean": round(float(a.mean()), 4),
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
        one_way, delay = back, float(back.mean())
    elif mode == "half_rtt":
        one_way, delay = rtt / 2.0, float(rtt.mean()) / 2.0
    else:
        one_way, delay = rtt / 2.0, float(rtt.mean())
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
