"""Shared pieces of ``bench_agent_latency.py`` and ``bench_agent_jitter.py``.

Loopback Zenoh wiring (as tests/runtime/test_agent.py: every process listens on its own free
port and connects to every process started before it; multicast and gossip scouting
off), the temporary ``fleet.toml``, the emulator process, a process group that is always
cleaned up (SIGTERM, then SIGKILL after a timeout), CPU accounting from ``/proc`` and an
observer session that keeps each agent's latest diag message.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from fleet.ops.launch import free_port as free_port  # re-exported for the benchmarks

LOCALHOST = "127.0.0.1"
HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
ROOM_W, ROOM_L = 4.0, 5.0  # the default anchors' room (fleet.config.model._DEFAULT_ANCHORS)
MIN_SPACING_M = 0.45  # centre-to-centre on one circle (> 0.4 m, the brief's floor)
RING_RADII_M = (1.6, 1.0, 0.4)  # concentric circles, 0.6 m apart, all inside the fence


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def endpoint(port: int) -> str:
    return f"tcp/{LOCALHOST}:{port}"


AGENT_WORKER = HERE / "_agentbench_agent.py"


def agent_argv(
    cfg_path: Path,
    robot_id: str,
    devices: dict[str, dict[str, str]],
    port: int,
    lifetime_s: float,
    rt_priority: int = 0,
    gc_freeze: bool = True,
) -> list[str]:
    """The command line of one agent worker listening on ``port``; ``lifetime_s`` is its
    ``--duration``, a safety net against orphans; ``rt_priority`` as ``fleet agent``'s;
    ``gc_freeze``: ``Agent(freeze_gc=...)``."""
    return [
        sys.executable,
        str(AGENT_WORKER),
        "--config",
        str(cfg_path),
        "--robot",
        robot_id,
        "--motor",
        devices[robot_id]["motor"],
        "--uwb",
        devices[robot_id]["uwb"],
        "--listen",
        endpoint(port),
        "--duration",
        f"{lifetime_s:g}",
        "--rt-priority",
        str(rt_priority),
        *(() if gc_freeze else ("--no-gc-freeze",)),
    ]


def listening_ports() -> set[int]:
    """Loopback TCP ports in LISTEN state (``/proc/net/tcp``; no connection is made, so a
    Zenoh listener never sees a stray probe)."""
    out: set[int] = set()
    with contextlib.suppress(OSError), open("/proc/net/tcp") as fh:
        next(fh, None)
        for line in fh:
            parts = line.split()
            if len(parts) > 3 and parts[3] == "0A":
                out.add(int(parts[1].rsplit(":", 1)[1], 16))
    return out


def wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if port in listening_ports():
            return
        if proc.poll() is not None:
            raise RuntimeError(f"process {proc.pid} exited ({proc.returncode}) before listening")
        time.sleep(0.02)
    raise RuntimeError(f"nothing listens on port {port} after {timeout_s:g} s")


def percentiles(values: Sequence[float] | np.ndarray) -> dict[str, float | None]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max())}


def fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


# -- fleet.toml ------------------------------------------------------------------------------


def circle_layout(n: int) -> list[tuple[float, float]]:
    """``n`` points around the room's centre on concentric circles (outer first), at least
    ``MIN_SPACING_M`` apart along a circle and 0.6 m between circles. One circle holds 22,
    so 32 robots use two (a single circle with 0.4 m spacing does not fit a 4 m room)."""
    cx, cy = ROOM_W / 2.0, ROOM_L / 2.0
    caps = [max(1, int(2.0 * math.pi * r / MIN_SPACING_M)) for r in RING_RADII_M]
    if n > sum(caps):
        raise ValueError(f"at most {sum(caps)} robots fit the room at this spacing")
    if n <= caps[0]:
        counts = [n]
    else:
        counts, left = [], n
        for cap in caps:
            counts.append(min(cap, left))
            left -= counts[-1]
            if left == 0:
                break
    pts: list[tuple[float, float]] = []
    for ring, k in enumerate(counts):
        r = RING_RADII_M[ring]
        phase = 0.5 * ring  # so the circles' robots do not line up radially
        for i in range(k):
            a = phase + 2.0 * math.pi * i / k
            pts.append((round(cx + r * math.cos(a), 4), round(cy + r * math.sin(a), 4)))
    return pts


def fleet_toml(name: str, n: int, rate_hz: float, emulated: range | None = None) -> str:
    """``n`` robots ``r1``..``rn`` already in formation (offset = start - centre), all on
    ``"sim"`` devices (``emulated``: only the robots of these indices, the others on
    ``/dev/null``, so that ``fleet emulate`` serves only those), linked in a ring
    ``r_i <-> r_{i+1}`` (both ways)."""
    cx, cy = ROOM_W / 2.0, ROOM_L / 2.0
    lines = [f'[fleet]\nname = "{name}"\nrate_hz = {rate_hz:g}\n', "[gains]\nk1 = 1.0\nk2 = 1.4\n"]
    for i, (x, y) in enumerate(circle_layout(n)):
        dev = "sim" if emulated is None or i in emulated else "/dev/null"
        lines.append(
            f'[[robots]]\nid = "r{i + 1}"\noffset = [{x - cx:.4f}, {y - cy:.4f}]\n'
            f'start = [{x:.4f}, {y:.4f}]\nmotor = "{dev}"\nuwb = "{dev}"\n'
        )
    pairs = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if n > 2 else [])
    for a, b in pairs:
        lines.append(f'[[links]]\nfrom = "r{a + 1}"\nto = "r{b + 1}"\nboth_ways = true\n')
    return "".join(lines)


# -- processes -------------------------------------------------------------------------------


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log_fh: IO[bytes]

    def tail(self, n: int = 15) -> str:
        with contextlib.suppress(OSError):
            lines = self.log_path.read_text(errors="replace").splitlines()
            return "\n".join(lines[-n:])
        return ""


@dataclass
class ProcGroup:
    """Every child process of a run; :meth:`stop_all` is idempotent and always safe."""

    workdir: Path
    procs: list[Proc] = field(default_factory=list)

    def spawn(self, name: str, argv: Sequence[str], *, stdout: bool = False) -> Proc:
        log_path = self.workdir / f"{name}.log"
        fh = open(log_path, "wb")  # noqa: SIM115 - closed in stop_all
        popen = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE if stdout else subprocess.DEVNULL,
            stderr=fh,
            cwd=REPO,
            start_new_session=True,  # Ctrl-C reaches only us; we stop the children ourselves
        )
        proc = Proc(name, popen, log_path, fh)
        self.procs.append(proc)
        return proc

    def signal_all(self, sig: int, procs: Sequence[Proc] | None = None) -> None:
        for p in self.procs if procs is None else procs:
            if p.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.popen.send_signal(sig)

    def stop(self, procs: Sequence[Proc], timeout_s: float = 10.0) -> None:
        """SIGTERM, wait up to ``timeout_s`` in all, SIGKILL what is left."""
        self.signal_all(signal.SIGTERM, procs)
        deadline = time.monotonic() + timeout_s
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.popen.wait(max(0.0, deadline - time.monotonic()))
        for p in procs:
            if p.popen.poll() is None:
                log(f"  {p.name} (pid {p.popen.pid}) did not stop in {timeout_s:g} s: SIGKILL")
                with contextlib.suppress(ProcessLookupError):
                    p.popen.kill()
                p.popen.wait(5.0)

    def stop_all(self, timeout_s: float = 10.0) -> None:
        """Stop everything, the emulator last (so no agent sees its devices vanish)."""
        self.stop([p for p in self.procs if not p.name.startswith("emulator")], timeout_s)
        self.stop([p for p in self.procs if p.name.startswith("emulator")], timeout_s)
        for p in self.procs:
            with contextlib.suppress(OSError):
                p.log_fh.close()
            if p.popen.stdout is not None:
                with contextlib.suppress(OSError):
                    p.popen.stdout.close()
        self.procs = []

    def remove_workdir(self) -> None:
        """After a clean run only: on failure the logs stay for the error message."""
        shutil.rmtree(self.workdir, ignore_errors=True)


def read_json_stdout(proc: Proc, timeout_s: float) -> dict[str, Any] | None:
    """The last JSON line the worker printed on stdout (after it exited)."""
    try:
        out, _ = proc.popen.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None
    for line in reversed((out or b"").decode(errors="replace").splitlines()):
        with contextlib.suppress(ValueError):
            obj = json.loads(line)
            if isinstance(obj, dict):
                return obj
    return None


def start_emulator(
    group: ProcGroup, config: Path, lifetime_s: float, timeout_s: float = 30.0,
    name: str = "emulator", extra: Sequence[str] = (),
) -> dict[str, Any]:
    """``fleet emulate --devices-json`` in its own process; the devices map once ready.
    ``lifetime_s`` is its ``--duration``: a safety net should we be killed by SIGKILL.
    ``name`` (starting with "emulator") names its log and its row in the CPU counts."""
    devices = group.workdir / f"{name}-devices.json"
    proc = group.spawn(
        name,
        [
            sys.executable,
            "-m",
            "fleet.cli",
            "emulate",
            "--config",
            str(config),
            "--devices-json",
            str(devices),
            "--duration",
            f"{lifetime_s:g}",
            *extra,
        ],
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if devices.exists():
            data: dict[str, Any] = json.loads(devices.read_text())
            return data
        if proc.popen.poll() is not None:
            raise RuntimeError(f"fleet emulate exited ({proc.popen.returncode}):\n{proc.tail()}")
        time.sleep(0.05)
    raise RuntimeError(f"fleet emulate wrote no devices in {timeout_s:g} s:\n{proc.tail()}")


def log_sizes(log_paths: Sequence[Path]) -> dict[Path, int]:
    """Each log's size now: where a later :func:`world_behind` starts or ends."""
    sizes = {}
    for path in log_paths:
        with contextlib.suppress(OSError):
            sizes[path] = path.stat().st_size
    return sizes


def world_behind(
    log_paths: Sequence[Path],
    since: dict[Path, int] | None = None,
    until: dict[Path, int] | None = None,
) -> dict[str, float]:
    """How often the emulator's world clock fell more than 0.25 s behind the wall clock
    and dropped its backlog (sim_hw.world.RealtimeSchedule logs each), and the seconds
    dropped: where it did, the emulated robots were not real-time. Over the whole run,
    or between two :func:`log_sizes` (the measurement window)."""
    times = 0
    dropped = 0.0
    for log_path in log_paths:
        data = b""
        with contextlib.suppress(OSError):
            data = log_path.read_bytes()
        start = (since or {}).get(log_path, 0)
        end = (until or {}).get(log_path, len(data))
        for line in data[start:end].decode(errors="replace").splitlines():
            m = re.search(r"world clock ([0-9.]+) s behind", line)
            if m:
                times += 1
                dropped += float(m.group(1))
    return {"times": times, "dropped_s": round(dropped, 3)}


# -- the machine's own stalls ---------------------------------------------------------------

WITNESS = Path(__file__).resolve().parent / "_stall_witness.py"
WITNESS_RATE_HZ = 500.0
STALL_MS = (2.0, 10.0)  # a witness period this much longer than its own is a stall
WITNESS_WORK_EVERY = 25  # the timed work 20 times a second at 500 Hz


def start_witness(
    group: ProcGroup, name: str, rate_hz: float, rt_priority: int, lifetime_s: float,
    work_every: int = 0,
) -> tuple[Proc, Path]:
    """A :mod:`_stall_witness` process ticking at ``rate_hz`` (``work_every``: timing its
    fixed work every that many ticks); its stamps go to the file returned, written when
    it is stopped."""
    out = group.workdir / f"{name}.ticks"
    argv = [sys.executable, str(WITNESS), "--rate", f"{rate_hz:g}", "--out", str(out),
            "--rt-priority", str(rt_priority), "--duration", f"{lifetime_s:g}",
            "--work-every", str(work_every)]
    return group.spawn(name, argv), out


def witness_ticks(path: Path) -> np.ndarray:
    """A stopped witness's tick stamps (wall ns)."""
    try:
        return np.fromfile(path, dtype="<i8")
    except OSError:
        return np.zeros(0, dtype="<i8")


def witness_work(path: Path) -> np.ndarray:
    """A stopped witness's timed work, rows of (tick stamp, wall ns of the work); empty
    without ``work_every``."""
    return witness_ticks(Path(f"{path}.work")).reshape(-1, 2)


def _between(t: np.ndarray, since_ns: int | None, until_ns: int | None) -> np.ndarray:
    keep = np.ones(t.shape, dtype=bool)
    if since_ns is not None:
        keep &= t >= since_ns
    if until_ns is not None:
        keep &= t <= until_ns
    return keep


def witness_report(
    ticks: np.ndarray, rate_hz: float, since_ns: int | None = None, until_ns: int | None = None,
    work: np.ndarray | None = None,
) -> dict[str, Any]:
    """What the witness saw between two wall times: its ticks, its stalls (periods at
    least ``STALL_MS`` longer than its own, each count), the longest, the seconds lost,
    and its jitter ``|period - 1/rate|`` p99, as an agent's is taken; with ``work``
    (:func:`witness_work`), the fixed work's wall time p50 and p90 in us."""
    t = ticks[_between(ticks, since_ns, until_ns)]
    period_ms = np.diff(t) / 1e6
    over = period_ms - 1e3 / rate_hz
    out: dict[str, Any] = {"ticks": int(t.size), "rate_hz": rate_hz}
    for limit in STALL_MS:
        out[f"stalls_over_{limit:g}ms"] = int(np.count_nonzero(over >= limit))
    out["longest_ms"] = round(float(over.max()), 2) if over.size else None
    out["lost_s"] = round(float(over[over >= STALL_MS[0]].sum()) / 1e3, 3)
    out["jitter_p99_ms"] = (
        round(float(np.percentile(np.abs(over), 99)), 3) if over.size else None
    )
    if work is not None and work.size:
        w = work[_between(work[:, 0], since_ns, until_ns), 1] / 1e3
        if w.size:
            out["work_us_p50"] = round(float(np.percentile(w, 50)), 1)
            out["work_us_p90"] = round(float(np.percentile(w, 90)), 1)
    return out


def make_workdir(prefix: str) -> Path:
    return Path(tempfile.mkdtemp(prefix=prefix))


# -- CPU -------------------------------------------------------------------------------------

CLK_TCK = os.sysconf("SC_CLK_TCK")


def machine_jiffies() -> tuple[int, int, int]:
    """(busy, total, steal) jiffies over all CPUs from ``/proc/stat``; steal is the time
    the hypervisor ran someone else on our virtual CPUs."""
    with open("/proc/stat") as fh:
        vals = [int(v) for v in fh.readline().split()[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)  # idle + iowait
    total = sum(vals[:8])  # guest time is already inside user
    steal = vals[7] if len(vals) > 7 else 0
    return total - idle, total, steal


def proc_cpu_s(pid: int) -> float:
    """On-CPU time of one process, seconds, summed over its live threads from
    ``/proc/<pid>/task/*/schedstat`` (nanoseconds, exact; ``utime``/``stime`` are sampled
    at the scheduler tick, which over-charges processes that wake at 50 or 100 Hz).
    Falls back to utime + stime; 0 once the process is gone."""
    total_ns = 0
    found = False
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError, ValueError, IndexError):
                with open(f"/proc/{pid}/task/{task}/schedstat") as fh:
                    total_ns += int(fh.read().split()[0])
                found = True
    if found:
        return total_ns / 1e9
    try:
        with open(f"/proc/{pid}/stat") as fh:
            rest = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(rest[11]) + int(rest[12])) / CLK_TCK


@dataclass
class CpuMark:
    t: float
    busy: int
    total: int
    per_proc: dict[str, float]
    steal: int = 0


def cpu_mark(procs: Sequence[Proc]) -> CpuMark:
    busy, total, steal = machine_jiffies()
    return CpuMark(
        time.monotonic(), busy, total, {p.name: proc_cpu_s(p.popen.pid) for p in procs}, steal
    )


def cpu_between(a: CpuMark, b: CpuMark) -> dict[str, Any]:
    """Cores in use between two marks: the machine as a whole and per process."""
    wall = b.t - a.t
    ncpu = os.cpu_count() or 1
    machine = (b.busy - a.busy) / max(1, b.total - a.total) * ncpu
    steal = (b.steal - a.steal) / max(1, b.total - a.total) * ncpu
    per = {k: (b.per_proc.get(k, 0.0) - v) / wall for k, v in a.per_proc.items()}
    return {"wall_s": wall, "machine_cores": machine, "steal_cores": steal, "ncpu": ncpu,
            "per_proc_cores": per}


# -- diag observer ---------------------------------------------------------------------------


class DiagObserver:
    """A tool session (``fleet.net.bus.Bus`` without a robot id) on its own port, connected
    to every agent, keeping each robot's latest diag (and every diag, for series)."""

    def __init__(self, prefix: str, connect: Sequence[str]) -> None:
        from fleet.net.bus import Bus, isolated_config

        self._lock = threading.Lock()
        self.latest: dict[str, dict[str, Any]] = {}
        self.history: dict[str, list[dict[str, Any]]] = {}
        self.prefix = prefix
        self.bus = Bus(prefix, None, isolated_config([endpoint(free_port())], connect)).open()
        self.bus.subscribe_diag(self._on_diag)

    def _on_diag(self, robot_id: str, diag: dict[str, Any]) -> None:
        with self._lock:
            self.latest[robot_id] = diag
            self.history.setdefault(robot_id, []).append(diag)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return dict(self.latest)

    def series(self, robot_id: str) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.history.get(robot_id, []))

    def wait(self, pred: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred(self.snapshot()):
                return True
            time.sleep(0.1)
        return bool(pred(self.snapshot()))

    def close(self) -> None:
        self.bus.close()


def sigterm_as_interrupt() -> None:
    """SIGTERM raises KeyboardInterrupt, so the harness's cleanup runs for it too."""

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)


def load_average() -> tuple[float, float, float]:
    return os.getloadavg()
