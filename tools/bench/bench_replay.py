"""Benchmark: how closely ``fleet.recording.replay`` keeps a recording's timing when sped up.

    python tools/bench/bench_replay.py [--duration 15] [--rate 10] [--cases 4x50,16x100]
    python tools/bench/bench_replay.py --quick        # 4 s recordings, < 1 min

Per case ``NxHZ`` (N robots at HZ):

1. record: one publisher session (a declared publisher per key) puts every robot's
   State at HZ, tick phases staggered over the period as the demo's agents are
   (DESIGN.md pitfalls), its pose every HZ/10 ticks and a diag once a second, for
   ``--duration`` s; the real :class:`fleet.recording.recorder.Recorder`, connected to it, writes
   the MCAP file (its drops are printed).
2. replay: a subscriber *process* (this script with ``--subscriber``) listens on a free
   port and takes every sample; :class:`fleet.recording.replay.Replayer`, in this process,
   connects to it and replays the file at ``--rate``.
3. report, from the replayer: its own lateness per put (put time minus due time), p50,
   p99 and max; from the subscriber: the messages received, and the spacing error of
   each, ``(t_i - t_0) - (log_i - log_0) / rate`` on the subscriber's clock minus its
   median (the median is the constant transport latency), p50, p99 and max of its
   magnitude. That is what a consumer of the replay sees: the replay's lateness plus
   Zenoh's jitter.
4. reading, no replay: the CPU per message of a full pass over the file through
   :class:`fleet.recording.mcap_read.McapScan` and through the ``mcap`` library's
   ``iter_messages(log_time_order=True)``, and the longest the thread is held at once:
   one :meth:`~fleet.recording.mcap_read.McapScan.pump` slice as the replay calls it,
   against the longest wait between two messages of the library's iterator. Thread
   CPU time, so what else runs on the machine moves these less than the timings.

Target: replayer p99 lateness < 2 ms at rate 10 for 4 robots at 50 Hz (16 at 100 Hz
is measured, with no target). The subscriber runs in its own process on purpose: a
subscriber's Python callbacks in the replaying process take the GIL from the replay
thread, and a thread waiting for the GIL can wait a whole switch interval (5 ms).
Everything is wall-clock on a 2-core machine: whatever else runs moves the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from fleet.analysis.formation import ring_config
from fleet.net.bus import isolated_config
from fleet.net.messages import State, diag_key, encode_state, pose_key, state_key
from fleet.ops.launch import free_port
from fleet.recording.mcap_read import McapScan
from fleet.recording.recorder import Recorder
from fleet.recording.replay import SLICE_S, Replayer, ReplayStats

TARGET_P99_MS = 2.0
TARGET_CASE = (4, 50.0)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


# -- the recording -------------------------------------------------------------------------


def record(path: Path, robots: int, hz: float, duration_s: float) -> dict[str, Any]:
    """Record ``duration_s`` of a fleet of ``robots`` at ``hz`` into ``path``."""
    cfg = ring_config(robots, rate_hz=hz, name=f"replaybench{os.getpid()}")
    ep = endpoint(free_port())
    session = zenoh.open(isolated_config([ep], []))
    recorder: Recorder | None = None
    declared: list[zenoh.Publisher] = []
    sent = 0
    try:
        ids = cfg.robot_ids
        states = [session.declare_publisher(state_key(cfg.key_prefix, r)) for r in ids]
        poses = [session.declare_publisher(pose_key(cfg.key_prefix, r)) for r in ids]
        diags = [session.declare_publisher(diag_key(cfg.key_prefix, r)) for r in ids]
        declared = [*states, *poses, *diags]
        recorder = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [ep]), path).start()
        deadline = time.monotonic() + 15
        while not all(p.matching_status for p in declared):
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder did not subscribe within 15 s")
            time.sleep(0.01)
        period = 1.0 / hz
        pose_every = max(1, round(hz / 10))
        start = time.monotonic() + 0.05
        ticks = round(duration_s * hz)
        for k in range(ticks):
            for j, rid in enumerate(ids):
                due = start + k * period + j * period / robots
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                payload = encode_state(State(rid, k + 1, time.time_ns(),
                                             (1.0 + 0.001 * k, 1.0 + 0.1 * j), (0.05, 0.0)))
                states[j].put(payload)
                sent += 1
                if k % pose_every == 0:
                    poses[j].put(payload)
                    sent += 1
                if k % round(hz) == 0:
                    diags[j].put(msgpack.packb({"id": rid, "seq": k + 1, "t_ns": time.time_ns(),
                                                "loop": {"period_ms": 1e3 * period}}))
                    sent += 1
        deadline = time.monotonic() + 15
        while recorder.stats.received < sent and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        stats = recorder.stop() if recorder is not None else None
        for p in declared:
            p.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    assert stats is not None
    return {"sent": sent, "received": stats.received, "drops": stats.drops,
            "bytes": path.stat().st_size}


def recorded_times(path: Path) -> dict[tuple[str, bytes], int]:
    """(key, payload) -> log time of every raw message, read with the mcap library."""
    from mcap.reader import make_reader

    out: dict[tuple[str, bytes], int] = {}
    with open(path, "rb") as f:
        for _schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic.startswith("raw/"):
                out.setdefault((ch.topic[4:], msg.data), msg.log_time)
    return out


def read_costs(path: Path) -> dict[str, float]:
    """CPU per message and the longest hold of the thread, reading ``path`` with
    McapScan (the replay's slices, then a plain pass) and with the mcap library."""
    from mcap.reader import make_reader

    scan = McapScan(path)
    longest_slice = 0.0
    while not scan.finished():
        t = time.perf_counter()
        scan.pump(t + SLICE_S)
        longest_slice = max(longest_slice, time.perf_counter() - t)
        while scan.ready():
            scan.pop()
    scan.close()
    cpu0 = time.thread_time()
    n = sum(1 for _ in McapScan(path).messages())
    ours_cpu = time.thread_time() - cpu0
    longest_step = 0.0
    cpu0 = time.thread_time()
    with open(path, "rb") as f:
        last = time.perf_counter()
        for _ in make_reader(f).iter_messages(log_time_order=True):
            now = time.perf_counter()
            longest_step = max(longest_step, now - last)
            last = now
    theirs_cpu = time.thread_time() - cpu0
    return {"messages": n, "mcapscan_us_per_msg": 1e6 * ours_cpu / max(n, 1),
            "mcapscan_longest_slice_ms": 1e3 * longest_slice,
            "library_us_per_msg": 1e6 * theirs_cpu / max(n, 1),
            "library_longest_step_ms": 1e3 * longest_step}


# -- the subscriber process ----------------------------------------------------------------


def subscriber_main(ep: str, out: str, expect: int, timeout_s: float) -> int:
    """Listen on ``ep``, keep (monotonic ns, key, payload) of every sample, write them to
    ``out`` (msgpack, with the process's CPU seconds from the first sample to the last)
    when ``expect`` have come, after ``timeout_s``, or on SIGTERM."""
    got: list[tuple[int, str, bytes]] = []
    cpu: list[float] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append((time.monotonic_ns(), str(sample.key_expr), sample.payload.to_bytes()))
        if len(got) == 1 or len(got) >= expect:
            cpu.append(time.process_time())
        if len(got) >= expect:
            done.set()

    signal.signal(signal.SIGTERM, lambda signum, frame: done.set())
    session = zenoh.open(isolated_config([ep], []))
    sub = session.declare_subscriber("**", zenoh.handlers.Callback(on_sample, indirect=False))
    print("listening", flush=True)
    done.wait(timeout_s)
    sub.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    cpu_s = cpu[-1] - cpu[0] if len(cpu) > 1 else None
    Path(out).write_bytes(msgpack.packb({"samples": got, "cpu_s": cpu_s}))
    return 0


# -- one case ------------------------------------------------------------------------------


def quantiles(values: np.ndarray[Any, np.dtype[np.float64]]) -> tuple[float, float, float]:
    if values.size == 0:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99), float(values.max())


def run_case(robots: int, hz: float, duration_s: float, rate: float,
             workdir: Path) -> dict[str, Any]:
    path = workdir / f"rec_{robots}x{hz:g}.mcap"
    log(f"{robots} robots x {hz:g} Hz: recording {duration_s:g} s into {path}")
    rec = record(path, robots, hz, duration_s)
    times = recorded_times(path)
    n = len(times)
    ep = endpoint(free_port())
    out = workdir / f"sub_{robots}x{hz:g}.msgpack"
    timeout_s = duration_s / rate + 60
    proc = subprocess.Popen(
        [sys.executable, __file__, "--subscriber", ep, str(out), str(n), f"{timeout_s:g}"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "listening":
            raise RuntimeError("the subscriber process did not start")
        log(f"  replaying {n} messages at rate {rate:g}")
        replayer = Replayer(path, isolated_config([], [ep]), rate=rate,
                            wait_for_subscribers_s=10.0)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        stats: ReplayStats = replayer.run(threading.Event())
        cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
        proc.wait(timeout_s + 10)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
    sub = msgpack.unpackb(out.read_bytes()) if out.exists() else {"samples": [], "cpu_s": None}
    got = sub["samples"]
    t_rx = np.array([g[0] for g in got], dtype=np.float64) / 1e9
    t_log = np.array([times.get((g[1], g[2]), -1) for g in got], dtype=np.float64)
    unknown = int((t_log < 0).sum())
    spacing = np.array([], dtype=np.float64)
    if got and not unknown:
        err = (t_rx - t_rx[0]) - (t_log - t_log[0]) / 1e9 / rate
        spacing = np.abs(err - np.median(err)) * 1e3
    sp50, sp99, spmax = quantiles(spacing)
    reading = read_costs(path)
    return {
        "robots": robots, "hz": hz, "duration_s": duration_s, "rate": rate,
        "recording": {**rec, "raw_messages": n},
        "replay": {**stats.as_dict(), "cpu_s": cpu_s, "wall_s": wall_s},
        "subscriber": {"received": len(got), "unknown": unknown, "cpu_s": sub["cpu_s"],
                       "spacing_error_ms": {"p50": sp50, "p99": sp99, "max": spmax}},
        "reading": reading,
    }


def report(r: dict[str, Any]) -> bool | None:
    rec, rp, sub = r["recording"], r["replay"], r["subscriber"]
    print(f"case {r['robots']} robots x {r['hz']:g} Hz, {r['duration_s']:g} s recorded: "
          f"{rec['raw_messages']} raw messages, recorder drops {rec['drops']}, "
          f"file {rec['bytes'] / 1e6:.2f} MB")
    print(f"  replayer at rate {r['rate']:g}: {rp['messages']} published in "
          f"{rp['duration_s']:.3f} s, lateness p50 {rp['error_p50_ms']:.3f} ms, "
          f"p99 {rp['error_p99_ms']:.3f} ms, max {rp['error_max_ms']:.3f} ms; "
          f"{rp['cpu_s']:.2f} s CPU in {rp['wall_s']:.2f} s")
    sp = sub["spacing_error_ms"]
    print(f"  subscriber (another process): {sub['received']}/{rec['raw_messages']} "
          f"received, spacing error p50 {sp['p50']:.3f} ms, p99 {sp['p99']:.3f} ms, "
          f"max {sp['max']:.3f} ms; {_cpu(sub['cpu_s'])} while receiving")
    rd = r["reading"]
    print(f"  reading {rd['messages']} messages, no replay: McapScan "
          f"{rd['mcapscan_us_per_msg']:.1f} us CPU per message, longest slice "
          f"{rd['mcapscan_longest_slice_ms']:.2f} ms; mcap library (log-time order) "
          f"{rd['library_us_per_msg']:.1f} us per message, longest step "
          f"{rd['library_longest_step_ms']:.1f} ms")
    if (r["robots"], r["hz"]) == TARGET_CASE and r["rate"] == 10:
        ok = bool(rp["error_p99_ms"] < TARGET_P99_MS)
        print(f"  target replayer p99 < {TARGET_P99_MS:g} ms: {'met' if ok else 'MISSED'}")
        return ok
    return None


def _cpu(seconds: float | None) -> str:
    return "?" if seconds is None else f"{seconds:.2f} s CPU"


def parse_cases(text: str) -> list[tuple[int, float]]:
    cases = []
    for part in text.split(","):
        n, _, hz = part.strip().partition("x")
        cases.append((int(n), float(hz)))
    return cases


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in[:1] == ["--subscriber"]:
        ep, out, expect, timeout_s = args_in[1:5]
        return subscriber_main(ep, out, int(expect), float(timeout_s))
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=float, default=15.0, help="seconds recorded per case")
    p.add_argument("--rate", type=float, default=10.0, help="replay time scale")
    p.add_argument("--cases", default="4x50,16x100", help="NxHZ,... (robots x rate)")
    p.add_argument("--quick", action="store_true", help="4 s recordings")
    p.add_argument("--keep", metavar="DIR", help="keep the recordings in DIR")
    p.add_argument("--json", metavar="OUT", help="write every number to OUT")
    args = p.parse_args(args_in)
    duration = 4.0 if args.quick else args.duration
    load = os.getloadavg()
    print(f"Python {sys.version.split()[0]}, {os.cpu_count()} cores, load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    results = []
    with tempfile.TemporaryDirectory(prefix="replaybench-") as tmp:
        workdir = Path(args.keep) if args.keep else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        verdicts = []
        for robots, hz in parse_cases(args.cases):
            r = run_case(robots, hz, duration, args.rate, workdir)
            results.append(r)
            verdicts.append(report(r))
    if args.json:
        Path(args.json).write_text(json.dumps({"load": load, "cases": results}, indent=1))
    return 1 if any(v is False for v in verdicts) else 0


if __name__ == "__main__":
    sys.exit(main())
