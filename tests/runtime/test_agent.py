"""fleet.runtime.agent end to end: emulated boards and tags, Zenoh on loopback, agents in threads.

Each agent listens on its own free loopback port and connects to every agent before
it (in peer mode a session does not route for two others, so a full mesh is needed);
multicast and gossip scouting are off, as in tests/net/test_bus.py. The world runs at
speed 1: the boards' clocks and timers are wall-clock while encoder ticks follow world
time, so a faster world would make the encoder velocities wrong.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from fleet.config import FleetConfig, parse_config
from fleet.errors import FleetError
from fleet.net.bus import isolated_config
from fleet.net.messages import WireError, decode_state
from fleet.ops.launch import free_port
from fleet.runtime import gc_pauses
from fleet.runtime.agent import Agent
from fleet.runtime.devices import close_all
from fleet.runtime.loop import ControlLoop, next_deadline, pose_due
from fleet.runtime.together import run_together
from sim_hw.emulator import EmulatedRobot, FleetEmulator

LOCALHOST = "127.0.0.1"


def _zconf(listen: str, connect: list[str]) -> zenoh.Config:
    return isolated_config([listen], connect)


def _config(robots: dict[str, tuple[tuple[float, float], tuple[float, float]]]) -> FleetConfig:
    ids = list(robots)
    text = ['[fleet]\nname = "agenttest"\nrate_hz = 50\n[gains]\nk1 = 1.0\nk2 = 1.4\n']
    for rid, (offset, start) in robots.items():
        text.append(
            f'[[robots]]\nid = "{rid}"\noffset = [{offset[0]}, {offset[1]}]\n'
            f"start = [{start[0]}, {start[1]}]\n"
        )
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            text.append(f'[[links]]\nfrom = "{a}"\nto = "{b}"\nboth_ways = true\n')
    return parse_config("".join(text), "test_agent")


class _Fleet:
    def __init__(
        self, cfg: FleetConfig, emu: FleetEmulator, shared: bool = False, at_tick: bool = False,
        freeze_gc: bool = False, together: bool = False,
    ) -> None:
        self.cfg = cfg
        # together: every agent's loop on one thread (fleet.runtime.together.run_together), one stop
        self.together = together
        self.emu = emu
        devices = emu.devices()
        ports = [f"tcp/{LOCALHOST}:{free_port()}" for _ in cfg.robots]
        self.ports = ports
        # shared: every agent on one session, as several agents in one process run
        self.session = zenoh.open(_zconf(ports[0], [])) if shared else None
        self.agents: dict[str, Agent] = {}
        self.stops: dict[str, threading.Event] = {}
        self.threads: dict[str, threading.Thread] = {}
        self.errors: dict[str, BaseException] = {}
        for i, r in enumerate(cfg.robots):
            self.agents[r.id] = Agent(
                cfg,
                r.id,
                motor_url=devices[r.id]["motor"],
                uwb_url=devices[r.id]["uwb"],
                zenoh=None if self.session else _zconf(ports[i], ports[:i]),
                session=self.session,
                states_at_tick=at_tick,
                freeze_gc=freeze_gc,
            )
            self.stops[r.id] = threading.Event()

    def start(self) -> None:
        if self.together:
            stop = threading.Event()
            self.stops = dict.fromkeys(self.agents, stop)
            t = threading.Thread(target=self._run_together, args=(stop,), name="agents")
            self.threads = dict.fromkeys(self.agents, t)
            t.start()
            return
        for rid, agent in self.agents.items():
            t = threading.Thread(target=self._run, args=(rid, agent), name=f"agent {rid}")
            self.threads[rid] = t
            t.start()

    def _run_together(self, stop: threading.Event) -> None:
        try:
            run_together(list(self.agents.values()), stop)
        except BaseException as exc:
            self.errors["together"] = exc

    def _run(self, rid: str, agent: Agent) -> None:
        try:
            agent.run(self.stops[rid])
        except BaseException as exc:
            self.errors[rid] = exc

    def stop(self, rid: str, timeout_s: float = 10.0) -> None:
        self.stops[rid].set()
        t = self.threads.get(rid)
        if t is not None:
            t.join(timeout_s)
            assert not t.is_alive(), f"agent {rid} did not stop"

    def formation_error(self) -> float:
        """RMS distance of each robot's (true position - offset) from their mean (m)."""
        pts = np.array(
            [
                np.array(self.emu.world.pose(i)[:2]) - np.array(r.offset)
                for i, r in enumerate(self.cfg.robots)
            ]
        )
        return float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))


@contextmanager
def _fleet(
    robots: dict[str, tuple[tuple[float, float], tuple[float, float]]],
    shared: bool = False,
    at_tick: bool = False,
    before_start: Callable[[FleetEmulator], None] | None = None,
    freeze_gc: bool = False,
    together: bool = False,
) -> Iterator[_Fleet]:
    threads_before = set(threading.enumerate())
    cfg = _config(robots)
    emu = FleetEmulator(
        [EmulatedRobot(r.id, r.start) for r in cfg.robots],
        [(a.id, a.pos) for a in cfg.uwb.anchors],
        seed=1,
    )
    emu.start()
    device_dir = emu.device_dir
    assert device_dir is not None
    fleet: _Fleet | None = None
    try:
        fleet = _Fleet(cfg, emu, shared, at_tick, freeze_gc, together)
        if before_start is not None:
            before_start(emu)
        fleet.start()
        yield fleet
    finally:
        if fleet is not None:
            for rid in fleet.agents:
                fleet.stop(rid)
            if fleet.session is not None:
                fleet.session.close()  # type: ignore[no-untyped-call]
        emu.stop()
    assert fleet.errors == {}, fleet.errors
    assert not Path(device_dir).exists()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        left = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        if not left:
            break
        time.sleep(0.05)
    assert left == [], left


def _wait(pred: object, timeout_s: float) -> bool:
    assert callable(pred)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


TRIANGLE = {
    "r1": ((0.0, 0.0), (1.2, 1.8)),
    "r2": ((0.5, 0.0), (2.3, 2.0)),
    "r3": ((0.25, 0.45), (1.6, 2.9)),
}


@pytest.mark.timeout(60)
def test_three_agents_converge_to_formation() -> None:
    try:
        _three_agents_converge()
    finally:
        gc_pauses.unfreeze()  # Agent(freeze_gc=True) froze this test process's objects too


def _three_agents_converge() -> None:
    with _fleet(TRIANGLE, freeze_gc=True) as fleet:
        before = fleet.formation_error()
        assert _wait(lambda: all(not a.stats.stopped for a in fleet.agents.values()), 10.0)
        t0 = time.monotonic()
        errors = []
        while time.monotonic() - t0 < 7.0:
            time.sleep(0.5)
            errors.append(fleet.formation_error())
        after = float(np.mean(errors[-4:]))  # the last 2 s, to average the UWB noise
        stats = {rid: a.stats for rid, a in fleet.agents.items()}
        series = " ".join(f"{e:.3f}" for e in errors[1::2])
        print(f"formation error {before:.3f} m -> {after:.3f} m in 7 s (each s: {series})")
        print(f"stats {stats}")
        for a in fleet.agents.values():
            assert a.stats.published > 100
            # dead-reckoned poses: at most 10 Hz while moving, a 4 Hz heartbeat still
            # (and a few before the start, on every change of ready/go)
            assert a.stats.published / 13 <= a.stats.poses <= a.stats.published / 5 + 10
            assert a.stats.uwb_fixes > 10
            assert a.stats.encoder_reports > 100
            assert a.stats.overruns < a.stats.loops * 0.05
        # freeze_gc: what the process made while starting is frozen; the diag shows the
        # collector's pauses
        gc_diag = fleet.agents["r1"].diag(time.monotonic(), 0, {})["loop"]["gc"]
        assert gc_diag["frozen"] > 10_000, gc_diag
        assert len(gc_diag["count"]) == len(gc_diag["max_ms"]) == 3
        # The starts are 0.37 m RMS off the formation. Single UWB fixes are 7 cm noisy,
        # so a 0.1 m bound leaves room for the estimate's noise; a factor of 3 below the
        # start then still means the law, not the noise, did the work.
        assert before > 0.3
        assert after < before / 3
        assert after < 0.1
    for a in fleet.agents.values():
        assert a.stats.stopped


@pytest.mark.timeout(60)
@pytest.mark.parametrize("at_tick", [False, True])
def test_agents_sharing_one_session_drive_on_each_others_states(at_tick: bool) -> None:
    """Two agents of one process on one Zenoh session (an emulating host's setup,
    docs/scaling.md): their States and poses are delivered inside the process, and
    both drive on them; also with the States taken from a ring at each tick."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots, shared=True, at_tick=at_tick) as fleet:
        assert _wait(lambda: all(not a.stats.stopped for a in fleet.agents.values()), 10.0)
        time.sleep(0.5)
        for a in fleet.agents.values():
            assert a.neighbour_states() > 10
            assert a.stats.poses > 0 and not a.stats.stopped
        assert np.max(np.abs(fleet.emu.world.wheel_setpoints(1))) > 0.1


@pytest.mark.timeout(60)
def test_agents_run_together_on_one_thread_each_in_its_slot() -> None:
    """run_together: three agents' loops on one thread (an emulating host's), each in
    its own third of the period; all drive on each other's States at the full rate, and
    stop with the others."""
    with _fleet(TRIANGLE, shared=True, together=True) as fleet:
        threads = {t.name for t in threading.enumerate()}
        assert "agents" in threads and not any(n.startswith("agent ") for n in threads)
        assert _wait(lambda: all(not a.stats.stopped for a in fleet.agents.values()), 10.0)
        for a in fleet.agents.values():
            a.reset_timing()
        time.sleep(1.5)
        loops = {rid: a.stats.loops for rid, a in fleet.agents.items()}
        for a in fleet.agents.values():
            assert a.neighbour_states() > 10 and not a.stats.stopped
            periods = a.timing.periods()
            assert abs(float(np.median(periods)) - a.view.period_s) < 0.002, periods
        assert max(loops.values()) - min(loops.values()) <= 1, loops
    for a in fleet.agents.values():
        assert a.stats.stopped


def _lag_behind(starts: list[float], leader: list[float], period: float) -> float:
    """Median of how long after the leader's last step start each of ``starts`` came."""
    lead = np.asarray(leader)
    lags = []
    for t in starts:
        k = int(np.searchsorted(lead, t)) - 1
        if k >= 0:
            lags.append((t - lead[k]) % period)
    return float(np.median(lags))


@pytest.mark.timeout(60)
def test_run_together_keeps_each_loops_slot_after_a_stall(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """One 70 ms stall of the shared thread (r1's controller sleeps once, as a stall of
    the machine holds every loop): each loop skips what it missed on its own grid, so
    r2 and r3 still step a third and two thirds of the period after r1, as before. (The
    loops restarted their grids where the stall ended: all three then stepped within a
    millisecond of one another, for good.)"""
    from fleet.control.control_step import ControlCore

    starts: dict[str, list[float]] = {rid: [] for rid in TRIANGLE}
    step = ControlLoop.step

    def recording(self: ControlLoop) -> None:
        starts[self.robot_id].append(time.monotonic())
        step(self)

    stall = threading.Event()
    tick = ControlCore.tick

    def stalling(self: ControlCore, inp: object) -> object:
        if self.robot_id == "r1" and stall.is_set():
            stall.clear()
            time.sleep(0.07)
        return tick(self, inp)  # type: ignore[arg-type]

    monkeypatch.setattr(ControlLoop, "step", recording)
    monkeypatch.setattr(ControlCore, "tick", stalling)
    with _fleet(TRIANGLE, shared=True, together=True) as fleet:
        assert _wait(lambda: all(not a.stats.stopped for a in fleet.agents.values()), 10.0)
        period = fleet.agents["r1"].view.period_s
        time.sleep(0.5)
        t_stall = time.monotonic()
        before = {rid: [t for t in ts if t_stall - 0.4 < t < t_stall] for rid, ts in starts.items()}
        stall.set()
        time.sleep(0.6)
        after = {rid: [t for t in ts if t_stall + 0.2 < t] for rid, ts in starts.items()}
        overruns = {rid: a.stats.overruns for rid, a in fleet.agents.items()}
    assert not stall.is_set() and all(n >= 1 for n in overruns.values()), overruns
    for rid, slot in (("r2", 1), ("r3", 2)):
        lag_before = _lag_behind(before[rid], before["r1"], period)
        lag_after = _lag_behind(after[rid], starts["r1"], period)
        print(f"{rid}: {lag_before * 1e3:.2f} ms after r1 before, {lag_after * 1e3:.2f} after")
        assert abs(lag_before - slot * period / 3) < 0.002
        assert abs(lag_after - slot * period / 3) < 0.002


def test_a_missed_deadline_is_skipped_on_the_loops_own_grid() -> None:
    assert next_deadline(1.000, 1.005, 0.02) == (pytest.approx(1.020), False)
    # 84 ms late: four deadlines missed, the next one is on the grid, still ahead
    nxt, late = next_deadline(1.000, 1.084, 0.02)
    assert late and nxt == pytest.approx(1.100)
    # exactly on a grid point is not ahead of it
    nxt, late = next_deadline(1.000, 1.040, 0.02)
    assert late and nxt == pytest.approx(1.060) and nxt > 1.040
    nxt, late = next_deadline(5.000, 5.0199, 0.02)
    assert not late and nxt == pytest.approx(5.020)


def test_run_together_refuses_agents_of_different_rates() -> None:
    fast = _config(TRIANGLE).model_copy(
        update={"fleet": _config(TRIANGLE).fleet.model_copy(update={"rate_hz": 100.0})}
    )
    agents = [
        Agent(cfg, "r1", motor_url="/dev/null", uwb_url="/dev/null", zenoh=zenoh.Config())
        for cfg in (_config(TRIANGLE), fast)
    ]
    with pytest.raises(FleetError, match="one rate_hz"):
        run_together(agents, threading.Event())
    with pytest.raises(ValueError, match="at least one"):
        run_together([], threading.Event())


@pytest.mark.timeout(60)
def test_a_neighbour_that_stops_stops_the_robot() -> None:
    """r1's agent stops: its liveliness token goes, and r2 holds at once on that (before
    the stale limit would); a neighbour whose States stop while its session lives is
    held on as stale (tests/ops/test_demo.py cuts a link for that)."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots) as fleet:
        r2 = fleet.agents["r2"]
        assert _wait(lambda: not r2.stats.stopped, 10.0)
        time.sleep(0.5)  # let it pick up speed
        assert np.max(np.abs(fleet.emu.world.wheel_setpoints(1))) > 0.5
        t_stop = time.monotonic()
        fleet.stop("r1")
        assert _wait(lambda: r2.stats.stopped, 2.0)
        assert _wait(lambda: np.max(np.abs(fleet.emu.world.wheel_setpoints(1))) == 0.0, 1.0)
        took = time.monotonic() - t_stop
        assert r2.stats.stop_reason == "neighbour_gone:r1"
        assert r2.stats.reasons.get("neighbour_gone") == 1
        assert r2.peers.liveliness_lost == {"r1": 1}
        print(f"r2 stopped {took:.2f} s after r1's agent was told to stop")
        assert took < 1.5  # r1's shutdown, then its token's undeclaration


def _hostile_payloads(prefix: str) -> list[tuple[str, bytes, str]]:
    """(key, payload, the drop counter it must land in) for each kind of bad input.

    Every decodable one claims a position 2 m away, so one accepted would move r1.
    """
    now = time.time_ns()
    far = {"id": "r2", "seq": 10**9, "t_ns": now, "pos": [3.5, 4.5], "vel": [0.4, 0.4]}
    key = f"{prefix}/r2/state"

    def pack(obj: object) -> bytes:
        return bytes(msgpack.packb(obj))

    return [
        (key, b"\xc1\xc1 not msgpack", "msgpack"),
        (key, pack([1, 2, 3]), "not_map"),
        (key, pack({"id": "r2", "seq": 1}), "missing_key"),
        (key, pack({**far, "pos": ["3.5", "4.5"]}), "wrong_type"),
        (key, pack({**far, "seq": "5"}), "wrong_type"),
        (key, pack({**far, "ready": "yes"}), "wrong_type"),
        (key, pack({**far, "pos": [float("nan"), 1.0]}), "non_finite"),
        (key, pack({**far, "vel": [float("inf"), 0.0]}), "non_finite"),
        (key, pack({**far, "seq": -1}), "out_of_range"),
        (key, pack({**far, "id": "R2!"}), "bad_id"),
        # on the pose key: r1 subscribes to r2's States only, but to everyone's poses
        (f"{prefix}/zz/pose", pack({**far, "id": "zz"}), "unknown_robot"),
        (key, pack({**far, "id": "r1"}), "key_mismatch"),
        (key, b"\x00" * 100_000, "too_large"),
        # valid, but from before r2's run began (older stamp, lower seq): old
        (key, pack({**far, "seq": 1, "t_ns": now - 60 * 10**9}), "old"),
    ]


@pytest.mark.timeout(60)
def test_hostile_payloads_are_dropped_counted_and_do_not_move_the_robot() -> None:
    """A stranger's session publishes every kind of bad State on the fleet's keys, 20
    of each, and replays 20 of r2's real States as they go by. r1 counts every one
    under its reason and keeps its place."""
    robots = {"r1": ((0.0, 0.0), (1.5, 2.5)), "r2": ((0.6, 0.0), (2.1, 2.5))}
    with _fleet(robots) as fleet:
        r1 = fleet.agents["r1"]
        assert _wait(lambda: not r1.stats.stopped, 15.0)
        prefix = fleet.cfg.key_prefix
        conf = _zconf(f"tcp/{LOCALHOST}:{free_port()}", fleet.ports)
        session = zenoh.open(conf)
        # The replays go out from a session of their own: queued behind the flood's
        # 100 kB payloads they would reach r1 after r2's next State, and a flood put with
        # Zenoh's default congestion control is dropped when its queue is full (one run
        # in six lost a round's last two payloads), so the flood blocks instead.
        replayer = zenoh.open(_zconf(f"tcp/{LOCALHOST}:{free_port()}", fleet.ports))
        try:
            before_drops = r1.drops()
            before_pos = np.array(fleet.emu.world.pose(0)[:2])
            replayed: list[bytes] = []

            def replay(sample: zenoh.Sample) -> None:
                # Straight back: r1 has just had the original, r2's next is 20 ms away.
                # (This session hears its own puts too: replay only r2's real States.)
                try:
                    state = decode_state(sample.payload.to_bytes(), {"r1", "r2"})
                except WireError:
                    return
                if state.pos != (3.5, 4.5) and len(replayed) < 20:
                    replayed.append(sample.payload.to_bytes())
                    replayer.put(sample.key_expr, replayed[-1])

            sub = replayer.declare_subscriber(f"{prefix}/r2/state", replay)
            payloads = _hostile_payloads(prefix)
            for _ in range(20):
                for key, payload, _reason in payloads:
                    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.02)
            assert _wait(lambda: len(replayed) == 20, 5.0)
            sub.undeclare()
            time.sleep(0.5)
            after_pos = np.array(fleet.emu.world.pose(0)[:2])
            drops = r1.drops()
        finally:
            replayer.close()  # type: ignore[no-untyped-call]
            session.close()  # type: ignore[no-untyped-call]
        want: dict[str, int] = {"duplicate": 20}
        for _key, _payload, reason in payloads:
            want[reason] = want.get(reason, 0) + 20
        got = {k: drops.get(k, 0) - before_drops.get(k, 0) for k in want}
        print(f"drops: {got}; r1 moved {np.linalg.norm(after_pos - before_pos) * 100:.1f} cm")
        # A replay is a duplicate, or old if r2's next State got to r1 first (this
        # process also runs the world and both agents, so a callback can lag 20 ms).
        duplicate, old = got.pop("duplicate"), got.pop("old")
        assert duplicate + old == want.pop("duplicate") + want.pop("old"), (duplicate, old)
        # Which of the two depends on whether the replay beats r2's next State by its
        # 20 ms: 5 to 20 of the 20 in twelve quiet runs here, 0 of 20 in a CI run beside
        # the suite's other workers: the machine's speed, not the fleet's. Both are
        # counted by one path (Peers._check_seq); SeqFilter's own tests tell them apart.
        assert got == want, (got, want)
        assert r1.stats.stop_reason == "", r1.stats  # still driving on r2's real States
        # In formation from the start, r1 only answers UWB noise: a few mm. One accepted
        # payload 2 m away would pull it at the speed limit for a period or more.
        assert np.linalg.norm(after_pos - before_pos) < 0.03


@pytest.mark.timeout(90)
def test_lost_motor_board_or_uwb_tag_holds_the_robot_until_it_returns() -> None:
    """The board unplugged (the pty and its path vanish), then plugged back in; the tag
    silent, then answering again. Each time the robot holds, counts the reason, and
    drives again by itself once the device is back."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots) as fleet:
        r1 = fleet.agents["r1"]
        assert _wait(lambda: not r1.stats.stopped, 15.0)
        board = fleet.emu.boards["r1"]
        board.unplug()
        assert _wait(lambda: r1.stats.stopped, 2.0)
        assert r1.stats.stop_reason.split(":")[0] in ("motor_lost", "motor_stale")
        time.sleep(0.5)
        board.replug()
        assert _wait(lambda: not r1.stats.stopped, 10.0), r1.stats.stop_reason
        assert r1.stats.reconfigures >= 1  # a replugged board is configured again
        tag = fleet.emu.tags["r1"]
        tag.freeze()
        assert _wait(lambda: r1.stats.stop_reason == "uwb_stale", 3.0), r1.stats.stop_reason
        tag.thaw()
        assert _wait(lambda: not r1.stats.stopped, 5.0), r1.stats.stop_reason
        reasons = dict(r1.stats.reasons)
        print(f"r1 holds by reason: {reasons}")
        assert reasons.get("uwb_stale") == 1
        assert reasons.get("motor_lost", 0) + reasons.get("motor_stale", 0) >= 1


def _break_controller(monkeypatch: pytest.MonkeyPatch, robot_id: str) -> None:
    """From now on, ``robot_id``'s controller raises (a bug in the loop)."""
    from fleet.control.control_step import ControlCore

    original = ControlCore.tick

    def broken(self: ControlCore, inp: object) -> object:
        if self.robot_id == robot_id:
            raise RuntimeError("controller bug")
        return original(self, inp)  # type: ignore[arg-type]

    monkeypatch.setattr(ControlCore, "tick", broken)


@pytest.mark.timeout(60)
def test_an_unhandled_error_engages_the_estop(monkeypatch: pytest.MonkeyPatch) -> None:
    """A bug in the loop (here: r1's controller raises) ends the run with the board's
    e-stop engaged, and the error reaches the caller; r2 holds on r1's going."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots) as fleet:
        r1, r2 = fleet.agents["r1"], fleet.agents["r2"]
        assert _wait(lambda: not r1.stats.stopped, 15.0)
        assert not fleet.emu.boards["r1"].estopped
        _break_controller(monkeypatch, "r1")
        assert _wait(lambda: "r1" in fleet.errors, 5.0)
        assert _wait(lambda: fleet.emu.boards["r1"].estopped, 2.0)
        assert r1.stats.estop_engaged
        assert np.max(np.abs(fleet.emu.world.wheel_setpoints(0))) == 0.0
        assert isinstance(fleet.errors["r1"], RuntimeError)
        assert _wait(lambda: r2.stats.stop_reason == "neighbour_gone:r1", 5.0)
        assert "r2" not in fleet.errors
        monkeypatch.undo()
        fleet.errors.clear()
        fleet.stop("r1")


@pytest.mark.timeout(60)
def test_an_error_in_one_agent_run_together_e_stops_them_all(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """run_together: r1's controller raises; the error reaches the caller and every
    robot of the thread, not only r1, has its e-stop engaged."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots, shared=True, together=True) as fleet:
        assert _wait(lambda: all(not a.stats.stopped for a in fleet.agents.values()), 15.0)
        _break_controller(monkeypatch, "r1")
        assert _wait(lambda: "together" in fleet.errors, 5.0)
        assert isinstance(fleet.errors["together"], RuntimeError)
        for rid in robots:
            assert _wait(lambda rid=rid: fleet.emu.boards[rid].estopped, 2.0), rid
            assert fleet.agents[rid].stats.estop_engaged
        monkeypatch.undo()
        fleet.errors.clear()


@pytest.mark.timeout(60)
def test_run_together_stops_every_robot_at_once_however_slow_a_close(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Stopping agents run together engages every robot's e-stop at once: r2 (the last
    opened) takes 3 s to close its bus, and r1's e-stop does not wait for it (one after
    the other it came after r2's whole close)."""
    from fleet.net.bus import Bus

    slow_s = 3.0
    close = Bus.close

    def slow_close(self: Bus) -> None:
        if self.robot_id == "r2":
            time.sleep(slow_s)
        close(self)

    monkeypatch.setattr(Bus, "close", slow_close)
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (2.5, 3.0))}
    with _fleet(robots, shared=True, together=True) as fleet:
        assert _wait(lambda: all(a.bus is not None for a in fleet.agents.values()), 15.0)
        assert _wait(lambda: not any(fleet.emu.boards[r].estopped for r in robots), 5.0)
        fleet.stops["r1"].set()  # one event stops them all
        t0 = time.monotonic()
        engaged: dict[str, float] = {}
        while len(engaged) < len(robots) and time.monotonic() - t0 < 2 * slow_s:
            for rid in robots:
                if rid not in engaged and fleet.emu.boards[rid].estopped:
                    engaged[rid] = time.monotonic() - t0
            time.sleep(0.01)
        print(f"e-stops engaged after the stop (s): {engaged}")
        assert set(engaged) == set(robots), engaged
        assert max(engaged.values()) < 1.0, engaged
        fleet.stop("r1", timeout_s=2 * slow_s + 5.0)
        for rid in robots:
            assert fleet.agents[rid].stats.estop_engaged, rid


AGENT_CONFIG = """
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[links]]
from = "r1"
to = "r2"
"""


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["--robot", "r9"], 2, "r9"),  # unknown robot: a config/usage error
        (["--robot", "r2"], 1, "sim"),  # devices are "sim": run fleet emulate first
        (  # checked before any device is opened
            ["--robot", "r2", "--motor", "/dev/null", "--uwb", "/dev/null", "--rt-priority", "100"],
            1,
            "--rt-priority 100",
        ),
    ],
)
def test_agent_cli_refuses_in_one_line(
    tmp_path: Path, args: list[str], code: int, needle: str
) -> None:
    import subprocess
    import sys

    cfg = tmp_path / "fleet.toml"
    cfg.write_text(AGENT_CONFIG)
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "agent", "--config", str(cfg), *args],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert proc.returncode == code, proc.stderr
    # (the file's robots share the default start: the config warns, then the one error)
    lines = [ln for ln in proc.stderr.strip().splitlines() if ": warning: " not in ln]
    assert len(lines) == 1 and needle in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("last", "now", "est", "due"),
    [
        (None, 0.0, (0.0, 0.0, 0.0, 0.0), True),  # the first one
        ((0.0, 1.0, 2.0, 0.0, 0.0), 0.2, (1.0, 2.0, 0.0, 0.0), False),  # still, within 0.25 s
        ((0.0, 1.0, 2.0, 0.0, 0.0), 0.25, (1.0, 2.0, 0.0, 0.0), True),  # the heartbeat
        # moving as announced: the others' extrapolation is right, nothing to send
        ((0.0, 1.0, 2.0, 0.5, 0.0), 0.2, (1.1, 2.0, 0.5, 0.0), False),
        # turned: 0.1 s at 0.5 m/s the other way is 5 cm off, past the 2 cm
        ((0.0, 1.0, 2.0, 0.5, 0.0), 0.1, (1.0, 2.0, -0.5, 0.0), True),
        ((0.0, 1.0, 2.0, 0.5, 0.0), 0.05, (0.95, 2.0, -0.5, 0.0), False),  # but not so soon
        ((0.0, 1.0, 2.0, 0.0, 0.0), 0.15, (1.0, 2.019, 0.0, 0.0), False),  # 1.9 cm: inside
    ],
)
def test_pose_is_due_when_the_extrapolation_is_off_or_old(
    last: tuple[float, float, float, float, float] | None,
    now: float,
    est: tuple[float, float, float, float],
    due: bool,
) -> None:
    assert pose_due(last, now, est, heartbeat_s=0.25, min_gap_s=0.095) is due


@pytest.mark.timeout(10)
def test_closing_goes_on_through_an_error_and_names_a_slow_step(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The agent's shutdown runs every closer in order even when one raises, and a slow
    shutdown is logged with its slowest step (what a killed agent's log would show)."""
    import fleet.runtime.devices

    monkeypatch.setattr(fleet.runtime.devices, "SLOW_STOP_S", 0.05)
    cfg = _config({"r1": ((0, 0), (1, 1)), "r2": ((1, 0), (2, 1))})
    # nothing is opened before run()
    agent = Agent(cfg, "r1", motor_url="/dev/null", uwb_url="/dev/null", zenoh=zenoh.Config())
    ran: list[str] = []

    def broken() -> None:
        ran.append("log")
        raise OSError("disk gone")

    def slow() -> None:
        time.sleep(0.1)
        ran.append("bus")

    with caplog.at_level("INFO", logger="fleet.runtime.devices"):
        close_all(agent.robot_id, ("log", broken), ("uwb tag", None), ("bus", slow),
                  ("motor board", lambda: ran.append("motor")))
    assert ran == ["log", "bus", "motor"]
    assert any("closing the log failed" in r.getMessage() for r in caplog.records)
    slow_line = [r.getMessage() for r in caplog.records if "closing took" in r.getMessage()]
    assert len(slow_line) == 1 and "(bus 0.1 s" in slow_line[0], slow_line


@pytest.mark.timeout(60)
def test_a_board_that_answers_late_is_waited_for(caplog: pytest.LogCaptureFixture) -> None:
    """A motor board silent for the first second and a half of its agent's start (a
    board still booting; an emulator busy starting 32 robots) is waited for, said at
    once and then once a second, and the robot then drives."""
    robots = {"r1": ((0.0, 0.0), (1.0, 1.5)), "r2": ((0.5, 0.0), (1.5, 1.5))}
    with caplog.at_level("INFO", logger="fleet.runtime.devices"), _fleet(
        robots, before_start=lambda emu: emu.boards["r1"].freeze()
    ) as fleet:
        time.sleep(1.5)
        assert fleet.agents["r1"].stats.loops == 0 and fleet.errors == {}
        fleet.emu.boards["r1"].thaw()
        assert _wait(lambda: fleet.agents["r1"].stats.loops > 50, 15.0)
    messages = [r.getMessage() for r in caplog.records if r.getMessage().startswith("r1:")]
    waiting = [m for m in messages if "waiting up to 5 s" in m]
    assert len(waiting) == 1 and "no reply to CONFIGURE" in waiting[0], messages
    assert any(m.startswith("r1: the motor board answered after") for m in messages), messages
