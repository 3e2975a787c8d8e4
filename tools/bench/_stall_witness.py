"""A process that does nothing but tick, to tell the machine's stalls from the fleet's.

    python tools/bench/_stall_witness.py --rate HZ --out FILE [--rt-priority P]
        [--duration S] [--work-every K]

It wakes on a monotonic schedule (the agent's: a missed deadline is skipped, not
caught up) and records when each tick started, on the wall clock (ns, as the benches'
windows are marked), until SIGINT/SIGTERM or ``--duration``; then it writes the stamps
to ``--out`` as little-endian int64s. With ``--rt-priority`` above the agents' it
preempts them, so what delays it is not the fleet but the kernel or the hypervisor: a
1 kHz witness doing no work on an idle 2-vCPU VM here was 30-80 ms late in bursts, both
vCPUs at once, about once a minute (docs/scaling.md). Without numpy or fleet, so its
own cost stays a wake-up's.

``--work-every K``: every K-th tick it also times a fixed piece of arithmetic
(``WORK_ITERATIONS`` loop turns, about 0.1 ms here) and writes the wall times (int64 ns,
the tick's stamp beside each) to ``FILE.work``: the same work taking longer in one
window than in another means the machine ran this code slower (a busy host, a shared
core), which a stall count does not show.
"""

from __future__ import annotations

import argparse
import array
import os
import sys
import time

from _worker_signals import signal_events


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rate", type=float, required=True, help="ticks per second")
    p.add_argument("--out", required=True, help="file for the tick stamps (int64 ns)")
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority (0: none)")
    p.add_argument("--duration", type=float, default=3600.0, help="safety net, s")
    p.add_argument("--work-every", type=int, default=0, help="time a fixed work every K ticks")
    args = p.parse_args(argv)
    if args.rate <= 0:
        p.error(f"--rate must be > 0, got {args.rate}")
    if args.rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except OSError as exc:
            print(f"stall witness: no SCHED_FIFO ({exc}); ticking at normal priority",
                  file=sys.stderr)
    stop, _reset = signal_events()
    stamps = array.array("q")
    work = array.array("q")  # pairs: tick stamp, wall ns of the fixed work
    every = max(0, args.work_every)
    period_ns = round(1e9 / args.rate)
    end = time.monotonic_ns() + round(args.duration * 1e9)
    due = time.monotonic_ns()
    while not stop.is_set():
        now = time.monotonic_ns()
        if now >= end:
            break
        stamps.append(time.time_ns())
        if every and len(stamps) % every == 0:
            work.append(stamps[-1])
            work.append(_timed_work())
        due += period_ns
        if due <= now:  # missed: skip to the next deadline ahead, as the agent does
            due = now + period_ns - (now - due) % period_ns
        time.sleep(max(0, due - time.monotonic_ns()) / 1e9)
    for arr, path in ((stamps, args.out), (work, args.out + ".work")):
        if arr is work and not every:
            continue
        if sys.byteorder != "little":
            arr.byteswap()
        with open(path, "wb") as f:
            arr.tofile(f)
    return 0


WORK_ITERATIONS = 2000


def _timed_work() -> int:
    """Wall ns of ``WORK_ITERATIONS`` turns of integer arithmetic (CPython runs every
    turn; nothing here is optimised away)."""
    t0 = time.perf_counter_ns()
    acc = 0
    for i in range(WORK_ITERATIONS):
        acc = (acc + i * i) & 0xFFFF
    return time.perf_counter_ns() - t0


if __name__ == "__main__":
    raise SystemExit(main())
