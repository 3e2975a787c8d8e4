"""Benchmark: how long the ``fleet`` command takes to start, as whole processes.

    python tools/bench/bench_startup.py [--runs 10] [--module] [--json OUT]

Runs ``python -c pass`` (the interpreter's own start-up, the floor), ``fleet --help``,
``fleet analyze --config examples/paper_physical.toml`` (with ``--plant ideal`` and as
built) and ``fleet sim --config
examples/paper_physical.toml`` ``--runs`` times each, alternating (one of each per
round, so that a burst of load on a shared machine hits every command alike), and prints
per command the min/median/max wall-clock time, the same for the CPU time of the process
(user + system, from the kernel's accounting of the reaped child) and the median wall time
minus that of ``python -c pass``. ``fleet`` is the venv's console script next to this
interpreter; ``--module`` runs ``python -m fleet.cli`` instead (as the launcher does).
One untimed round comes first (disk caches). The children inherit the environment, so
with ``PYTHONDONTWRITEBYTECODE`` set and no ``__pycache__`` in the tree every run
compiles fleet's modules anew; ``--pyc`` lets them write and use bytecode caches, as on a
user's machine. Targets (median wall time): ``fleet --help`` under 0.2 s, ``fleet
analyze --plant ideal`` under 0.6 s; exit 1 when one is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = "examples/paper_physical.toml"
# The commands' own exit codes that are not failures: 3 is "not stable / did not converge".
OK_CODES = (0, 3)
# The start-up target was set for fleet analyze on the continuous model (what it
# computed then, and --plant ideal computes now); the as-built verdict's computation
# comes on top of it (its figures in docs/analysis.md).
TARGETS_S = {"fleet --help": 0.2, "fleet analyze --plant ideal": 0.6}


@dataclass
class Timings:
    """One command's samples, in seconds."""

    name: str
    argv: list[str]
    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    def row(self) -> dict[str, float]:
        return {
            "wall_min": min(self.wall),
            "wall_median": statistics.median(self.wall),
            "wall_max": max(self.wall),
            "cpu_min": min(self.cpu),
            "cpu_median": statistics.median(self.cpu),
            "cpu_max": max(self.cpu),
        }


def fleet_argv(module: bool) -> list[str]:
    """The ``fleet`` command: the console script beside this interpreter, else the module."""
    script = Path(sys.executable).with_name("fleet")
    if module or not script.exists():
        return [sys.executable, "-m", "fleet.cli"]
    return [str(script)]


def commands(module: bool) -> list[Timings]:
    fleet = fleet_argv(module)
    return [
        Timings("python -c pass", [sys.executable, "-c", "pass"]),
        Timings("fleet --help", [*fleet, "--help"]),
        Timings("fleet analyze --plant ideal",
                [*fleet, "analyze", "--config", EXAMPLE, "--plant", "ideal"]),
        Timings("fleet analyze", [*fleet, "analyze", "--config", EXAMPLE]),
        Timings("fleet sim", [*fleet, "sim", "--config", EXAMPLE]),
    ]


def run_once(cmd: Timings, env: dict[str, str], *, timed: bool = True) -> None:
    """Run ``cmd`` once and append its wall and CPU time (unless not ``timed``); a failure
    ends the benchmark."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd.argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        check=False,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in OK_CODES:
        sys.stderr.write(proc.stderr.decode(errors="replace"))
        raise SystemExit(
            f"bench_startup: {' '.join(cmd.argv)} exited {proc.returncode}; "
            "fix the command (its stderr is above) before timing it"
        )
    if not timed:
        return
    cmd.wall.append(wall)
    cmd.cpu.append(
        (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=10, help="runs per command (default 10)")
    p.add_argument("--module", action="store_true",
                   help="time python -m fleet.cli instead of the fleet script")
    p.add_argument("--pyc", action="store_true",
                   help="let the children write and use bytecode caches (drops "
                   "PYTHONDONTWRITEBYTECODE from their environment)")
    p.add_argument("--json", metavar="OUT", help="also write the samples and medians here")
    args = p.parse_args(argv)
    if args.runs < 1:
        p.error(f"--runs {args.runs}: give at least 1")
    env = dict(os.environ)
    if args.pyc:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    bytecode = "no bytecode written" if env.get("PYTHONDONTWRITEBYTECODE") else "bytecode cached"
    cmds = commands(args.module)
    for cmd in cmds:  # the untimed round
        run_once(cmd, env, timed=False)
    for round_no in range(args.runs):
        for cmd in cmds:
            run_once(cmd, env)
        print(f"round {round_no + 1}/{args.runs} done", file=sys.stderr)

    floor = statistics.median(cmds[0].wall)
    print(f"{args.runs} runs each, alternating, {bytecode}; times in seconds; "
          f"'- pass' = median wall minus python -c pass's")
    print(f"{'command':<16} {'wall min':>8} {'median':>8} {'max':>8}   "
          f"{'cpu min':>8} {'median':>8} {'max':>8}   {'- pass':>7}  target")
    missed: list[str] = []
    rows = []
    for cmd in cmds:
        r = cmd.row()
        target = TARGETS_S.get(cmd.name)
        verdict = ""
        if target is not None:
            ok = r["wall_median"] < target
            verdict = f"< {target:g} {'ok' if ok else 'MISSED'}"
            if not ok:
                missed.append(f"{cmd.name}: median {r['wall_median']:.3f} s >= {target:g} s")
        print(f"{cmd.name:<16} {r['wall_min']:8.3f} {r['wall_median']:8.3f} {r['wall_max']:8.3f}"
              f"   {r['cpu_min']:8.3f} {r['cpu_median']:8.3f} {r['cpu_max']:8.3f}"
              f"   {r['wall_median'] - floor:7.3f}  {verdict}")
        rows.append({"command": cmd.name, "argv": cmd.argv, **r,
                     "wall_median_minus_pass": r["wall_median"] - floor,
                     "target_s": target, "wall": cmd.wall, "cpu": cmd.cpu})
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"runs": args.runs, "python": sys.executable,
                                   "bytecode": bytecode, "commands": rows}, indent=2) + "\n")
    for line in missed:
        print(f"target missed: {line}", file=sys.stderr)
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
