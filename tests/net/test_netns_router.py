"""A fleet spread over network namespaces, joined by `fleet router`.

The test makes its own namespaces: one per robot and one for the router, each robot's
joined to the router's by a veth pair on a /30 of its own (10.R.i.0/30, R picked from
the test's pid), plus one pair from this (root) namespace to the router's for the
tools. Each agent runs in its robot's namespace as a Zenoh *client* of the router; the
emulator runs here (its ptys are files, seen from every namespace). Nothing but the
router links the agents: they cannot reach each other's namespaces. The fleet must
converge (on the emulator's ground truth) and `fleet ping`, a client of the router
from this namespace, must measure every link.

Needs root and `ip netns` (skipped without them); cleans up its processes, links and
namespaces whatever happens.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.formation import FORMATION_TOL_M, formation_error, read_truth
from fleet.config import load_config

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"
PORT = 7447


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *args] if ns is None else ["ip", "netns", "exec", ns, "ip", *args]
    subprocess.run(cmd, check=True, capture_output=True, timeout=10)


def _can_netns() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = f"ofprobe{os.getpid() % 10000}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError):
        return False
    with contextlib.suppress(subprocess.CalledProcessError):
        _ip("netns", "del", probe)
    return True


pytestmark = pytest.mark.skipif(not _can_netns(), reason="needs root and ip netns")


class _Net:
    """The namespaces and links of one test run."""

    def __init__(self, robots: list[str]) -> None:
        tag = os.getpid() % 10000
        self.octet = 100 + os.getpid() % 100
        self.router = f"ofr{tag}"
        self.ns = {rid: f"ofa{tag}{rid}" for rid in robots}
        self.tool_veth = f"ofv{tag}t"
        self.made: list[str] = []

    def build(self) -> None:
        _ip("netns", "add", self.router)
        self.made.append(self.router)
        _ip("link", "set", "lo", "up", ns=self.router)
        # tools: root namespace <-> router, 10.R.0.1 (here) - 10.R.0.2 (router)
        self._pair(self.tool_veth, None, f"10.{self.octet}.0.1", f"10.{self.octet}.0.2")
        for i, ns in enumerate(self.ns.values(), start=1):
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("link", "set", "lo", "up", ns=ns)
            self._pair(f"ofv{os.getpid() % 10000}{i}", ns, f"10.{self.octet}.{i}.2",
                       f"10.{self.octet}.{i}.1")

    def _pair(self, name: str, ns: str | None, near: str, far: str) -> None:
        """A veth pair: ``name`` in ``ns`` (None: here) at ``near``, its peer in the
        router's namespace at ``far``."""
        peer = name + "p"
        _ip("link", "add", name, "type", "veth", "peer", "name", peer)
        if ns is None:
            self.made.append("link:" + name)
        else:
            _ip("link", "set", name, "netns", ns)
        _ip("link", "set", peer, "netns", self.router)
        _ip("addr", "add", f"{near}/30", "dev", name, ns=ns)
        _ip("link", "set", name, "up", ns=ns)
        _ip("addr", "add", f"{far}/30", "dev", peer, ns=self.router)
        _ip("link", "set", peer, "up", ns=self.router)

    def router_endpoint(self, index: int) -> str:
        """The router's address on robot ``index``'s link (0: the tools' link)."""
        return f"tcp/10.{self.octet}.{index}.{2 if index == 0 else 1}:{PORT}"

    def teardown(self) -> None:
        for item in reversed(self.made):
            with contextlib.suppress(subprocess.CalledProcessError, OSError):
                if item.startswith("link:"):
                    _ip("link", "del", item[5:])
                else:
                    _ip("netns", "del", item)


def _fleet(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleet.cli", *args]


@contextlib.contextmanager
def _processes() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGINT)
        deadline = time.monotonic() + 10
        for p in reversed(procs):
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.mark.timeout(150)
def test_agents_in_separate_namespaces_converge_through_a_router(tmp_path: Path) -> None:
    cfg = load_config(PHYSICAL)
    robots = list(cfg.robot_ids)
    net = _Net(robots)
    devices_json = tmp_path / "devices.json"
    truth = tmp_path / "truth.jsonl"
    logs = {name: open(tmp_path / f"{name}.log", "wb") for name in  # noqa: SIM115
            ["router", "emulate", *robots, "ping"]}
    try:
        net.build()
        with _processes() as procs:
            def spawn(name: str, cmd: list[str], ns: str | None = None) -> None:
                full = cmd if ns is None else ["ip", "netns", "exec", ns, *cmd]
                procs.append(subprocess.Popen(full, stdout=logs[name], stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, start_new_session=True))

            spawn("router", _fleet("router", "--config", str(PHYSICAL), "-l",
                                   f"tcp/0.0.0.0:{PORT}"), net.router)
            spawn("emulate", _fleet("emulate", "--config", str(PHYSICAL), "--devices-json",
                                    str(devices_json), "--truth", str(truth)))
            deadline = time.monotonic() + 30
            while not devices_json.exists():
                assert time.monotonic() < deadline, "the emulator did not start"
                time.sleep(0.1)
            devices = json.loads(devices_json.read_text())
            for i, rid in enumerate(robots, start=1):
                spawn(rid, _fleet("agent", "--config", str(PHYSICAL), "--robot", rid,
                                  "--motor", devices[rid]["motor"], "--uwb", devices[rid]["uwb"],
                                  "-m", "client", "-e", net.router_endpoint(i),
                                  "--no-multicast-scouting"), net.ns[rid])
            # let the fleet start and form up, then survey it through the router
            time.sleep(25)
            for p in procs:
                assert p.poll() is None, f"a process exited: {p.args}"
            ping = subprocess.run(
                _fleet("ping", "--config", str(PHYSICAL), "-m", "client", "-e",
                       net.router_endpoint(0), "--no-multicast-scouting",
                       "--delay-estimate", "clock", "-n", "20", "--json", "--no-suggest"),
                capture_output=True, text=True, timeout=60,
            )
            logs["ping"].write(ping.stderr.encode())
            assert ping.returncode in (0, 3), ping.stderr
            report = json.loads(ping.stdout)
            measured = {(lk["from"], lk["to"]) for lk in report["links"]}
            assert measured == {(d.source, d.target) for d in cfg.directed_links()}
            for lk in report["links"]:
                # through the router on veths: fast links, a millisecond or so; the worst
                # of 20 samples stalled to 24.5 ms beside another fleet's test, still far
                # below any configured delay (63-82 ms, which no netem adds here)
                assert 0 <= lk["one_way_stats_ms"]["median"] < 10, lk
                assert 0 <= lk["one_way_ms"] < 50, lk
            assert report["stable"] is True
    finally:
        for f in logs.values():
            f.close()
        net.teardown()
    remaining = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert net.router not in remaining
    traj = read_truth(truth, robots)
    offsets = np.array([r.offset for r in cfg.robots])
    err = formation_error(traj.pos, offsets)
    print(f"formation error: start {err[0]:.3f} m, end {err[-1]:.4f} m; ping "
          + ", ".join(f"{lk['from']}->{lk['to']} {lk['one_way_ms']:.2f} ms"
                      for lk in report["links"]))
    assert err[0] > 0.3 and err[-1] < FORMATION_TOL_M
