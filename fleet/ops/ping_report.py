"""``fleet ping``'s report: every link's delay (:mod:`fleet.net.link_delays`) and the
stability verdict on them."""


from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fleet.analysis.margin import analyze_measured
from fleet.config import FleetConfig
from fleet.net.link_delays import CLOCK_SLACK_MS, DelayEstimate, link_report
from fleet.net.survey import SurveyAnswer, SurveyError

__all__ = ["missing_links", "ping_report"]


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
    # the verdict's input is the transport delay (the as-built model adds the wait for
    # the tick and the rest); tau_s, the paper's effective delay, is shown beside it
    measured = {(row["from"], row["to"]): float(row["one_way_ms"]) / 1e3 for row in links}
    report = analyze_measured(cfg, measured, "one_way")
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
        "delay_input": report["delay_input"],
        "link_delays": report["link_delays"],
        "plant": report["plant"],
        "ideal": report["ideal"],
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
