"""Benchmark: the as-built verdict for large fleets, the tick-domain walk against the dense one.

    python tools/bench/bench_asbuilt_large.py [--robots 10 25 50] [--ring 1000]
        [--repeat 3] [--old-max 25] [--k3 K] [--workers 1 2] [--json OUT]

Times :func:`fleet.analysis.asbuilt_sparse.asbuilt_verdict` (new) and
:func:`fleet.analysis.asbuilt.asbuilt_verdict` (old, for fleets of at most ``--old-max``
robots: it takes minutes at 25 and does not finish at 50) on the fleets of
``bench_verdict.py`` (a directed ring of N robots plus N/2 seeded random links, each
link's delay one of 4 classes between 20 and 80 ms, k2 = 1.4, k1 = min(1, half of Lemma
2's limit), zeta in [1, 2]) and on a bidirectional ring (50 ms on every link, k1 = 1,
k2 = 1.4, zeta in [1, 2]), every robot at 50 Hz with the config's default plant (50 ms
lag, the Kalman filter with 10 Hz fixes) and ``k3`` as ``fleet analyze`` takes it. The
walk ends where ``config_verdict`` ends it, a quarter past the continuous model's
margin (computed first, untimed). The new walk is timed with each ``--workers`` count
(processes, as ``fleet analyze`` takes one per core up to 2), and its verdicts must be
the same whatever the count. Prints min / median per fleet and side, the margins and
whether old and new agree. Targets: 50 robots under 5 s, a ring of 1000 under 30 s.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools" / "bench"))

from bench_verdict import fleet_graph  # noqa: E402

from fleet.analysis import asbuilt, asbuilt_sparse  # noqa: E402
from fleet.analysis.loop_model import EstimatorModel, LoopPlant  # noqa: E402
from fleet.analysis.stability import SCALE_CAP, delay_verdict, exact_tau_max, lemma2  # noqa: E402
from fleet.analysis.topology import Topology  # noqa: E402
from fleet.config.model import K3_DEFAULT  # noqa: E402
from fleet.errors import AnalysisError  # noqa: E402

PLANT = LoopPlant(50.0, 0.05, 0.0, EstimatorModel(uwb_period_s=0.1))
ZETA = (1.0, 2.0)


def ring(n: int, delay: float = 0.05) -> Topology:
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = a[(i + 1) % n, i] = 1.0
    return Topology.from_matrices(a, delay)


def _fleet(name: str, n: int, k3: float) -> tuple[Topology, float, float]:
    """The topology, k1 and the walk's cap (config_verdict's rule)."""
    if name == "ring":
        topo = ring(n)
        k1 = 1.0
        # every delay the same: the continuous margin is Theorem 2's exact one
        ideal = exact_tau_max(topo.eigenvalues(), k1, 1.4, *ZETA, k3=k3).tau / 0.05
    else:
        topo = fleet_graph(n, 4, 0)
        limit = lemma2(topo.eigenvalues(), 1.0, 1.4, ZETA[0]).k1_limit
        k1 = min(1.0, 0.5 * limit) if limit is not None else 1.0
        ideal = delay_verdict(topo, k1, 1.4, *ZETA, k3=k3).delay_scale_margin
    cap = min(SCALE_CAP, 1.25 * ideal + 0.5) if math.isfinite(ideal) else 20.0
    return topo, k1, cap


def _time(run: Callable[[], Any], repeat: int) -> tuple[list[float], Any]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - t0)
    return times, out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, nargs="*", default=[10, 25, 50],
                   help="sizes of the bench_verdict.py fleet")
    p.add_argument("--ring", type=int, nargs="*", default=[1000],
                   help="sizes of the bidirectional ring")
    p.add_argument("--repeat", type=int, default=3, help="timed runs per fleet and side")
    p.add_argument("--old-max", type=int, default=25,
                   help="time the dense walk only up to this many robots")
    p.add_argument("--old-repeat", type=int, default=1,
                   help="timed runs of the dense walk (minutes each at 25 robots)")
    p.add_argument("--k3", type=float, default=K3_DEFAULT,
                   help="the law's velocity damping (fleet analyze's default)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                   help="processes for the new walk, each count timed")
    p.add_argument("--json", metavar="OUT", help="write the rows here")
    args = p.parse_args(argv)
    rows = []
    print(f"{'fleet':>9} {'robots':>6} {'states':>6} {'margin':>9} {'side':>4} "
          f"{'min s':>8} {'median s':>9}  agree")
    plan = [("bench", n) for n in args.robots] + [("ring", n) for n in args.ring]
    for name, n in plan:
        topo, k1, cap = _fleet(name, n, args.k3)
        call = (topo, k1, 1.4, ZETA, (PLANT,) * n, "matched")
        kw: dict[str, Any] = {"scale_cap": cap, "k3": args.k3}
        timed: dict[int, tuple[list[float], Any]] = {}
        try:
            for w in args.workers:
                timed[w] = _time(
                    lambda: asbuilt_sparse.asbuilt_verdict(*call, **kw, workers=w),  # noqa: B023
                    args.repeat)
        except AnalysisError as exc:
            print(f"{name:>9} {n:>6} {'':>6} {'':>9} {'new':>4}  refused: {exc}", flush=True)
            rows.append({"fleet": name, "robots": n, "refused": str(exc)})
            continue
        verdicts = [v for _, v in timed.values()]
        if any(v != verdicts[0] for v in verdicts[1:]):
            print(f"{name:>9} {n:>6}  the verdict changed with the worker count: {verdicts}")
            return 1
        new_times, new = timed[args.workers[0]]
        row: dict[str, Any] = {
            "fleet": name, "robots": n, "states": new.states, "cap": cap,
            "margin": new.delay_scale_margin, "radius": new.radius,
            "new_min_s": min(new_times), "new_median_s": statistics.median(new_times),
            "new_runs": len(new_times),
            "by_workers": {str(w): {"min_s": min(t), "median_s": statistics.median(t)}
                           for w, (t, _) in timed.items()},
        }
        agree = ""
        if n <= args.old_max:
            old_times, old = _time(lambda: asbuilt.asbuilt_verdict(*call, **kw),  # noqa: B023
                                   args.old_repeat)
            same = (old.stable == new.stable
                    and math.isclose(old.delay_scale_margin, new.delay_scale_margin,
                                     rel_tol=1e-9)
                    and math.isclose(old.radius, new.radius, rel_tol=1e-9)
                    and old.margin_timing == new.margin_timing
                    and old.margin_zeta == new.margin_zeta)
            agree = "yes" if same else (f"NO (old margin {old.delay_scale_margin:.6f}, "
                                        f"radius {old.radius:.9f})")
            row.update(old_min_s=min(old_times), old_median_s=statistics.median(old_times),
                       old_runs=len(old_times), old_margin=old.delay_scale_margin,
                       old_radius=old.radius, agree=same)
            print(f"{name:>9} {n:>6} {old.states:>6} {old.delay_scale_margin:>9.5f} {'old':>4} "
                  f"{min(old_times):>8.2f} {statistics.median(old_times):>9.2f}")
        for w, (times, _) in timed.items():
            print(f"{name:>9} {n:>6} {new.states:>6} {new.delay_scale_margin:>9.5f} "
                  f"{'new':>4} {min(times):>8.2f} {statistics.median(times):>9.2f}  "
                  f"{agree or '-'}  workers {w}", flush=True)
        rows.append(row)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
