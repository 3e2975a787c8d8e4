"""Benchmark: the machine's own stalls, the floor under every jitter figure here.

    python tools/bench/bench_machine_stalls.py [--duration 300] [--windows 20,60]
        [--rate 50] [--rt-priority 10] [--json OUT]

Two tools/bench/_stall_witness.py processes and nothing else: a detector ticking at
500 Hz at SCHED_FIFO priority ``--rt-priority + 10`` (above any agent loop), and a
loop doing no work at the agents' rate and priority (``--rate``, ``--rt-priority``:
what the jitter bench's agents would see if their work cost nothing). Over
``--duration`` s it cuts their records into windows of each length in ``--windows``,
as the jitter bench's measurement windows are, and prints per window: the detector's
stalls (periods 2 ms and 10 ms longer than its own) and its longest, and the no-work
loop's jitter p99 (``|period - 1/rate|``). A window in which the no-work loop's p99 is
over 1 ms is one where no program on this machine could have met the 1 ms target.
Needs root (or CAP_SYS_NICE) for SCHED_FIFO; without it the witnesses tick at normal
priority and say so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c
import numpy as np

TARGET_MS = 1.0


def _windows(
    ticks: np.ndarray, rate_hz: float, start_ns: int, end_ns: int, length_s: float,
    work: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    rows = []
    step = round(length_s * 1e9)
    for w0 in range(start_ns, end_ns - step + 1, step):
        rows.append(c.witness_report(ticks, rate_hz, w0, w0 + step, work))
    return rows


def run(duration_s: float, windows_s: list[float], rate_hz: float, rt: int) -> dict[str, Any]:
    group = c.ProcGroup(c.make_workdir("machine-stalls-"))
    try:
        detector, det_path = c.start_witness(group, "detector", c.WITNESS_RATE_HZ, rt + 10,
                                             duration_s + 60, c.WITNESS_WORK_EVERY)
        loop, loop_path = c.start_witness(group, "loop", rate_hz, rt, duration_s + 60)
        time.sleep(1.0)  # both up and ticking
        start_ns = time.time_ns()
        c.log(f"measuring {duration_s:g} s (load average {c.load_average()[0]:.2f})")
        for k in range(int(duration_s // 30)):
            time.sleep(30.0)
            c.log(f"  {30 * (k + 1)} s")
        time.sleep(duration_s % 30)
        end_ns = time.time_ns()
        group.stop([detector, loop])
        notes = [p.tail(1) for p in (detector, loop) if p.tail(1)]
        det, lp = c.witness_ticks(det_path), c.witness_ticks(loop_path)
        work = c.witness_work(det_path)
    finally:
        group.stop_all()
    group.remove_workdir()
    out: dict[str, Any] = {
        "duration_s": duration_s, "rate_hz": rate_hz, "rt_priority": rt, "notes": notes,
        "detector": c.witness_report(det, c.WITNESS_RATE_HZ, start_ns, end_ns, work),
        "loop": c.witness_report(lp, rate_hz, start_ns, end_ns),
        "windows": {},
    }
    for length in windows_s:
        d_rows = _windows(det, c.WITNESS_RATE_HZ, start_ns, end_ns, length, work)
        l_rows = _windows(lp, rate_hz, start_ns, end_ns, length)
        out["windows"][f"{length:g}"] = [
            {"detector": d, "loop": lr} for d, lr in zip(d_rows, l_rows, strict=True)
        ]
    return out


def report(res: dict[str, Any]) -> None:
    d, lp = res["detector"], res["loop"]
    minutes = res["duration_s"] / 60
    print(f"\n# The machine's stalls, {res['duration_s']:g} s, nothing else of ours running")
    print(f"detector ({c.WITNESS_RATE_HZ:g} Hz, SCHED_FIFO {res['rt_priority'] + 10}): "
          f"{d['stalls_over_2ms']} stalls of 2 ms or more ({d['stalls_over_2ms'] / minutes:.1f}"
          f" a minute), {d['stalls_over_10ms']} of 10 ms or more, longest {d['longest_ms']} ms,"
          f" {d['lost_s']} s lost in all; its fixed work {d.get('work_us_p50')} us p50, "
          f"{d.get('work_us_p90')} us p90")
    print(f"no-work loop ({res['rate_hz']:g} Hz, SCHED_FIFO {res['rt_priority']}): jitter p99 "
          f"{lp['jitter_p99_ms']} ms over the whole run, longest late period "
          f"{lp['longest_ms']} ms")
    for note in res["notes"]:
        print(f"note: {note}")
    for length, rows in res["windows"].items():
        over = sum(1 for r in rows if (r["loop"]["jitter_p99_ms"] or 0) >= TARGET_MS)
        print(f"\n## windows of {length} s: the no-work loop's p99 was {TARGET_MS:g} ms or more "
              f"in {over} of {len(rows)}")
        print("| window | stalls >= 2 ms | >= 10 ms | longest ms | no-work loop p99 ms "
              "| fixed work p50 / p90 us |")
        print("|---|---|---|---|---|---|")
        for i, r in enumerate(rows):
            dd, ll = r["detector"], r["loop"]
            print(f"| {i + 1} | {dd['stalls_over_2ms']} | {dd['stalls_over_10ms']} | "
                  f"{dd['longest_ms']} | {ll['jitter_p99_ms']} | "
                  f"{dd.get('work_us_p50')} / {dd.get('work_us_p90')} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=300.0, help="seconds (default 300)")
    p.add_argument("--windows", default="20,60", help="window lengths, s (default 20,60)")
    p.add_argument("--rate", type=float, default=50.0, help="the no-work loop's Hz")
    p.add_argument("--rt-priority", type=int, default=10, help="its SCHED_FIFO priority")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args(argv)
    try:
        windows = [float(x) for x in args.windows.split(",") if x.strip()]
    except ValueError:
        p.error(f"--windows: comma list of seconds, got {args.windows!r}")
    if args.duration < max(windows, default=0) or not windows or min(windows) <= 0:
        p.error(f"--duration {args.duration:g} must hold one window of each of {windows}")
    c.sigterm_as_interrupt()
    try:
        res = run(args.duration, windows, args.rate, args.rt_priority)
    except KeyboardInterrupt:
        print("interrupted; every process stopped", file=sys.stderr)
        return 130
    res["machine"] = {"host": platform.node(), "cpus": os.cpu_count()}
    report(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
