"""Several agents in one process: :func:`run_together` runs their control loops on one
thread, and :class:`RobotTag` says which robot each log line is about.

Why one thread: a host that emulates many robots (``fleet agent --robot r1,r2,r3,r4``,
``fleet demo`` beyond a few robots) pays one interpreter, one Zenoh runtime and one
scheduler's worth of threads for K agents instead of K, and K loops on one thread
never wait for one another's interpreter lock (docs/scaling.md). Why the tag: the K
agents write into one process log, and a line such as "delay margin lost" or an agent
log's write error names no robot; :class:`RobotTag` puts the robot in every line whose
thread it can tell (the loop thread while it steps a robot, and the threads an agent
started while it opened its devices and helpers).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator, Sequence

from fleet.errors import FleetError
from fleet.runtime.agent import Agent
from fleet.runtime.loop import DIAG_PERIOD_S, ControlLoop
from fleet.runtime.realtime import make_process_realtime, make_thread_normal

__all__ = ["NO_ROBOT", "RobotTag", "current_robot", "run_together"]

NO_ROBOT = "-"  # the tag of a line no robot can be told for (Zenoh's own threads, say)

# The robot the calling thread works for right now (the loop thread of run_together),
# and the threads each agent started: thread ident -> robot id.
_current = threading.local()
_thread_robot: dict[int, str] = {}
_thread_lock = threading.Lock()


def current_robot() -> str | None:
    """The robot the calling thread works for: the one run_together steps, opens or
    closes right now, or the owner of a thread an agent started; None if unknown."""
    rid: str | None = getattr(_current, "robot", None)
    if rid is not None:
        return rid
    with _thread_lock:
        return _thread_robot.get(threading.get_ident())


class RobotTag(logging.Filter):
    """A log filter that sets ``record.robot`` (:func:`current_robot`, else
    :data:`NO_ROBOT`), for a format with ``%(robot)s``; it drops nothing."""

    def filter(self, record: logging.LogRecord) -> bool:
        rid: str | None = getattr(_current, "robot", None)
        if rid is None:
            with _thread_lock:
                rid = _thread_robot.get(record.thread or 0)
        record.robot = rid if rid is not None else NO_ROBOT
        return True


@contextlib.contextmanager
def _as_current(robot_id: str | None) -> Iterator[None]:
    before = getattr(_current, "robot", None)
    _current.robot = robot_id
    try:
        yield
    finally:
        _current.robot = before


@contextlib.contextmanager
def _opened(agent: Agent, stop: threading.Event) -> Iterator[ControlLoop]:
    """``agent.running(stop)`` with its opening and closing told to be about its robot,
    and the threads it starts (serial readers, pollers, clock sync) remembered as its."""
    rid = agent.robot_id
    before = {t.ident for t in threading.enumerate()}
    mine: set[int] = set()
    try:
        with _as_current(rid), agent.running(stop) as loop:
            # Threads Python started; not Zenoh's own (seen as dummy threads once they
            # run a callback), which one runtime shares between every session.
            mine = {
                t.ident
                for t in threading.enumerate()
                if t.ident is not None
                and t.ident not in before
                and type(t).__name__ != "_DummyThread"
            }
            with _thread_lock:
                _thread_robot.update(dict.fromkeys(mine, rid))
            with _as_current(None):
                yield loop
    finally:
        with _thread_lock:
            for ident in mine:
                _thread_robot.pop(ident, None)


class _Entered:
    """The agents opened so far, for :func:`_closed_together` to close."""

    def __init__(self) -> None:
        self.managers: list[contextlib.AbstractContextManager[ControlLoop]] = []

    def enter(self, cm: contextlib.AbstractContextManager[ControlLoop]) -> ControlLoop:
        loop = cm.__enter__()
        self.managers.append(cm)
        return loop


@contextlib.contextmanager
def _closed_together(realtime: bool) -> Iterator[_Entered]:
    """Open agents one after the other; close them all at once, each on a thread of its
    own. One after the other, every robot's e-stop waited for the closing of the ones
    after it (a Zenoh session's close took up to 5 s, measured), so the first robot's
    came last, seconds late, and a supervisor that gave up killed the process with some
    e-stops never sent (the boards' watchdogs still stop the wheels). ``realtime``: an
    agent made this thread real-time when it opened; it goes on as it came."""
    entered = _Entered()
    try:
        yield entered
    except BaseException as exc:
        _close_all(entered.managers, exc)
        raise
    else:
        _close_all(entered.managers, None)
    finally:
        if realtime:
            make_thread_normal()


def _close_all(managers: Sequence[contextlib.AbstractContextManager[ControlLoop]],
               exc: BaseException | None) -> None:
    """Exit every manager with ``exc`` (None: a clean end), all at once; the first error
    an exit raises is raised once every one has ended, unless ``exc`` is already on its
    way."""
    errors: list[BaseException] = []
    kind = None if exc is None else type(exc)
    tb = None if exc is None else exc.__traceback__

    def close(cm: contextlib.AbstractContextManager[ControlLoop]) -> None:
        try:
            cm.__exit__(kind, exc, tb)
        except BaseException as err:  # kept, and raised below
            if err is not exc:
                errors.append(err)

    threads = [threading.Thread(target=close, args=(cm,), name="closing", daemon=True)
               for cm in managers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors and exc is None:
        raise errors[0]


def run_together(
    agents: Sequence[Agent],
    stop: threading.Event,
    duration_s: float | None = None,
    *,
    rt_all_threads: int = 0,
) -> None:
    """Run several agents' control loops on the calling thread, each in its own slot of
    the period, until ``stop`` is set (or for ``duration_s``).

    ``rt_all_threads``: once every agent is open, every thread of the process (Zenoh's,
    the serial readers', the loop's) ``SCHED_FIFO`` at this priority
    (:func:`fleet.runtime.realtime.make_process_realtime`; after the start, so that the
    agents' start-up does not starve the emulator of their boards).

    For a host that emulates several robots in one process: its K loops never wait for
    one another's interpreter lock. Each runs in a slot of its own, ``k / K`` of the
    period after the first, so that no step moves another's start. Each agent opens as in
    :meth:`Agent.run <fleet.runtime.agent.Agent.run>`, in order, and they close all at
    once (:func:`_closed_together`); an error in one ends them all, each with its e-stop
    engaged (the end of ``duration_s`` only zeroes the wheels, as for one agent).
    """
    if not agents:
        raise ValueError("run_together needs at least one agent")
    rates = sorted({a.cfg.fleet.rate_hz for a in agents})
    if len(rates) != 1:
        raise FleetError(f"run_together runs agents of one rate_hz, got {rates}")
    ids = [a.robot_id for a in agents]
    if len(set(ids)) != len(ids):
        raise FleetError(f"run_together runs each robot once, got {', '.join(ids)}")
    with _closed_together(any(a.rt_priority for a in agents)) as stack:
        loops = [stack.enter(_opened(a, stop)) for a in agents]
        if rt_all_threads:
            make_process_realtime(rt_all_threads)
        start = time.monotonic()
        slot = loops[0].parts.view.period_s / len(loops)
        for k, loop in enumerate(loops):
            # Each loop in a slot of its own in the period, so that one's step does not
            # move the next one's start; and their diags (about a millisecond each) in
            # different periods.
            loop.begin(start + k * slot, None if duration_s is None else duration_s - k * slot)
            loop.next_diag += DIAG_PERIOD_S * k / len(loops)
        while not stop.is_set():
            loop = min(loops, key=lambda lp: lp.next_t)
            wait = loop.next_t - time.monotonic()
            if wait > 0.0 and stop.wait(wait):
                return
            # set and cleared inline: a context manager's cost at every step is not wanted
            _current.robot = loop.robot_id
            try:
                going = loop.iterate(time.monotonic())
            finally:
                _current.robot = None
            if not going:
                for done in loops:
                    done.finished = True
                return
