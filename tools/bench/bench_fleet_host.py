"""Benchmark: a host of N emulated robots run with the product's own commands only.

    python tools/bench/bench_fleet_host.py [--robots 32] [--per-process 4] [--rate 50]
        [--window 60] [--settle 20] [--agent-rt 10] [--rt-all-threads] [--shared-session]
        [--switch-interval S] [--emulator-rt 5] [--repeat 1] [--json OUT]

What runs is what a user types (docs/scaling.md): one ``fleet emulate --config F
--devices-json D --rt-priority E``, then ceil(N/K) ``fleet agent --config F --robot
r1,r2,r3,r4 --devices-json D --rt-priority P -l r1=... -e ...`` processes, the agents
of one process started once the process before it listens, each robot on its own
loopback port and connected to every robot started before it (multicast and gossip
scouting off), a ring of links both ways (tools/bench/_agentbench_common.py's fleet:
the robots start in formation). No bench worker, no netem, no recorder.

The window opens once every agent has published a diag and every robot drives (or
after ``START_BUDGET_S``), plus ``--settle`` s; it lasts ``--window`` s, and the figures
are each agent's last diag at its end: ``loop.jitter_ms`` is over the diag's own 60 s
window (``window_s``), so with ``--window 60`` or more it holds no start-up. Printed:
the worst and median agent's p99 jitter (target: under 1 ms at 32 robots, 50 Hz), the
overruns, how often the emulator's world fell behind and dropped its backlog inside the
window (target: never), the robots driving at the end and why the others hold, and the
cores used (the machine's, the emulator's, the agents').
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c

START_BUDGET_S = 180.0


def _agent_argv(cfg: Path, devices: Path, group: list[str], ports: dict[str, int],
                earlier: list[str], a: argparse.Namespace, lifetime_s: float) -> list[str]:
    argv = [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg),
            "--robot", ",".join(group), "--devices-json", str(devices),
            "--no-multicast-scouting", "--no-gossip-scouting",
            "--duration", f"{lifetime_s:g}"]
    if a.shared_session:
        # one session per process: it listens on its first robot's port and connects to
        # each earlier process's once (as the jitter bench wires its shared sessions);
        # more endpoints of one session would only add connections between the same two
        first = group[0]
        argv += ["-l", f"{first}={c.endpoint(ports[first])}"]
        for other in earlier[::a.per_process]:
            argv += ["-e", f"{first}={c.endpoint(ports[other])}"]
    else:
        for rid in group:
            argv += ["-l", f"{rid}={c.endpoint(ports[rid])}"]
            # each robot connects to every robot started before it: a full mesh, as a
            # host's agents on one switch (the elected agent hears every diag)
            for other in earlier:
                argv += ["-e", f"{rid}={c.endpoint(ports[other])}"]
            earlier = [*earlier, rid]
    if a.agent_rt:
        argv += ["--rt-priority", str(a.agent_rt)]
    if a.rt_all_threads:
        argv.append("--rt-all-threads")
    if a.shared_session:
        argv.append("--shared-session")
    if a.switch_interval is not None:
        argv += ["--switch-interval", f"{a.switch_interval:g}"]
    return argv


def _holding(snap: dict[str, dict[str, Any]]) -> dict[str, int]:
    count: collections.Counter[str] = collections.Counter()
    for d in snap.values():
        safety = d.get("safety", {})
        if not safety.get("driving"):
            count[str(safety.get("reason"))] += 1
    return dict(count)


def run_once(a: argparse.Namespace) -> dict[str, Any]:
    n, k = a.robots, a.per_process
    ids = [f"r{i + 1}" for i in range(n)]
    workdir = c.make_workdir("fleet-host")
    cfg = workdir / "fleet.toml"
    cfg.write_text(c.fleet_toml("host", n, a.rate))
    # a safety net against orphans, past the longest start-up the window waits for
    lifetime = 2 * START_BUDGET_S + a.settle + a.window + 60.0
    group = c.ProcGroup(workdir)
    observer: c.DiagObserver | None = None
    try:
        c.start_emulator(group, cfg, lifetime, extra=(
            ["--rt-priority", str(a.emulator_rt)] if a.emulator_rt else []))
        devices = workdir / "emulator-devices.json"
        ports = {rid: c.free_port() for rid in ids}
        started: list[str] = []
        t_start = time.monotonic()
        for g in range(0, n, k):
            members = ids[g:g + k]
            proc = group.spawn(f"agents-{members[0]}",
                               _agent_argv(cfg, devices, members, ports, started, a, lifetime))
            for rid in members[:1] if a.shared_session else members:
                c.wait_listening(ports[rid], proc.popen, 60.0)
            started += members
        c.log(f"  {n} agents in {len(group.procs) - 1} processes listening after "
              f"{time.monotonic() - t_start:.1f} s")
        listening = ids[::k] if a.shared_session else ids
        observer = c.DiagObserver("fleet/host", [c.endpoint(ports[r]) for r in listening])

        def all_driving(snap: dict[str, dict[str, Any]]) -> bool:
            return len(snap) == n and all(d.get("safety", {}).get("driving") for d in snap.values())

        drove = observer.wait(all_driving, START_BUDGET_S)
        t_up = time.monotonic() - t_start
        c.log(f"  every robot driving: {drove} after {t_up:.1f} s; settling {a.settle:g} s")
        time.sleep(a.settle)
        emu_log = [p.log_path for p in group.procs if p.name.startswith("emulator")]
        since = c.log_sizes(emu_log)
        mark0 = c.cpu_mark(group.procs)
        load0 = c.load_average()[0]
        c.log(f"  measuring {a.window:g} s (load average {load0:.2f})")
        time.sleep(a.window)
        mark1 = c.cpu_mark(group.procs)
        until = c.log_sizes(emu_log)
        snap = observer.snapshot()
    finally:
        if observer is not None:
            observer.close()
        group.stop_all()
    cpu = c.cpu_between(mark0, mark1)
    per = cpu["per_proc_cores"]
    p99 = {r: d["loop"]["jitter_ms"]["p99"] for r, d in snap.items()
           if d.get("loop", {}).get("jitter_ms", {}).get("p99") is not None}
    worst = max(p99, key=lambda r: p99[r]) if p99 else None
    row = {
        "robots": n, "per_process": k, "rate_hz": a.rate,
        "agent_rt": a.agent_rt, "rt_all_threads": a.rt_all_threads,
        "shared_session": a.shared_session, "switch_interval": a.switch_interval,
        "emulator_rt": a.emulator_rt, "window_s": a.window,
        "all_driving_after_s": round(t_up, 1) if drove else None,
        "p99_worst_ms": round(p99[worst], 3) if worst else None, "p99_worst_robot": worst,
        "p99_median_ms": round(statistics.median(p99.values()), 3) if p99 else None,
        "diag_window_s": min((d.get("window_s") or 0.0) for d in snap.values()) if snap else None,
        "overruns": sum(int(d.get("loop", {}).get("overruns") or 0) for d in snap.values()),
        "world_behind": c.world_behind(emu_log, since, until),
        "driving": sum(bool(d.get("safety", {}).get("driving")) for d in snap.values()),
        "holding": _holding(snap),
        "machine_cores": round(cpu["machine_cores"], 2),
        "emulator_cores": round(sum(v for q, v in per.items() if q.startswith("emulator")), 3),
        "agents_cores": round(sum(v for q, v in per.items() if q.startswith("agents")), 3),
        "load_average": [round(load0, 2), round(c.load_average()[0], 2)],
    }
    group.remove_workdir()
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=32, help="fleet size (default 32)")
    ap.add_argument("--per-process", type=int, default=4, metavar="K",
                    help="robots per fleet agent process (default 4)")
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50)")
    ap.add_argument("--window", type=float, default=60.0, help="measurement window, s")
    ap.add_argument("--settle", type=float, default=20.0,
                    help="seconds after every robot drives before the window opens")
    ap.add_argument("--agent-rt", type=int, default=10,
                    help="fleet agent --rt-priority (0: normal scheduling)")
    ap.add_argument("--rt-all-threads", action="store_true", help="fleet agent --rt-all-threads")
    ap.add_argument("--shared-session", action="store_true",
                    help="fleet agent --shared-session")
    ap.add_argument("--switch-interval", type=float, default=None, metavar="S",
                    help="fleet agent --switch-interval S")
    ap.add_argument("--emulator-rt", type=int, default=5,
                    help="fleet emulate --rt-priority (0: normal scheduling)")
    ap.add_argument("--repeat", type=int, default=1, help="runs (default 1)")
    ap.add_argument("--json", metavar="OUT", help="also write the rows as JSON")
    a = ap.parse_args(argv)
    c.sigterm_as_interrupt()
    rows = []
    try:
        for i in range(a.repeat):
            c.log(f"run {i + 1} of {a.repeat}")
            row = run_once(a)
            rows.append(row)
            print(json.dumps(row), flush=True)
    except KeyboardInterrupt:
        c.log("interrupted")
        return 130
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
