"""Run the end-to-end tests beside CPU hogs, and say which pass, which fail, how long.

    python tools/loadtest.py                      # the end-to-end tests beside 4 hogs
    python tools/loadtest.py --hogs 2 -k demo     # a selection, 2 hogs
    python tools/loadtest.py --repeat 3 tests/ops/test_say_why.py
    python tools/loadtest.py --list               # which tests it would run

Why: the fleet's end-to-end tests (agents, demos, the emulator, real processes and
timing) pass on a quiet machine, and users run the fleet on busy ones: this shows what
breaks when other programs take the CPU. A *hog* is a process that busy-loops
(``while True: pass``), one core's worth each; ``--hogs 0`` is the quiet baseline.

Which tests: every ``test_*.py`` under the end-to-end directories (:data:`E2E_DIRS`)
and any other test file whose source starts agents, demos or the emulator (one of
:data:`E2E_MARKERS`), or the paths given. pytest runs them (once per ``--repeat``, in
one process each round, ``-k`` passed on) with a JUnit XML report, from which each
test's outcome, duration and first line of failure are read. The hogs start before the
first round and are ended (by their process ids) after the last, or on any error.
The load average before and after is printed beside the results. Exit status 0 when
every test passed in every round, 1 otherwise, 2 for bad usage.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
E2E_DIRS = ("tests/ops", "tests/faults", "tests/runtime")
# a test file whose source holds one of these starts real agents, demos or emulators
# (physical_demo: tests/conftest.py's shared demo run; _fleet("agent": a helper's command)
E2E_MARKERS = ("run_demo(", "LocalFleet(", "FleetEmulator(", "Agent(", "physical_demo",
               '"fleet.cli", "demo"', '"fleet.cli", "agent"', '"fleet.cli", "emulate"',
               '_fleet("agent"', '_fleet("emulate"')
HOG_CODE = "while True:\n    pass\n"


def e2e_tests(root: Path = ROOT) -> list[Path]:
    """The end-to-end test files of the module doc, in path order."""
    found = []
    for path in sorted((root / "tests").rglob("test_*.py")):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(tuple(d + "/" for d in E2E_DIRS)):
            found.append(path)
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        if any(m in text for m in E2E_MARKERS):
            found.append(path)
    return found


@dataclass
class Result:
    """One test over the rounds: its outcomes and durations, the failures' first lines."""

    name: str
    outcomes: list[str] = field(default_factory=list)
    durations_s: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(1 for o in self.outcomes if o in ("failed", "error"))

    def row(self) -> dict[str, Any]:
        return {
            "test": self.name,
            "passed": self.outcomes.count("passed"),
            "failed": self.failed,
            "skipped": self.outcomes.count("skipped"),
            "median_s": round(statistics.median(self.durations_s), 2) if self.durations_s else None,
            "max_s": round(max(self.durations_s), 2) if self.durations_s else None,
            "failures": self.failures,
        }


def read_junit(path: Path) -> list[tuple[str, str, float, str]]:
    """(test id, outcome, seconds, first line of the failure) per test case."""
    out = []
    for case in ET.parse(path).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        seconds = float(case.get("time") or 0.0)
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            el = case.find(tag)
            if el is not None:
                outcome = {"failure": "failed"}.get(tag, tag)
                text = (el.get("message") or el.text or "").strip()
                message = text.splitlines()[0][:300] if text else ""
                break
        out.append((name, outcome, seconds, message))
    return out


def start_hogs(n: int) -> list[subprocess.Popen[bytes]]:
    """``n`` busy-looping processes, each told to end with this one (Linux)."""
    from fleet.runtime.procs import die_with_parent

    return [
        subprocess.Popen([sys.executable, "-c", HOG_CODE], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         preexec_fn=die_with_parent)
        for _ in range(n)
    ]


def stop_hogs(hogs: Sequence[subprocess.Popen[bytes]]) -> None:
    for h in hogs:
        if h.poll() is None:
            h.kill()
    for h in hogs:
        h.wait(10.0)


def run_round(paths: Sequence[Path], keyword: str | None, junit: Path,
              extra: Sequence[str]) -> tuple[int, float]:
    """One pytest run over ``paths``; its exit status and wall time."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
           f"--junitxml={junit}", *extra, *(str(p) for p in paths)]
    if keyword:
        cmd += ["-k", keyword]
    started = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, check=False)
    return proc.returncode, time.monotonic() - started


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python tools/loadtest.py",
        description="Run the end-to-end tests (agents, demos, the emulator) beside CPU "
        "hogs and report which pass or fail, with their durations.")
    ap.add_argument("paths", nargs="*", help="test files, directories or node ids (default: the "
                    f"end-to-end tests: {', '.join(E2E_DIRS)} and test files that start "
                    "agents, demos or the emulator)")
    ap.add_argument("--hogs", type=int, default=4, metavar="N",
                    help="busy-looping processes beside the tests (default 4; 0: none)")
    ap.add_argument("--repeat", type=int, default=1, metavar="R",
                    help="run the selection R times (default 1)")
    ap.add_argument("-k", dest="keyword", metavar="EXPR",
                    help="pytest's -k: only the tests whose names match EXPR")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object")
    ap.add_argument("--list", action="store_true",
                    help="print the test files it would run, and exit")
    ap.add_argument("--pytest-arg", action="append", default=[], metavar="ARG",
                    help="one more argument for pytest (repeatable), e.g. --pytest-arg=-x")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.hogs < 0 or args.repeat < 1:
        print("loadtest: --hogs must be >= 0 and --repeat >= 1", file=sys.stderr)
        return 2
    paths = [Path(p).resolve() for p in args.paths] or e2e_tests()
    missing = [p for p in paths if not Path(str(p).split("::", 1)[0]).exists()]
    if missing:
        print(f"loadtest: no such test path: {missing[0]}", file=sys.stderr)
        return 2
    if args.list:
        for p in paths:
            print(p.relative_to(ROOT) if p.is_relative_to(ROOT) else p)
        return 0
    results: dict[str, Result] = {}
    rounds: list[dict[str, Any]] = []
    load_before = os.getloadavg()
    hogs: list[subprocess.Popen[bytes]] = []
    try:
        hogs = start_hogs(args.hogs)
        with tempfile.TemporaryDirectory(prefix="loadtest-") as tmp:
            for k in range(args.repeat):
                junit = Path(tmp) / f"round{k}.xml"
                print(f"loadtest: round {k + 1}/{args.repeat}, {args.hogs} hogs, "
                      f"{len(paths)} test files", file=sys.stderr, flush=True)
                status, wall = run_round(paths, args.keyword, junit, args.pytest_arg)
                rounds.append({"status": status, "wall_s": round(wall, 1)})
                if not junit.exists():
                    print(f"loadtest: pytest wrote no report (exit {status})", file=sys.stderr)
                    return 1
                for name, outcome, seconds, message in read_junit(junit):
                    r = results.setdefault(name, Result(name))
                    r.outcomes.append(outcome)
                    r.durations_s.append(seconds)
                    if message and outcome in ("failed", "error"):
                        r.failures.append(message)
    finally:
        stop_hogs(hogs)
    load_after = os.getloadavg()
    rows = [r.row() for r in results.values()]
    report = {
        "hogs": args.hogs, "repeat": args.repeat, "keyword": args.keyword,
        "cores": len(os.sched_getaffinity(0)),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in load_after],
        "rounds": rounds, "tests": rows,
        "failed": sorted(r["test"] for r in rows if r["failed"]),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print(report)
    return 1 if report["failed"] or any(r["status"] not in (0, 5) for r in rounds) else 0


def _print(report: dict[str, Any]) -> None:
    print(f"{report['hogs']} hogs on {report['cores']} cores, {report['repeat']} round(s); "
          f"load average {report['load_before'][0]:.1f} before, "
          f"{report['load_after'][0]:.1f} after")
    width = max((len(r["test"]) for r in report["tests"]), default=10)
    for r in sorted(report["tests"], key=lambda r: (-r["failed"], r["test"])):
        mark = "FAIL" if r["failed"] else ("skip" if r["skipped"] and not r["passed"] else "ok")
        print(f"{mark:4} {r['test']:<{width}}  {r['passed']}/{r['passed'] + r['failed']} "
              f"passed  median {r['median_s']} s, max {r['max_s']} s")
        for f in dict.fromkeys(r["failures"]):
            print(f"       {f}")
    n = len(report["tests"])
    print(f"{n - len(report['failed'])} of {n} tests passed every round"
          + (f"; failed: {', '.join(report['failed'])}" if report["failed"] else ""))


if __name__ == "__main__":
    sys.exit(main())
