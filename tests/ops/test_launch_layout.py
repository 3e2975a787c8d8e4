"""Tests of fleet.ops.launch's process layout: :func:`plan_layout` (pure), how
:class:`LocalFleet` picks and checks one (no process started), and one grouped run.

The run: eight robots on a ring, grouped four to a process (forced, whatever this
computer's cores), emulator, netem proxies and recorder as ``fleet demo`` starts them;
it must converge on the emulator's ground truth, every robot's lines must be in
``logs/agent-<id>.log`` tagged with it, every robot must have its tick log and an exit
code, and nothing may be left running or listening afterwards.
"""

from __future__ import annotations

import math
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

import fleet.ops.launch as launch
from fleet.analysis.formation import read_truth, summarize
from fleet.config import parse_config
from fleet.errors import FleetError
from fleet.ops.launch import (
    AGENT_RT_PRIORITY,
    EMULATOR_RT_PRIORITY,
    AgentLayout,
    LocalFleet,
    group_name,
    plan_layout,
)
from fleet.recording.mcap_read import summary_of
from fleet.runtime.realtime import realtime_refusal

IDS = [f"r{k}" for k in range(1, 17)]
REFUSED = "real-time priorities 10: this user may not use real-time scheduling; ..."


def test_a_small_fleet_keeps_a_process_per_robot_and_normal_scheduling() -> None:
    # 2 robots per core: up to 4 on 2 cores, 8 on 4; and never fewer than 4 (the
    # default demo), even on one core
    for n, cores in ((4, 2), (8, 4), (4, 1), (2, 1)):
        layout = plan_layout(IDS[:n], cores)
        assert layout == AgentLayout(tuple((r,) for r in IDS[:n])), (n, cores)
        assert not layout.grouped and layout.agent_rt == 0 and layout.emulator_rt == 0
        assert layout.describe() == f"{n} agents, a process each"


def test_a_large_fleet_goes_four_to_a_process_with_the_agents_above_the_emulator() -> None:
    layout = plan_layout(IDS, 2)
    assert layout.groups == (
        ("r1", "r2", "r3", "r4"), ("r5", "r6", "r7", "r8"),
        ("r9", "r10", "r11", "r12"), ("r13", "r14", "r15", "r16"),
    )
    assert (layout.agent_rt, layout.emulator_rt) == (AGENT_RT_PRIORITY, EMULATOR_RT_PRIORITY)
    assert layout.agent_rt > layout.emulator_rt > 0
    assert layout.note == ""
    assert layout.describe() == (
        "16 agents in 4 processes of 4 (loops SCHED_FIFO 10, the emulator 5)"
    )


@pytest.mark.parametrize(
    ("n", "sizes"),
    [(5, [3, 2]), (9, [3, 3, 3]), (10, [4, 3, 3]), (12, [4, 4, 4]), (13, [4, 3, 3, 3])],
)
def test_groups_are_as_few_as_hold_the_fleet_and_differ_by_one_at_most(
    n: int, sizes: list[int]
) -> None:
    layout = plan_layout(IDS[:n], 2)
    assert [len(g) for g in layout.groups] == sizes
    assert [r for g in layout.groups for r in g] == IDS[:n]  # config order kept


def test_robots_with_their_own_flags_get_a_process_each_in_config_order() -> None:
    layout = plan_layout(IDS[:10], 2, alone={"r2", "r7"})
    # the other 8 in two groups of 4, each process in the order of its first robot
    assert layout.groups == (
        ("r1", "r3", "r4", "r5"), ("r2",), ("r6", "r8", "r9", "r10"), ("r7",),
    )


def test_without_the_right_to_real_time_the_layout_says_why_in_one_line() -> None:
    layout = plan_layout(IDS, 2, rt_refusal=REFUSED)
    assert layout.grouped
    assert (layout.agent_rt, layout.emulator_rt) == (0, 0)
    assert layout.note == REFUSED and "\n" not in layout.note
    assert "SCHED_FIFO" not in layout.describe()
    # None: real-time not asked for at all (no note)
    assert plan_layout(IDS, 2, rt_refusal=None) == AgentLayout(layout.groups)


def test_bad_layout_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="per_process and cores"):
        plan_layout(IDS, 0)
    with pytest.raises(ValueError, match="per_process and cores"):
        plan_layout(IDS, 2, per_process=0)
    assert not plan_layout(IDS, 2, per_process=1).grouped


def _ring(n: int, name: str = "layout") -> str:
    """``n`` robots on a bidirectional ring, 50 ms links, offsets on a 0.6 m circle
    around the room's centre and starts on a 0.9 m one: the fleet forms up in seconds
    and no two paths cross (the separation guard stays out of it)."""
    text = [f'[fleet]\nname = "{name}"\nrate_hz = 50\nnoise_bound = 1.0\nnoise_floor = 1.0\n',
            "[gains]\nk1 = 1.0\nk2 = 1.4\n",
            "[safety]\nmax_speed = 1.0\nmax_accel = 4.0\n"]
    for k in range(n):
        a = 2.0 * math.pi * k / n
        off = (0.6 * math.cos(a), 0.6 * math.sin(a))
        start = (2.0 + 0.9 * math.cos(a + 0.15), 2.5 + 0.9 * math.sin(a + 0.15))
        text.append(f'[[robots]]\nid = "r{k + 1}"\noffset = [{off[0]:.4f}, {off[1]:.4f}]\n'
                    f"start = [{start[0]:.4f}, {start[1]:.4f}]\n")
    for k in range(n):
        text.append(f'[[links]]\nfrom = "r{k + 1}"\nto = "r{(k + 1) % n + 1}"\n'
                    "delay = 0.05\nboth_ways = true\n")
    return "".join(text)


def test_local_fleet_plans_for_this_computer_and_asks_for_real_time_only_when_grouped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked: list[int] = []

    def refusal(priority: int, what: str = "", who: str = "") -> str:
        asked.append(priority)
        return REFUSED

    monkeypatch.setattr(launch, "realtime_refusal", refusal)
    monkeypatch.setattr(launch, "machine_cores", lambda: 2)
    small = LocalFleet(parse_config(_ring(4)), tmp_path / "a")
    assert not small.agent_layout.grouped and asked == []
    big = LocalFleet(parse_config(_ring(8)), tmp_path / "b",
                     extra_agent_args={"r8": ("--clock-offset-ms", "5")})
    assert asked == [AGENT_RT_PRIORITY]
    assert big.agent_layout.groups == (("r1", "r2", "r3", "r4"), ("r5", "r6", "r7"), ("r8",))
    assert big.agent_layout.note == REFUSED
    assert big.agent_process("r6") == "agent-r5+r6+r7" == group_name(("r5", "r6", "r7"))
    assert big.agent_process("r8") == "agent-r8"
    with pytest.raises(FleetError, match="no robot 'r9'"):
        big.agent_process("r9")
    monkeypatch.setattr(launch, "machine_cores", lambda: 8)
    assert not LocalFleet(parse_config(_ring(8)), tmp_path / "c").agent_layout.grouped


def test_a_layout_must_place_every_robot_once(tmp_path: Path) -> None:
    cfg = parse_config(_ring(4))
    with pytest.raises(FleetError, match="give every robot of the config"):
        LocalFleet(cfg, tmp_path, layout=AgentLayout((("r1", "r2"), ("r3",))))
    with pytest.raises(FleetError, match="give every robot of the config"):
        LocalFleet(cfg, tmp_path, layout=AgentLayout((("r1", "r2", "r3", "r4"), ("r4",))))


def _text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def _leftovers(run_dir: Path) -> list[str]:
    needle = str(run_dir).encode()
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if needle in cmdline:
            found.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
    return found


def _listening(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, int(port))) == 0


@pytest.mark.timeout(150)
def test_eight_robots_four_to_a_process_converge(tmp_path: Path) -> None:
    cfg = parse_config(_ring(8, f"layout{os.getpid()}"), "ring8")
    run_dir = tmp_path / "run"
    layout = plan_layout(cfg.robot_ids, 2, rt_refusal=realtime_refusal(AGENT_RT_PRIORITY))
    assert len(layout.groups) == 2
    fleet = LocalFleet(cfg, run_dir, layout=layout, record=True)
    devices: dict[str, dict[str, str]] = {}
    endpoints: list[str] = []
    codes: dict[str, int | None] = {}
    try:
        fleet.start()
        devices, endpoints = fleet.devices, [fleet.endpoint(r) for r in cfg.robot_ids]
        assert fleet.names()[:2] == ["emulate", "netem"]
        assert set(fleet.names()) >= {"agent-r1+r2+r3+r4", "agent-r5+r6+r7+r8"}
        # every robot started (start_together: they set off at one instant), then
        # 12 s to form up, which takes about 5
        deadline = time.monotonic() + 60.0
        while not all(f"{rid}: moving" in _text(fleet.log_dir / f"agent-{rid}.log")
                      for rid in cfg.robot_ids):
            assert fleet.dead() == [], {n: fleet.tail(n) for n in fleet.dead()}
            assert time.monotonic() < deadline, "the robots did not all set off in 60 s"
            time.sleep(0.5)
        time.sleep(12.0)
        assert fleet.dead() == [], {n: fleet.tail(n) for n in fleet.dead()}
        ended = time.time()
    finally:
        codes = fleet.stop()
    for rid in cfg.robot_ids:
        assert codes[f"agent-{rid}"] == 0, codes
    traj = read_truth(fleet.truth_path, cfg.robot_ids).until(ended)
    offsets = np.array([r.offset for r in cfg.robots])
    summ = summarize(traj, offsets)
    assert summ.converged, summ
    for rid in cfg.robot_ids:
        log = (fleet.log_dir / f"agent-{rid}.log")
        assert log.is_symlink() and log.resolve().name.startswith("agent-r")
        text = log.read_text()
        assert f"[{rid}] {rid}: moving" in text, text[-2000:]
        got = summary_of(fleet.agent_log(rid))
        assert got is not None and got[1].get("agent_log"), rid
    # nothing left: processes, ptys, ports
    deadline = time.monotonic() + 5.0
    while _leftovers(run_dir) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _leftovers(run_dir) == []
    for entry in devices.values():
        for path in entry.values():
            assert not os.path.lexists(path), f"{path} left behind"
    for endpoint in endpoints:
        assert not _listening(endpoint), f"{endpoint} still listening"
