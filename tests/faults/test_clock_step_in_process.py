"""A wall-clock step of +-5 s on a *running* robot: nothing may change.

The agent stamps everything with its fleet clock (the wall clock read once at start,
moved on by the monotonic clock), so a step of the wall clock under a running agent
(NTP slewing in late, an operator's ``date -s``) must not move a single stamp: no
neighbour may see an offset step, hold, or feel it in its consensus law. A step can be
injected into a running agent only from inside its process, so this runs three agents
in threads on an in-process emulator (real ptys, real Zenoh on loopback, direct links)
and steps r1's wall clock (``Agent.fleet_clock.clock_offset_ns``, what
``--clock-offset-ms`` sets) by +5 s and then by -10 s (to -5 s). A restarted agent does
read the wall clock again: tests/faults/test_devices_and_clocks.py covers that.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import read_ticks, wait_for

from fleet.analysis.formation import FORMATION_TOL_M, formation_error
from fleet.config import FleetConfig, parse_config
from fleet.net.bus import isolated_config
from fleet.ops.launch import free_port
from fleet.runtime.agent import Agent
from sim_hw.emulator import EmulatedRobot, FleetEmulator

JUMPED = "r1"
USERS = ("r2", "r3")  # they use r1's States
STEP_NS = 5_000_000_000

# A triangle, every link both ways, no netem: the agents' own timing only.
CONFIG = """
[fleet]
name = "clockstep"
rate_hz = 50
[gains]
k1 = 1.0
k2 = 1.4
[[robots]]
id = "r1"
offset = [0.0, 0.0]
start = [1.2, 1.8]
[[robots]]
id = "r2"
offset = [0.5, 0.0]
start = [2.3, 2.0]
[[robots]]
id = "r3"
offset = [0.25, 0.45]
start = [1.6, 2.9]
[[links]]
from = "r1"
to = "r2"
both_ways = true
[[links]]
from = "r2"
to = "r3"
both_ways = true
[[links]]
from = "r3"
to = "r1"
both_ways = true
"""


@contextmanager
def _agents(
    cfg: FleetConfig, log_dir: Path
) -> Iterator[tuple[dict[str, Agent], FleetEmulator]]:
    """Every robot's agent running in a thread on one emulator; all stopped at the end
    (and their errors raised)."""
    emu = FleetEmulator([EmulatedRobot(r.id, r.start) for r in cfg.robots],
                        [(a.id, a.pos) for a in cfg.uwb.anchors], seed=3)
    emu.start()
    stops: dict[str, threading.Event] = {}
    threads: list[threading.Thread] = []
    errors: dict[str, BaseException] = {}
    try:
        devices = emu.devices()
        ports = [f"tcp/127.0.0.1:{free_port()}" for _ in cfg.robots]
        agents = {
            r.id: Agent(cfg, r.id, motor_url=devices[r.id]["motor"],
                        uwb_url=devices[r.id]["uwb"],
                        zenoh=isolated_config([ports[i]], ports[:i]),
                        log_path=log_dir / f"{r.id}.mcap",
                        freeze_gc=False)  # in the test's process: not frozen
            for i, r in enumerate(cfg.robots)
        }

        def run(rid: str) -> None:
            try:
                agents[rid].run(stops[rid])
            except BaseException as exc:
                errors[rid] = exc

        for rid in agents:
            stops[rid] = threading.Event()
            threads.append(threading.Thread(target=run, args=(rid,), name=f"agent {rid}"))
            threads[-1].start()
        yield agents, emu
    finally:
        for stop in stops.values():
            stop.set()
        for t in threads:
            t.join(10.0)
        emu.stop()
    assert not any(t.is_alive() for t in threads)
    assert errors == {}, errors


def _offsets(agents: dict[str, Agent]) -> dict[str, tuple[int, int, float]]:
    """Each user's estimate of r1's offset (ns), the offset steps it has seen, and the
    one-way delay (ns) of the sample the estimate came from: its error bound."""
    out = {}
    for user in USERS:
        sync = agents[user].peers.clock_sync
        assert sync is not None
        est = sync.estimate(JUMPED)
        assert est is not None, user
        out[user] = (est.offset_ns, sync.steps(JUMPED), est.delay_ns)
    return out


@pytest.mark.timeout(90)
def test_a_wall_clock_step_on_a_running_robot_changes_nothing(tmp_path: Path) -> None:
    cfg = parse_config(CONFIG, "clockstep")
    jumps: list[float] = []
    offsets = np.array([r.offset for r in cfg.robots])
    with _agents(cfg, tmp_path) as (agents, emu):

        def error() -> float:
            pos = np.array([[emu.world.pose(i)[:2] for i in range(len(cfg.robots))]])
            return float(formation_error(pos, offsets)[0])

        assert wait_for(lambda: all(not a.stats.stopped for a in agents.values()), 30.0)
        # formed up (true positions), so that the law is small and a spike would show
        assert wait_for(lambda: error() < FORMATION_TOL_M, 30.0), error()
        time.sleep(2.0)
        stops = {r: a.stats.safety_stops for r, a in agents.items()}
        before = _offsets(agents)
        jumped = agents[JUMPED]
        for delta in (STEP_NS, -2 * STEP_NS):
            jumps.append(time.time())
            wall_before = jumped.fleet_clock.wall_ns() - time.time_ns()
            jumped.fleet_clock.clock_offset_ns += delta
            # the injection is real: this robot's wall clock did step
            wall_after = jumped.fleet_clock.wall_ns() - time.time_ns()
            assert abs(wall_after - wall_before - delta) < 50_000_000
            time.sleep(3.0)  # three ping exchanges per link at least
            now = _offsets(agents)
            for user in USERS:
                assert now[user][1] == before[user][1], (user, now, before)  # no step seen
                # Two estimates of the same (unstepped) offset differ by at most the sum
                # of their error bounds (each sample's offset is within its one-way
                # delay of the truth); a fixed 1 ms failed on CI, where all three agents
                # share one process and the best sample's delay was over 0.6 ms.
                bound = now[user][2] + before[user][2] + 200_000
                assert abs(now[user][0] - before[user][0]) < bound, (user, now, before)
                assert abs(now[user][0] - before[user][0]) < 20_000_000  # far from 5 s
            assert {r: a.stats.safety_stops for r, a in agents.items()} == stops
            assert all(not a.stats.stopped for a in agents.values())
    end = time.time()
    for user in USERS:
        ticks = read_ticks(tmp_path / f"{user}.mcap", user)
        assert not ticks.truncated
        after = (ticks.t >= jumps[0]) & (ticks.t <= end - 0.5)
        assert ticks.driving[after].all()
        ages = ticks.ages[JUMPED][after]
        assert np.isfinite(ages).all()
        # direct links: a State is at most a period and the Zenoh hop old, never 5 s
        assert ages.min() > -0.005 and ages.max() < 0.1, (ages.min(), ages.max())
        u_before = ticks.max_u_law(jumps[0] - 2.0, jumps[0])
        u_after = ticks.max_u_law(jumps[0], end - 0.5)
        print(f"{user}: ages of r1's States {ages.min() * 1e3:.1f}-{ages.max() * 1e3:.1f} ms, "
              f"|u_law| max {u_before:.3f} before, {u_after:.3f} after the steps")
        assert u_after < max(2.0 * u_before, 0.05), (u_before, u_after)
