"""The pseudo-terminal plumbing shared by the emulated devices.

:class:`PtyDevice` is a device behind a real pty: a stable symlink :attr:`path` (in a
temporary directory unless ``link_dir`` is given) that is re-pointed atomically at
each new pty, a raw slave and a non-blocking master, and one serving thread that owns
the fds: the device's own, or a :class:`~sim_hw.device_loop.DeviceLoop` shared with
other devices (:meth:`PtyDevice.serve_on`). Other threads never touch the fds: they
queue an operation with :meth:`_control` and wake the serving thread through a pipe,
so nothing is closed under its ``select()``. :meth:`unplug` / :meth:`replug` take the
pty away and bring a new one.

Output goes through a timed write queue and a byte-level fault filter
(:class:`ByteFaults`): every ``drop_every``-th counted write is not sent, every
``corrupt_every``-th is altered by the faults' own corruption, and each one sent is
written in ``split`` pieces ``split_gap_s`` apart, the first ``delay_s`` late; order
is always kept, as bytes on a UART are.

A device supplies its protocol: :meth:`_on_input` (called once per loop turn with
what was read, or None), :meth:`_deadlines_ns` (its own timers), :meth:`_on_op` (its
own control operations) and :meth:`_reset_input` (after an unplug).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import select
import shutil
import tempfile
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Generic, Protocol, Self, TypeVar

__all__ = ["ByteFaults", "DeviceServer", "PtyDevice", "PtyNames"]


@dataclass(frozen=True)
class ByteFaults:
    """Drop, corrupt, split or delay the writes of a :class:`PtyDevice`.

    A subclass says which writes count (:meth:`_covers`, by a key the device passes
    with each write) and how one is corrupted (:meth:`_corrupt`).
    """

    drop_every: int = 0
    corrupt_every: int = 0
    split: int = 1
    split_gap_s: float = 0.0
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        if self.drop_every < 0 or self.corrupt_every < 0 or self.split < 1:
            raise ValueError("drop_every, corrupt_every must be >= 0 and split >= 1")
        if not (self.split_gap_s >= 0.0 and self.delay_s >= 0.0):
            raise ValueError("split_gap_s and delay_s must be >= 0")

    @property
    def active(self) -> bool:
        return bool(self.drop_every or self.corrupt_every or self.split > 1 or self.delay_s > 0.0)

    def _covers(self, key: int | None) -> bool:
        return True

    @staticmethod
    def _corrupt(data: bytes) -> bytes:
        raise NotImplementedError


F = TypeVar("F", bound=ByteFaults)


@dataclass(frozen=True)
class PtyNames:
    """How a kind of :class:`PtyDevice` calls itself."""

    what: str  # in messages: "the {what} is not running"
    thread: str  # the serving thread's name, before the device path
    dir_prefix: str  # of the temporary directory made for the device path
    output: str  # what it sends: the counters are {output}_sent, _dropped, _corrupted


class DeviceServer(Protocol):
    """What a device needs of a loop that serves it and others from one thread
    (:class:`sim_hw.device_loop.DeviceLoop`); said here so that the device module does
    not import the loop, which imports it."""

    @property
    def running(self) -> bool:
        """Whether the loop's thread is alive."""

    def add(self, device: PtyDevice[Any]) -> None:
        """Serve ``device`` from now on."""

    def serves(self, device: PtyDevice[Any]) -> bool:
        """Whether ``device`` is on the loop."""

    def discard(self, device: PtyDevice[Any]) -> None:
        """Let go of ``device`` while the loop is not running."""

    def wake(self) -> None:
        """Make the loop run its devices' queued operations now."""


class PtyDevice(Generic[F]):
    """An emulated device behind a pty; clients open :attr:`path` (a stable symlink)."""

    # Set by each device. Its output counters are int attributes it sets to 0.
    _names: ClassVar[PtyNames]

    def __init__(self, name: str, link_dir: str | os.PathLike[str] | None, faults: F) -> None:
        self._name = name
        # Logged under the device's own module, e.g. sim_hw.motor_board.
        self._logger = logging.getLogger(type(self).__module__)
        self._own_dir = link_dir is None
        self._dir: Path | None = Path(link_dir) if link_dir is not None else None
        self._lock = threading.Lock()
        self._frozen = threading.Event()
        self._byte_faults = faults
        self._fault_count = 0
        # (due monotonic ns, bytes) still to be written; only the serving thread
        # touches it.
        self._out: deque[tuple[int, bytes]] = deque()
        self._ops: list[tuple[str, object, threading.Event]] = []
        self._master: int | None = None
        self._slave: int | None = None
        self.pty_path: str | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._loop: DeviceServer | None = None
        # Bumped at every plug and unplug: a shared loop re-registers the new master.
        self.plug_generation = 0
        output = self._names.output
        self._counters = (f"{output}_sent", f"{output}_dropped", f"{output}_corrupted")

    # ------------------------------------------------------------- lifecycle

    @property
    def path(self) -> str:
        """The device path for clients: a symlink that follows the device across replugs."""
        if self._dir is None:
            raise RuntimeError(f"the emulated {self._names.what} has no device path before start()")
        return str(self._dir / self._name)

    def serve_on(self, loop: DeviceServer) -> Self:
        """Be served by ``loop`` (one thread for many devices) instead of a thread of its own.

        Call before :meth:`start`.
        """
        if self._thread is not None or self._started_on_loop():
            raise RuntimeError(f"{self._names.what} already started")
        self._loop = loop
        return self

    def start(self) -> Self:
        """Open the pty, point :attr:`path` at it and start serving."""
        if self._thread is not None or self._started_on_loop():
            raise RuntimeError(f"{self._names.what} already started")
        if self._dir is None:
            self._dir = Path(tempfile.mkdtemp(prefix=self._names.dir_prefix))
        if self._loop is None:
            self._wake_r, self._wake_w = os.pipe()
        self._plug()
        self._on_start()
        if self._loop is not None:
            self._loop.add(self)
            return self
        self._thread = threading.Thread(
            target=self._run, name=f"{self._names.thread} {self.path}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, close the pty, remove the device path (idempotent)."""
        if self._thread is not None:
            self._control("stop")
            self._thread.join(2.0)
            self._thread = None
        elif self._loop is not None and self._loop.serves(self):
            if self._loop.running:
                self._control("stop")  # the loop lets go of the fds before it answers
            else:
                self._loop.discard(self)
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._own_dir and self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _on_start(self) -> None:
        """Called by :meth:`start` once the pty is there, before the thread starts."""

    # ------------------------------------------------------------ fault hooks

    def unplug(self) -> None:
        """Close the pty and remove :attr:`path`, as when the USB cable is pulled."""
        self._control("unplug")

    def replug(self) -> None:
        """Open a new pty (a new /dev/pts/N) and point :attr:`path` at it."""
        self._control("replug")

    def _set_byte_faults(self, faults: F) -> None:
        # Takes effect from the next write; the count starts again (bytes queued stay).
        with self._lock:
            self._byte_faults = faults
            self._fault_count = 0

    def _started_on_loop(self) -> bool:
        return self._loop is not None and self._loop.serves(self)

    def _serving(self) -> bool:
        if self._loop is not None:
            return self._loop.running and self._loop.serves(self)
        return self._thread is not None and self._thread.is_alive()

    def _control(self, op: str, arg: object = None, timeout_s: float = 2.0) -> None:
        # The serving thread owns the fds (and the device state); other threads only
        # queue operations for it, so nothing is closed under its select().
        if not self._serving():
            raise RuntimeError(f"the {self._names.what} is not running")
        done = threading.Event()
        with self._lock:
            self._ops.append((op, arg, done))
        if self._loop is not None:
            self._loop.wake()
        else:
            os.write(self._wake_w, b"x")
        if not done.wait(timeout_s):
            raise RuntimeError(f"the emulated {self._names.what} did not {op} within {timeout_s} s")

    def _plug(self) -> None:
        master, slave = os.openpty()
        # Raw at once: with the default line discipline the slave would echo our own
        # output back to us as requests before the client sets raw mode.
        tty.setraw(slave)
        flags = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self._master, self._slave = master, slave
        self.pty_path = os.ttyname(slave)
        assert self._dir is not None
        tmp = self._dir / f".{self._name}.new"
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.pty_path, tmp)
        os.replace(tmp, self.path)
        self.plug_generation += 1
        self._logger.debug("%s -> %s", self.path, self.pty_path)

    def _unplug(self) -> None:
        if self._dir is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        # Holding the slave open keeps the master readable without a client; closing
        # both hangs up the client's side.
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        if self._master is not None:
            self.plug_generation += 1
        self._master = self._slave = None
        self.pty_path = None
        self._out.clear()

    # -------------------------------------------------------------- serving

    def _run(self) -> None:
        self._serve_forever()

    def _serve_forever(self) -> None:
        while True:
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            due = self._next_due_ns()
            timeout = None if due is None else max(0.0, (due - time.monotonic_ns()) / 1e9)
            readable, _, _ = select.select(fds, [], [], timeout)
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
                stops = self._run_ops()
                if stops:
                    for done in stops:
                        done.set()
                    return
            self._turn(self._master is not None and self._master in readable)

    def _turn(self, readable: bool) -> None:
        """One turn of serving: read what is there, run the protocol and timers, write."""
        self._on_input(self._read() if readable else None)
        self._flush()

    def _next_due_ns(self) -> int | None:
        """When the serving thread must run a turn even if nothing is read (monotonic ns)."""
        deadlines = self._deadlines_ns()
        if self._out:
            deadlines.append(self._out[0][0])
        return min(deadlines) if deadlines else None

    def _read(self) -> bytes | None:
        """What the master has (b"" on a hang-up), or None when nothing was there."""
        assert self._master is not None
        try:
            return os.read(self._master, 4096)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EINTR):
                return None
            if exc.errno != errno.EIO:
                raise
            return b""

    def _run_ops(self) -> list[threading.Event]:
        """Run the queued operations; the events of the "stop" ones, for the server to
        set once it has let go of the device (none: keep serving)."""
        with self._lock:
            ops, self._ops = self._ops, []
        stops: list[threading.Event] = []
        for op, arg, done in ops:
            if op == "stop":
                stops.append(done)
                continue
            if op == "unplug":
                if self._master is not None:
                    self._unplug()
                    self._reset_input()
            elif op == "replug":
                if self._master is None:
                    self._plug()
            else:
                self._on_op(op, arg)
            done.set()
        return stops

    def _deadlines_ns(self) -> list[int]:
        """When the device's own timers want the serving thread (monotonic ns)."""
        return []

    def _on_input(self, chunk: bytes | None) -> None:
        """One turn of the serving loop: ``chunk`` was read (None: nothing was)."""

    def _on_op(self, op: str, arg: object) -> None:
        """A control operation of the device's own (run by the serving thread)."""

    def _reset_input(self) -> None:
        """Forget partial input (after an unplug)."""

    # ---------------------------------------------------------------- output

    def _count(self, counter: str) -> None:
        setattr(self, counter, getattr(self, counter) + 1)

    def _send_bytes(self, data: bytes, key: int | None) -> None:
        """Queue ``data`` (one frame or answer, ``key`` for the faults) through the faults."""
        sent, dropped, corrupted = self._counters
        with self._lock:
            faults = self._byte_faults
            counted = faults.active and faults._covers(key)
            if counted:
                self._fault_count += 1
            n = self._fault_count
        now = time.monotonic_ns()
        # Behind a delayed write every write waits: a UART keeps the byte order.
        after = self._out[-1][0] if self._out else now
        if not counted:
            self._count(sent)
            self._out.append((max(now, after), data))
            self._flush()
            return
        if faults.drop_every and n % faults.drop_every == 0:
            self._count(dropped)
            return
        self._count(sent)
        if faults.corrupt_every and n % faults.corrupt_every == 0:
            data = faults._corrupt(data)
            self._count(corrupted)
        due = max(now + int(faults.delay_s * 1e9), after)
        step = -(-len(data) // faults.split)
        gap_ns = int(faults.split_gap_s * 1e9)
        for k, start in enumerate(range(0, len(data), step)):
            self._out.append((due + k * gap_ns, data[start : start + step]))
        self._flush()

    def _flush(self) -> None:
        now = time.monotonic_ns()
        out = self._out
        while out and out[0][0] <= now:
            self._write(out.popleft()[1])

    def _log_label(self) -> str:
        return self.path

    def _write(self, data: bytes) -> int:
        """Write now; returns how many bytes went out (0 when frozen or unplugged)."""
        if self._master is None or self._frozen.is_set():
            return 0
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            # Nobody is reading and the pty buffer is full: a UART just loses the bytes.
            self._logger.debug(
                "%s: output buffer full, %d bytes lost", self._log_label(), len(data)
            )
            return 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            return 0
        if written < len(data):
            self._logger.debug(
                "%s: output buffer full, %d bytes lost", self._log_label(), len(data) - written
            )
        return written
