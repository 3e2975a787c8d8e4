"""Benchmark: what ``fleet emulate`` costs per robot, and whether it keeps time, alone.

    python tools/bench/bench_emulator.py [--robots 8,16,32] [--rate 50] [--duration 15]
        [--serving loop,grid,threads] [--code DIR,.] [--repeat K] [--json OUT]
    python tools/bench/bench_emulator.py --quick        # smoke run, < 60 s

One ``fleet emulate`` process serves N robots (a motor board and a UWB tag each); this
process plays their N agents with one lean thread (epoll over every pty, no Zenoh, no
controller), so that the emulator is the only real load on the machine: per robot it
configures the board for ``--rate`` Hz encoder reports and a 300 ms watchdog, sends a
Setpoint every period (the robots' phases spread over the period, as agents started one
after another are) and polls the tag's position at 10 Hz, as ``fleet agent`` does.

Columns per row (N robots, serving mode):

* ``emu cores``: the emulator's on-CPU time over the window (``/proc/<pid>/task/*/
  schedstat``), in cores; ``us/robot/tick`` the same per robot per control period;
* ``report late p50/p99/max``: how late each encoder report arrived against its board's
  own schedule, ``|gap between two reports - 1/rate|``, over every board (ms);
* ``missing``: encoder reports not received, of the ones due in the window;
* ``uwb p99``: the time from a position request to its answer (ms);
* ``behind``: how often the emulator's world clock fell more than 0.25 s behind real
  time and dropped its backlog (its log), over the whole run.

``--serving`` runs each N with every listed way of serving the devices, side by side:
``loop`` (one thread serves every pty and steps the world, the default of
``fleet emulate``), ``grid`` (that thread serving the ptys only at the world's steps) and
``threads`` (a thread per device and one for the world).

``--code DIR[,DIR...]`` runs each row once per code tree, side by side (interleaved, so
the machine's load falls on both alike): the emulator imports ``sim_hw`` and
``firmware_iface`` from DIR (a copy of those two packages from another version, e.g.
before a change), ``fleet`` from this checkout; ``.`` is this checkout. The rows say
which. On a shared machine judge the ``emu cores`` (CPU time) of rows run side by side,
not the lateness columns (wall clock).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import select
import sys
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import _agentbench_common as c

from firmware_iface.framing import FrameReader
from firmware_iface.motor_messages import (
    Configure,
    MsgType,
    Setpoint,
    encode_message,
)
from firmware_iface.uwb_tlv import encode_pos_get
from sim_hw.emulator import SERVING_MODES

WATCHDOG_MS = 300
UWB_HZ = 10.0


@dataclass
class Board:
    fd: int
    reader: FrameReader = field(default_factory=FrameReader)
    seq: int = 0
    next_ns: int = 0
    last_report_ns: int = 0
    lateness_ns: list[int] = field(default_factory=list)
    reports: int = 0


@dataclass
class Tag:
    fd: int
    next_ns: int
    asked_ns: int = 0
    answers_ns: list[int] = field(default_factory=list)


def _open_raw(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd)
    return fd


def _send(board: Board, message: Any) -> None:
    board.seq = (board.seq + 1) & 0xFFFF
    with contextlib.suppress(BlockingIOError):
        os.write(board.fd, encode_message(message, board.seq, 0))


def drive(
    devices: dict[str, Any],
    rate_hz: float,
    settle_s: float,
    window_s: float,
    on_window: Callable[[], None],
) -> dict[str, Any]:
    """Play the agents for ``settle_s + window_s``; ``on_window`` is called as the window
    starts and as it ends. Returns the lateness, answer times and counts of the window."""
    period_ns = round(1e9 / rate_hz)
    uwb_ns = round(1e9 / UWB_HZ)
    robots = sorted(devices)
    n = len(robots)
    now = time.monotonic_ns()
    boards: dict[int, Board] = {}
    tags: dict[int, Tag] = {}
    ep = select.epoll()
    try:
        for k, rid in enumerate(robots):
            board = Board(_open_raw(devices[rid]["motor"]), next_ns=now + k * period_ns // n)
            boards[board.fd] = board
            _send(board, Configure(WATCHDOG_MS, round(rate_hz)))
            tag = Tag(_open_raw(devices[rid]["uwb"]), next_ns=now + k * uwb_ns // n)
            tags[tag.fd] = tag
            for fd in (board.fd, tag.fd):
                ep.register(fd, select.EPOLLIN)
        start_ns = time.monotonic_ns() + round(settle_s * 1e9)
        end_ns = start_ns + round(window_s * 1e9)
        zero = Setpoint((0.0, 0.0, 0.0))
        measuring = False
        while True:
            now = time.monotonic_ns()
            if now >= end_ns:
                on_window()
                break
            if not measuring and now >= start_ns:
                measuring = True
                on_window()
                for board in boards.values():
                    board.lateness_ns.clear()
                    board.reports = 0
                for tag in tags.values():
                    tag.answers_ns.clear()
            for board in boards.values():
                if now >= board.next_ns:
                    _send(board, zero)
                    board.next_ns += period_ns
            for tag in tags.values():
                if now >= tag.next_ns:
                    with contextlib.suppress(BlockingIOError):
                        os.write(tag.fd, encode_pos_get())
                    tag.asked_ns = now
                    tag.next_ns += uwb_ns
            due = min(
                min(b.next_ns for b in boards.values()), min(t.next_ns for t in tags.values())
            )
            for fd, _ in ep.poll(max(0.0, (due - time.monotonic_ns()) / 1e9)):
                arrived = time.monotonic_ns()
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    continue
                if fd in tags:
                    tag = tags[fd]
                    if tag.asked_ns:
                        tag.answers_ns.append(arrived - tag.asked_ns)
                        tag.asked_ns = 0
                    continue
                board = boards[fd]
                for frame in board.reader.feed(data):
                    if frame.msg_type != MsgType.ENCODER_REPORT:
                        continue
                    if board.last_report_ns:
                        board.lateness_ns.append(abs(arrived - board.last_report_ns - period_ns))
                    board.last_report_ns = arrived
                    board.reports += 1
    finally:
        ep.close()
        for fd in [*boards, *tags]:
            with contextlib.suppress(OSError):
                os.close(fd)
    late_ns = np.concatenate([np.asarray(b.lateness_ns, dtype=np.float64) for b in boards.values()])
    answers_ns = np.concatenate([np.asarray(t.answers_ns, dtype=np.float64) for t in tags.values()])
    expected = int(n * window_s * rate_hz)
    received = sum(b.reports for b in boards.values())
    return {
        "late_ms": c.percentiles(late_ns / 1e6),
        "uwb_answer_ms": c.percentiles(answers_ns / 1e6),
        "reports_expected": expected,
        "reports_missing": max(0, expected - received),
    }


@contextlib.contextmanager
def code_from(code: str) -> Iterator[None]:
    """Children started inside import ``sim_hw`` and ``firmware_iface`` from ``code``
    ("." : this checkout). PYTHONSAFEPATH keeps the child's working directory (the
    repository) off the front of its path, so PYTHONPATH comes first."""
    if code == ".":
        yield
        return
    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "PYTHONSAFEPATH")}
    os.environ["PYTHONSAFEPATH"] = "1"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(Path(code).resolve())] + ([saved["PYTHONPATH"]] if saved["PYTHONPATH"] else [])
    )
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def check_code(code: str) -> None:
    """Refuse a ``--code`` directory without both packages, before any row runs."""
    if code == ".":
        return
    for package in ("sim_hw", "firmware_iface"):
        if not (Path(code) / package / "__init__.py").is_file():
            raise SystemExit(
                f"bench_emulator: --code {code}: no {package}/ package there; give a "
                "directory holding copies of sim_hw/ and firmware_iface/"
            )


def run_row(
    n: int, rate_hz: float, serving: str, settle_s: float, window_s: float, code: str = "."
) -> dict[str, Any]:
    workdir = c.make_workdir(f"emubench-{n}-")
    group = c.ProcGroup(workdir)
    config = workdir / "fleet.toml"
    config.write_text(c.fleet_toml("emubench", n, rate_hz))
    ok = False
    try:
        with code_from(code):
            devices = c.start_emulator(
                group, config, settle_s + window_s + 60.0, extra=("--serving", serving)
            )
        emulator = group.procs[0]
        marks: list[c.CpuMark] = []
        result = drive(
            devices, rate_hz, settle_s, window_s, lambda: marks.append(c.cpu_mark([emulator]))
        )
        cpu = c.cpu_between(marks[0], marks[-1])
        group.stop_all()
        behind = c.world_behind([emulator.log_path])
        ok = True
    finally:
        group.stop_all()
        if ok:
            group.remove_workdir()
    cores = cpu["per_proc_cores"]["emulator"]
    return {
        "robots": n,
        "rate_hz": rate_hz,
        "serving": serving,
        "code": code,
        "emulator_cores": cores,
        "machine_cores": cpu["machine_cores"],
        "us_per_robot_tick": cores / (n * rate_hz) * 1e6,
        **result,
        "behind": behind,
    }


def render(rows: list[dict[str, Any]]) -> None:
    print(f"Python {platform.python_version()}, {os.cpu_count()} CPUs")
    head = (
        f"{'robots':>6} {'Hz':>4} {'serving':>8} {'emu cores':>9} {'us/robot/tick':>13} "
        f"{'machine':>7} {'late p50':>8} {'p99':>6} {'max':>6} {'missing':>11} "
        f"{'uwb p99':>7} {'behind':>12}  code"
    )
    print(head)
    for r in rows:
        late, uwb, b = r["late_ms"], r["uwb_answer_ms"], r["behind"]
        print(
            f"{r['robots']:>6} {r['rate_hz']:>4g} {r['serving']:>8} {r['emulator_cores']:>9.3f} "
            f"{r['us_per_robot_tick']:>13.0f} {r['machine_cores']:>7.2f} "
            f"{c.fmt(late['p50']):>8} {c.fmt(late['p99']):>6} {c.fmt(late['max'], 1):>6} "
            f"{r['reports_missing']:>5}/{r['reports_expected']:<5} {c.fmt(uwb['p99']):>7} "
            f"{b['times']:>3}x {b['dropped_s']:>5.1f} s  {r.get('code', '.')}"
        )
    by_n: dict[int, dict[str, float]] = {}
    for r in rows:
        if r.get("code", ".") == ".":
            by_n.setdefault(r["robots"], {})[r["serving"]] = r["emulator_cores"]
    for n, per in by_n.items():
        if "loop" in per and "threads" in per and per["loop"] > 0:
            print(f"{n} robots: threads / loop CPU = {per['threads'] / per['loop']:.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    ap.add_argument("--robots", default="8,16,32", help="comma list of N")
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz")
    ap.add_argument("--duration", type=float, default=15.0, help="measurement window per row, s")
    ap.add_argument(
        "--settle", type=float, default=3.0, help="s after the start, before the window"
    )
    ap.add_argument(
        "--serving", default="loop,threads",
        help="comma list of serving modes: loop, grid, threads",
    )
    ap.add_argument(
        "--code", default=".",
        help="comma list of code trees to run the emulator from, side by side: each a "
        "directory holding sim_hw/ and firmware_iface/ (e.g. copies from before a "
        "change); '.' is this checkout (the default)",
    )
    ap.add_argument(
        "--repeat", type=int, default=1, help="run the whole set of rows this many times"
    )
    ap.add_argument("--quick", action="store_true", help="8 and 16 robots, 5 s windows")
    ap.add_argument("--json", type=Path, help="write the rows here too")
    args = ap.parse_args(argv)
    c.sigterm_as_interrupt()
    robots = [8, 16] if args.quick else [int(x) for x in args.robots.split(",")]
    window = 5.0 if args.quick else args.duration
    modes = [m.strip() for m in args.serving.split(",") if m.strip()]
    for m in modes:
        if m not in SERVING_MODES:
            ap.error(f"--serving {m!r}: choose from {', '.join(SERVING_MODES)}")
    codes = [x.strip() for x in args.code.split(",") if x.strip()]
    for code in codes:
        check_code(code)
    rows: list[dict[str, Any]] = []
    try:
        for _ in range(max(1, args.repeat)):
            for n in robots:
                for mode in modes:
                    for code in codes:
                        c.log(f"{n} robots, {mode}, code {code}: {args.settle + window:g} s")
                        rows.append(run_row(n, args.rate, mode, args.settle, window, code))
    except KeyboardInterrupt:
        c.log("interrupted: the rows so far")
    render(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0 if rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
