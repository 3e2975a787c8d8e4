"""Worker of the agent benchmarks: one real :class:`fleet.runtime.agent.Agent`, as ``fleet agent``.

    python tools/bench/_agentbench_agent.py --config F --robot ID --motor DEV --uwb DEV \
        --listen tcp/127.0.0.1:P [--connect tcp/127.0.0.1:Q ...] \
        [--raw-listen EP --raw-connect EP ... --raw-rate HZ] [--duration S]

It does what ``fleet agent`` does (``fleet.cli.runtime.cmd_agent``: same Zenoh settings with
multicast and gossip scouting off, SIGINT/SIGTERM set the stop event), with two
additions for the benchmarks:

* SIGUSR1 starts a fresh measurement window: the agent's loop-period ring (what the
  diag's ``loop.period_ms``/``jitter_ms`` are computed from), each neighbour's latency
  ring, ``stats.loops``/``stats.overruns`` and this worker's raw samples are cleared,
  so a benchmark can leave the start-up of the other processes out
  (``Agent.reset_timing``). The reset runs on a helper thread, never inside the signal
  handler (which interrupts the loop, maybe while it holds the agent's lock).
* ``--raw-listen`` adds, in the same process, a second Zenoh session of plain
  zenoh-python: a publisher on ``agentbench/raw/<ID>`` at ``--raw-rate`` sending a
  payload as long as an encoded State, stamped with ``time.time_ns()``, and a
  subscriber on ``agentbench/raw/*`` whose callback takes ``time.time_ns()`` first and
  records receive time minus stamp: raw Zenoh's one-way latency between the same two
  processes.

* ``--tap``: the agent's State callback is wrapped to record, before anything of the
  agent's runs, this host's wall clock minus the State's ``t_ns``, per sender: the
  agent's latency on the one clock both processes share, without the clock-sync
  estimate the agent's own figure goes through (on one host the true offset is 0).

At exit it prints one JSON line on stdout: the agent's stats, the raw samples and the
tap's (ms).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import struct
import sys
import threading
import time
from typing import Any

import zenoh
from _worker_signals import worker_signals

from fleet.config import load_config
from fleet.net.messages import State
from fleet.runtime.agent import Agent

RAW_PREFIX = "agentbench/raw"
RAW_PAYLOAD_BYTES = 76  # len(encode_state(...)) of a typical State


class RawPair:
    """The raw zenoh-python publisher/subscriber pair of one worker."""

    def __init__(self, robot_id: str, conf: zenoh.Config, rate_hz: float) -> None:
        self.robot_id = robot_id
        self.period_s = 1.0 / rate_hz
        self._lock = threading.Lock()
        self.samples: dict[str, list[float]] = {}  # sender -> one-way latency (ms)
        self.sent = 0
        self.session = zenoh.open(conf)
        self.pub = self.session.declare_publisher(f"{RAW_PREFIX}/{robot_id}")
        self.sub = self.session.declare_subscriber(f"{RAW_PREFIX}/*", self._on_sample)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="raw-pub", daemon=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        if sender == self.robot_id:
            return
        (stamp,) = struct.unpack_from("<q", sample.payload.to_bytes())
        with self._lock:
            self.samples.setdefault(sender, []).append((rx - stamp) / 1e6)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        pad = b"\x00" * (RAW_PAYLOAD_BYTES - 8)
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.pub.put(struct.pack("<q", time.time_ns()) + pad)
            self.sent += 1
            next_t += self.period_s
            now = time.monotonic()
            if next_t <= now:
                next_t = now
            self._stop.wait(next_t - now)

    def reset(self) -> None:
        with self._lock:
            self.samples = {}

    def close(self) -> dict[str, Any]:
        self._stop.set()
        self._thread.join(2.0)
        with self._lock:
            samples = {k: [round(v, 5) for v in vs] for k, vs in self.samples.items()}
        for entity in (self.sub, self.pub):
            with contextlib.suppress(Exception):
                entity.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]
        return {"sent": self.sent, "latency_ms": samples}


def _zconf(listen: str, connect: list[str]) -> zenoh.Config:
    from fleet.net.bus import isolated_config

    return isolated_config([listen], connect)


def _reset_agent(agent: Agent) -> None:
    agent.reset_timing()


class StateTap:
    """Wraps ``agent.peers.on_state`` (before the agent subscribes: it subscribes the bound
    attribute when it opens) to record the same-clock latency of every State."""

    def __init__(self, agent: Agent) -> None:
        self._lock = threading.Lock()
        self.samples: dict[str, list[float]] = {}
        inner = agent.peers.on_state

        def tapped(state: State) -> None:
            rx = time.time_ns()
            with self._lock:
                self.samples.setdefault(state.id, []).append((rx - state.t_ns) / 1e6)
            inner(state)

        agent.peers.on_state = tapped  # type: ignore[method-assign]

    def reset(self) -> None:
        with self._lock:
            self.samples = {}

    def report(self) -> dict[str, list[float]]:
        with self._lock:
            return {k: [round(v, 5) for v in vs] for k, vs in self.samples.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", required=True)
    p.add_argument("--robot", required=True)
    p.add_argument("--motor", required=True)
    p.add_argument("--uwb", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--raw-listen")
    p.add_argument("--raw-connect", action="append", default=[])
    p.add_argument("--raw-rate", type=float, default=50.0)
    p.add_argument("--duration", type=float, help="safety net: stop after this many s")
    p.add_argument("--rt-priority", type=int, default=0, help="as fleet agent's")
    p.add_argument("--no-gc-freeze", action="store_true", help="Agent(freeze_gc=False)")
    p.add_argument("--tap", action="store_true", help="record same-clock State latency")
    args = p.parse_args(argv)

    cfg = load_config(args.config)
    agent = Agent(
        cfg,
        args.robot,
        motor_url=args.motor,
        uwb_url=args.uwb,
        zenoh=_zconf(args.listen, args.connect),
        rt_priority=args.rt_priority,
        freeze_gc=not args.no_gc_freeze,
    )
    raw = (
        RawPair(args.robot, _zconf(args.raw_listen, args.raw_connect), args.raw_rate)
        if args.raw_listen
        else None
    )
    tap = StateTap(agent) if args.tap else None
    resets = [0]

    def reset() -> None:
        _reset_agent(agent)
        if raw is not None:
            raw.reset()
        if tap is not None:
            tap.reset()
        resets[0] += 1

    stop = worker_signals(reset)
    if raw is not None:
        raw.start()
    t0 = time.monotonic()
    error = None
    try:
        agent.run(stop, duration_s=args.duration)
    except Exception as exc:  # reported in the JSON line; the harness shows the log
        error = f"{type(exc).__name__}: {exc}"
        print(f"{args.robot}: agent.run failed: {error}", file=sys.stderr, flush=True)
    stop.set()
    st = agent.stats
    out: dict[str, Any] = {
        "robot": args.robot,
        "ran_s": time.monotonic() - t0,
        "resets": resets[0],
        "loops": st.loops,
        "overruns": st.overruns,
        "published": st.published,
        "neighbour_states": agent.neighbour_states(),
        "safety_stops": st.safety_stops,
        "error": error,
    }
    if raw is not None:
        out["raw"] = raw.close()
    if tap is not None:
        out["tap_latency_ms"] = tap.report()
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0 if error is None else 1


if __name__ == "__main__":
    sys.exit(main())
