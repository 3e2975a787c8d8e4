"""`fleet record` without a fleet.toml: a recorder joins a running fleet by its
endpoints.json (and, optionally, its key prefix), as a user would join a `fleet demo`.

A real demo (emulator, netem proxies, two `fleet agent` processes on loopback; its own
recorder off), and two `fleet record` processes started from the demo's ``on_ready``
hook, once every agent is up: one with ``--endpoints`` alone, one with ``--endpoints``
and ``--prefix`` and a key expression. Their files are read back with the official
``mcap`` reader.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from rich.console import Console

from fleet.config import parse_config
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet

PAIR = """
[fleet]
name = "norecfile"
[[robots]]
id = "r1"
offset = [-0.3, 0.0]
start = [1.0, 1.0]
[[robots]]
id = "r2"
offset = [0.3, 0.0]
start = [2.5, 2.0]
[[links]]
from = "r1"
to = "r2"
delay = 0.02
both_ways = true
"""
RECORD_S = 3.0


def _assert_cleaned_up(run_dir: Path, *files: Path) -> None:
    """No process left whose command line names the run or the recordings (every child
    of the demo and both recorders have one), and no agent endpoint still listening."""
    needles = [str(p).encode() for p in (run_dir, *files)]
    deadline = time.monotonic() + 5.0  # the kernel may take a moment to reap
    while True:
        left = []
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if int(pid) != os.getpid() and any(n in cmdline for n in needles):
                left.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert left == []
    for endpoint in json.loads((run_dir / "endpoints.json").read_text())["robots"].values():
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        with socket.socket() as sock:
            sock.settimeout(0.5)
            assert sock.connect_ex((host, int(port))) != 0, f"{endpoint} still listening"


def _record(out: Path, endpoints: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "record", "-o", str(out), "--endpoints",
         str(endpoints), "--duration", str(RECORD_S), "--json", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _read(path: Path) -> tuple[Counter[str], dict[str, dict[str, str]], list[Any]]:
    """Messages per topic, the metadata records, and the /alive messages."""
    topics: Counter[str] = Counter()
    alive: list[Any] = []
    with path.open("rb") as f:
        reader = make_reader(f)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages():
            topics[channel.topic] += 1
            if channel.topic == "/alive":
                alive.append(json.loads(message.data))
    return topics, metadata, alive


@pytest.mark.timeout(150)
def test_record_joins_a_running_demo_by_its_endpoints_without_the_fleet_file(
    tmp_path: Path,
) -> None:
    cfg = parse_config(PAIR, "pair.toml")
    prefix = cfg.key_prefix
    plain, prefixed = tmp_path / "plain.mcap", tmp_path / "prefixed.mcap"
    done: dict[str, subprocess.CompletedProcess[str]] = {}

    def on_ready(fleet: LocalFleet) -> None:
        procs = {
            "plain": _record(plain, fleet.endpoints_path),
            "prefixed": _record(prefixed, fleet.endpoints_path, "--prefix", prefix,
                                f"{prefix}/*/state"),
        }
        for name, proc in procs.items():
            try:
                out, err = proc.communicate(timeout=60)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            done[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    run_dir = tmp_path / "run"
    run_demo(cfg, run_dir=run_dir, duration_s=1.0, console=Console(file=StringIO()),
             on_ready=on_ready, record=False)
    _assert_cleaned_up(run_dir, plain, prefixed)

    for name, proc in done.items():
        assert proc.returncode == 0, f"{name}: {proc.stderr}"
        assert "Traceback" not in proc.stderr, proc.stderr

    # --endpoints alone: every key the agents carry, robots known from the file
    report = json.loads(done["plain"].stdout)
    assert report["files"] == [str(plain)] and report["drops"] == 0
    topics, metadata, alive = _read(plain)
    print(f"--endpoints alone: {report['received']} messages; per topic {dict(topics)}")
    for rid in cfg.robot_ids:
        # 50 Hz for 3 s: well over a hundred States each (a loaded machine loses some)
        assert topics[f"{prefix}/{rid}/state"] > 60, topics
        assert topics[f"raw/{prefix}/{rid}/state"] == topics[f"{prefix}/{rid}/state"]
        assert topics[f"{prefix}/{rid}/diag"] >= 1, topics
    assert topics["/poses"] > 10 and topics["/tf"] == topics["/poses"]
    assert {a["id"] for a in alive if a["alive"]} == set(cfg.robot_ids)
    # what needs the fleet file is left out; the robots come from the endpoints file
    assert json.loads(metadata["fleet"]["robots"]) == list(cfg.robot_ids)
    assert "config_toml" not in metadata["fleet"] and "prefix" not in metadata["fleet"]
    assert "gains" not in metadata and "laplacian" not in metadata
    assert "recorder" in metadata and "measured_delays" in metadata

    # --prefix and a key expression: only the States, under that prefix
    topics, metadata, _ = _read(prefixed)
    recorded = {t for t in topics if not t.startswith(("raw/", "/"))}
    assert recorded == {f"{prefix}/{rid}/state" for rid in cfg.robot_ids}, topics
    assert metadata["fleet"]["prefix"] == prefix
    assert json.loads(metadata["fleet"]["robots"]) == list(cfg.robot_ids)
