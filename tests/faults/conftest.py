"""The fault-injection harness: a running emulated fleet, its faults, and what it left.

Every fault test here runs against real parts: :class:`~fleet.ops.launch.LocalFleet` (the
emulator with its control socket, the netem proxies, one ``fleet agent`` process per
robot logging its ticks, ``fleet record``), real signals, real ptys, real MCAP files
read back. A fleet run takes 27-38 s on a 2-core machine, so each test module runs
*one* fleet through a sequence of faults in a module-scoped fixture and records what
happened (:class:`Step`); its tests then each judge one fault on that record. The
fixture never asserts: a fault that goes wrong must not hide the others.

What is judged comes from four sources, each of which the fault cannot corrupt:

* the agents' tick logs (``agents/<id>.mcap``, every control tick's inputs and
  outputs, :mod:`fleet.recording.agent_log`): when each robot held, why, and what the consensus
  law computed (``u_law``);
* the emulator's ground truth (``truth.jsonl``): where the robots really were, so
  "holds still" and "re-converged" are not the agents' own opinion;
* the agents' text logs (``logs/agent-<id>.log``, timestamped lines) and their diag
  messages, heard by an observer connected to every agent directly;
* the recording (``run.mcap``, ``run_1.mcap``... from ``fleet record``, which also
  hears every agent directly, not through netem).

Times: everything is put on this host's wall clock (seconds since the epoch). The
agents stamp with their "fleet clock" (the wall clock read at start, plus an injected
``--clock-offset-ms``), so a tick log is shifted back by its agent's offset.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleet.analysis.formation import (
    FORMATION_TOL_M,
    VELOCITY_TOL_MPS,
    Trajectories,
    formation_error,
    velocity_spread,
)
from fleet.config import FleetConfig, ZenohSection, load_config
from fleet.net.bus import Bus, zenoh_config
from fleet.ops.launch import LocalFleet
from fleet.ops.monitor import FleetMonitor
from fleet.recording.mcap_read import McapScan
from sim_hw.emulator_control import control as emulator_request
from sim_hw.emulator_control import read_control_file as read_emulator_file
from sim_hw.netem_control import control as netem_request
from sim_hw.netem_control import read_control_file as read_netem_file

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"

# A robot is still once its true speed is under this (m/s); the emulated wheels come to
# rest within ~0.2 s of a zero setpoint (first-order response), 0.3 s after the
# board's watchdog (250 ms) when the agent cannot reach the board.
STILL_MPS = 0.01
BRAKE_S = 0.4
WATCHDOG_BRAKE_S = 0.7
# Re-converged: the formation error and the velocity spread, each averaged over this
# window of ground truth, under the demo's tolerances (fleet.analysis.formation).
CONVERGED_WINDOW_S = 1.0
_LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (\w+) (.*)$")


def wall() -> float:
    return time.time()


def wait_for(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll ``cond`` until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


# ------------------------------------------------------------------ ground truth


class TruthTail:
    """``truth.jsonl`` read as it grows (20 samples a second, a torn last line left for
    the next poll)."""

    def __init__(self, path: Path, ids: Sequence[str]) -> None:
        self.path = path
        self.ids = tuple(ids)
        self._offset = 0
        self._t: list[float] = []
        self._rows: list[list[list[float]]] = []

    def poll(self) -> None:
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n")
        if end < 0:
            return
        self._offset += end + 1
        for line in data[: end + 1].splitlines():
            with contextlib.suppress(ValueError, KeyError):
                obj = json.loads(line)
                self._rows.append([obj["robots"][r] for r in self.ids])
                self._t.append(obj["t_ns"] / 1e9)

    def traj(self) -> Trajectories:
        self.poll()
        data = np.array(self._rows, dtype=float).reshape(len(self._rows), len(self.ids), 5)
        return Trajectories(self.ids, np.array(self._t), data[..., 0:2], data[..., 3:5])


def formation_series(traj: Trajectories, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per truth sample: the formation error (m) and the velocity spread (m/s)."""
    if len(traj) == 0:
        return np.zeros(0), np.zeros(0)
    return formation_error(traj.pos, offsets), velocity_spread(traj.vel)


def converged_at(traj: Trajectories, offsets: np.ndarray, t_from: float) -> float | None:
    """The first time ``t >= t_from`` whose next :data:`CONVERGED_WINDOW_S` of truth
    has mean formation error and mean velocity spread under the tolerances; None if
    there is none yet."""
    err, spread = formation_series(traj, offsets)
    t = traj.t
    if t.size == 0:
        return None
    starts = np.flatnonzero(t >= t_from)
    for k in starts:
        end = np.searchsorted(t, t[k] + CONVERGED_WINDOW_S, side="right")
        if t[end - 1] < t[k] + CONVERGED_WINDOW_S - 0.11:
            return None  # the window is not complete yet
        if err[k:end].mean() < FORMATION_TOL_M and spread[k:end].mean() < VELOCITY_TOL_MPS:
            return float(t[k])
    return None


def still_between(traj: Trajectories, robot: str, t0: float, t1: float) -> dict[str, float]:
    """How much ``robot`` truly moved in ``[t0, t1]``: its largest speed (m/s) and how
    far it got from where it was at ``t0`` (m); both 0 for an empty window."""
    k = traj.ids.index(robot)
    sel = (traj.t >= t0) & (traj.t <= t1)
    if not sel.any():
        return {"max_speed_mps": 0.0, "moved_m": 0.0, "samples": 0}
    pos = traj.pos[sel, k]
    speed = np.linalg.norm(traj.vel[sel, k], axis=1)
    return {
        "max_speed_mps": float(speed.max()),
        "moved_m": float(np.linalg.norm(pos - pos[0], axis=1).max()),
        "samples": int(sel.sum()),
    }


def true_law(cfg: FleetConfig, traj: Trajectories, robot: str, t: np.ndarray) -> np.ndarray:
    """The consensus law (DESIGN.md, zeta = 1) of ``robot`` on the ground truth at times
    ``t``, shape ``(len(t), 2)``: what the robots' true positions and velocities ask of
    it. The links' delays (63-82 ms) are left out: the fleet moves a few cm/s when this
    is used, so they change it by well under the estimates' own noise."""
    ids = traj.ids
    k = np.clip(np.searchsorted(traj.t, t), 0, len(traj) - 1)
    offsets = {r.id: np.array(r.offset) for r in cfg.robots}
    i = ids.index(robot)
    u = np.zeros((len(t), 2))
    for link in cfg.directed_links():
        if link.target != robot:
            continue
        j = ids.index(link.source)
        dx = traj.pos[k, i] - traj.pos[k, j] - (offsets[robot] - offsets[link.source])
        dv = traj.vel[k, i] - traj.vel[k, j]
        u -= link.weight * (cfg.gains.k1 * dx + cfg.gains.k2 * dv)
    return u


# ------------------------------------------------------------------ tick logs


@dataclass
class Ticks:
    """One agent run's tick log on the host's wall clock."""

    robot: str
    path: Path
    t: np.ndarray  # tick time, wall s
    driving: np.ndarray  # bool
    reason: list[str]
    u_law: np.ndarray  # (n, 2), nan while holding
    ages: dict[str, np.ndarray]  # per in-neighbour: age of its State at use (s), nan if none
    truncated: bool

    def holds(self, t0: float = -math.inf, t1: float = math.inf) -> list[Hold]:
        """Maximal runs of held ticks that overlap ``[t0, t1]``."""
        out: list[Hold] = []
        n = self.t.size
        k = 0
        while k < n:
            if self.driving[k]:
                k += 1
                continue
            j = k
            while j + 1 < n and not self.driving[j + 1]:
                j += 1
            start, end = float(self.t[k]), float(self.t[j])
            resumed = float(self.t[j + 1]) if j + 1 < n else None
            if end >= t0 and start <= t1:
                reasons = list(dict.fromkeys(self.reason[k : j + 1]))
                out.append(Hold(start, end, resumed, reasons))
            k = j + 1
        return out

    def first_driving_after(self, t: float) -> float | None:
        sel = np.flatnonzero((self.t >= t) & self.driving)
        return None if sel.size == 0 else float(self.t[sel[0]])

    def max_u_law(self, t0: float, t1: float) -> float:
        sel = (self.t >= t0) & (self.t <= t1) & self.driving
        if not sel.any():
            return 0.0
        return float(np.nanmax(np.linalg.norm(self.u_law[sel], axis=1)))


@dataclass(frozen=True)
class Hold:
    start: float  # first held tick
    end: float  # last held tick
    resumed: float | None  # first driving tick after, None if it never drove again
    reasons: list[str]  # in order of appearance

    def as_dict(self) -> dict[str, Any]:
        return {"start": self.start, "end": self.end, "resumed": self.resumed,
                "reasons": self.reasons}


def read_ticks(path: Path, robot: str, clock_offset_s: float = 0.0) -> Ticks:
    """An agent's tick log (finished or cut short by a kill), shifted by the agent's
    injected clock offset onto the host's wall clock."""
    scan = McapScan(path)
    inputs: dict[int, dict[str, Any]] = {}
    outputs: dict[int, tuple[int, dict[str, Any]]] = {}
    for channel, message in scan.messages():
        obj = json.loads(message.data)
        if channel.topic.endswith("/input"):
            inputs[int(obj["tick"])] = obj
        elif channel.topic.endswith("/output"):
            outputs[int(obj["tick"])] = (message.log_time, obj)
    ticks = sorted(set(inputs) & set(outputs))
    t = np.array([outputs[k][0] / 1e9 - clock_offset_s for k in ticks])
    driving = np.array([bool(outputs[k][1]["driving"]) for k in ticks], dtype=bool)
    reason = [str(outputs[k][1]["reason"]) for k in ticks]
    u_law = np.array(
        [outputs[k][1]["u_law"] or [math.nan, math.nan] for k in ticks], dtype=float
    ).reshape(len(ticks), 2)
    names = sorted({j for k in ticks for j in inputs[k]["neighbours"]})
    ages = {
        j: np.array([
            inputs[k]["t"] - inputs[k]["neighbours"][j][0]
            if j in inputs[k]["neighbours"] else math.nan
            for k in ticks
        ])
        for j in names
    }
    return Ticks(robot, path, t, driving, reason, u_law, ages, scan.truncated)


# ------------------------------------------------------------------ text logs


def log_lines(path: Path) -> list[tuple[float, str, str]]:
    """``(wall s, level, message)`` of every timestamped line of an agent's log."""
    out: list[tuple[float, str, str]] = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        m = _LOG_LINE.match(line)
        if m:
            when = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timestamp()
            out.append((when + int(m.group(2)) / 1e3, m.group(3), m.group(4)))
    return out


def first_line(
    lines: Sequence[tuple[float, str, str]], needle: str, after: float
) -> tuple[float, str] | None:
    """The first line containing ``needle`` logged at or after ``after`` (1 ms slack:
    the log's resolution)."""
    for when, _, text in lines:
        if when >= after - 0.001 and needle in text:
            return when, text
    return None


# ------------------------------------------------------------------ the record


@dataclass
class RecordedState:
    seq: int
    log_s: float  # when the recorder received it (host wall clock)
    file: int  # index in the list of files read


def recorded_states(paths: Sequence[Path], prefix: str) -> tuple[
    dict[str, list[RecordedState]], list[McapScan]
]:
    """Every robot's States in the recording files, in order, and the scans (to see
    which files were cut short)."""
    out: dict[str, list[RecordedState]] = {}
    scans = []
    for index, path in enumerate(paths):
        scan = McapScan(path)
        for channel, message in scan.messages():
            topic = channel.topic
            if topic.startswith(prefix + "/") and topic.endswith("/state"):
                robot = topic[len(prefix) + 1 : -len("/state")]
                out.setdefault(robot, []).append(
                    RecordedState(message.sequence, message.log_time / 1e9, index)
                )
        scans.append(scan)
    return out, scans


def seq_gaps(states: Sequence[RecordedState]) -> list[dict[str, Any]]:
    """Every break in a robot's run of recorded seqs: ``missing`` States skipped
    (``restart`` when the seq went back, a new agent run), with the receive times and
    files on either side."""
    gaps = []
    for a, b in itertools.pairwise(states):
        if b.seq == a.seq + 1:
            continue
        gaps.append({
            "after_seq": a.seq, "next_seq": b.seq,
            "missing": b.seq - a.seq - 1 if b.seq > a.seq else None,
            "restart": b.seq <= a.seq,
            "from_s": a.log_s, "to_s": b.log_s, "files": (a.file, b.file),
        })
    return gaps


# ------------------------------------------------------------------ the run


@dataclass
class Step:
    """One injected fault: when it went in and out (host wall clock) and what the run
    measured about it (filled by the scenario, judged by the tests)."""

    name: str
    injected: float
    cleared: float | None = None
    data: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "injected": self.injected, "cleared": self.cleared,
                **self.data}


class FaultRun:
    """One :class:`LocalFleet` (recorded) with an observer, driven from this thread.

    Fault injections must come from the thread that started the fleet: the children
    die with the thread that forked them (``PR_SET_PDEATHSIG`` is per thread), so an
    agent restarted from a short-lived thread would be sent SIGTERM when it ends.
    """

    def __init__(self, cfg: FleetConfig, run_dir: Path) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        self.fleet = LocalFleet(cfg, run_dir, record=True)
        self.ids = cfg.robot_ids
        self.offsets = np.array([r.offset for r in cfg.robots], dtype=float)
        self.truth = TruthTail(self.fleet.truth_path, self.ids)
        self.steps: list[Step] = []
        self.clock_offset_s: dict[str, float] = dict.fromkeys(self.ids, 0.0)
        # every agent run's tick log, in order: (robot, path, clock offset s)
        self.tick_logs: list[tuple[str, Path, float]] = []
        self.diags: list[tuple[float, str, dict[str, Any]]] = []
        self.alive: list[tuple[float, str, bool]] = []
        self.started_wall = 0.0
        self.up_wall = 0.0
        self.ended_wall = 0.0
        self._lock = threading.Lock()
        self._bus: Bus | None = None
        self.monitor: FleetMonitor | None = None

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        self.started_wall = wall()
        self.fleet.start()
        self.tick_logs = [(r, self.fleet.agent_log(r), 0.0) for r in self.ids]
        # Like the recorder: connected to every agent directly, never through netem, and
        # with the run's fast reconnects (an agent restarted on its port is found again).
        zconf = zenoh_config(
            ZenohSection(), config_file=self.fleet.zenoh_path, listen=["tcp/127.0.0.1:0"],
            connect=[self.fleet.endpoint(r) for r in self.ids], multicast_scouting=False,
            gossip_scouting=False,
        )
        self._bus = Bus(self.cfg.key_prefix, None, zconf).open()
        self._bus.subscribe_diag(self._on_diag)
        self._bus.subscribe_alive(self._on_alive)
        self.emulator_address = read_emulator_file(self.fleet.emulator_control_path)
        self.netem_address = read_netem_file(self.fleet.netem_path)

    def stop(self) -> None:
        if self.monitor is not None:
            self.monitor.stop()
            self.monitor = None
        self.ended_wall = wall()
        if self._bus is not None:
            self._bus.close()
            self._bus = None
        self.fleet.stop()

    def _on_diag(self, robot: str, diag: dict[str, Any]) -> None:
        with self._lock:
            self.diags.append((wall(), robot, diag))

    def _on_alive(self, robot: str, up: bool) -> None:
        with self._lock:
            self.alive.append((wall(), robot, up))

    # -- waiting -----------------------------------------------------------------------

    def latest_diag(self, robot: str, after: float = 0.0) -> dict[str, Any] | None:
        with self._lock:
            for when, rid, diag in reversed(self.diags):
                if rid == robot and when >= after:
                    return dict(diag)
        return None

    def diags_of(self, robot: str, t0: float, t1: float) -> list[tuple[float, dict[str, Any]]]:
        with self._lock:
            return [(w, d) for w, r, d in self.diags if r == robot and t0 <= w <= t1]

    def all_driving(self, after: float) -> bool:
        """Every robot's diag since ``after`` says it drives."""
        for r in self.ids:
            d = self.latest_diag(r, after)
            if d is None or not d.get("safety", {}).get("driving"):
                return False
        return True

    def wait_up(self, timeout_s: float = 60.0) -> bool:
        """Every agent alive (liveliness) and driving (diag)."""
        assert self._bus is not None
        bus = self._bus
        ok = wait_for(lambda: set(self.ids) <= bus.alive_peers(timeout_s=0.5), timeout_s)
        ok = ok and wait_for(lambda: self.all_driving(wall() - 1.5), timeout_s, poll_s=0.2)
        self.up_wall = wall()
        return ok

    def wait_converged(self, t_from: float, timeout_s: float) -> float | None:
        """The time the fleet (re-)converged after ``t_from`` (see :func:`converged_at`),
        or None if it had not within ``timeout_s``."""
        found: list[float] = []

        def check() -> bool:
            got = converged_at(self.truth.traj(), self.offsets, t_from)
            if got is not None:
                found.append(got)
            return got is not None

        wait_for(check, timeout_s, poll_s=0.25)
        return found[0] if found else None

    # -- faults ------------------------------------------------------------------------

    def step(self, name: str) -> Step:
        s = Step(name, wall())
        self.steps.append(s)
        return s

    def netem(self, request: dict[str, Any]) -> dict[str, Any]:
        reply = netem_request(self.netem_address, request)
        if reply.get("ok") is not True:
            raise RuntimeError(f"netem refused {request}: {reply}")
        return reply

    def emulator(self, request: dict[str, Any]) -> dict[str, Any]:
        reply = emulator_request(self.emulator_address, request)
        if reply.get("ok") is not True:
            raise RuntimeError(f"the emulator refused {request}: {reply}")
        return reply

    def kill(self, name: str) -> tuple[float, int | None]:
        """SIGKILL child ``name``; when (wall) and its exit status."""
        when = wall()
        return when, self.fleet.kill(name, signal.SIGKILL)

    def restart_agent(self, robot: str, clock_offset_ms: float | None = None) -> float:
        """Start robot ``robot``'s agent again, as a supervisor would, with its tick log in
        a new file (the same ``--log`` would overwrite the killed run's) and, if given,
        a clock shifted by ``clock_offset_ms`` (a robot whose clock jumped)."""
        index = sum(1 for r, _, _ in self.tick_logs if r == robot)
        path = self.fleet.agent_log_dir / f"{robot}_{index}.mcap"
        extra = ["--log", str(path)]
        if clock_offset_ms is not None:
            extra += ["--clock-offset-ms", str(clock_offset_ms)]
            self.clock_offset_s[robot] = clock_offset_ms / 1e3
        when = wall()
        self.fleet.restart(f"agent-{robot}", extra)
        self.tick_logs.append((robot, path, self.clock_offset_s[robot]))
        return when

    def start_monitor(self) -> FleetMonitor:
        assert self._bus is not None
        self.monitor = FleetMonitor(self.cfg, bus=self._bus).start()
        return self.monitor

    def stop_monitor(self) -> None:
        if self.monitor is not None:
            self.monitor.stop()
            self.monitor = None

    # -- after the run -----------------------------------------------------------------

    def ticks(self, robot: str) -> list[Ticks]:
        """Every run of ``robot``'s agent, in order."""
        return [read_ticks(p, r, off) for r, p, off in self.tick_logs if r == robot and
                p.exists()]

    def all_ticks(self, robot: str) -> Ticks:
        """All of ``robot``'s runs as one log (the runs do not overlap in time)."""
        runs = self.ticks(robot)
        return Ticks(
            robot, runs[0].path,
            np.concatenate([r.t for r in runs]),
            np.concatenate([r.driving for r in runs]),
            [x for r in runs for x in r.reason],
            np.concatenate([r.u_law for r in runs]),
            {j: np.concatenate([r.ages.get(j, np.full(r.t.size, math.nan)) for r in runs])
             for j in sorted({j for r in runs for j in r.ages})},
            any(r.truncated for r in runs),
        )

    def recording_files(self) -> list[Path]:
        base = self.fleet.mcap_path
        files = [base]
        k = 1
        while (p := base.with_name(f"{base.stem}_{k}{base.suffix}")).exists():
            files.append(p)
            k += 1
        return files

    def agent_log(self, robot: str) -> list[tuple[float, str, str]]:
        return log_lines(self.fleet.log_dir / f"agent-{robot}.log")


def _arming_off(cfg: FleetConfig) -> FleetConfig:
    return cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"arming": "off"})})


@contextlib.contextmanager
def fault_run(run_dir: Path, cfg: FleetConfig | None = None) -> Iterator[FaultRun]:
    """A started :class:`FaultRun` of the paper's physical experiment (4 robots, links of
    63-82 ms), stopped at the end however the block ends."""
    base = cfg if cfg is not None else load_config(PHYSICAL)
    # arming off: these runs are about links, devices and processes; under strict arming
    # (the default) every cut and restart would add margin holds to the holds they judge
    run = FaultRun(_arming_off(base), run_dir)
    try:
        run.start()
        yield run
    finally:
        run.stop()


def report(run: FaultRun, title: str, extra: dict[str, Any]) -> None:
    """Print the run's measurements (``pytest -s`` shows them; docs/reliability.md
    quotes them) and keep them beside the run's files."""
    text = json.dumps(
        {"run": title, "wall_s": round(run.ended_wall - run.started_wall, 1),
         "steps": [s.as_dict() for s in run.steps], **extra},
        indent=1, default=_jsonable,
    )
    (run.run_dir / "faults.json").write_text(text + "\n", encoding="utf-8")
    print(f"\n=== {title} ===\n{text}")


def _jsonable(obj: object) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Hold):
        return obj.as_dict()
    return str(obj)


def leftovers(run: FaultRun) -> list[str]:
    """What a stopped run left behind: live processes whose command line names its
    directory (every child's does), device paths, the emulator's control file."""
    needle = str(run.run_dir).encode()
    found: list[str] = []
    deadline = time.monotonic() + 5.0  # let the kernel reap the grandchildren
    while True:
        found = []
        for pid in os.listdir("/proc"):
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            with contextlib.suppress(OSError):
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
                if needle in cmdline:
                    text = cmdline.replace(b"\0", b" ").decode(errors="replace")
                    found.append(f"{pid}: {text}")
        if not found or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    if run.fleet.devices_path.exists():
        for entry in json.loads(run.fleet.devices_path.read_text()).values():
            found += [f"device {p}" for p in entry.values() if os.path.lexists(p)]
    if run.fleet.emulator_control_path.exists():
        found.append(f"{run.fleet.emulator_control_path}")
    return found


@pytest.fixture(scope="module")
def module_dir(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    """A fresh directory per test module (its fleet run goes in ``run``)."""
    return tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
