"""The README's main job, run again and again: how often does `fleet demo` exit 0?

Each run is the README's first command's last word, `fleet demo` with its defaults
(or ``--config F``, ``--duration S`` and any extra demo flags after ``--``), as a
child process with its own run directory. Per run: the exit code, and from its
summary the formation error, the velocity spread, the time to converge, the model's
distance (``model_rms_m``) and the centre's motion where the summary has it. The
table ends with each figure's minimum, median and maximum over the runs and the
count of runs that exited 0. Example (about 45 s a run with the defaults):

    python tools/bench/bench_demo_repeat.py --runs 20 --json demo-20.json

A run that exits non-zero keeps its run directory (``--keep`` keeps all of them) so
that its logs can be read; the path is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# The figures a run's summary carries, in the order the table shows them: key, title,
# factor to the unit shown, unit.
FIGURES: tuple[tuple[str, str, float, str], ...] = (
    ("formation_error_m", "formation error", 100.0, "cm"),
    ("velocity_spread_mps", "velocity spread", 100.0, "cm/s"),
    ("time_to_converge_s", "time to converge", 1.0, "s"),
    ("model_rms_m", "distance from the model", 100.0, "cm"),
    ("centre_drift_mps", "centre drift, last 20 s", 100.0, "cm/s"),
    ("centre_travel_m", "centre travel after forming", 100.0, "cm"),
)


def one_run(index: int, workdir: Path, args: argparse.Namespace) -> dict[str, Any]:
    run_dir = workdir / f"run-{index:02d}"
    cmd = [sys.executable, "-m", "fleet.cli", "demo", "--out", str(run_dir), "--json"]
    if args.config:
        cmd += ["--config", args.config]
    if args.duration:
        cmd += ["--duration", f"{args.duration:g}"]
    cmd += args.demo_args
    started = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    wall = time.monotonic() - started
    summary: dict[str, Any] = {}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if lines:
        summary = json.loads(lines[-1])
    row: dict[str, Any] = {"run": index, "exit": proc.returncode, "wall_s": round(wall, 1)}
    for key, *_ in FIGURES:
        row[key] = summary.get(key)
    if proc.returncode != 0:
        row["run_dir"] = str(run_dir)
        row["stderr_tail"] = proc.stderr[-600:]
        why = {rid: r.get("why") for rid, r in summary.get("per_robot", {}).items()
               if r.get("why")}
        if why:
            row["why"] = why
    elif not args.keep:
        shutil.rmtree(run_dir, ignore_errors=True)
    return row


def _cell(value: Any, factor: float) -> str:
    return "-" if value is None else f"{value * factor:.2f}"


def print_table(rows: list[dict[str, Any]]) -> None:
    heads = ["run", "exit", "wall s"] + [f"{t} ({u})" for _, t, _, u in FIGURES]
    print(" | ".join(heads))
    for r in rows:
        cells = [str(r["run"]), str(r["exit"]), f"{r['wall_s']:.0f}"]
        cells += [_cell(r[key], f) for key, _, f, _ in FIGURES]
        print(" | ".join(cells) + (f"   kept: {r['run_dir']}" if "run_dir" in r else ""))
        if "why" in r:
            print("    why: " + "; ".join(f"{k}: {v}" for k, v in r["why"].items()))
    print()
    for key, title, factor, unit in FIGURES:
        vals = [r[key] * factor for r in rows if r[key] is not None]
        if vals:
            print(f"{title}: min {min(vals):.2f}, median {statistics.median(vals):.2f}, "
                  f"max {max(vals):.2f} {unit} ({len(vals)} runs)")
    ok = sum(r["exit"] == 0 for r in rows)
    print(f"exit 0 in {ok} of {len(rows)} runs")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Flags after -- go to fleet demo.")
    p.add_argument("--runs", type=int, default=20, help="how many demos (default 20)")
    p.add_argument("--config", help="a fleet file (default: the demo's own)")
    p.add_argument("--duration", type=float, help="each demo's --duration")
    p.add_argument("--timeout", type=float, default=600.0, help="per run, s (default 600)")
    p.add_argument("--keep", action="store_true", help="keep every run's directory")
    p.add_argument("--json", metavar="OUT", help="write the rows and the counts here")
    p.add_argument("demo_args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.demo_args[:1] == ["--"]:
        args.demo_args = args.demo_args[1:]
    workdir = Path(tempfile.mkdtemp(prefix="demo-repeat-"))
    rows: list[dict[str, Any]] = []
    try:
        for i in range(1, args.runs + 1):
            row = one_run(i, workdir, args)
            rows.append(row)
            print(f"run {i}/{args.runs}: exit {row['exit']} in {row['wall_s']:.0f} s",
                  file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(f"interrupted after {len(rows)} runs", file=sys.stderr)
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"runs": rows, "exit_0": sum(r["exit"] == 0 for r in rows), "of": len(rows)},
            indent=1))
    if not any("run_dir" in r for r in rows) and not args.keep:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0 if rows and all(r["exit"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
