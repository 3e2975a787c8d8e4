"""Benchmark: strict arming's cost, the fleet's one delay-margin verdict computed by the
elected agent (fleet.runtime.arming).

    python tools/bench/bench_arming.py [--robots 4,16,32] [--rate 50] [--window 60]
        [--settle 30] [--arming strict|warn|off] [--per-process K] [--json OUT]
    python tools/bench/bench_arming.py --quick        # 4 robots, a 20 s window

Per fleet size N: one ``fleet emulate`` process and N agent workers
(tools/bench/_agentbench_agent.py: a real ``fleet.runtime.agent.Agent``, as in
bench_survey.py) on loopback Zenoh, a ring of links both ways (2N directed links, no
netem), control at ``--rate``, ``[safety] arming = "strict"`` (the default). The agents
start in formation, so once the verdict lets them they drive but hardly move.
``--per-process K`` (K > 1): the agents K to a process instead, on one Zenoh session and
one loop thread (tools/bench/_agentbench_multi.py ``--shared-session --one-thread``, the
layout a host of 32 emulated robots needs: one process per agent does not start on two
cores); the rows are then of processes (the elected's holds r1 to rK), and the per-agent
figures are a process's divided by K.

Measured, over a window of ``--window`` s that opens once every agent has published a
diag and ``--settle`` s have passed:

* CPU (cores) of the elected agent's process with its verdict worker (r1, the first
  robot of the file), of r2 (the first standby, whose worker idles), and of the other
  agents (mean and max of one process each); the machine's busy cores; the load average
  at the window's start and end;
* the verdicts r1 computed in the window (its diag's ``margin.verdicts``) and the
  verdict's period (window / verdicts; the elected agent recomputes when an age moves
  a grid cell, every 30 s anyway, at most every 5 s, one at a time, so a verdict slower
  than that sets the period itself), and the verdict's age as the other agents see it
  (``margin.verdict_age_s``: max over agents at the window's end);
* from the start: how long after the first diag the first verdict, and the first
  verdict on measured ages, reached every agent; how many robots drove.

CPU is read from ``/proc/<pid>/task/*/schedstat`` of each agent process and of its
child processes (the verdict worker).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c
from bench_agent_jitter import START_BUDGET_S, _spawn_chain, _spawn_groups


def _children(pid: int) -> list[int]:
    out: list[int] = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{task}/children") as fh:
                out += [int(x) for x in fh.read().split()]
    return out


def _tree_cpu_s(pid: int) -> float:
    """On-CPU seconds of a process and its live children (the verdict worker)."""
    return c.proc_cpu_s(pid) + sum(c.proc_cpu_s(k) for k in _children(pid))


def _margins(observer: c.DiagObserver) -> dict[str, dict[str, Any]]:
    return {r: d.get("margin", {}) for r, d in observer.snapshot().items()}


def _holds(snap: dict[str, dict[str, Any]]) -> dict[str, tuple[int, str]]:
    count: collections.Counter[str] = collections.Counter()
    words: dict[str, str] = {}
    for d in snap.values():
        safety = d.get("safety", {})
        if safety.get("driving"):
            continue
        code = str(safety.get("reason"))
        count[code] += 1
        words.setdefault(code, str(safety.get("why")))
    return {code: (k, words[code]) for code, k in count.items()}


def run(n: int, rate: float, window_s: float, settle_s: float, arming: str = "strict",
        per_process: int = 1) -> dict[str, Any]:
    from fleet.config import load_config

    workdir = c.make_workdir(f"armingbench-{n}-")
    name = f"armbench{os.getpid()}n{n}"
    cfg_path = workdir / "fleet.toml"
    cfg_path.write_text(c.fleet_toml(name, n, rate) + f'[safety]\narming = "{arming}"\n')
    cfg = load_config(cfg_path)
    ids = list(cfg.robot_ids)
    group = c.ProcGroup(workdir)
    observer: c.DiagObserver | None = None
    lifetime = START_BUDGET_S + settle_s + window_s + 600.0
    out: dict[str, Any] = {"robots": n, "links": len(cfg.directed_links()), "rate_hz": rate,
                           "arming": arming, "agents_per_process": per_process}
    try:
        devices = c.start_emulator(group, cfg_path, lifetime + 60.0)
        if per_process == 1:
            procs, ports, _ = _spawn_chain(
                group, n, lambda i, port: c.agent_argv(cfg_path, ids[i], devices, port,
                                                       lifetime),
                60.0,
            )
        else:
            procs, ports = _spawn_groups(group, cfg_path, ids, devices, per_process, lifetime,
                                         60.0 + 10.0 * per_process, shared=True,
                                         extra=("--one-thread",))
        observer = c.DiagObserver(f"fleet/{name}", [c.endpoint(p) for p in ports])
        if not observer.wait(lambda s: all(r in s for r in ids), 60.0):
            raise RuntimeError("not every agent published a diag in 60 s")
        t0 = time.monotonic()
        first: dict[str, float | None] = {"any": None, "measured": None}
        settle_end = t0 + settle_s
        while time.monotonic() < settle_end:
            m = _margins(observer)
            now = time.monotonic() - t0
            if first["any"] is None and all(m.get(r, {}).get("basis") for r in ids):
                first["any"] = round(now, 1)
            if first["measured"] is None and all(
                    m.get(r, {}).get("basis") == "measured" for r in ids):
                first["measured"] = round(now, 1)
            time.sleep(0.2)
        by_name = {p.name: p for p in procs}
        mark0 = c.cpu_mark(group.procs)
        tree0 = {p.name: _tree_cpu_s(p.popen.pid) for p in procs}
        load0 = c.load_average()
        verdicts0 = _margins(observer).get("r1", {}).get("verdicts") or 0
        c.log(f"  {n} robots: window of {window_s:g} s (load average {load0[0]:.2f})")
        time.sleep(window_s)
        tree1 = {p.name: _tree_cpu_s(p.popen.pid) for p in procs}
        cpu = c.cpu_between(mark0, c.cpu_mark(group.procs))
        wall = cpu["wall_s"]
        load1 = c.load_average()
        margins = _margins(observer)
        verdicts1 = margins.get("r1", {}).get("verdicts") or 0
        cores = {k: (tree1[k] - tree0[k]) / wall for k in tree0}
        others = [cores[f"w{i + 1}"] for i in range(2, len(procs)) if f"w{i + 1}" in by_name]
        ages = [m.get("verdict_age_s") for r, m in margins.items() if r != "r1"]
        snap = observer.snapshot()
        out.update({
            "first_verdict_s": first["any"],
            "first_measured_verdict_s": first["measured"],
            "elected_cores": round(cores["w1"], 3),
            "standby_cores": round(cores.get("w2", 0.0), 3),
            "others_cores_mean": round(sum(others) / len(others), 3) if others else None,
            "others_cores_max": round(max(others), 3) if others else None,
            "machine_cores": round(cpu["machine_cores"], 2),
            "load_average": [round(load0[0], 2), round(load1[0], 2)],
            "verdicts_in_window": verdicts1 - verdicts0,
            "verdict_period_s": round(wall / (verdicts1 - verdicts0), 1)
            if verdicts1 > verdicts0 else None,
            "verdict_age_s_max": max((a for a in ages if a is not None), default=None),
            "elected": sorted({str(m["elected"]) for m in margins.values() if m.get("elected")}),
            "driving": sum(1 for d in snap.values() if d.get("safety", {}).get("driving")),
            # why the others do not drive, as their diags say it: each hold's code, how
            # many hold for it, and one of their explanations
            "holds": {code: [n_code, why] for code, (n_code, why) in _holds(snap).items()},
            "stable": margins.get("r1", {}).get("stable"),
            "window_s": round(wall, 1),
        })
    finally:
        if observer is not None:
            observer.close()
        group.stop_all()
    group.remove_workdir()
    return out


def _print(rows: list[dict[str, Any]]) -> None:
    grouped = any(r["agents_per_process"] > 1 for r in rows)
    # grouped, the rows are processes: the elected's (r1..rK), the next one, the rest
    head = ("robots", "first verdict s", "measured s", "elected cores",
            "2nd process" if grouped else "standby", "others mean", "others max", "machine",
            "load", "verdicts", "period s", "age max s", "driving")
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(str(x) for x in (
            r["robots"], r["first_verdict_s"], r["first_measured_verdict_s"],
            r["elected_cores"], r["standby_cores"], r["others_cores_mean"],
            r["others_cores_max"], r["machine_cores"],
            f"{r['load_average'][0]}-{r['load_average'][1]}", r["verdicts_in_window"],
            r["verdict_period_s"], r["verdict_age_s_max"], f"{r['driving']}/{r['robots']}",
        )))
        if r.get("holds"):
            print(f"  {r['robots']} robots, holding: {r['holds']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="4,16,32", help="fleet sizes, comma-separated")
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50)")
    ap.add_argument("--window", type=float, default=60.0,
                    help="the measured window, s (default 60)")
    ap.add_argument("--settle", type=float, default=30.0,
                    help="from the first diags to the window, s (default 30)")
    ap.add_argument("--arming", choices=["strict", "warn", "off"], default="strict",
                    help="[safety] arming of the fleet (default strict; off: the baseline)")
    ap.add_argument("--per-process", type=int, default=1, metavar="K",
                    help="agents per process (default 1; K > 1: one session, one loop thread)")
    ap.add_argument("--quick", action="store_true", help="4 robots, a 20 s window")
    ap.add_argument("--json", metavar="OUT", help="also write the rows as JSON")
    args = ap.parse_args()
    c.sigterm_as_interrupt()
    sizes = [4] if args.quick else [int(x) for x in args.robots.split(",")]
    window = 20.0 if args.quick else args.window
    rows = []
    for n in sizes:
        rows.append(run(n, args.rate, window, 15.0 if args.quick else args.settle, args.arming,
                        max(1, args.per_process)))
        c.log(json.dumps(rows[-1]))
    _print(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
