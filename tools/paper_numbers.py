"""Print every number of docs/paper-reproduction.md, recomputed from the paper's own
formulas (``fleet.analysis.stability.paper_tau_max``, ``lemma2``) and from the exact analysis.

    python tools/paper_numbers.py            # readable report
    python tools/paper_numbers.py --json     # the same numbers as JSON

Takes about ten seconds. ``tests/analysis/test_paper_numbers.py`` pins the key values.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from fleet.analysis import paper_check as pc
from fleet.analysis.stability import exact_tau_max, lemma2, paper_tau_max
from fleet.analysis.topology import Topology

EXP2_GROUPS = {"group1": (0.13, 0.12, 0.11, 0.10), "group2": (0.14, 0.141, 0.142, 0.143)}
EXP1_GROUPS = {"group1": (0.21, 0.22), "group2": (0.23, 0.24)}


def _c(z: complex) -> list[float]:
    return [round(z.real, 6), round(z.imag, 6)]


def _r(x: float) -> float:
    return round(x, 6)


def exp1_with(t1: float, t2: float) -> Topology:
    e1 = pc.example("paper_exp1")
    return e1.with_delays(np.where(e1.delays == 0.21, t1, np.where(e1.delays == 0.22, t2, 0.0)))


def exp2_with(taus: tuple[float, ...]) -> Topology:
    """Reconstructed Figure 4 with the per-receiver delay rule of the example file."""
    e2 = pc.example("paper_exp2")
    receiver = {1: taus[0], 2: taus[1], 3: taus[2], 0: taus[3]}  # r2, r3, r4, r1
    d = np.zeros_like(e2.delays)
    for i, j in e2.links:
        d[i, j] = receiver[i]
    return e2.with_delays(d)


def compute() -> dict[str, Any]:
    out: dict[str, Any] = {}
    e1 = pc.example("paper_exp1")
    printed, corrected = pc.eq5_rightmost(e1.laplacian, 1.0, 1.0)
    out["eq5"] = {"printed_sign_rightmost": _r(printed), "psi_sign_rightmost": _r(corrected)}

    lam = 1 + 2j
    l2 = lemma2(np.array([0, lam, lam.conjugate()]), 1.0, 1.0, 1.0)
    out["lemma2_example"] = {
        "eigenvalue": _c(lam),
        "k0": _r(l2.k0 or math.nan),
        "k0_paper": _r(l2.k0_paper or math.nan),
        "hurwitz_boundary_k1": _r(pc.lemma2_boundary(lam, 1.0)),
        "hurwitz_boundary_k1_zeta_0_5": _r(pc.lemma2_boundary(lam, 1.0, 0.5)),
        "rightmost_at_k1_2": _r(pc.polynomial_rightmost(lam, 2.0, 1.0)),
    }

    eig1 = e1.eigenvalues()
    readings = {}
    for k1, k2 in ((1.0, 1.0), (1.0, 1.4)):
        readings[f"k1={k1:g},k2={k2:g}"] = {
            "zeta=1": _r(paper_tau_max(eig1, False, k1, k2, 1.0)),
            "zeta=2": _r(paper_tau_max(eig1, False, k1, k2, 2.0)),
            "zeta_giving_0.226": [_r(z) for z in pc.zetas_for_tau(eig1, False, k1, k2, 0.226)],
            "lambda2_instead_of_lambda_max_zeta=2": _r(
                paper_tau_max(np.array([0.0, 2.0]), False, k1, k2, 2.0)
            ),
        }
    out["exp1"] = {
        "eigenvalues": [_c(complex(x)) for x in eig1],
        "theorem1": readings,
        "groups": {
            g: {
                "rightmost_zeta1": _c(pc.rightmost(exp1_with(*d), 1.0, 1.0, 1.0)),
                "rightmost_zeta2": _c(pc.rightmost(exp1_with(*d), 1.0, 1.0, 2.0)),
                "stability_changes_at_zeta": [
                    _r(z) for z in pc.stable_zeta_interval(exp1_with(*d), 1.0, 1.0)
                ],
            }
            for g, d in EXP1_GROUPS.items()
        },
    }

    rows, eig34 = pc.printed_eq34()
    e2 = pc.example("paper_exp2")
    cyc = pc.directed_cycle()
    exp2: dict[str, Any] = {
        "eq34_row_sums": rows.tolist(),
        "eq34_eigenvalues": sorted(_r(float(x.real)) + 0.0 for x in eig34),
    }
    for name, topo in (("reconstructed", e2), ("cycle_only", cyc)):
        eig = topo.eigenvalues()
        l2 = lemma2(eig, 1.0, 1.0, 1.0)
        exp2[name] = {
            "eigenvalues": [_c(complex(x)) for x in eig],
            "k0": _r(l2.k0 or math.nan),
            "k0_paper": _r(l2.k0_paper or math.nan),
            "theorem2_zeta1": _r(paper_tau_max(eig, True, 1.0, 1.0, 1.0)),
            "theorem2_zeta2": _r(paper_tau_max(eig, True, 1.0, 1.0, 2.0)),
            "exact_tau_max_zeta_1_2": _r(exact_tau_max(eig, 1.0, 1.0, 1.0, 2.0).tau),
            "zeta_giving_0.137": [_r(z) for z in pc.zetas_for_tau(eig, True, 1.0, 1.0, 0.137)],
        }
        groups = {}
        for g, d in EXP2_GROUPS.items():
            t = exp2_with(d) if name == "reconstructed" else pc.directed_cycle(d)
            groups[g] = {
                "rightmost_zeta1": _c(pc.rightmost(t, 1.0, 1.0, 1.0)),
                "rightmost_zeta2": _c(pc.rightmost(t, 1.0, 1.0, 2.0)),
                "stability_changes_at_zeta": [_r(z) for z in pc.stable_zeta_interval(t, 1.0, 1.0)],
            }
        exp2[name]["groups"] = groups
    out["exp2"] = exp2

    ph = pc.example("paper_physical")
    eigp = ph.eigenvalues()
    out["physical"] = {
        "delays_from_parts": {
            "0.056+0.021": _r(0.056 + 0.021),
            "0.56+0.021": _r(0.56 + 0.021),
            "0.043+0.02": _r(0.043 + 0.02),
            "0.047+0.021": _r(0.047 + 0.021),
            "0.061+0.021": _r(0.061 + 0.021),
        },
        "theorem2_zeta2": _r(paper_tau_max(eigp, True, 1.0, 1.4, 2.0)),
        "rightmost_zeta1": _c(pc.rightmost(ph, 1.0, 1.4, 1.0)),
        "rightmost_zeta2": _c(pc.rightmost(ph, 1.0, 1.4, 2.0)),
        "stability_changes_at_zeta": [_r(z) for z in pc.stable_zeta_interval(ph, 1.0, 1.4)],
    }

    ce = pc.theorem2_counterexample()
    ce_small = pc.theorem2_counterexample(small=0.02)
    out["theorem2_counterexample"] = {
        "eigenvalues": [_c(complex(x)) for x in ce.eigenvalues],
        "paper_tau_max": _r(ce.paper_tau_max),
        "lemma2_ok": ce.lemma2_ok,
        "rightmost_two_links_at_0": _c(ce.root),
        "rightmost_two_links_at_0.02": _c(ce_small.root),
        "rightmost_all_at_0.99_tau_max": _c(ce.uniform_root),
        "numerical_range_max_arg_deg": _r(
            math.degrees(pc.numerical_range_max_arg(ce.topology.laplacian))
        ),
    }
    trials, worst = pc.undirected_random_check(200)
    out["theorem1_random_undirected"] = {"trials": trials, "worst_rightmost": _r(worst)}
    return out


def _print(d: dict[str, Any], indent: int = 0) -> None:
    for key, value in d.items():
        if isinstance(value, dict):
            print(" " * indent + f"{key}:")
            _print(value, indent + 2)
        else:
            print(" " * indent + f"{key}: {value}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of the report")
    args = ap.parse_args(argv)
    try:
        numbers = compute()
    except KeyboardInterrupt:
        return 130
    if args.json:
        json.dump(numbers, sys.stdout, indent=2)
        print()
    else:
        _print(numbers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
