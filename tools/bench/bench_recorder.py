"""Benchmark: how many messages/s `fleet record` keeps without a drop, and MCAP size.

    python tools/bench/bench_recorder.py [--robots 16] [--rate 100] [--factors 1,5,10,15,20]
        [--duration 8] [--generators 2] [--json OUT]
    python tools/bench/bench_recorder.py --quick

For each load factor F, ``--generators`` load processes (tools/bench/_recbench_load.py)
publish the States of ``--robots`` robots at ``F x --rate`` Hz each between them (the
robots split among them), and one real ``fleet record`` process (the command, with its
own Zenoh session connected to every generator, scouting off) records them. The
target of issue 6: 10x the load of 16 robots at 100 Hz (16,000 States/s) with no drop.

Columns: the offered rate, what the generators managed (their p99 lateness says
whether the load was real), messages in the file (its summary's count of the state
channels) against sent, the recorder's own drop count (a full queue), its CPU (of one
core), and the MCAP bytes per robot-hour for the fleet at the base rate (the file of
factor 1 divided by robots and hours; zstd chunks, both the json and msgpack channels).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from fleet.ops.launch import free_port

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "fleet" / "examples" / "paper_physical.toml"
PREFIX = "fleet/paper-physical"


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_one(robots: int, rate: float, duration: float, generators: int,
            out: Path) -> dict[str, Any]:
    ports = [free_port() for _ in range(generators)]
    start_at = time.time() + 4.0  # the recorder's imports and connection first
    shares = [robots // generators + (1 if g < robots % generators else 0)
              for g in range(generators)]
    gens = []
    for g, port in enumerate(ports):
        gens.append(subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("_recbench_load.py")),
             "--listen", f"tcp/127.0.0.1:{port}", "--prefix", PREFIX,
             "--robots", str(shares[g]), "--first", str(1 + sum(shares[:g])),
             "--rate", str(rate), "--duration", str(duration), "--start-at", str(start_at)],
            stdout=subprocess.PIPE, text=True))
    cmd = [sys.executable, "-m", "fleet.cli", "record", "--config", str(CONFIG), "-o",
           str(out), "--overwrite", "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting",
           "--no-gossip-scouting", "--json"]
    for port in ports:
        cmd += ["-e", f"tcp/127.0.0.1:{port}"]
    rec = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        reports = []
        cpu_before = None
        while time.time() < start_at:
            time.sleep(0.05)
        cpu_before = _cpu_s(rec.pid)
        for gen in gens:
            stdout, _ = gen.communicate(timeout=duration + 60)
            reports.append(json.loads(stdout.strip().splitlines()[-1]))
        time.sleep(1.0)
        cpu = _cpu_s(rec.pid) - cpu_before
        rec.send_signal(2)
        stdout, _ = rec.communicate(timeout=60)
        stats = json.loads(stdout.strip().splitlines()[-1])
    finally:
        for p in [*gens, rec]:
            if p.poll() is None:
                p.kill()
                p.wait()
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    in_file = sum(
        summary.statistics.channel_message_counts.get(cid, 0)
        for cid, ch in summary.channels.items()
        if ch.topic.endswith("/state") and not ch.topic.startswith("raw/")
    )
    sent = sum(r["sent"] for r in reports)
    return {
        "robots": robots,
        "rate_hz": rate,
        "offered_per_s": robots * rate,
        "sent": sent,
        "in_file": in_file,
        "lost": sent - in_file,
        "recorder_drops": stats["drops"],
        "generator_late_ms_p99": max(r["late_ms_p99"] for r in reports),
        "recorder_cpu": cpu / duration,
        "bytes": out.stat().st_size,
        "duration_s": duration,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--factors", default="1,5,10,15,20")
    p.add_argument("--duration", type=float, default=8.0)
    p.add_argument("--generators", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="factors 1 and 10, 4 s each")
    p.add_argument("--json", metavar="OUT")
    args = p.parse_args()
    factors = [1.0, 10.0] if args.quick else [float(f) for f in args.factors.split(",")]
    duration = 4.0 if args.quick else args.duration
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for f in factors:
            row = run_one(args.robots, args.rate * f, duration, args.generators,
                          Path(tmp) / f"x{f:g}.mcap")
            row["factor"] = f
            rows.append(row)
            print(f"x{f:<4g} {row['offered_per_s']:8.0f}/s offered  sent {row['sent']:7d}  "
                  f"in file {row['in_file']:7d}  lost {row['lost']:5d}  recorder drops "
                  f"{row['recorder_drops']:5d}  generator late p99 "
                  f"{row['generator_late_ms_p99']:6.2f} ms  recorder CPU "
                  f"{row['recorder_cpu'] * 100:5.1f} %", flush=True)
    base = next((r for r in rows if r["factor"] == 1.0), None)
    if base is not None:
        per_robot_hour = base["bytes"] / base["robots"] / (base["duration_s"] / 3600.0)
        print(f"MCAP size at x1 ({args.robots} robots, {args.rate:g} Hz States only): "
              f"{per_robot_hour / 1e6:.1f} MB per robot-hour")
    ok = [r for r in rows if r["lost"] == 0 and r["recorder_drops"] == 0]
    best = max((r["offered_per_s"] for r in ok), default=0)
    print(f"largest load recorded without a loss: {best:.0f} messages/s "
          f"({best / (args.robots * args.rate):g}x {args.robots} robots at {args.rate:g} Hz; "
          "target 10x)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
