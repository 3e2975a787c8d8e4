"""`fleet analyze`: everything the math says about one fleet.toml, as one report.

The report is a plain dict shaped as docs/reference.md's ``--json`` contract (more keys
may be added, the listed ones never change meaning); :mod:`fleet.cli` prints it as JSON
or renders it with rich.

Two models judge the configured delays. ``ideal`` is the paper's continuous double
integrator (14), exactly (:mod:`fleet.analysis.stability`); ``delays`` is the verdict
the exit status follows: by default the loop as built (:mod:`fleet.analysis.asbuilt`:
the sampled controller, the integrated velocity command, the wheels' lag, the
estimator, the wait for each receiver's tick), or the ideal one with ``plant="ideal"``.
The uniform-delay figures (``exact_tau_max`` and Lemma 2) are the ideal model's.
Every verdict includes the law's damping ``[gains] k3`` (:mod:`fleet.control.controller`)
except Lemma 2 and Theorems 1-2, which are the paper's own statements about its law
(``k3 = 0``; with ``k3 > 0`` Lemma 2's bound is still sufficient, no longer necessary).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from fleet.analysis.stability import (
    SCALE_CAP,
    UniformMargin,
    delay_scale_margin,
    delay_verdict,
    exact_tau_max,
    lemma2,
    paper_tau_max,
)
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig


def finite_or_none(x: float | None) -> float | None:
    """JSON has no infinity: an unbounded margin is reported as null."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


PlantModel = Literal["as_built", "ideal"]


def plant_report(cfg: FleetConfig, model: PlantModel) -> dict[str, Any]:
    """What the verdict assumed of the robots: the ``[plant]`` keys per robot."""
    robots = {r.id: cfg.plant_of(r.id).model_dump() for r in cfg.robots}
    return {"model": model, "rate_hz": cfg.fleet.rate_hz, "robots": robots}


def _as_built_delays(cfg: FleetConfig, topo: Topology, ideal_margin: float,
                     margin_cap: float | None, workers: int) -> dict[str, Any]:
    from fleet.analysis.asbuilt_sparse import fleet_config_verdict as config_verdict

    v = config_verdict(cfg, topo, ideal_margin, margin_cap, workers)
    return {
        "model": "as_built",
        "stable": v.stable,
        "rightmost_real": v.rightmost_real,
        "rightmost_imag": v.frequency,
        "spectral_radius": v.radius,
        "worst_zeta": v.zeta,
        "worst_timing": v.timing,
        "delay_scale_margin": v.delay_scale_margin,
        "capped": v.capped,
        "margin_zeta": v.margin_zeta,
        "margin_frequency": v.margin_frequency,
        "margin_timing": v.margin_timing,
        "margin_spread": [v.margin_spread[0], finite_or_none(v.margin_spread[1])],
        "timing_draws": v.draws,
    }


def analyze(
    cfg: FleetConfig, topo: Topology | None = None, plant: PlantModel = "as_built",
    margin_cap: float | None = None, workers: int = 1,
) -> dict[str, Any]:
    """The analysis report of docs/reference.md (``fleet analyze --json``).
    ``margin_cap``: the as-built margin is searched no further than this delay scale
    (then reported as it, ``capped``): for a caller that only acts on the verdict and a
    margin up to there (the agents' arming), the search above costs the most.
    ``workers``: processes the as-built verdict of a large fleet may use (the same
    verdict with any count); 1 for a caller beside a running fleet."""
    topo = topo or Topology.from_config(cfg)
    k1, k2, k3 = cfg.gains.k1, cfg.gains.k2, cfg.gains.k3
    z_lo, z_hi = cfg.fleet.noise_floor, cfg.fleet.noise_bound
    eigs = topo.eigenvalues()
    spanning = topo.has_spanning_tree()
    link_delays = [float(topo.delays[i, j]) for i, j in topo.links]
    report: dict[str, Any] = {
        "robots": list(topo.ids),
        "links": len(link_delays),
        "directed": topo.directed,
        "connected": topo.is_connected(),
        "eigenvalues": [[float(x.real), float(x.imag)] for x in eigs],
        "spanning_tree": spanning,
        "gains": {"k1": k1, "k2": k2, "k3": k3},
        "zeta_range": [z_lo, z_hi],
        "self_delay": cfg.fleet.self_delay,
        "max_delay": max(link_delays, default=0.0),
        "k0": None,
        "k0_paper": None,
        "k1_limit": None,
        "k1_limit_paper": None,
        "gains_ok": False,
        "paper_tau_max": None,
        "exact_tau_max": None,
        "exact_tau_max_zeta": None,
        "critical_eigenvalue": None,
        "paper_verdict": None,
        "delays": {"stable": None, "rightmost_real": None, "delay_scale_margin": None},
        "ideal": {"stable": None, "rightmost_real": None, "delay_scale_margin": None},
        "plant": plant_report(cfg, plant),
        "delay_input": "configured",
    }
    if not spanning:
        report["reason"] = (
            "no robot's state reaches every other robot along the links (no spanning tree):"
            " the fleet splits into groups that never agree; add links"
        )
        return report
    l2 = lemma2(eigs, k1, k2, z_lo)
    paper_tau = paper_tau_max(eigs, topo.directed, k1, k2, z_hi)
    um = exact_tau_max(eigs, k1, k2, z_lo, z_hi, k3)
    if cfg.fleet.self_delay == "none" and topo.n >= 2:
        # The closed form is for eq. (14), where the own state is delayed too. With a
        # fresh own state the equation does not split per eigenvalue: the uniform
        # margin is the scale margin of "every delay = 1 s".
        tau, zeta, w = delay_scale_margin(topo.with_delays(1.0), k1, k2, z_lo, z_hi, "none",
                                          k3=k3)
        um = UniformMargin(tau, zeta, um.eigenvalue, w)
    report.update(
        k0=l2.k0,
        k0_paper=l2.k0_paper,
        k1_limit=l2.k1_limit,
        k1_limit_paper=l2.k1_limit_paper,
        gains_ok=l2.gains_ok,
        paper_tau_max=finite_or_none(paper_tau),
        exact_tau_max=finite_or_none(um.tau),
        exact_tau_max_zeta=um.zeta,
        critical_eigenvalue=[um.eigenvalue.real, um.eigenvalue.imag],
        # What the paper would conclude: every delay below its tau_max.
        paper_verdict=bool(max(link_delays, default=0.0) < paper_tau),
    )
    if topo.n >= 2:
        v = delay_verdict(topo, k1, k2, z_lo, z_hi, cfg.fleet.self_delay, k3=k3)
        report["ideal"] = {
            "model": "ideal",
            "stable": v.stable,
            "rightmost_real": v.rightmost_real,
            "rightmost_imag": v.rightmost_imag,
            "worst_zeta": v.zeta,
            # Past SCALE_CAP the search stops: the margin is then a lower bound.
            "delay_scale_margin": min(v.delay_scale_margin, SCALE_CAP),
            "capped": not math.isfinite(v.delay_scale_margin),
            "margin_zeta": v.margin_zeta,
            "margin_frequency": v.margin_frequency,
        }
        report["paper_agrees"] = report["paper_verdict"] == v.stable
        report["delays"] = (
            _as_built_delays(cfg, topo, v.delay_scale_margin, margin_cap, workers)
            if plant == "as_built"
            else report["ideal"]
        )
    else:
        alone = {"stable": True, "rightmost_real": None, "delay_scale_margin": None}
        report["delays"], report["ideal"] = alone, dict(alone)
    return report


def configured_delays_stable(report: dict[str, Any]) -> bool:
    return bool(report["spanning_tree"] and report["delays"]["stable"])
