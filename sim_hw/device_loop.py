"""One thread that serves many emulated devices and steps their world.

A :class:`~sim_hw.pty_device.PtyDevice` serves its pty on a thread of its own by
default. For a whole fleet that is two threads per robot plus the world's 1 kHz clock,
and on a small machine their wake-ups, not the protocols, are what the emulator costs:
every one is a thread switch and a hand-off of the interpreter's lock (measured by
``tools/bench/bench_emulator.py``; ``docs/scaling.md``). :class:`DeviceLoop` runs the same
devices' turns from one thread: one ``epoll`` over every device's pty and a wake pipe,
each device's own timers (:meth:`~sim_hw.pty_device.PtyDevice._next_due_ns`) kept in a
heap (so a turn costs what is due, not the size of the fleet), and, if it is given a
world, that world's real-time steps (:class:`~sim_hw.world.RealtimeSchedule`), taken
before any device turn so that every device reads a world that is up to date.

A device joins with ``device.serve_on(loop)`` before its ``start()``; its control
operations (unplug, freeze, stop...) reach the loop through the shared wake pipe, and
run on the loop's thread, as they would on the device's own. A device whose turn raises
is logged and let go, as a device thread that crashed would end; the others go on. A
world step that raises ends the loop, and :meth:`DeviceLoop.stop` re-raises it (as
:class:`~sim_hw.world.WorldClock` does).

On the grid (``on_grid=True``) the loop wakes only at the world's steps, as a board's
firmware runs a fixed-rate main loop: at each step it takes what the ptys hold, runs the
devices' due timers and answers, so requests wait for the next step (at most one
period, 1 ms at the default rate) and a client's write no longer wakes the emulator at
once. Why: on a small machine the loop's turn for a wheel command (about 0.3 ms,
waking on the command) ran at the very moment the agent that sent it published its
State, on the same two cores, and the State waited for it; on the grid the emulator's
work comes at its own times, uncorrelated with the agents'. It costs about the same CPU
for 16 to 32 robots and more for a few (it wakes 1,000 times a second whatever the
traffic). Measured in ``docs/scaling.md`` and ``tools/bench/README.md``.

The loop is a stand-in for :class:`~sim_hw.world.WorldClock`: ``start``, ``stop``,
``running`` and ``ticks`` (world steps taken) mean the same.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import os
import select
import threading
import time
from typing import Any

from firmware_iface.threads import ThreadRunner
from sim_hw.pty_device import PtyDevice
from sim_hw.world import RealtimeSchedule, World

__all__ = ["DeviceLoop"]

_log = logging.getLogger(__name__)

# With nothing else to do the loop still steps the world, but lets it lag this much
# behind before waking for it alone: a device turn steps it up to date first anyway, so
# only observers off the loop (the truth log, the control port) see the lag.
IDLE_WORLD_LAG_S = 0.004
# At most this many world steps per loop turn, so a loop far behind still serves its
# devices in between (50 ms of world at the default 1 kHz).
MAX_STEPS_PER_TURN = 50

_Device = PtyDevice[Any]


class _Slot:
    """What the loop keeps per device: the fd it registered and when it is next due."""

    __slots__ = ("alive", "device", "due_ns", "fd", "generation", "order")

    _joined = itertools.count()

    def __init__(self, device: _Device) -> None:
        self.device = device
        self.order = next(self._joined)
        self.fd: int | None = None
        self.generation = -1
        self.due_ns: int | None = None
        self.alive = True


class _Timers:
    """The slots' next due times in a heap, so that a turn costs what is due, not the fleet.

    A slot's entry is pushed each time its due time is set; entries whose time is no
    longer the slot's (or whose slot was let go) are dropped when they reach the top.
    With 64 devices a turn would otherwise look at every slot twice (for the timeout and
    for what is due), thousands of times a second.
    """

    __slots__ = ("_count", "_heap")

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, _Slot]] = []
        self._count = itertools.count()

    def set(self, slot: _Slot, due_ns: int | None) -> None:
        if due_ns is not None and due_ns != slot.due_ns:
            heapq.heappush(self._heap, (due_ns, next(self._count), slot))
        slot.due_ns = due_ns

    def _drop_stale(self) -> None:
        heap = self._heap
        while heap:
            due, _, slot = heap[0]
            if slot.alive and slot.due_ns == due:
                return
            heapq.heappop(heap)

    def next_ns(self) -> int | None:
        """The earliest due time of a live slot, None if no slot has one."""
        self._drop_stale()
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now_ns: int) -> list[_Slot]:
        """The live slots due at ``now_ns`` (each once), taken off the heap."""
        heap = self._heap
        due: list[_Slot] = []
        while heap and heap[0][0] <= now_ns:
            at, _, slot = heapq.heappop(heap)
            if slot.alive and slot.due_ns == at:
                # Taken: the turn sets the next time, even if it is this one again.
                slot.due_ns = None
                due.append(slot)
        return due


def _order(slot: _Slot) -> int:
    return slot.order


class DeviceLoop(ThreadRunner):
    """Serve devices (and step ``world`` at ``rate_hz`` x ``speed``) from one thread.

    ``start()`` serves the devices added so far (and any added later); ``stop()`` joins
    the thread and re-raises the world's error, if any. Devices still on the loop are not
    stopped: each one's own ``stop()`` closes it (and, the loop gone, lets go of it from
    the caller's thread). ``on_grid``: serve the devices only at the world's steps (the
    module docstring); it needs a world."""

    _what = "device loop"

    def __init__(
        self,
        world: World | None = None,
        rate_hz: float = 1000.0,
        speed: float = 1.0,
        *,
        name: str = "sim_hw-devices",
        on_grid: bool = False,
    ) -> None:
        if on_grid and world is None:
            raise ValueError(
                "DeviceLoop(on_grid=True) serves at the world's steps: give it a world"
            )
        super().__init__(name)
        self.world = world
        self.on_grid = on_grid
        self.rate_hz, self.speed = rate_hz, speed
        # Built now so that a bad rate fails here; built again, from now, in start().
        self._schedule = RealtimeSchedule(rate_hz, speed) if world is not None else None
        self._lock = threading.Lock()
        self._slots: dict[_Device, _Slot] = {}
        self._joining: list[_Device] = []
        self._wake_r, self._wake_w = -1, -1
        self._timers = _Timers()
        self.ticks = 0

    # ------------------------------------------------------------- lifecycle

    def _starting(self) -> None:
        self._ensure_pipe()
        if self._schedule is not None:
            self._schedule = RealtimeSchedule(self.rate_hz, self.speed)

    def _wake(self) -> None:
        self.wake()

    def _stopped(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._wake_r = self._wake_w = -1

    # ------------------------------------------------------------- devices

    def add(self, device: _Device) -> None:
        """Serve ``device`` (called by its ``start()``, once its pty exists)."""
        self._ensure_pipe()
        with self._lock:
            self._slots[device] = _Slot(device)
            self._joining.append(device)
        self.wake()

    def serves(self, device: _Device) -> bool:
        """Whether ``device`` is on this loop (added, and not let go)."""
        with self._lock:
            return device in self._slots

    def discard(self, device: _Device) -> None:
        """Let go of ``device`` without the loop's thread: only once that thread is gone."""
        if self.running:
            raise RuntimeError("discard() is for a loop that is not running; stop the device")
        with self._lock:
            self._slots.pop(device, None)

    def wake(self) -> None:
        """Make the loop look at its devices' queued operations now."""
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError):  # a full pipe wakes it just as well
                os.write(self._wake_w, b"x")

    # ------------------------------------------------------------- serving

    def _ensure_pipe(self) -> None:
        with self._lock:
            if self._wake_r < 0:
                self._wake_r, self._wake_w = os.pipe()
                os.set_blocking(self._wake_w, False)

    def _run(self) -> None:
        ep = select.epoll()
        # On the grid the loop sleeps on the wake pipe alone and looks at the devices'
        # epoll (without waiting) once a step; otherwise one epoll holds both.
        waiter = select.epoll() if self.on_grid else ep
        try:
            waiter.register(self._wake_r, select.EPOLLIN)
            self._serve(ep, waiter)
        finally:
            ep.close()
            waiter.close()

    def _serve(self, ep: select.epoll, waiter: select.epoll) -> None:
        by_fd: dict[int, _Slot] = {}
        active: list[_Slot] = []
        timers = self._timers = _Timers()
        wake_r = self._wake_r
        while not self._stop.is_set():
            timeout = self._timeout(timers)
            events = waiter.poll(timeout)
            if waiter is not ep:
                events += ep.poll(0)
            if self._schedule is not None:
                self._step_world()
            # Slots with input, or touched by an operation: both read what is there.
            readable: set[_Slot] = set()
            for fd, _ in events:
                if fd == wake_r:
                    os.read(wake_r, 4096)
                    readable |= self._run_ops(ep, by_fd, active)
                    active = [s for s in active if s.alive]
                else:
                    slot = by_fd.get(fd)
                    if slot is not None:
                        readable.add(slot)
            turns = set(readable)
            turns.update(timers.pop_due(time.monotonic_ns()))
            # In the order the devices joined, as a scan of every slot would take them.
            for slot in sorted(turns, key=_order) if len(turns) > 1 else turns:
                if slot.alive and not self._turn(
                    slot, slot in readable and slot.fd is not None, ep, by_fd
                ):
                    active.remove(slot)

    def _timeout(self, timers: _Timers) -> float:
        if self.on_grid:
            assert self._schedule is not None
            return max(0.0, self._schedule.next_at - time.monotonic())
        due = timers.next_ns()
        wait_ns: float | None = None if due is None else due - time.monotonic_ns()
        if self._schedule is not None:
            world_ns = (self._schedule.next_at + IDLE_WORLD_LAG_S - time.monotonic()) * 1e9
            wait_ns = world_ns if wait_ns is None else min(wait_ns, world_ns)
        return -1.0 if wait_ns is None else max(0.0, wait_ns / 1e9)

    def _step_world(self) -> None:
        schedule, world = self._schedule, self.world
        assert schedule is not None and world is not None
        now = time.monotonic()
        schedule.drop_backlog_if_behind(now, world.time_s)
        for _ in range(MAX_STEPS_PER_TURN):
            if schedule.next_at > now:
                break
            world.step(schedule.dt)
            schedule.taken()
            self.ticks += 1

    def _run_ops(
        self, ep: select.epoll, by_fd: dict[int, _Slot], active: list[_Slot]
    ) -> set[_Slot]:
        """New devices join; queued operations run. The slots to give a turn now."""
        with self._lock:
            joining, self._joining = self._joining, []
            slots = dict(self._slots)
        touched: set[_Slot] = set()
        for device in joining:
            slot = slots.get(device)
            if slot is not None:
                active.append(slot)
                self._register(slot, ep, by_fd)
                touched.add(slot)
        for slot in slots.values():
            device = slot.device
            if not device._ops:
                continue
            stops = device._run_ops()
            if stops:
                self._let_go(slot, ep, by_fd)
                for done in stops:
                    done.set()
                continue
            self._register(slot, ep, by_fd)
            touched.add(slot)
        return touched

    def _turn(
        self, slot: _Slot, readable: bool, ep: select.epoll, by_fd: dict[int, _Slot]
    ) -> bool:
        device = slot.device
        try:
            device._turn(readable)
            if device.plug_generation != slot.generation:
                self._register(slot, ep, by_fd)
            self._timers.set(slot, device._next_due_ns())
        except Exception:  # as a device thread that crashed: this device ends, not the loop
            _log.exception("%s: emulated device stopped by an error", device._log_label())
            self._let_go(slot, ep, by_fd)
            return False
        return True

    def _register(self, slot: _Slot, ep: select.epoll, by_fd: dict[int, _Slot]) -> None:
        """Follow the device's current master across unplugs and replugs."""
        device = slot.device
        if device.plug_generation != slot.generation:
            self._unregister(slot, ep, by_fd)
            master = device._master
            if master is not None:
                ep.register(master, select.EPOLLIN)
                by_fd[master] = slot
                slot.fd = master
            slot.generation = device.plug_generation
        self._timers.set(slot, device._next_due_ns())

    @staticmethod
    def _unregister(slot: _Slot, ep: select.epoll, by_fd: dict[int, _Slot]) -> None:
        if slot.fd is not None and by_fd.get(slot.fd) is slot:
            del by_fd[slot.fd]
            # Closing the old master took it out of the epoll set already (unregister
            # then fails, harmlessly); if its number went to another device's new pty,
            # by_fd names that device and the registration is left to it.
            with contextlib.suppress(OSError):
                ep.unregister(slot.fd)
        slot.fd = None

    def _let_go(self, slot: _Slot, ep: select.epoll, by_fd: dict[int, _Slot]) -> None:
        slot.alive = False
        self._unregister(slot, ep, by_fd)
        with self._lock:
            self._slots.pop(slot.device, None)
