"""Benchmark: the heterogeneous-delay verdict for large fleets.

    python tools/bench/bench_verdict.py [--robots 50] [--classes 4] [--repeat 3]

A directed ring of N robots plus N/2 random extra links (seeded), each link's delay
drawn from ``classes`` values between 20 and 80 ms, k2 = 1.4, zeta in [1, 2], and
k1 = min(1, half of Lemma 2's limit) so that every fleet is stable without delay.
It times :func:`fleet.analysis.stability.delay_verdict` (stable, rightmost root worst over zeta,
delay_scale_margin), counts the collocation spectra it needed, and, as an accuracy
check, compares its margin with a plain bisection on full spectra at the worst zeta.
Target: 50 robots, 4 delay classes, under 5 s on the 2-core CI machine.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fleet.analysis.stability import _Ray, delay_verdict, lemma2
from fleet.analysis.topology import Topology


def fleet_graph(n: int, classes: int, seed: int) -> Topology:
    rng = np.random.default_rng(seed)
    a = np.zeros((n, n))
    for i in range(n):
        a[(i + 1) % n, i] = 1.0
    for _ in range(n // 2):
        i, j = rng.integers(0, n, 2)
        if i != j:
            a[i, j] = 1.0
    values = np.linspace(0.02, 0.08, classes)
    return Topology.from_matrices(a, rng.choice(values, size=(n, n)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--robots", type=int, nargs="+", default=[4, 10, 25, 50])
    p.add_argument("--classes", type=int, default=4)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--check", action="store_true", help="also bisect with full spectra")
    p.add_argument("--json", help="write the rows to this file")
    args = p.parse_args(argv)
    rows = []
    print(
        f"{'robots':>6} {'classes':>7} {'best s':>8} {'stable':>6} {'rightmost':>10} "
        f"{'margin':>9} {'bisect':>9}"
    )
    for n in args.robots:
        topo = fleet_graph(n, args.classes, args.seed)
        limit = lemma2(topo.eigenvalues(), 1.0, 1.4, 1.0).k1_limit
        k1 = min(1.0, 0.5 * limit) if limit is not None else 1.0
        times = []
        verdict = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            verdict = delay_verdict(topo, k1, 1.4, 1.0, 2.0)
            times.append(time.perf_counter() - t0)
        assert verdict is not None
        bisect = None
        if args.check:
            ray = _Ray(topo, k1, 1.4, verdict.margin_zeta, "matched")
            lo = 0.5 * verdict.delay_scale_margin
            hi = 1.5 * verdict.delay_scale_margin
            bisect, _ = ray._bisect(lo, hi)
        row = {
            "robots": n,
            "classes": args.classes,
            "best_s": min(times),
            "stable": verdict.stable,
            "rightmost_real": verdict.rightmost_real,
            "delay_scale_margin": verdict.delay_scale_margin,
            "bisect_margin": bisect,
        }
        rows.append(row)
        print(
            f"{n:>6} {args.classes:>7} {min(times):>8.3f} {verdict.stable!s:>6} "
            f"{verdict.rightmost_real:>10.5f} {verdict.delay_scale_margin:>9.6f} "
            f"{'' if bisect is None else f'{bisect:.6f}':>9}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
