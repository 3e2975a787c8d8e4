"""Benchmark: what a wake-up and a received message cost in CPU on this machine.

    python tools/bench/bench_wakeup.py [--duration 5] [--json OUT]

Why: an agent's CPU is mostly neither its arithmetic nor Zenoh's, but waking up: its
loop 50 times a second, a Zenoh thread per State received, the motor board's reader
per encoder report. On a virtual machine a wake-up can cost more than the work it
wakes for, and that decides how many agents one computer emulates
(docs/scaling.md). Two measurements, each in a child process of its own, CPU from
``getrusage`` (user + system) over ``--duration`` s:

* ``sleep``: a Python loop that does nothing but sleep to the next tick of a
  monotonic schedule (as the agent's loop does), at 10, 50, 200 and 1000 Hz: CPU per
  wake-up.
* ``receive``: a zenoh-python subscriber taking messages from a publisher process on
  loopback, each decoded as a State, in two patterns: 310 a second leaving in bursts
  (31 keys put one after the other at 10 Hz, the poses of a 32-robot fleet: Zenoh
  batches them, one wake-up per burst) and 50 a second one at a time (a neighbour's
  States: a wake-up each); and three ways: a callback on Zenoh's thread
  (``indirect=False``, as ``fleet.net.bus`` declares them), zenoh-python's default
  callback (its own Python thread), and a ring drained by a 50 Hz loop
  (``Bus.poll_states``). The subscriber's loop runs at 50 Hz in all of them; ``idle``
  is that loop with nothing published, so the rows minus it are the messages' cost.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import _agentbench_common as c

RATES_HZ = (10.0, 50.0, 200.0, 1000.0)
PATTERNS = ((31, 10.0), (1, 50.0))  # (keys, Hz): bursts of poses; one neighbour's States
RECEIVE_MODES = ("callback", "default", "ring")


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def child_sleep(rate_hz: float, duration_s: float) -> dict[str, Any]:
    period = 1.0 / rate_hz
    cpu0, t0 = _cpu_s(), time.monotonic()
    next_t, wakes = t0, 0
    while True:
        next_t += period
        now = time.monotonic()
        if now - t0 >= duration_s:
            break
        time.sleep(max(0.0, next_t - now))
        wakes += 1
    cpu = _cpu_s() - cpu0
    return {"rate_hz": rate_hz, "wakes": wakes, "cpu_ms_per_s": cpu / duration_s * 1e3,
            "us_per_wake": cpu / max(wakes, 1) * 1e6}


def child_publish(port: int, keys: int, rate_hz: float, duration_s: float) -> None:
    import zenoh

    from fleet.net.bus import isolated_config
    from fleet.net.messages import State, encode_state

    session = zenoh.open(isolated_config([c.endpoint(port)], []))
    pubs = [session.declare_publisher(f"wakebench/r{i + 1}/pose") for i in range(keys)]
    payload = encode_state(State("r1", 1, time.time_ns(), (1.0, 2.0), (0.1, 0.2)))
    t0 = next_t = time.monotonic()
    while time.monotonic() - t0 < duration_s:
        for pub in pubs:
            pub.put(payload)
        next_t += 1.0 / rate_hz
        time.sleep(max(0.0, next_t - time.monotonic()))
    session.close()  # type: ignore[no-untyped-call]


def child_receive(port: int, mode: str, keys: int, duration_s: float) -> dict[str, Any]:
    import zenoh

    from fleet.net.bus import isolated_config
    from fleet.net.messages import decode_state

    session = zenoh.open(isolated_config([], [c.endpoint(port)]))
    lock = threading.Lock()
    got = [0]
    latest: dict[str, Any] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        state = decode_state(sample.payload.to_bytes())
        with lock:
            latest[state.id] = state
            got[0] += 1

    key = "wakebench/*/pose"
    ring: Any = None
    if mode == "callback":
        handler: Any = zenoh.handlers.Callback(on_sample, indirect=False)
        held = session.declare_subscriber(key, handler)
    elif mode == "default":
        held = session.declare_subscriber(key, on_sample)
    else:
        held = ring = session.declare_subscriber(key, zenoh.handlers.RingChannel(1024))

    def tick() -> None:
        if ring is not None:
            while (sample := ring.try_recv()) is not None:
                on_sample(sample)

    # until the publisher is heard (if it publishes), then a second's settling
    deadline = time.monotonic() + (10.0 if keys else 1.0)
    while got[0] == 0 and time.monotonic() < deadline:
        tick()
        time.sleep(0.02)
    end_settle = time.monotonic() + 1.0
    while time.monotonic() < end_settle:
        tick()
        time.sleep(0.02)
    cpu0, t0, n0 = _cpu_s(), time.monotonic(), got[0]
    next_t = t0
    while time.monotonic() - t0 < duration_s:
        tick()
        next_t += 0.02
        time.sleep(max(0.0, next_t - time.monotonic()))
    cpu, n = _cpu_s() - cpu0, got[0] - n0
    held.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    return {"mode": mode, "messages_per_s": n / duration_s, "cpu_ms_per_s": cpu / duration_s * 1e3}


def _receive_row(keys: int, rate_hz: float, mode: str, duration_s: float) -> dict[str, Any]:
    port = c.free_port()
    life = duration_s + 20
    argv = [sys.executable, __file__, "--child", "publish", str(port), str(keys), str(rate_hz),
            str(life)]
    pub = subprocess.Popen(argv)
    try:
        c.wait_listening(port, pub, 20.0)
        r = _run_child(["receive", str(port), mode, str(keys)], duration_s + 30)
    finally:
        pub.terminate()
        pub.wait(10)
    return {**r, "keys": keys, "rate_hz": rate_hz}


def _run_child(args: list[str], timeout_s: float) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"child {args} failed: {out.stderr.strip().splitlines()[-1:]}")
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=float, default=5.0, help="each measurement's window (s)")
    p.add_argument("--json", metavar="OUT", help="write the rows here")
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        what, *rest = args.child
        if what == "sleep":
            print(json.dumps(child_sleep(float(rest[0]), args.duration)))
        elif what == "publish":
            child_publish(int(rest[0]), int(rest[1]), float(rest[2]), float(rest[3]))
        else:
            print(json.dumps(child_receive(int(rest[0]), rest[1], int(rest[2]), args.duration)))
        return 0

    c.sigterm_as_interrupt()
    load = " ".join(f"{x:.2f}" for x in c.load_average())
    print(f"Python {platform.python_version()}, {os.cpu_count()} CPUs, load average {load}")
    rows: dict[str, Any] = {"sleep": [], "receive": []}
    print("a loop that only sleeps (CPU per wake-up):")
    for rate in RATES_HZ:
        r = _run_child(["sleep", str(rate)], args.duration + 30)
        rows["sleep"].append(r)
        print(f"  {rate:>6g} Hz  {r['cpu_ms_per_s']:6.2f} ms/s  "
              f"{r['us_per_wake']:6.1f} us per wake-up")
    idle = _receive_row(0, 1.0, "callback", args.duration)
    rows["receive"].append(idle)
    print(f"a subscriber whose loop runs at 50 Hz: idle {idle['cpu_ms_per_s']:.2f} ms/s")
    for keys, rate in PATTERNS:
        print(f"  taking {keys} key(s) x {rate:g} Hz:")
        for mode in RECEIVE_MODES:
            r = _receive_row(keys, rate, mode, args.duration)
            rows["receive"].append(r)
            n = r["messages_per_s"]
            per = (r["cpu_ms_per_s"] - idle["cpu_ms_per_s"]) / n * 1e3 if n else float("nan")
            print(f"    {mode:<9} {n:6.0f} msg/s  {r['cpu_ms_per_s']:6.2f} ms/s  "
                  f"{per:6.1f} us per message")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
