"""Worker of bench_agent_jitter.py --per-process K: K real agents in one process.

    python tools/bench/_agentbench_multi.py --config F --spec JSON [--duration S]

``--spec`` is a JSON list of ``{"robot", "motor", "uwb", "listen", "connect": [...]}``:
one :class:`fleet.agent.Agent` per entry, each with its own Zenoh session (as on a robot:
nothing is shared but the process), each run on a thread of its own. Why: K agents in
one process share one interpreter, one Zenoh runtime and one set of page tables, where K
processes pay each of those K times and wake K schedulers' worth of threads; whether
that beats the GIL they now share is what the benchmark measures.

SIGUSR1 clears every agent's timing records (``Agent.reset_timing``) from a helper
thread; SIGINT/SIGTERM stop them all. At exit one JSON line on stdout:
``{"agents": [{robot, loops, overruns, ...}], "error": ...}``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

from fleet.agent import Agent
from fleet.bus import isolated_config
from fleet.config import load_config


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", required=True)
    p.add_argument("--spec", required=True, help="JSON list of agents (module doc)")
    p.add_argument("--duration", type=float, help="safety net: stop after this many s")
    p.add_argument("--rt-priority", type=int, default=0, help="each agent's loop thread's")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    specs: list[dict[str, Any]] = json.loads(args.spec)
    agents = [
        Agent(cfg, s["robot"], motor_url=s["motor"], uwb_url=s["uwb"],
              zenoh=isolated_config([s["listen"]], list(s.get("connect", []))),
              rt_priority=args.rt_priority)
        for s in specs
    ]
    stop = threading.Event()
    reset = threading.Event()
    errors: dict[str, str] = {}

    def run(agent: Agent) -> None:
        try:
            agent.run(stop, duration_s=args.duration)
        except Exception as exc:  # reported in the JSON line
            errors[agent.robot_id] = f"{type(exc).__name__}: {exc}"
            print(f"{agent.robot_id}: agent.run failed: {exc}", file=sys.stderr, flush=True)

    def resetter() -> None:
        while not stop.is_set():
            if reset.wait(0.2):
                reset.clear()
                for agent in agents:
                    agent.reset_timing()

    def on_stop(signum: int, frame: object) -> None:
        stop.set()

    def on_usr1(signum: int, frame: object) -> None:
        reset.set()

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_usr1)
    threading.Thread(target=resetter, name="bench-reset", daemon=True).start()
    t0 = time.monotonic()
    threads = [threading.Thread(target=run, args=(a,), name=f"agent {a.robot_id}")
               for a in agents]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    out = {
        "ran_s": time.monotonic() - t0,
        "agents": [
            {"robot": a.robot_id, "loops": a.stats.loops, "overruns": a.stats.overruns,
             "published": a.stats.published, "safety_stops": a.stats.safety_stops}
            for a in agents
        ],
        "error": "; ".join(f"{k}: {v}" for k, v in errors.items()) or None,
    }
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
