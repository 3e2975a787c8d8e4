"""Benchmark: control-loop period jitter of N agent processes plus the emulator, one host.

    python tools/bench/bench_agent_jitter.py [--robots 4,8,16,32] [--rates 50,100]
        [--duration 20] [--baseline all|none] [--json OUT]
    python tools/bench/bench_agent_jitter.py --quick       # smoke run, < 60 s

Per configuration (N robots, rate):

* ``agents``: one ``fleet emulate`` process serving N emulated robots, and N worker
  processes (tools/bench/_agentbench_agent.py: a real ``fleet.runtime.agent.Agent`` run as
  ``fleet agent`` runs it) on loopback Zenoh, each listening on its own free port and
  connected to every agent started before it, multicast and gossip scouting off. The
  fleet.toml puts the robots on a circle around the room's centre (two concentric
  circles above 22 robots: one circle with > 0.4 m spacing does not fit the 4 m room),
  with matching offsets, so they start in formation; links form a ring
  ``r_i <-> r_{i+1}``, both ways. The agents are started one after another, each
  once the previous one listens, so their tick phases are spread by their start-up
  times (no deliberate stagger is added). An observer session connected to every
  agent keeps each agent's latest diag message.
* ``bare zenoh``: the baseline, N tools/bench/_agentbench_bare.py processes wired the
  same way, ticking on the agent's schedule and doing nothing per tick but publishing
  76 bytes (each subscribes to everyone's key with a callback that only counts, so the
  traffic is the agents'). No emulator. ``bare ring-sub`` (``--baseline ring``):
  each subscribes to its two ring neighbours' keys only; ``bare pub-only``
  (``--baseline pub-only``): no subscriber, so Zenoh sends nothing at all;
  ``--baseline every`` runs all three.

Measurement window: once every process is up (and, for agents, has published a
diag), ``--settle`` s later, SIGUSR1 clears every process's period record and
overrun count, so the start-up of the others is left out; the window is ``--duration``
s (agents: up to the next diag message). jitter = |period - 1/rate| where period is
the time between the starts of consecutive control steps, as in ``fleet.net.diag``.

Columns (over the N processes): ``p50`` median of their p50 jitter; ``p99 med`` and
``p99 max`` the median and the max of their p99 jitter; ``max`` the largest single
jitter; ``overruns`` total missed deadlines / total loops; ``cpu`` cores in use, the
machine as a whole (/proc/stat: includes other users' work, but it is sampled at the
scheduler tick and under-counts light periodic loads like these; trust it when it reads
near the core count) and our processes, exactly (/proc/<pid>/task/*/schedstat: the
emulator, the N workers); the 1-minute load average at the start (it lags: it still
shows a previous heavy row for a minute or two). Notes after a row: the robots not
driving at the end and why; the longest garbage-collector pause an agent reported
(``loop.gc``); and how often the emulator's world clock fell more than 0.25 s behind
and dropped its backlog, over the whole run (start-up included) and in the window (if
it did in the window, the emulated robots were not real-time, and the row says nothing
about a real fleet of that size).

Targets: agents, 16 at 100 Hz: p99 (max over agents) < 1 ms. Bare zenoh, 32 at
100 Hz: p99 < 0.1 ms, using about one core.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import re
import signal
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import _agentbench_common as c

HERE = Path(__file__).resolve().parent
BARE_WORKER = HERE / "_agentbench_bare.py"
MULTI_WORKER = HERE / "_agentbench_multi.py"
TARGET_AGENT_P99_MS = 1.0  # 16 agents at 100 Hz
TARGET_BARE_P99_MS = 0.1  # 32 bare processes at 100 Hz
WITNESS_RT = 20  # above the agents' loops (--rt-priority, --threads-rt): only the machine delays it
START_BUDGET_S = 180.0  # all N processes of a row must be up within this
FRESH_S = 2.0  # a final diag older than this before the window's end is stale


def _summary(per: list[dict[str, Any]]) -> dict[str, Any]:
    """Across processes: each entry has jitter_ms {p50, p99, max}, loops, overruns."""
    p50 = [x["jitter_ms"]["p50"] for x in per if x["jitter_ms"].get("p50") is not None]
    p99 = [x["jitter_ms"]["p99"] for x in per if x["jitter_ms"].get("p99") is not None]
    mx = [x["jitter_ms"]["max"] for x in per if x["jitter_ms"].get("max") is not None]
    return {
        "processes": len(per),
        "reported": len(p99),
        "p50_median_ms": statistics.median(p50) if p50 else None,
        "p99_median_ms": statistics.median(p99) if p99 else None,
        "p99_max_ms": max(p99) if p99 else None,
        "max_ms": max(mx) if mx else None,
        "loops": sum(int(x.get("loops") or 0) for x in per),
        "overruns": sum(int(x.get("overruns") or 0) for x in per),
    }


def _spawn_chain(
    group: c.ProcGroup, n: int, argv_for: Any, start_timeout_s: float, retries: int = 2
) -> tuple[list[c.Proc], list[int], int]:
    """Start the N workers one after another, each once the one before listens. A worker
    that dies before listening (an agent whose board does not answer ``configure`` in
    time on an overloaded machine) is started again, on a new port, up to ``retries``
    times; the number of restarts is returned and reported."""
    ports: list[int] = []
    procs: list[c.Proc] = []
    restarts = 0
    budget_end = time.monotonic() + START_BUDGET_S
    for i in range(n):
        if time.monotonic() > budget_end:
            raise RuntimeError(
                f"only {i} of {n} processes started within {START_BUDGET_S:g} s "
                "(the machine is overloaded)"
            )
        for attempt in range(retries + 1):
            port = c.free_port()
            argv = argv_for(i, port)
            for q in ports:
                argv += ["--connect", c.endpoint(q)]
            proc = group.spawn(
                f"w{i + 1}" + (f"-retry{attempt}" if attempt else ""), argv, stdout=True
            )
            try:
                c.wait_listening(port, proc.popen, start_timeout_s)
                break
            except RuntimeError as exc:
                if proc.popen.poll() is None or attempt == retries:
                    raise RuntimeError(f"worker {i + 1}: {exc}\n{proc.tail(5)}") from None
                restarts += 1
                c.log(f"  worker {i + 1} died before listening, restarting: {proc.tail(1)}")
        ports.append(port)
        procs.append(proc)
    if time.monotonic() > budget_end:
        c.log(f"  (start-up took longer than {START_BUDGET_S:g} s: the machine is overloaded)")
    return procs, ports, restarts


def _measure(
    group: c.ProcGroup, procs: list[c.Proc], duration_s: float, label: str
) -> tuple[dict[str, Any], int, int]:
    group.signal_all(signal.SIGUSR1, procs)
    reset_ns = time.time_ns()
    load = c.load_average()
    mark0 = c.cpu_mark(group.procs)
    c.log(f"  {label}: measuring {duration_s:g} s (load average {load[0]:.2f})")
    time.sleep(duration_s)
    mark1 = c.cpu_mark(group.procs)
    cpu = c.cpu_between(mark0, mark1)
    per = cpu["per_proc_cores"]
    cpu["emulator_cores"] = sum(v for k, v in per.items() if k.startswith("emulator"))
    cpu["workers_cores"] = sum(
        v for k, v in per.items() if not k.startswith(("emulator", "witness")))
    cpu["witness_cores"] = sum(v for k, v in per.items() if k.startswith("witness"))
    cpu["load_average_start"] = load
    cpu["load_average_end"] = c.load_average()
    return cpu, reset_ns, time.time_ns()


def _spawn_groups(
    group: c.ProcGroup, cfg_path: Path, ids: list[str], devices: dict[str, dict[str, str]],
    per_process: int, lifetime_s: float, start_timeout_s: float, rt_priority: int = 0,
    shared: bool = False, extra: tuple[str, ...] = (),
) -> tuple[list[c.Proc], list[int]]:
    """``--per-process K``: the N agents in ceil(N/K) worker processes of K agents each
    (tools/bench/_agentbench_multi.py), each agent listening on its own port and
    connected to every agent started before it, as _spawn_chain wires them."""
    ports: list[int] = []
    procs: list[c.Proc] = []
    for g in range(0, len(ids), per_process):
        spec = []
        mine: list[int] = []
        for rid in ids[g:g + per_process]:
            port = mine[0] if shared and mine else c.free_port()
            spec.append({"robot": rid, "motor": devices[rid]["motor"],
                         "uwb": devices[rid]["uwb"], "listen": c.endpoint(port),
                         "connect": [c.endpoint(q) for q in ports + mine if q != port]})
            if port not in mine:
                mine.append(port)
        argv = [sys.executable, str(MULTI_WORKER), "--config", str(cfg_path),
                "--spec", json.dumps(spec), "--duration", f"{lifetime_s:g}",
                "--rt-priority", str(rt_priority), *extra] + (
                    ["--shared-session"] if shared else [])
        proc = group.spawn(f"w{g // per_process + 1}", argv, stdout=True)
        for port in mine:
            c.wait_listening(port, proc.popen, start_timeout_s)
        ports += mine
        procs.append(proc)
    return procs, ports


def _thread_cpu_per_agent(results: list[dict[str, Any] | None], n: int) -> dict[str, float]:
    """The multi-workers' CPU by thread kind (tools/bench/_thread_cpu.py), in ms per
    agent per second, largest first."""
    total: dict[str, float] = {}
    for r in results:
        if not r or not r.get("thread_cpu_window_s"):
            continue
        for kind, sec in r.get("thread_cpu_s", {}).items():
            total[kind] = total.get(kind, 0.0) + sec / r["thread_cpu_window_s"]
    return {k: round(v / n * 1e3, 2) for k, v in sorted(total.items(), key=lambda kv: -kv[1])}


@dataclass(frozen=True)
class AgentSetup:
    """How one agents row runs them (the row lists of the command line multiply into
    these): agents per worker process and whether they share a session, the loops'
    SCHED_FIFO priority, the GC freeze, the emulator's priority and its processes."""

    per_process: int = 1
    shared: bool = False
    one_thread: bool = False
    rt_priority: int = 0
    gc_freeze: bool = True
    emulator_rt: int = 0
    emulator_shards: int = 1
    overrun_restarts_grid: bool = False  # the loops' old overrun rule, for comparison

    @property
    def label(self) -> str:
        """The row's name in the table: ``agents/4s rt20 emu/2`` and so on."""
        k = self.per_process
        return (
            ("agents" if k == 1 else f"agents/{k}")
            + ("s" if self.shared and k > 1 else "")
            + ("t" if self.one_thread and k > 1 else "")
            + (f" rt{self.rt_priority}" if self.rt_priority else "")
            + ("" if self.gc_freeze else " no-gc-freeze")
            + (f" emu-rt{self.emulator_rt}" if self.emulator_rt else "")
            + (f" emu/{self.emulator_shards}" if self.emulator_shards > 1 else "")
            + (" restart-grid" if self.overrun_restarts_grid else "")
        )


def run_agents(
    n: int, rate: float, duration_s: float, settle_s: float,
    setup: AgentSetup = AgentSetup(), multi_extra: tuple[str, ...] = (),
) -> dict[str, Any]:
    workdir = c.make_workdir(f"agentbench-jitter-{n}-")
    name = f"jitbench{os.getpid()}n{n}"
    cfg_path = workdir / "fleet.toml"
    cfg_path.write_text(c.fleet_toml(name, n, rate))
    group = c.ProcGroup(workdir)
    observer: c.DiagObserver | None = None
    ids = [f"r{i + 1}" for i in range(n)]
    lifetime = 2 * START_BUDGET_S + settle_s + duration_s + 60.0  # the safety net
    freeze = () if setup.gc_freeze else ("--no-gc-freeze",)
    try:
        witness, witness_path = c.start_witness(
            group, "witness", c.WITNESS_RATE_HZ, WITNESS_RT, lifetime + 60.0,
            c.WITNESS_WORK_EVERY)
        devices = _start_emulators(group, workdir, name, n, rate, lifetime + 60.0,
                                   setup.emulator_shards)
        if setup.emulator_rt:
            for emulator in (p for p in group.procs if p.name.startswith("emulator")):
                _threads_fifo(emulator.popen.pid, setup.emulator_rt)

        def argv_for(i: int, port: int) -> list[str]:
            return c.agent_argv(cfg_path, ids[i], devices, port, lifetime, setup.rt_priority,
                                setup.gc_freeze)

        t0 = time.monotonic()
        if setup.per_process == 1:
            procs, ports, restarts = _spawn_chain(group, n, argv_for, 60.0)
        else:
            restarts = 0
            k = setup.per_process
            procs, ports = _spawn_groups(group, cfg_path, ids, devices, k, lifetime,
                                         60.0 + 10.0 * k, setup.rt_priority, setup.shared,
                                         (*multi_extra, *freeze,
                                          *(("--one-thread",) if setup.one_thread else ()),
                                          *(("--overrun-restarts-grid",)
                                            if setup.overrun_restarts_grid else ())))
        c.log(f"  {n} agents listening after {time.monotonic() - t0:.1f} s")
        observer = c.DiagObserver(f"fleet/{name}", [c.endpoint(p) for p in ports])
        if not observer.wait(lambda s: all(r in s for r in ids), 30.0):
            missing = [r for r in ids if r not in observer.snapshot()]
            raise RuntimeError(f"no diag from {missing} in 30 s")
        time.sleep(settle_s)
        snap = observer.snapshot()
        driving0 = sum(1 for r in ids if snap[r]["safety"]["driving"])
        emulator_logs = sorted(workdir.glob("emulator*.log"))
        logs_at_reset = c.log_sizes(emulator_logs)
        cpu, reset_ns, end_ns = _measure(group, procs, duration_s, f"{n} agents at {rate:g} Hz")
        logs_at_end = c.log_sizes(emulator_logs)
        observer.wait(lambda s: all(s[r]["t_ns"] >= end_ns for r in ids), 10.0)
        final = observer.snapshot()
        exited = sum(1 for p in procs if p.popen.poll() is not None)
        thread_cpu = None
        if setup.per_process > 1:
            group.stop(procs)
            thread_cpu = _thread_cpu_per_agent([c.read_json_stdout(p, 10.0) for p in procs], n)
        group.stop([witness])
        machine = c.witness_report(c.witness_ticks(witness_path), c.WITNESS_RATE_HZ,
                                   reset_ns, end_ns, c.witness_work(witness_path))
    finally:
        if observer is not None:
            observer.close()
        group.stop_all()
    behind = c.world_behind(emulator_logs)
    behind_in_window = c.world_behind(emulator_logs, logs_at_reset, logs_at_end)
    group.remove_workdir()
    fresh = [r for r in ids if final[r]["t_ns"] >= max(reset_ns, end_ns - FRESH_S * 1e9)]
    per = [
        {
            "id": r,
            "jitter_ms": final[r]["loop"]["jitter_ms"],
            "period_ms": final[r]["loop"]["period_ms"],
            "loops": final[r]["loop"]["loops"],
            "overruns": final[r]["loop"]["overruns"],
            "driving": final[r]["safety"]["driving"],
            "hold_reason": final[r]["safety"]["reason"],
            "diag_age_at_end_s": (end_ns - final[r]["t_ns"]) / 1e9,
            "safety_stops": final[r]["safety"]["stops"],
            "gc": final[r]["loop"].get("gc"),
        }
        for r in fresh
    ]
    return {
        "kind": setup.label,
        "agents_per_process": setup.per_process,
        "emulator_rt": setup.emulator_rt,
        "emulator_shards": setup.emulator_shards,
        "gc_freeze": setup.gc_freeze,
        "shared_session": setup.shared and setup.per_process > 1,
        "one_thread": setup.one_thread and setup.per_process > 1,
        "multi_options": list(multi_extra) if setup.per_process > 1 else [],
        "rt_priority": setup.rt_priority,
        "robots": n,
        "rate_hz": rate,
        "duration_s": duration_s,
        "summary": {**_summary(per), "processes": n},
        "worker_processes": len(procs),
        "restarts": restarts,
        "exited_early": exited,
        "driving_at_start": driving0,
        "driving_at_end": sum(1 for x in per if x["driving"]),
        "emulator_behind": behind,
        "emulator_behind_in_window": behind_in_window,
        "thread_cpu_ms_per_agent_s": thread_cpu,
        "machine_stalls": machine,
        "cpu": cpu,
        "per_process": per,
    }


BARE_KINDS = {"all": "bare zenoh", "ring": "bare ring-sub", "pub-only": "bare pub-only"}


def run_bare(
    n: int, rate: float, duration_s: float, settle_s: float, subscribe: str = "all"
) -> dict[str, Any]:
    """``subscribe``: "all" (everyone's key, like an agent), "ring" (the two ring
    neighbours' keys only, like an agent's in-neighbours), "pub-only" (none)."""
    workdir = c.make_workdir(f"agentbench-bare-{n}-")
    group = c.ProcGroup(workdir)
    lifetime = 2 * START_BUDGET_S + settle_s + duration_s + 60.0
    try:

        def argv_for(i: int, port: int) -> list[str]:
            return [
                sys.executable,
                str(BARE_WORKER),
                "--id",
                str(i + 1),
                "--rate",
                f"{rate:g}",
                "--listen",
                c.endpoint(port),
                "--duration",
                f"{lifetime:g}",
            ] + {
                "all": [],
                "pub-only": ["--no-subscribe"],
                "ring": ["--subscribe-to", f"{(i - 1) % n + 1},{(i + 1) % n + 1}"],
            }[subscribe]

        t0 = time.monotonic()
        procs, _, restarts = _spawn_chain(group, n, argv_for, 60.0)
        c.log(f"  {n} bare processes listening after {time.monotonic() - t0:.1f} s")
        time.sleep(settle_s)
        cpu, _, _ = _measure(group, procs, duration_s, f"{n} bare zenoh at {rate:g} Hz")
        exited = sum(1 for p in procs if p.popen.poll() is not None)
        group.stop(procs)
        results = [c.read_json_stdout(p, 10.0) for p in procs]
    finally:
        group.stop_all()
    group.remove_workdir()
    per = [r for r in results if r is not None]
    return {
        "kind": BARE_KINDS[subscribe],
        "robots": n,
        "rate_hz": rate,
        "duration_s": duration_s,
        "summary": {**_summary(per), "processes": n},
        "restarts": restarts,
        "exited_early": exited,
        "cpu": cpu,
        "per_process": per,
    }


def render(rows: list[dict[str, Any]]) -> bool:
    print(f"Python {platform.python_version()}, {os.cpu_count()} CPUs; jitter in ms")
    head = (
        f"  {'processes':<16} {'N':>3} {'Hz':>4} {'p50':>7} {'p99 med':>8} {'p99 max':>8} "
        f"{'max':>7} {'overruns':>14} {'cpu machine':>11} {'emu':>5} {'ours':>5} {'load':>5}"
    )
    print(head)
    verdicts: list[str] = []
    ok = True
    for r in rows:
        if "error" in r:
            first = r["error"].splitlines()[0]
            print(f"  {r['kind']:<16} {r['robots']:>3} {r['rate_hz']:>4g} FAILED: {first}")
            if r["kind"].startswith("agents") and r["robots"] == 16 and r["rate_hz"] == 100:
                ok = False
                verdicts.append(f"target {r['kind']} 16 at 100 Hz: MISSED (the run failed)")
            continue
        s, cpu = r["summary"], r["cpu"]
        over = f"{s['overruns']}/{s['loops']}"
        emu = f"{cpu['emulator_cores']:.2f}" if r["kind"].startswith("agents") else "—"
        note = ""
        if r["kind"].startswith("agents") and r["driving_at_end"] < r["robots"]:
            reasons = sorted({p["hold_reason"].split(":")[0] for p in r["per_process"]
                              if not p["driving"]})
            note = (f"  ({r['driving_at_end']}/{r['robots']} driving at the end; "
                    f"holding: {', '.join(reasons)})")
        gcs = [p["gc"] for p in r.get("per_process", []) if p.get("gc")]
        if gcs:
            worst = max(gcs, key=lambda g: max(g["max_ms"]))
            note += (f"  (gc: longest pause {max(worst['max_ms']):.2f} ms; full collections "
                     f"{max(g['count'][2] for g in gcs)} in the worst process's window)")
        if r.get("emulator_behind", {}).get("times"):
            eb, ew = r["emulator_behind"], r.get("emulator_behind_in_window", {})
            note += (f"  (emulator's world fell behind {eb['times']} times, "
                     f"{eb['dropped_s']:.2f} s dropped; in the window {ew.get('times', '?')} "
                     f"times, {ew.get('dropped_s', 0.0):.2f} s)")
        ms = r.get("machine_stalls")
        if ms:
            note += (f"  (machine stalls in the window: {ms['stalls_over_2ms']} >= 2 ms, "
                     f"{ms['stalls_over_10ms']} >= 10 ms, longest {ms['longest_ms']} ms; "
                     f"its fixed work took {ms.get('work_us_p50')} us p50, "
                     f"{ms.get('work_us_p90')} p90)")
        steal = r.get("cpu", {}).get("steal_cores", 0.0)
        if steal >= 0.005:
            note += f"  (hypervisor steal {steal:.3f} cores)"
        if r.get("thread_cpu_ms_per_agent_s"):
            top = list(r["thread_cpu_ms_per_agent_s"].items())[:8]
            note += ("  (workers' CPU, ms per agent per s: "
                     + ", ".join(f"{k} {v:.1f}" for k, v in top) + ")")
        if r.get("exited_early"):
            note += f"  ({r['exited_early']} exited during the window)"
        if r.get("multi_options"):
            note += f"  ({' '.join(r['multi_options'])})"
        if r.get("restarts"):
            note += f"  ({r['restarts']} restarted at start-up)"
        if s["reported"] < s["processes"]:
            note += f"  (only {s['reported']}/{s['processes']} reported in the window)"
        print(
            f"  {r['kind']:<16} {r['robots']:>3} {r['rate_hz']:>4g} {c.fmt(s['p50_median_ms']):>7} "
            f"{c.fmt(s['p99_median_ms']):>8} {c.fmt(s['p99_max_ms']):>8} {c.fmt(s['max_ms']):>7} "
            f"{over:>14} {cpu['machine_cores']:>11.2f} {emu:>5} {cpu['workers_cores']:>5.2f} "
            f"{cpu['load_average_start'][0]:>5.2f}{note}"
        )
        p99 = s["p99_max_ms"]
        if r["kind"].startswith("agents") and r["robots"] == 16 and r["rate_hz"] == 100:
            met = p99 is not None and p99 < TARGET_AGENT_P99_MS
            met &= s["reported"] == s["processes"] and not r.get("exited_early")
            ok &= met
            verdicts.append(
                f"target {r['kind']} 16 at 100 Hz p99 < {TARGET_AGENT_P99_MS:g} ms: "
                + ("met" if met else "MISSED")
            )
        if r["kind"].startswith("bare") and r["robots"] == 32 and r["rate_hz"] == 100:
            met = p99 is not None and p99 < TARGET_BARE_P99_MS
            met &= s["reported"] == s["processes"]
            verdicts.append(
                f"reference {r['kind']} 32 at 100 Hz p99 < {TARGET_BARE_P99_MS:g} ms: "
                + ("reproduced" if met else "NOT reproduced")
                + f" (our processes used {cpu['workers_cores']:.2f} cores)"
            )
    for v in verdicts:
        print(v)
    if not verdicts:
        print("(no target configuration in this run: 16 agents / 32 bare at 100 Hz)")
    return ok


def _start_emulators(
    group: c.ProcGroup, workdir: Path, name: str, n: int, rate: float, lifetime_s: float,
    shards: int,
) -> dict[str, Any]:
    """One ``fleet emulate`` for the N robots, or ``shards`` of them, each serving a
    contiguous block of robots (its own fleet.toml, the others' devices on /dev/null): one
    interpreter runs out at about 0.9 cores, 32 robots' worth (docs/scaling.md). The
    robots do not touch in the world, so the blocks are independent. The merged devices."""
    if shards <= 1:
        return c.start_emulator(group, workdir / "fleet.toml", lifetime_s)
    devices: dict[str, Any] = {}
    size = -(-n // shards)
    for k in range(shards):
        block = range(k * size, min(n, (k + 1) * size))
        path = workdir / f"fleet-emulator-{k + 1}.toml"
        path.write_text(c.fleet_toml(name, n, rate, emulated=block))
        devices.update(c.start_emulator(group, path, lifetime_s, name=f"emulator-{k + 1}"))
    return devices


def _threads_fifo(pid: int, priority: int) -> None:
    """Every thread process ``pid`` has now, ``SCHED_FIFO`` at ``priority``."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        os.sched_setscheduler(int(task.name), os.SCHED_FIFO, os.sched_param(priority))


def _multi_options(args: argparse.Namespace) -> tuple[str, ...]:
    """The K > 1 workers' options (tools/bench/_agentbench_multi.py) from ours."""
    out: list[str] = []
    if args.switch_interval:
        out += ["--switch-interval", str(args.switch_interval)]
    if args.threads_rt:
        out += ["--threads-rt", str(args.threads_rt)]
    if args.states_at_tick:
        out.append("--states-at-tick")
    return tuple(out)


def _groupings(text: str) -> list[tuple[int, bool, bool]]:
    """``1,4,8s,4st`` -> [(1, F, F), (4, F, F), (8, T, F), (4, T, T)]: agents per process,
    ``s`` one shared session, ``t`` all the process's loops on one thread."""
    out = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)([st]*)\s*", part)
        if m is None:
            raise argparse.ArgumentTypeError(f"{part!r}: give K, Ks, Kt or Kst (K agents)")
        out.append((int(m.group(1)), "s" in m.group(2), "t" in m.group(2)))
    return out


def _row_list(
    p: argparse.ArgumentParser, flag: str, parse: Any, default: object, metavar: str,
    what: str,
) -> None:
    """An option whose comma list makes rows of its own, run side by side."""
    p.add_argument(flag, type=parse, default=[default], metavar=metavar,
                   help=f"{what}; comma list, each a row of its own, side by side")


def _on_off(text: str) -> list[bool]:
    words = {"on": True, "off": False}
    try:
        return [words[x.strip()] for x in text.split(",") if x.strip()]
    except KeyError:
        raise argparse.ArgumentTypeError(f"{text!r}: give on, off or on,off") from None


def _overrun_rules(text: str) -> list[str]:
    rules = [x.strip() for x in text.split(",") if x.strip()]
    if not rules or any(r not in ("grid", "restart") for r in rules):
        raise argparse.ArgumentTypeError(f"{text!r}: give grid, restart or grid,restart")
    return rules


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--robots", type=_ints, default=[4, 8, 16, 32], help="comma list of N")
    p.add_argument("--rates", type=_floats, default=[50.0, 100.0], help="comma list of Hz")
    p.add_argument("--duration", type=float, default=20.0, help="measurement window per row, s")
    p.add_argument("--settle", type=float, default=2.0, help="s after all are up, before reset")
    p.add_argument(
        "--baseline",
        choices=["all", "ring", "pub-only", "every", "none"],
        default="all",
        help="bare zenoh rows too: all (each subscribes to everyone, as an agent does; the "
        "default), ring (to its two ring neighbours only), pub-only (no subscriber, so "
        "nothing crosses the network), every (all three), none",
    )
    p.add_argument("--no-agents", action="store_true", help="only the bare baseline rows")
    p.add_argument(
        "--per-process", type=_groupings, default=[(1, False, False)], metavar="K[s][t],...",
        help="agents per worker process (comma list; 1: one process per agent, as the "
        "demo runs them; K > 1: tools/bench/_agentbench_multi.py, K agents on threads, "
        "each with its own Zenoh session; Ks: the K sharing one session; Kt: the K loops "
        "on one thread, one after another each period, fleet.runtime.together.run_together)",
    )
    _row_list(p, "--rt-priority", _ints, 0, "P,...",
              "the agents' loop threads' SCHED_FIFO priority (fleet agent --rt-priority; "
              "0: normal scheduling)")
    p.add_argument(
        "--switch-interval", type=float, default=0.0, metavar="S",
        help="K > 1 rows: the workers' GIL switch interval (sys.setswitchinterval; "
        "default Python's 5 ms)",
    )
    p.add_argument(
        "--threads-rt", type=int, default=0, metavar="P",
        help="K > 1 rows: every thread of a worker SCHED_FIFO at P, Zenoh's included "
        "(the loops at --rt-priority above it)",
    )
    p.add_argument(
        "--states-at-tick", action="store_true",
        help="K > 1 rows: the agents take their neighbours' States from a ring at each "
        "tick (Agent(states_at_tick=True)) instead of on Zenoh's threads",
    )
    _row_list(p, "--gc-freeze", _on_off, True, "on,off",
              "whether the agents freeze the garbage collector's view of what they made "
              "while starting (Agent(freeze_gc=...), on in fleet agent)")
    _row_list(p, "--emulator-rt", _ints, 0, "P,...",
              "every thread of the emulator SCHED_FIFO at P once it is up (0: normal), as "
              "hardware is never late for the agents")
    _row_list(p, "--overrun", _overrun_rules, "grid", "grid,restart",
              "K > 1 rows: after a missed deadline the loop keeps its grid (grid, "
              "fleet.runtime.loop.next_deadline) or restarts it where the step ended (restart, "
              "the rule before 2026-12-15)")
    _row_list(p, "--emulator-shards", _ints, 1, "K,...",
              "the robots' boards and tags served by K fleet emulate processes, a block "
              "each (one interpreter runs out at about 32 robots)")
    p.add_argument("--quick", action="store_true", help="smoke run: 4 robots, 100 Hz, 5 s")
    p.add_argument("--json", metavar="OUT", help="write every row (and per process) here")
    args = p.parse_args(argv)
    if "restart" in args.overrun and any(k == 1 for k, _, _ in args.per_process):
        p.error("--overrun restart swaps the rule in the K > 1 workers only: give "
                "--per-process K with K > 1")
    if args.quick:
        args.robots, args.rates, args.duration, args.settle = [4], [100.0], 5.0, 1.0
    c.sigterm_as_interrupt()
    rows: list[dict[str, Any]] = []
    try:
        for rate in args.rates:
            for n in args.robots:
                subs = {
                    "all": ["all"],
                    "ring": ["ring"],
                    "pub-only": ["pub-only"],
                    "every": ["all", "ring", "pub-only"],
                    "none": [],
                }[args.baseline]
                setups = [] if args.no_agents else [
                    AgentSetup(k, sh, ot, rt, fz, erp, es, og == "restart")
                    for (k, sh, ot), rt, fz, erp, es, og in itertools.product(
                        args.per_process, args.rt_priority, args.gc_freeze, args.emulator_rt,
                        args.emulator_shards, args.overrun)
                ]
                todo: list[str | AgentSetup] = [*subs, *setups]
                for what in todo:
                    kind = what.label if isinstance(what, AgentSetup) else BARE_KINDS[what]
                    c.log(f"{kind}, {n} at {rate:g} Hz")
                    try:
                        if isinstance(what, AgentSetup):
                            rows.append(run_agents(n, rate, args.duration, args.settle, what,
                                                   _multi_options(args)))
                        else:
                            rows.append(run_bare(n, rate, args.duration, args.settle, what))
                    except RuntimeError as exc:  # this row failed; the others still run
                        c.log(f"  FAILED: {exc}")
                        rows.append({"kind": kind, "robots": n, "rate_hz": rate, "error": str(exc)})
    except KeyboardInterrupt:
        c.log("interrupted; every process was stopped")
        if not rows:
            return 130
    ok = render(rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "benchmark": "agent_jitter",
                    "python": platform.python_version(),
                    "ncpu": os.cpu_count(),
                    "rows": rows,
                },
                fh,
                indent=2,
            )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
