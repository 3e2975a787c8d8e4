"""Benchmark: `fleet ping`'s survey on a running fleet: its wall time, and what it does to
the agents' control loops.

    python tools/bench/bench_survey.py [--robots 4,16] [--rate 50] [--samples 20]
        [--duration 15] [--json OUT]
    python tools/bench/bench_survey.py --quick        # 4 robots, short windows

Per fleet size N: one ``fleet emulate`` process and N agent workers
(tools/bench/_agentbench_agent.py: a real ``fleet.runtime.agent.Agent``, as in
bench_agent_jitter.py) on loopback Zenoh, a ring of links both ways (2N directed links),
control at ``--rate``. An operator session connected to every agent asks for the
surveys exactly as ``fleet ping`` does (:func:`fleet.net.survey.request_surveys`:
``--samples`` pings per link at ``fleet ping``'s default pacing, 25 pings/s per link but
at most 200/s for the fleet (:func:`fleet.net.survey.paced_rate`: 25/s for 4 robots, 6.25/s
for 16), 0.2 s of warm-up, every agent at once).

Two windows of ``--duration`` s, one after the other, each opened by SIGUSR1 (which
clears the agents' timing records):

* ``quiet``: the fleet drives (it starts in formation), nobody surveys;
* ``survey``: surveys back to back for the whole window.

Columns: survey wall time (min / median / max over the window's surveys; target for 4
robots: under 2 s), pings lost, and per window the agents' control-loop period jitter
(|period - 1/rate|; median and max over agents of their p99) and CPU of the agents. The
links are loopback (no netem), so the survey's time is its pacing, not the delays: a
link with delay d adds about 2d (the last reply's round trip).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c
from bench_agent_jitter import START_BUDGET_S, _spawn_chain, _summary

TARGET_WALL_S = 2.0  # 4 robots, 20 samples per link


def _jitter(observer: c.DiagObserver, ids: list[str], end_ns: int) -> dict[str, Any]:
    observer.wait(lambda s: all(s[r]["t_ns"] >= end_ns for r in ids), 10.0)
    final = observer.snapshot()
    per = [
        {
            "id": r,
            "jitter_ms": final[r]["loop"]["jitter_ms"],
            "loops": final[r]["loop"]["loops"],
            "overruns": final[r]["loop"]["overruns"],
        }
        for r in ids
    ]
    return _summary(per)


def run(
    n: int, rate: float, samples: int, duration_s: float, settle_s: float, arming: str
) -> dict[str, Any]:
    from fleet.config import load_config
    from fleet.net.survey import SurveyRequest, paced_rate, request_surveys

    workdir = c.make_workdir(f"surveybench-{n}-")
    name = f"survbench{os.getpid()}n{n}"
    cfg_path = workdir / "fleet.toml"
    cfg_path.write_text(c.fleet_toml(name, n, rate) + f'[safety]\narming = "{arming}"\n')
    cfg = load_config(cfg_path)
    group = c.ProcGroup(workdir)
    observer: c.DiagObserver | None = None
    ids = list(cfg.robot_ids)
    lifetime = 2 * START_BUDGET_S + settle_s + 2 * duration_s + 120.0
    windows: dict[str, Any] = {}
    walls: list[float] = []
    lost = 0
    failures: list[str] = []
    try:
        devices = c.start_emulator(group, cfg_path, lifetime + 60.0)
        procs, ports, _ = _spawn_chain(
            group, n, lambda i, port: c.agent_argv(cfg_path, ids[i], devices, port, lifetime),
            60.0,
        )
        observer = c.DiagObserver(f"fleet/{name}", [c.endpoint(p) for p in ports])
        if not observer.wait(lambda s: all(r in s for r in ids), 30.0):
            raise RuntimeError("not every agent published a diag in 30 s")
        time.sleep(settle_s)
        rate = paced_rate(cfg.survey.rate_hz, len(cfg.directed_links()))
        request = SurveyRequest(samples=samples, warmup_s=0.2, rate_hz=rate)
        for label in ("quiet", "survey"):
            group.signal_all(signal.SIGUSR1, procs)
            mark0 = c.cpu_mark(group.procs)
            load = c.load_average()
            c.log(f"  {n} robots, {label}: {duration_s:g} s (load average {load[0]:.2f})")
            end = time.monotonic() + duration_s
            if label == "quiet":
                time.sleep(duration_s)
            while label == "survey" and time.monotonic() < end:
                t0 = time.monotonic()
                answers, failed = request_surveys(observer.bus, ids, request, 20.0)
                walls.append(time.monotonic() - t0)
                failures += list(failed.values())
                lost += sum(lk.lost for a in answers.values() for lk in a.links.values())
            end_ns = time.time_ns()
            cpu = c.cpu_between(mark0, c.cpu_mark(group.procs))
            per = cpu["per_proc_cores"]
            windows[label] = {
                "jitter": _jitter(observer, ids, end_ns),
                "agents_cores": round(sum(v for k, v in per.items() if k != "emulator"), 3),
                "load_average_start": load[0],
            }
    finally:
        if observer is not None:
            observer.close()
        group.stop_all()
    group.remove_workdir()
    return {
        "robots": n,
        "links": len(cfg.directed_links()),
        "rate_hz": rate,
        "arming": arming,
        "samples": samples,
        "surveys": len(walls),
        "wall_s": {
            "min": min(walls) if walls else None,
            "median": statistics.median(walls) if walls else None,
            "max": max(walls) if walls else None,
        },
        "lost": lost,
        "failures": failures[:5],
        "windows": windows,
    }


def _print(rows: list[dict[str, Any]]) -> None:
    head = (
        f"{'robots':>6} {'links':>5} {'surveys':>7} {'wall s min/med/max':>20} {'lost':>4}"
        f" | {'quiet p99 med/max ms':>20} {'cores':>5} | {'survey p99 med/max ms':>21}"
        f" {'cores':>5} | {'p99 max ratio':>13}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        q, s = r["windows"]["quiet"], r["windows"]["survey"]
        w = r["wall_s"]
        qj, sj = q["jitter"], s["jitter"]
        ratio = (
            sj["p99_max_ms"] / qj["p99_max_ms"]
            if qj["p99_max_ms"] and sj["p99_max_ms"] is not None
            else None
        )
        print(
            f"{r['robots']:>6} {r['links']:>5} {r['surveys']:>7} "
            f"{c.fmt(w['min'], 2) + '/' + c.fmt(w['median'], 2) + '/' + c.fmt(w['max'], 2):>20}"
            f" {r['lost']:>4} | "
            f"{c.fmt(qj['p99_median_ms']) + '/' + c.fmt(qj['p99_max_ms']):>20} "
            f"{q['agents_cores']:>5.2f} | "
            f"{c.fmt(sj['p99_median_ms']) + '/' + c.fmt(sj['p99_max_ms']):>21} "
            f"{s['agents_cores']:>5.2f} | {c.fmt(ratio, 2):>13}"
        )
    four = [r for r in rows if r["robots"] == 4 and r["wall_s"]["max"] is not None]
    if four:
        ok = four[0]["wall_s"]["max"] < TARGET_WALL_S
        print(
            f"target: a 4-robot survey under {TARGET_WALL_S:g} s: "
            f"{'met' if ok else 'MISSED'} (max {four[0]['wall_s']['max']:.2f} s)"
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="4,16")
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--quick", action="store_true", help="4 robots, 6 s windows")
    ap.add_argument(
        "--arming", choices=["strict", "warn", "off"], default="off",
        help="[safety] arming of the fleet (default off, the config's default)",
    )
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    c.sigterm_as_interrupt()
    sizes = [4] if args.quick else [int(x) for x in args.robots.split(",")]
    duration = 6.0 if args.quick else args.duration
    rows = []
    for n in sizes:
        c.log(f"fleet of {n}:")
        rows.append(run(n, args.rate, args.samples, duration, args.settle, args.arming))
    _print(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "argv": sys.argv}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
