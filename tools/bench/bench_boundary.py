"""Where the emulated fleet stops settling, against the as-built verdict's margin.

For one fleet (a fleet.toml, or ``--ring N``), each run is a whole ``fleet demo`` with
every link delay times a scale and zeta = 1 (the runtime adds no noise: the coupling
gain it runs is 1), judged on the emulator's ground truth (``truth.jsonl``):

* the velocity disagreement ``|v_i - mean v|`` (RMS over robots) is taken over the last
  ``2 W`` seconds of the run in two windows of ``W`` (default 15 s);
* the oscillation **decays** when the later window's RMS is below 1 cm/s (the noise
  floor of UWB-fed estimates), or falls from the earlier one's faster than 0.005/s;
  else it **does not decay** (it keeps its size, grows, or rides the speed limit):
  :func:`fleet.analysis.formation.settling`. The boundary is where the decay stops,
  the as-built model's spectral radius 1.

``--scales`` runs the given scales; ``--bisect`` starts from the prediction and halves
the bracket ``--steps`` times (each step one run). The as-built margin (worst over the
timing draws, and the spread over them) is printed beside it. Example (about 75 s a run):

    python tools/bench/bench_boundary.py --config examples/paper_physical.toml \\
        --bisect --steps 4 --json boundary-physical.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fleet.analysis.asbuilt import asbuilt_verdict, plants_of
from fleet.analysis.formation import read_truth, ring_config, settling
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig, load_config, to_toml


@dataclass(frozen=True)
class Run:
    scale: float
    decays: bool
    early_rms_mps: float
    late_rms_mps: float
    rate_per_s: float
    wall_s: float
    exit_code: int


def at_zeta_one(cfg: FleetConfig) -> FleetConfig:
    fleet = cfg.fleet.model_copy(update={"noise_bound": 1.0, "noise_floor": 1.0})
    return cfg.model_copy(update={"fleet": fleet})


def run_demo(cfg: FleetConfig, scale: float, duration: float, window: float,
             workdir: Path) -> Run:
    run_dir = workdir / f"scale-{scale:.4f}"
    cfg_path = workdir / f"fleet-{scale:.4f}.toml"
    cfg_path.write_text(to_toml(cfg.scaled_delays(scale)))
    started = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--config", str(cfg_path), "--duration",
         f"{duration:g}", "--out", str(run_dir), "--json", "--no-record"],
        capture_output=True, text=True, timeout=duration + 180,
    )
    wall = time.monotonic() - started
    truth = run_dir / "truth.jsonl"
    if not truth.exists():
        raise SystemExit(f"scale {scale}: the demo left no truth.jsonl: {proc.stderr[-2000:]}")
    judged = settling(read_truth(truth), window)
    return Run(scale, judged.decays, judged.early_rms_mps, judged.late_rms_mps,
               judged.rate_per_s, wall, proc.returncode)


def prediction(cfg: FleetConfig, draws: int) -> dict[str, Any]:
    topo = Topology.from_config(cfg)
    t0 = time.monotonic()
    v = asbuilt_verdict(topo, cfg.gains.k1, cfg.gains.k2, (1.0, 1.0), plants_of(cfg),
                        cfg.fleet.self_delay, draws=draws)
    return {
        "delay_scale_margin": v.delay_scale_margin,
        "margin_spread": list(v.margin_spread),
        "margin_timing": v.margin_timing,
        "draws": v.draws,
        "seconds": round(time.monotonic() - t0, 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--config", metavar="F", default="examples/paper_physical.toml")
    which.add_argument("--ring", type=int, metavar="N", help="the demo's ring of N robots")
    ap.add_argument("--ring-delay", type=float, default=0.1, metavar="S")
    ap.add_argument("--shift", type=float, default=0.0, metavar="M",
                    help="move every start this far in +x (the formation ends as far from "
                    "the x = 0 wall: the guards then stay out of the oscillation)")
    ap.add_argument("--scales", metavar="LIST", help="comma list of delay scales to run")
    ap.add_argument("--bisect", action="store_true", help="bisect around the prediction")
    ap.add_argument("--steps", type=int, default=4, help="bisection runs after the bracket")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S")
    ap.add_argument("--window", type=float, default=15.0, metavar="S")
    ap.add_argument("--draws", type=int, default=6, help="timing draws of the prediction")
    ap.add_argument("--json", metavar="OUT", help="write the runs and the prediction here")
    args = ap.parse_args()
    cfg = at_zeta_one(ring_config(args.ring, delay_s=args.ring_delay) if args.ring
                      else load_config(args.config))
    if args.shift:
        cfg = cfg.model_copy(update={"robots": tuple(
            r.model_copy(update={"start": (r.start[0] + args.shift, r.start[1])})
            for r in cfg.robots)})
    pred = prediction(cfg, args.draws)
    print(f"as built: margin x{pred['delay_scale_margin']:.3f} (over {pred['draws']} "
          f"timing draws x{pred['margin_spread'][0]:.3f}..x{pred['margin_spread'][1]:.3f}; "
          f"{pred['seconds']} s)", flush=True)
    runs: list[Run] = []
    with tempfile.TemporaryDirectory(prefix="boundary-") as tmp:
        work = Path(tmp)

        def one(scale: float) -> Run:
            r = run_demo(cfg, scale, args.duration, args.window, work)
            runs.append(r)
            verdict = "decays" if r.decays else "does not decay"
            print(f"  x{scale:.3f}: {verdict:16s} velocity spread RMS "
                  f"{r.early_rms_mps * 100:.1f} -> {r.late_rms_mps * 100:.1f} cm/s "
                  f"({r.rate_per_s:+.3f}/s; exit {r.exit_code}, {r.wall_s:.0f} s)", flush=True)
            return r

        if args.scales:
            for s in (float(x) for x in args.scales.split(",")):
                one(s)
        if args.bisect:
            m = pred["delay_scale_margin"]
            lo, hi = 0.9 * m, 1.1 * m
            while not one(lo).decays:
                lo *= 0.9
            while one(hi).decays:
                hi *= 1.1
            for _ in range(args.steps):
                mid = 0.5 * (lo + hi)
                if one(mid).decays:
                    lo = mid
                else:
                    hi = mid
            boundary = 0.5 * (lo + hi)
            print(f"measured boundary x{boundary:.3f} (decays at x{lo:.3f}, not at "
                  f"x{hi:.3f}); predicted x{m:.3f}: {100 * (m / boundary - 1):+.1f} %")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"config": args.config if not args.ring else f"ring {args.ring}",
             "shift_m": args.shift,
             "prediction": pred, "runs": [asdict(r) for r in runs]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
