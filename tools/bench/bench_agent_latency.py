"""Benchmark: State latency from publish to use, a real agent against raw Zenoh.

    python tools/bench/bench_agent_latency.py [--duration 20] [--rate 50] [--json OUT]
        [--runs 5] [--serving grid,loop]
    python tools/bench/bench_agent_latency.py --quick      # one run, < 60 s

Setup, all on loopback in one run: one ``fleet emulate`` process serving two emulated
robots (r1, r2, linked both ways, already in formation), and two worker processes
(tools/bench/_agentbench_agent.py), each running one real ``fleet.runtime.agent.Agent`` on its
robot's emulated board and tag exactly as ``fleet agent`` does, *and*, in the same
process, a plain zenoh-python publisher/subscriber pair on its own session and key
(``agentbench/raw/<id>``) publishing at the same rate a payload as long as an encoded
State (76 bytes), stamped with ``time.time_ns()``. One emulator process rather than
one per worker: the workers then hold only what a robot's computer runs (the world's
1 kHz stepping thread would otherwise compete for each worker's GIL and bias both
measurements by the emulator's, not the agent's, cost).

Measurement window: once both agents are driving and have latency samples, SIGUSR1
clears the agents' latency rings and the raw samples in both workers together; the
window then runs ``--duration`` s and ends with the next diag message.

Rows, per direction (sender -> receiver):

* raw zenoh: receive-callback time minus the sender's stamp, over every raw sample.
* agent: the receiver's own measurement, ``neighbours[sender].latency_ms`` of its last
  diag: receipt time in the agent's state callback (after decode, validation, seq
  filter and store) minus the sender's ``t_ns`` moved onto the receiver's clock with the
  ping-measured offset (``offset_ms`` is shown: on one host the true offset is 0, so it
  is the clock-sync error that the agent's figure carries).
* agent minus offset: the agent's p50 minus its final offset estimate, i.e. without
  the clock-sync error (approximate: the estimate may change during the window).
* ratio = agent p50 / raw p50 (the verdict), and the same without the offset.
  Target: at most 1.5 (the agent adds at most 50 % to raw Zenoh's p50, which is about
  0.15 ms one way on this machine).
* age at use: ``neighbours[sender].age_ms``, how old the State is when the controller
  uses it, averaged over each second (mean of the per-second means; max of the
  per-second maxima). It includes waiting for the receiver's next tick (up to one
  period, about half on average), so it is *not* comparable with the raw row: it is the
  effective delay tau the consensus law sees.

``--runs N`` repeats the whole measurement N times, each with fresh processes, and
ends with the **pooled** rows: every raw sample and every same-clock State sample of
the runs together, per direction. Why: every loop here (the agents', the raw
publishers', the emulator's world) runs at a fixed rate, so within one run the instant
a State or a raw sample is sent keeps its place relative to the others' work for the
whole window, and a run's p50 says as much about where the processes' start-up put
those phases as about the agent (single runs with the same code: 0.5x-3.1x). Fresh
processes draw fresh phases; the pooled p50 is over the draws. The pooled verdict is on
the same-clock figure; the agent's own figure (a diag's percentiles, which do not pool)
is judged by the median over the runs of its ratio.

``--serving`` runs the whole measurement once per way the emulator serves its devices
(``fleet emulate --serving``), one after the other in the same run: ``loop`` wakes on
every wheel command, at the instant the agent that sent it publishes its State;
``grid`` serves the devices at the world's 1 kHz steps, at times of its own, as a
board's firmware loop would (docs/scaling.md).

The machine's load average and CPU use are printed: on a shared 2-core machine other
work perturbs every row.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c
import numpy as np

from sim_hw.emulator import SERVING_MODES

TARGET_RATIO = 1.5


def _ratio(agent_ms: float | None, raw_ms: float | None) -> float | None:
    return agent_ms / raw_ms if agent_ms is not None and raw_ms else None


def run(duration_s: float, rate_hz: float, warmup_s: float, serving: str) -> dict[str, Any]:
    workdir = c.make_workdir("agentbench-latency-")
    name = f"latbench{os.getpid()}"
    cfg_path = workdir / "fleet.toml"
    cfg_path.write_text(c.fleet_toml(name, 2, rate_hz))
    prefix = f"fleet/{name}"
    group = c.ProcGroup(workdir)
    observer: c.DiagObserver | None = None
    ids = ["r1", "r2"]
    try:
        c.log(f"workdir {workdir}; starting fleet emulate")
        devices = c.start_emulator(
            group, cfg_path, duration_s + warmup_s + 180, extra=("--serving", serving)
        )
        agent_ports = [c.free_port() for _ in ids]
        raw_ports = [c.free_port() for _ in ids]
        workers = []
        for i, rid in enumerate(ids):
            argv = [
                *c.agent_argv(cfg_path, rid, devices, agent_ports[i], duration_s + warmup_s + 120),
                "--raw-listen",
                c.endpoint(raw_ports[i]),
                "--raw-rate",
                f"{rate_hz:g}",
                "--tap",
            ]
            for q in agent_ports[:i]:
                argv += ["--connect", c.endpoint(q)]
            for q in raw_ports[:i]:
                argv += ["--raw-connect", c.endpoint(q)]
            proc = group.spawn(rid, argv, stdout=True)
            workers.append(proc)
            c.wait_listening(agent_ports[i], proc.popen, 30.0)
            c.wait_listening(raw_ports[i], proc.popen, 30.0)
            c.log(f"  {rid} up (pid {proc.popen.pid})")
        observer = c.DiagObserver(prefix, [c.endpoint(p) for p in agent_ports])

        def ready(snap: dict[str, dict[str, Any]]) -> bool:
            for rid in ids:
                d = snap.get(rid)
                if d is None or not d["safety"]["driving"]:
                    return False
                other = "r2" if rid == "r1" else "r1"
                if d["neighbours"].get(other, {}).get("latency_ms", {}).get("p50") is None:
                    return False
            return True

        c.log("waiting for both agents to drive, with latency samples")
        if not observer.wait(ready, 40.0):
            snap = observer.snapshot()
            raise RuntimeError(
                "agents not ready in 40 s: "
                + "; ".join(f"{k}: {v['safety']}" for k, v in snap.items())
                + "\n"
                + "\n".join(p.tail() for p in workers)
            )
        time.sleep(warmup_s)
        group.signal_all(signal.SIGUSR1, workers)
        reset_wall_ns = time.time_ns()
        load_start = c.load_average()
        mark0 = c.cpu_mark(group.procs)
        c.log(f"measuring {duration_s:g} s at {rate_hz:g} Hz (load average {load_start[0]:.2f})")
        t_end = time.monotonic() + duration_s
        while (left := t_end - time.monotonic()) > 0:
            time.sleep(min(5.0, left))
            c.log(f"  {max(0.0, t_end - time.monotonic()):.0f} s left")
        end_wall_ns = time.time_ns()
        mark1 = c.cpu_mark(group.procs)
        load_end = c.load_average()
        observer.wait(lambda s: all(rid in s and s[rid]["t_ns"] >= end_wall_ns for rid in ids), 3.0)
        final = observer.snapshot()
        series = {rid: observer.series(rid) for rid in ids}
        c.log("stopping the workers")
        group.stop(workers)
        results = {p.name: c.read_json_stdout(p, 10.0) for p in workers}
    finally:
        if observer is not None:
            observer.close()
        group.stop_all()
    group.remove_workdir()

    rows: list[dict[str, Any]] = []
    for receiver, sender in (("r2", "r1"), ("r1", "r2")):
        res = results.get(receiver) or {}
        raw_samples = (res.get("raw") or {}).get("latency_ms", {}).get(sender, [])
        raw = c.percentiles(raw_samples)
        tap = c.percentiles(res.get("tap_latency_ms", {}).get(sender, []))
        nb = final.get(receiver, {}).get("neighbours", {}).get(sender, {})
        lat = nb.get("latency_ms") or {}
        # per-second age means/maxima from diags inside the window (after the reset second)
        ages = [
            d["neighbours"][sender]
            for d in series[receiver]
            if reset_wall_ns + 1e9 <= d["t_ns"] and sender in d.get("neighbours", {})
        ]
        age_means = [a["age_ms"] for a in ages if a.get("age_ms") is not None]
        age_maxes = [a["age_max_ms"] for a in ages if a.get("age_max_ms") is not None]
        ratio = _ratio(lat.get("p50"), raw["p50"])
        off = nb.get("offset_ms")
        # On one host the true offset is 0: the agent's figure minus the final offset
        # estimate is its latency without the clock-sync error (approximately: the
        # estimate can change during the window).
        p50_no_off = lat["p50"] - off if lat.get("p50") is not None and off is not None else None
        rows.append(
            {
                "direction": f"{sender}->{receiver}",
                "agent_minus_offset_p50_ms": p50_no_off,
                "ratio_p50_minus_offset": _ratio(p50_no_off, raw["p50"]),
                "raw_ms": raw,
                "same_clock_ms": tap,
                "ratio_p50_same_clock": _ratio(tap["p50"], raw["p50"]),
                "agent_ms": {k: lat.get(k) for k in ("p50", "p99", "max")},
                "ratio_p50": ratio,
                "offset_ms": nb.get("offset_ms"),
                "rtt_ms": nb.get("rtt_ms"),
                "age_at_use_ms": {
                    "seconds": len(age_means),
                    "mean": float(np.mean(age_means)) if age_means else None,
                    "max": float(np.max(age_maxes)) if age_maxes else None,
                },
            }
        )
    return {
        "benchmark": "agent_latency",
        "serving": serving,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "window_s": (end_wall_ns - reset_wall_ns) / 1e9,
        "load_average_start": load_start,
        "load_average_end": load_end,
        "cpu": c.cpu_between(mark0, mark1),
        "rows": rows,
        "workers": results,
        "python": platform.python_version(),
        "ncpu": os.cpu_count(),
    }


def render(out: dict[str, Any]) -> bool:
    print(
        f"emulator serving {out['serving']}: Python {out['python']}, {out['ncpu']} CPUs, "
        f"{out['rate_hz']:g} Hz, "
        f"window {out['window_s']:.1f} s, load average "
        f"{out['load_average_start'][0]:.2f} -> {out['load_average_end'][0]:.2f}"
    )
    cpu = out["cpu"]
    per = ", ".join(f"{k} {v:.2f}" for k, v in cpu["per_proc_cores"].items())
    print(f"CPU in use: machine {cpu['machine_cores']:.2f} of {cpu['ncpu']} cores ({per})")
    print(f"  {'one-way latency':<26} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}  note")
    ok = True
    ok_same = True
    for r in out["rows"]:
        raw, ag, age = r["raw_ms"], r["agent_ms"], r["age_at_use_ms"]
        d = r["direction"]
        print(
            f"  {'raw zenoh ' + d:<26} {raw['n']:>6} {c.fmt(raw['p50']):>8} "
            f"{c.fmt(raw['p99']):>8} {c.fmt(raw['max']):>8}"
        )
        ratio = r["ratio_p50"]
        verdict = "—" if ratio is None else f"{ratio:.2f}x raw p50"
        print(
            f"  {'agent ' + d:<26} {'diag':>6} {c.fmt(ag['p50']):>8} {c.fmt(ag['p99']):>8} "
            f"{c.fmt(ag['max']):>8}  {verdict} (clock-sync offset {c.fmt(r['offset_ms'], 4)} ms)"
        )
        tap, r3 = r["same_clock_ms"], r["ratio_p50_same_clock"]
        print(
            f"  {'  agent, same clock':<26} {tap['n']:>6} {c.fmt(tap['p50']):>8} "
            f"{c.fmt(tap['p99']):>8} {c.fmt(tap['max']):>8}  "
            + ("—" if r3 is None else f"{r3:.2f}x raw p50 (every State, this host's clock)")
        )
        ok_same &= r3 is not None and r3 <= TARGET_RATIO
        r2 = r["ratio_p50_minus_offset"]
        print(
            f"  {'  agent minus offset':<26} {'':>6} {c.fmt(r['agent_minus_offset_p50_ms']):>8} "
            f"{'':>8} {'':>8}  "
            + ("—" if r2 is None else f"{r2:.2f}x raw p50 (true offset is 0 on one host)")
        )
        print(
            f"  {'age at use ' + d:<26} {str(age['seconds']) + ' s':>6} {c.fmt(age['mean']):>8} "
            f"{'':>8} {c.fmt(age['max']):>8}  mean of 1 s means; includes the wait for the "
            "tick, not comparable"
        )
        ok &= ratio is not None and ratio <= TARGET_RATIO
    print(
        f"target agent p50 <= {TARGET_RATIO:g} x raw p50, both directions, the agent's own "
        "figure (its clock-sync error included): " + ("met" if ok else "MISSED")
    )
    print(
        f"target agent p50 <= {TARGET_RATIO:g} x raw p50, both directions, on the shared "
        "clock: " + ("met" if ok_same else "MISSED")
    )
    return ok and ok_same


def _samples(out: dict[str, Any], receiver: str, sender: str) -> tuple[list[float], list[float]]:
    """The raw and same-clock samples (ms) of one direction of one run."""
    res = out["workers"].get(receiver) or {}
    raw = (res.get("raw") or {}).get("latency_ms", {}).get(sender, [])
    return raw, res.get("tap_latency_ms", {}).get(sender, [])


def render_pooled(outs: list[dict[str, Any]]) -> bool:
    """The runs of one serving mode, pooled (module docstring); True if the target held."""
    mode = outs[0]["serving"]
    print(f"pooled, emulator serving {mode}: {len(outs)} runs of {outs[0]['duration_s']:g} s")
    print(f"  {'one-way latency':<26} {'n':>6} {'p50 ms':>8} {'p99 ms':>8}  note")
    ok = True
    for receiver, sender in (("r2", "r1"), ("r1", "r2")):
        d = f"{sender}->{receiver}"
        raw_all: list[float] = []
        tap_all: list[float] = []
        for out in outs:
            raw, tap = _samples(out, receiver, sender)
            raw_all += raw
            tap_all += tap
        raw_p, tap_p = c.percentiles(raw_all), c.percentiles(tap_all)
        ratio = _ratio(tap_p["p50"], raw_p["p50"])
        rows = [r for out in outs for r in out["rows"] if r["direction"] == d]
        own = [r["ratio_p50"] for r in rows]
        own_known = [x for x in own if x is not None]
        own_median = float(np.median(own_known)) if own_known else None
        per_run = ", ".join(c.fmt(r["ratio_p50_same_clock"], 2) for r in rows)
        print(
            f"  {'raw zenoh ' + d:<26} {raw_p['n']:>6} {c.fmt(raw_p['p50']):>8} "
            f"{c.fmt(raw_p['p99']):>8}"
        )
        print(
            f"  {'agent, same clock ' + d:<26} {tap_p['n']:>6} {c.fmt(tap_p['p50']):>8} "
            f"{c.fmt(tap_p['p99']):>8}  "
            + ("—" if ratio is None else f"{ratio:.2f}x raw p50 (runs: {per_run})")
        )
        print(
            f"  {'agent, own figure ' + d:<26} {'':>6} {'':>8} {'':>8}  "
            + (
                "—"
                if own_median is None
                else f"median of the runs' ratios {own_median:.2f}x "
                f"(runs: {', '.join(c.fmt(x, 2) for x in own)})"
            )
        )
        ok &= ratio is not None and ratio <= TARGET_RATIO
        ok &= own_median is not None and own_median <= TARGET_RATIO and len(own_known) == len(own)
    print(
        f"pooled target agent p50 <= {TARGET_RATIO:g} x raw p50, both directions, "
        f"emulator serving {mode}: " + ("met" if ok else "MISSED")
    )
    return ok


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=float, default=20.0, help="measurement window, s")
    p.add_argument("--rate", type=float, default=50.0, help="agent (and raw) rate, Hz")
    p.add_argument("--warmup", type=float, default=1.0, help="s after both drive, before reset")
    p.add_argument("--quick", action="store_true", help="smoke run: 6 s window")
    p.add_argument("--json", metavar="OUT", help="write the rows and environment here")
    p.add_argument(
        "--runs",
        type=int,
        default=5,
        metavar="N",
        help="repeat with fresh processes N times, then pool (the docstring); default 5",
    )
    p.add_argument(
        "--serving",
        default="grid",
        metavar="MODE,...",
        help="the emulator's ways of serving its devices, a run each: grid (default), loop, "
        "threads; the exit status is 0 only if the target held for every one",
    )
    args = p.parse_args(argv)
    modes = [m.strip() for m in args.serving.split(",") if m.strip()]
    for m in modes:
        if m not in SERVING_MODES:
            p.error(f"--serving {m!r}: choose from {', '.join(SERVING_MODES)}")
    if args.runs < 1:
        p.error(f"--runs {args.runs}: give 1 or more")
    if args.quick:
        args.runs = 1
    duration = 6.0 if args.quick else args.duration
    c.sigterm_as_interrupt()
    outs: list[dict[str, Any]] = []
    try:
        # the modes alternate run by run, so that each sees the machine's same moods
        for k in range(args.runs):
            for mode in modes:
                c.log(f"run {k + 1} of {args.runs}, emulator serving {mode}")
                outs.append(run(duration, args.rate, args.warmup, mode))
    except KeyboardInterrupt:
        c.log("interrupted; every process was stopped")
        if not outs:
            return 130
    each = [render(out) for out in outs]  # every run's table, whatever the verdict
    if args.runs == 1:
        ok = all(each)
    else:  # the verdict is the pooled one
        pooled = [[o for o in outs if o["serving"] == mode] for mode in modes]
        ok = all([render_pooled(mine) for mine in pooled if mine])
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(outs if len(outs) > 1 else outs[0], fh, indent=2)
    return 0 if ok and len(outs) == args.runs * len(modes) else 1


if __name__ == "__main__":
    sys.exit(main())
