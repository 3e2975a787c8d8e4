"""Worker of bench_agent_jitter.py --per-process K: K real agents in one process.

    python tools/bench/_agentbench_multi.py --config F --spec JSON [--duration S] \
        [--rt-priority P] [--shared-session]

``--spec`` is a JSON list of ``{"robot", "motor", "uwb", "listen", "connect": [...]}``:
one :class:`fleet.runtime.agent.Agent` per entry, each with its own Zenoh session (as on a robot:
nothing is shared but the process), each run on a thread of its own. Why: K agents in
one process share one interpreter, one Zenoh runtime and one set of page tables, where K
processes pay each of those K times and wake K schedulers' worth of threads; whether
that beats the GIL they now share is what the benchmark measures. ``--shared-session``:
the K agents share one Zenoh session instead (listening on the first entry's
``listen``, connected to its ``connect``), so what they send each other is delivered
inside the process, with no socket and no Zenoh thread woken. ``--switch-interval S``:
the interpreter's GIL switch interval (5 ms by default: a loop that wakes while another
agent's thread computes may wait that long). ``--threads-rt P``: every thread of the
process, Zenoh's and the serial readers' included, ``SCHED_FIFO`` at P (the loops at
``--rt-priority``, above it), so that no thread holding the GIL is preempted by the
emulator or another process's normal threads. ``--states-at-tick``: the agents take
their neighbours' States from a ring at each tick (``Agent(states_at_tick=True)``).
``--one-thread``: the K loops on one thread, one after another each period
(:func:`fleet.runtime.together.run_together`).

SIGUSR1 clears every agent's timing records (``Agent.reset_timing``) from a helper
thread; SIGINT/SIGTERM stop them all. At exit one JSON line on stdout:
``{"agents": [{robot, loops, overruns, ...}], "error": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from typing import Any

import _thread_cpu
import zenoh
from _worker_signals import worker_signals

import fleet.runtime.loop
from fleet.config import load_config
from fleet.net.bus import isolated_config
from fleet.runtime.agent import Agent
from fleet.runtime.together import run_together


def _restart_grid(due: float, now: float, period_s: float) -> tuple[float, bool]:
    """The agents' overrun rule before 2026-12-15 (``--overrun-restarts-grid``): after a
    missed deadline the grid restarts where the step ended."""
    nxt = due + period_s
    return (nxt, False) if nxt > now else (now, True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", required=True)
    p.add_argument("--spec", required=True, help="JSON list of agents (module doc)")
    p.add_argument("--duration", type=float, help="safety net: stop after this many s")
    p.add_argument("--rt-priority", type=int, default=0, help="each agent's loop thread's")
    p.add_argument("--shared-session", action="store_true", help="one session for all")
    p.add_argument("--switch-interval", type=float, default=0.0, help="sys.setswitchinterval")
    p.add_argument("--threads-rt", type=int, default=0, help="every thread SCHED_FIFO at P")
    p.add_argument("--states-at-tick", action="store_true", help="Agent(states_at_tick=True)")
    p.add_argument("--no-gc-freeze", action="store_true", help="Agent(freeze_gc=False)")
    p.add_argument("--one-thread", action="store_true",
                   help="all the loops on one thread (fleet.runtime.together.run_together)")
    p.add_argument("--overrun-restarts-grid", action="store_true",
                   help="the loops' overrun rule before 2026-12-15, for comparison")
    args = p.parse_args(argv)
    if args.overrun_restarts_grid:
        fleet.runtime.loop.next_deadline = _restart_grid
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    if args.threads_rt:
        # before any thread exists, so that every one inherits it (Zenoh's too)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.threads_rt))
    cfg = load_config(args.config)
    specs: list[dict[str, Any]] = json.loads(args.spec)
    session = None
    if args.shared_session:
        session = zenoh.open(isolated_config([specs[0]["listen"]], specs[0].get("connect", [])))
    agents = [
        Agent(cfg, s["robot"], motor_url=s["motor"], uwb_url=s["uwb"],
              zenoh=None if session else isolated_config([s["listen"]], s.get("connect", [])),
              session=session, rt_priority=args.rt_priority,
              states_at_tick=args.states_at_tick, freeze_gc=not args.no_gc_freeze)
        for s in specs
    ]
    errors: dict[str, str] = {}
    window: dict[str, Any] = {"t": time.monotonic(), "threads": _thread_cpu.snapshot()}

    def reset() -> None:
        for agent in agents:
            agent.reset_timing()
        window.update(t=time.monotonic(), threads=_thread_cpu.snapshot())

    stop = worker_signals(reset)

    def run(agent: Agent) -> None:
        try:
            agent.run(stop, duration_s=args.duration)
        except Exception as exc:  # reported in the JSON line
            errors[agent.robot_id] = f"{type(exc).__name__}: {exc}"
            print(f"{agent.robot_id}: agent.run failed: {exc}", file=sys.stderr, flush=True)

    def run_all() -> None:
        try:
            run_together(agents, stop, duration_s=args.duration)
        except Exception as exc:  # reported in the JSON line
            errors["all"] = f"{type(exc).__name__}: {exc}"
            print(f"run_together failed: {exc}", file=sys.stderr, flush=True)

    t0 = time.monotonic()
    threads = (
        [threading.Thread(target=run_all, name="agents")]
        if args.one_thread
        else [threading.Thread(target=run, args=(a,), name=f"agent {a.robot_id}")
              for a in agents]
    )
    for t in threads:
        t.start()
    # The window's thread CPU is taken at the stop signal, while every thread still runs.
    while not stop.wait(0.2) and any(t.is_alive() for t in threads):
        pass
    thread_cpu = _thread_cpu.by_kind(window["threads"], _thread_cpu.snapshot())
    window_s = time.monotonic() - window["t"]
    for t in threads:
        t.join()
    stop.set()
    if session is not None:
        session.close()  # type: ignore[no-untyped-call]
    out = {
        "ran_s": time.monotonic() - t0,
        "agents": [
            {"robot": a.robot_id, "loops": a.stats.loops, "overruns": a.stats.overruns,
             "published": a.stats.published, "safety_stops": a.stats.safety_stops}
            for a in agents
        ],
        "error": "; ".join(f"{k}: {v}" for k, v in errors.items()) or None,
        # seconds of CPU per thread kind from the last SIGUSR1 to the stop signal
        "thread_cpu_s": thread_cpu,
        "thread_cpu_window_s": window_s,
    }
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
