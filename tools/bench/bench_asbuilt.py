"""Benchmark: how long the as-built verdict takes (fleet analyze's default).

    python tools/bench/bench_asbuilt.py [--repeat 5] [--ring 10] [--json OUT]

Times :func:`fleet.analysis.asbuilt.config_verdict` (worst over the timing draws and
the zeta samples of the spectral radius at the configured delays, and of the margin's
walk over the delay scale) on the physical experiment, the directed five-robot bench
fleet and the demo's rings of the given sizes, in this process after one untimed run
(imports and caches), and prints min / median per fleet with the margin found. The
checkout it measures is the one it sits in (its ``fleet`` goes first on ``sys.path``),
so copying it into another checkout times that one side by side. Targets: the physical
experiment under 0.5 s; 50 robots with 4 delay classes under 5 s; a ring of 1000 under
30 s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

try:
    from fleet.analysis.asbuilt import config_verdict
except ImportError:  # a checkout from before config_verdict: the same call by hand
    import math

    from fleet.analysis.asbuilt import asbuilt_verdict, plants_of

    def config_verdict(  # type: ignore[misc]
        cfg: Any, topo: Any = None, ideal_margin: float = math.inf
    ) -> Any:
        cap = min(16.0, 1.25 * ideal_margin + 0.5) if math.isfinite(ideal_margin) else 20.0
        return asbuilt_verdict(topo, cfg.gains.k1, cfg.gains.k2,
                               (cfg.fleet.noise_floor, cfg.fleet.noise_bound), plants_of(cfg),
                               cfg.fleet.self_delay, scale_cap=cap, draws=6)
from fleet.analysis.formation import ring_config  # noqa: E402
from fleet.analysis.stability import delay_verdict  # noqa: E402
from fleet.analysis.topology import Topology  # noqa: E402
from fleet.config import FleetConfig, load_config  # noqa: E402

FLEETS = {
    "physical": REPO / "examples" / "paper_physical.toml",
    "digraph5": REPO / "tools" / "bench" / "configs" / "digraph5.toml",
}


def _time(cfg: FleetConfig, repeat: int) -> dict[str, Any]:
    topo = Topology.from_config(cfg)
    ideal = delay_verdict(topo, cfg.gains.k1, cfg.gains.k2, cfg.fleet.noise_floor,
                          cfg.fleet.noise_bound, cfg.fleet.self_delay).delay_scale_margin
    v = config_verdict(cfg, topo, ideal)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        config_verdict(cfg, topo, ideal)
        times.append(time.perf_counter() - t0)
    return {"robots": topo.n, "min_s": min(times), "median_s": statistics.median(times),
            "margin": v.delay_scale_margin, "states": v.states}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--ring", type=int, nargs="*", default=[], metavar="N",
                   help="also the demo's ring of N robots")
    p.add_argument("--json", metavar="OUT", help="write the rows here")
    args = p.parse_args(argv)
    rows = {}
    cfgs = {name: load_config(path) for name, path in FLEETS.items()}
    for n in args.ring:
        cfgs[f"ring{n}"] = ring_config(n)
    print(f"{'fleet':>10} {'robots':>6} {'states':>6} {'margin':>8} {'min s':>7} {'median s':>9}")
    for name, cfg in cfgs.items():
        row = _time(cfg, args.repeat)
        rows[name] = row
        print(f"{name:>10} {row['robots']:>6} {row['states']:>6} {row['margin']:>8.3f} "
              f"{row['min_s']:>7.3f} {row['median_s']:>9.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
