"""Benchmark: what the Foxglove live view (``--foxglove``) costs the process that serves it
and the agents, with and without clients.

    python tools/bench/bench_live_view.py [--window 10] [--rounds 2] [--json OUT]
    python tools/bench/bench_live_view.py --quick          # 4 s windows, one round

Three runs of the default ``fleet demo`` (the paper's physical experiment, four agents,
recorded), each a fresh process tree started as a user starts it:

* ``demo, no view``: ``fleet demo`` without ``--foxglove``: the baseline;
* ``demo --foxglove``: the demo serving the live view on a free loopback port;
* ``monitor --foxglove``: a demo without the view and, joined to it, ``fleet monitor
  --foxglove --endpoints DIR/endpoints.json`` serving it.

Once every agent is up and ``--settle`` s later, each run goes through windows of
``--window`` s, ``--rounds`` times in turn (the baseline has no clients: its windows
are all ``idle``):

* ``idle``: the server runs, no client;
* ``1 client``: one client (this script, a plain WebSocket client of the Foxglove
  protocol, subprotocol ``foxglove.sdk.v1``) subscribed to every channel, reading all;
* ``abuse``: two such readers, a client that subscribes to everything and never reads
  (its socket's receive buffer 4 KiB), and a client that connects, subscribes and
  vanishes (a TCP reset) every half second.

Per window: the serving process's cores (the demo's, or the monitor's, from
``/proc/<pid>/task/*/schedstat``; the demo's own process only, not its children); the
agents' control-loop jitter, |period - 1/rate| between consecutive ticks of their tick
logs (``agents/<id>.mcap``, every tick's time on the shared monotonic clock), pooled
over the four agents: p50, p99, max, and the share of ticks more than 1 ms off; the
readers' messages per second and poses per robot per second; the 1-minute load average.
At the end of the ``abuse`` window the never-reading client starts to read: how many
messages were waiting for it, against how many the view published in its stall (what
the SDK dropped is the difference, less its 4 KiB buffer and the kernel's), and how old
the oldest was.

Everything is wall-clock on the shared 2-core machine: compare windows of one run, and
windows of one kind across the three runs, with the load average beside them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import _agentbench_common as c
import numpy as np
from mcap.reader import make_reader
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from fleet.ops.launch import free_port

# the SDK's server speaks the Foxglove WebSocket protocol under its own subprotocol name
SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
RATE_HZ = 50.0
LATE_MS = 1.0
UP_TIMEOUT_S = 90.0
_UP = re.compile(r"all \d+ agents up")


# -- a plain Foxglove WebSocket client ----------------------------------------------------


@dataclass
class Reader:
    """Subscribes to every advertised channel and counts what arrives, on a thread."""

    url: str
    rcvbuf: int | None = None  # bytes; set before connecting (a never-reading client)
    reading: threading.Event = field(default_factory=threading.Event)
    counts: dict[str, int] = field(default_factory=dict)
    log_times: list[int] = field(default_factory=list)
    ws: ClientConnection | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    topics: dict[int, str] = field(default_factory=dict)
    _stack: contextlib.ExitStack[Any] = field(default_factory=contextlib.ExitStack)

    def open(self) -> Reader:
        host, port = self.url.removeprefix("ws://").rsplit(":", 1)
        sock = socket.socket()
        if self.rcvbuf is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
        sock.connect((host, int(port)))
        # max_queue=1: the library reads ahead one message at most, so a client that does
        # not read stops reading its socket at once
        self.ws = self._stack.enter_context(connect(
            self.url, sock=sock, subprotocols=SUBPROTOCOLS, max_queue=1, open_timeout=10,
            ping_interval=None, close_timeout=2))
        channels: dict[int, str] = {}
        deadline = time.monotonic() + 10.0
        while not channels and time.monotonic() < deadline:
            m = self.ws.recv(timeout=10.0)
            if isinstance(m, str) and json.loads(m).get("op") == "advertise":
                channels = {ch["id"]: ch["topic"] for ch in json.loads(m)["channels"]}
        self.topics = channels
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": cid, "channelId": cid} for cid in channels]}))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self.ws is not None
        while not self._stop.is_set():
            if not self.reading.wait(0.1):
                continue
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            if isinstance(m, bytes) and m[0] == 1:
                sid, log_ns = struct.unpack_from("<IQ", m, 1)
                topic = self.topics.get(sid, "?")
                self.counts[topic] = self.counts.get(topic, 0) + 1
                self.log_times.append(log_ns)

    def total(self) -> int:
        return sum(self.counts.values())

    def close(self) -> None:
        self.reading.set()  # the server's close frame comes behind the data: read on
        with contextlib.suppress(Exception):
            self._stack.close()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)


def vanish_once(url: str) -> None:
    """Connect, subscribe to everything, then reset the connection."""
    r = Reader(url)
    try:
        r.open()
        assert r.ws is not None
        r.ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        r.ws.socket.close()
    except OSError:
        pass
    r._stop.set()


# -- processes and measurements ------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    return c.proc_cpu_s(pid)


def _wait_up(proc: subprocess.Popen[bytes], err_path: Path) -> None:
    deadline = time.monotonic() + UP_TIMEOUT_S
    while time.monotonic() < deadline:
        if _UP.search(err_path.read_text(errors="replace")):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"the demo exited: {err_path.read_text()[-2000:]}")
        time.sleep(0.2)
    raise RuntimeError(f"the agents were not up in {UP_TIMEOUT_S:g} s")


def _wait_listening(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while port not in c.listening_ports():
        if time.monotonic() > deadline:
            raise RuntimeError(f"nothing listens on {port}")
        time.sleep(0.1)


def tick_times(run_dir: Path) -> dict[str, np.ndarray]:
    """Every agent's tick times (s, the shared monotonic clock) from its tick log."""
    out = {}
    for path in sorted((run_dir / "agents").glob("*.mcap")):
        rid = path.stem
        ts = []
        with open(path, "rb") as f:
            for _, _, msg in make_reader(f).iter_messages(topics=[f"agent/{rid}/input"]):
                ts.append(json.loads(msg.data)["t"])
        out[rid] = np.asarray(ts)
    return out


def jitter_in(ticks: dict[str, np.ndarray], t0: float, t1: float) -> dict[str, Any]:
    js = []
    for t in ticks.values():
        sel = t[(t >= t0) & (t <= t1)]
        js.append(np.abs(np.diff(sel) - 1.0 / RATE_HZ) * 1e3)
    j = np.concatenate(js) if js else np.zeros(0)
    if j.size == 0:
        return {"n": 0}
    p50, p99 = np.percentile(j, [50, 99])
    return {"n": int(j.size), "p50_ms": float(p50), "p99_ms": float(p99),
            "max_ms": float(j.max()), "late_share": float(np.mean(j > LATE_MS))}


@dataclass
class Window:
    label: str
    t0: float
    t1: float
    cores: float
    load: float
    readers: list[dict[str, Any]]
    stall: dict[str, Any] | None = None
    jitter: dict[str, Any] = field(default_factory=dict)


def run_windows(url: str | None, pid: int, kinds: list[str], window_s: float
                ) -> list[Window]:
    out = []
    for label in kinds:
        readers: list[Reader] = []
        stuck: Reader | None = None
        stop_vanish = threading.Event()
        vanisher: threading.Thread | None = None
        if url is not None and label in ("1 client", "abuse"):
            readers = [Reader(url).open() for _ in range(1 if label == "1 client" else 2)]
        if url is not None and label == "abuse":
            stuck = Reader(url, rcvbuf=4096).open()

            def vanishing(u: str = url, stop: threading.Event = stop_vanish) -> None:
                while not stop.wait(0.5):
                    vanish_once(u)

            vanisher = threading.Thread(target=vanishing, daemon=True)
            vanisher.start()
        for r in readers:
            r.reading.set()
        load = c.load_average()[0]
        cpu0, t0 = _cpu_s(pid), time.monotonic()
        time.sleep(window_s)
        cpu1, t1 = _cpu_s(pid), time.monotonic()
        stop_vanish.set()
        if vanisher is not None:
            vanisher.join(5.0)
        stats = [{"msgs_per_s": r.total() / window_s,
                  "poses_per_robot_s": statistics.mean(
                      n for t, n in r.counts.items() if t.endswith("/pose")) / window_s
                  if any(t.endswith("/pose") for t in r.counts) else None}
                 for r in readers]
        stall = None
        if stuck is not None:
            # what waited for the client that never read: read it all, now
            resumed_ns = time.time_ns()
            stuck.reading.set()
            time.sleep(1.0)
            queued = [ns for ns in stuck.log_times if ns < resumed_ns]
            published = readers[0].total() if readers else None
            stall = {"queued": len(queued), "published_in_stall": published,
                     "oldest_s": (resumed_ns - min(queued)) / 1e9 if queued else None}
            stuck.close()
        for r in readers:
            r.close()
        w = Window(label, t0, t1, (cpu1 - cpu0) / (t1 - t0), load, stats, stall)
        out.append(w)
        c.log(f"    {label}: {w.cores:.3f} cores, readers {stats}, stall {stall}")
    return out


def run(kind: str, window_s: float, rounds: int, settle_s: float) -> dict[str, Any]:
    workdir = Path(tempfile.mkdtemp(prefix="liveviewbench-"))
    run_dir = workdir / "run"
    kinds = ["idle"] * (3 * rounds) if kind == "demo, no view" else \
        ["idle", "1 client", "abuse"] * rounds
    duration = settle_s + len(kinds) * (window_s + 1.5) + 5.0
    port = free_port()
    argv = [sys.executable, "-m", "fleet.cli", "demo", "--out", str(run_dir), "--duration",
            f"{duration:g}", "--json"]
    if kind == "demo --foxglove":
        argv += ["--foxglove", f"127.0.0.1:{port}"]
    err_path = workdir / "demo.err"
    monitor: subprocess.Popen[bytes] | None = None
    with open(err_path, "wb") as err:
        demo = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, cwd=workdir,
                                start_new_session=True)
    try:
        _wait_up(demo, err_path)
        pid = demo.pid
        url: str | None = None
        if kind == "demo --foxglove":
            url = f"ws://127.0.0.1:{port}"
        elif kind == "monitor --foxglove":
            monitor = subprocess.Popen(
                [sys.executable, "-m", "fleet.cli", "monitor", "--config",
                 str(run_dir / "fleet.toml"), "--endpoints", str(run_dir / "endpoints.json"),
                 "--foxglove", f"127.0.0.1:{port}", "--duration", f"{duration:g}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=workdir,
                start_new_session=True)
            pid = monitor.pid
            url = f"ws://127.0.0.1:{port}"
        if url is not None:
            _wait_listening(port)
        time.sleep(settle_s)
        c.log(f"  {kind}:")
        windows = run_windows(url, pid, kinds, window_s)
        if monitor is not None:
            monitor.send_signal(signal.SIGTERM)
            monitor.wait(20.0)
        out, _ = demo.communicate(timeout=duration + 120.0)
        summary = json.loads(out)
    finally:
        for p in (monitor, demo):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(30.0)
                if p.poll() is None:
                    p.kill()
    ticks = tick_times(run_dir)
    for w in windows:
        w.jitter = jitter_in(ticks, w.t0, w.t1)
    return {
        "run": kind,
        "converged": summary["converged"],
        "formation_error_m": summary["formation_error_m"],
        "windows": [w.__dict__ for w in windows],
        "workdir": str(workdir),
    }


def _print(rows: list[dict[str, Any]]) -> None:
    head = (f"{'run':<20} {'window':<9} {'cores':>6} | {'jitter p50/p99/max ms':>22}"
            f" {'>1ms':>6} | {'msgs/s':>7} {'poses/s':>7} | {'load':>5}")
    print(head)
    print("-" * len(head))
    for r in rows:
        for w in r["windows"]:
            j = w["jitter"]
            js = (f"{c.fmt(j.get('p50_ms'), 2)}/{c.fmt(j.get('p99_ms'), 2)}/"
                  f"{c.fmt(j.get('max_ms'), 1)}")
            rd = w["readers"]
            msgs = statistics.mean(x["msgs_per_s"] for x in rd) if rd else None
            poses = [x["poses_per_robot_s"] for x in rd if x["poses_per_robot_s"] is not None]
            print(f"{r['run']:<20} {w['label']:<9} {w['cores']:>6.3f} | {js:>22}"
                  f" {100 * j.get('late_share', 0):>5.1f}% | {c.fmt(msgs, 1):>7}"
                  f" {c.fmt(statistics.mean(poses) if poses else None, 2):>7} |"
                  f" {w['load']:>5.2f}")
            if w["stall"] is not None:
                s = w["stall"]
                print(f"{'':<31}never-reader on resume: {s['queued']} messages waiting, "
                      f"{s['published_in_stall']} published in its stall, oldest "
                      f"{c.fmt(s['oldest_s'], 2)} s")
        print(f"{'':<31}converged {r['converged']}, formation error "
              f"{r['formation_error_m'] * 100:.1f} cm")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=10.0, help="seconds per window")
    ap.add_argument("--rounds", type=int, default=2, help="idle/1 client/abuse rounds")
    ap.add_argument("--settle", type=float, default=3.0, help="s after the agents are up")
    ap.add_argument("--runs", default="demo, no view;demo --foxglove;monitor --foxglove",
                    help="which runs, ';'-separated")
    ap.add_argument("--quick", action="store_true", help="4 s windows, one round")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    c.sigterm_as_interrupt()
    window, rounds = (4.0, 1) if args.quick else (args.window, args.rounds)
    rows = [run(kind, window, rounds, args.settle) for kind in args.runs.split(";")]
    _print(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "argv": sys.argv,
                                               "pid": os.getpid()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
