"""Worker of bench_agent_jitter.py's baseline: a bare zenoh-python process that ticks.

    python tools/bench/_agentbench_bare.py --id N --rate HZ --listen EP [--connect EP ...]

It opens one session wired like an agent (its own listen port, connected to every
process started before it, multicast and gossip scouting off), declares a publisher on
``agentbench/bare/<N>`` and a subscriber on ``agentbench/bare/*`` whose callback only
counts (so the traffic is the agents': everyone gets everyone's sample each tick), and
runs the agent's schedule (fleet.runtime.loop ``ControlLoop.run``: monotonic deadlines, a missed one
is counted and skipped) doing nothing per tick but publishing 76 bytes
(``--subscribe-to`` limits the subscriptions to the given processes' keys,
``--no-subscribe`` drops them). It records the time between tick starts. SIGUSR1
clears the record (a fresh measurement window); SIGINT/SIGTERM stop it, and it prints
one JSON line on stdout: loops, overruns and jitter = |period - 1/rate| p50/p99/max in
ms.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import struct
import sys
import time

import zenoh
from _worker_signals import signal_events

PAYLOAD_BYTES = 76


def _pct(sorted_vals: list[float], q: float) -> float | None:
    if not sorted_vals:
        return None
    # numpy's default (linear) percentile, without importing numpy
    pos = q / 100.0 * (len(sorted_vals) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(sorted_vals) - 1)
    return sorted_vals[lo] + (sorted_vals[hi] - sorted_vals[lo]) * (pos - lo)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--id", required=True)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--no-subscribe", action="store_true", help="publish only")
    p.add_argument(
        "--subscribe-to",
        metavar="IDS",
        help="comma list: subscribe to these processes' keys only (default: everyone's)",
    )
    p.add_argument("--duration", type=float, help="safety net: stop after this many s")
    args = p.parse_args(argv)

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("connect/endpoints", json.dumps(list(dict.fromkeys(args.connect))))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")

    stop, reset = signal_events()
    received = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        received[0] += 1

    session = zenoh.open(conf)
    pub = session.declare_publisher(f"agentbench/bare/{args.id}")
    subs = []
    if args.subscribe_to:
        for other in args.subscribe_to.split(","):
            subs.append(session.declare_subscriber(f"agentbench/bare/{other}", on_sample))
    elif not args.no_subscribe:
        subs.append(session.declare_subscriber("agentbench/bare/*", on_sample))
    period = 1.0 / args.rate
    pad = b"\x00" * (PAYLOAD_BYTES - 8)
    periods: list[float] = []
    loops = overruns = 0
    start = time.monotonic()
    deadline = None if args.duration is None else start + args.duration
    next_t = start
    last_start: float | None = None
    while not stop.is_set():
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            break
        if reset.is_set():
            reset.clear()
            periods, loops, overruns, received[0] = [], 0, 0, 0
            last_start = None
        if last_start is not None:
            periods.append(now - last_start)
        last_start = now
        pub.put(struct.pack("<q", time.time_ns()) + pad)
        loops += 1
        next_t += period
        now = time.monotonic()
        if next_t <= now:  # skipped on the loop's own grid, as fleet.runtime.loop.next_deadline
            overruns += 1
            next_t += (math.floor((now - next_t) / period) + 1) * period
        stop.wait(next_t - now)
    for sub in subs:
        with contextlib.suppress(Exception):
            sub.undeclare()  # type: ignore[no-untyped-call]
    with contextlib.suppress(Exception):
        pub.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    jit = sorted(abs(x - period) * 1e3 for x in periods)
    per = sorted(x * 1e3 for x in periods)
    out = {
        "id": args.id,
        "loops": loops,
        "overruns": overruns,
        "received": received[0],
        "period_ms": {
            "mean": sum(per) / len(per) if per else None,
            "p50": _pct(per, 50),
            "p99": _pct(per, 99),
            "max": per[-1] if per else None,
        },
        "jitter_ms": {"p50": _pct(jit, 50), "p99": _pct(jit, 99), "max": jit[-1] if jit else None},
    }
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
