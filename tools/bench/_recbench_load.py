"""Load generator of bench_recorder.py: States of N robots at R Hz each, from one process.

    python tools/bench/_recbench_load.py --listen ENDPOINT --prefix P --robots N
        [--first K] --rate HZ --duration S --start-at UNIX_S

Opens a Zenoh peer listening on ENDPOINT (the recorder connects to it), waits for
``--start-at``, then publishes, every millisecond, the States that are due (robot k's
i-th State at ``start + i/R + k/(N R)``: staggered, as agents' ticks are), real
``fleet.net.messages`` encodings with increasing seq. Prints one JSON line at the end:
``{"sent": n, "late_ms_p99": ..., "cpu_s": ...}`` (how far behind the schedule the
sends ran, so that a load the generator itself could not make is seen as such).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import zenoh

from fleet.net.bus import isolated_config
from fleet.net.messages import State, encode_state


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True)
    p.add_argument("--prefix", required=True)
    p.add_argument("--robots", type=int, required=True)
    p.add_argument("--first", type=int, default=1, help="the first robot's number")
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--start-at", type=float, required=True)
    args = p.parse_args()
    session = zenoh.open(isolated_config([args.listen], []))
    ids = [f"r{args.first + k}" for k in range(args.robots)]
    pubs = [session.declare_publisher(f"{args.prefix}/{rid}/state") for rid in ids]
    n, rate = args.robots, args.rate
    total = int(args.duration * rate) * n
    # message m: robot m % n, its (m // n)-th State
    due = np.arange(total) / (rate * n)
    while time.time() < args.start_at:
        time.sleep(0.001)
    start = time.perf_counter()
    cpu0 = time.process_time()
    late = np.zeros(total)
    m = 0
    while m < total:
        now = time.perf_counter() - start
        while m < total and due[m] <= now:
            k, i = m % n, m // n
            t_ns = time.time_ns()
            pubs[k].put(encode_state(State(ids[k], i + 1, t_ns, (0.001 * i, 0.5 * k),
                                           (0.1, 0.0))))
            late[m] = now - due[m]
            m += 1
        nxt = due[m] if m < total else now
        delay = nxt - (time.perf_counter() - start)
        if delay > 0:
            time.sleep(min(delay, 0.001))
    time.sleep(0.5)  # let the last ones leave
    cpu = time.process_time() - cpu0
    for pub in pubs:
        pub.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    print(json.dumps({"sent": total, "late_ms_p99": float(np.percentile(late, 99) * 1e3),
                      "cpu_s": cpu, "pid": os.getpid()}))


if __name__ == "__main__":
    main()
