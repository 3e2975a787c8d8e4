"""Real-time scheduling for the control loop's thread (``fleet agent --rt-priority``) and
the emulator's serving threads (``fleet emulate --rt-priority``).

Why: the loop's period jitter on a loaded computer is mostly the time its thread waits
to be scheduled after its timer fires, behind every other runnable thread of the
computer. A ``SCHED_FIFO`` thread runs as soon as it is runnable (ahead of every normal
thread), which is what robot controllers on Linux do (ros2_control's control thread,
PREEMPT_RT setups). Only the calling thread is raised: the agent calls this from its
loop thread before it opens anything, and with ``SCHED_RESET_ON_FORK`` every thread it
starts (serial readers, Zenoh's) is a normal one. Several agents of one process
(:func:`fleet.runtime.together.run_together`) share that one loop thread.

The emulator raises its serving threads the other way round: the thread that starts
them is raised with ``inherit=True`` (no ``SCHED_RESET_ON_FORK``), so that every thread
it starts until it is made normal again inherits the priority.

The loop sleeps most of each period, so a real-time loop cannot starve the computer;
the kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by
default) is the backstop. :func:`realtime_refusal` asks, without changing anything,
whether this process may use a priority (``fleet demo`` chooses its layout by it).
"""

from __future__ import annotations

import errno
import os
import threading

from fleet.errors import FleetError

PRIORITY_MIN = 1
PRIORITY_MAX = 99


def check_priority(priority: int, what: str = "--rt-priority") -> int:
    """``priority`` if it is 0 (off) or a ``SCHED_FIFO`` priority, else a one-line
    :class:`FleetError` naming ``what``."""
    if priority != 0 and not PRIORITY_MIN <= priority <= PRIORITY_MAX:
        raise FleetError(
            f"{what} {priority}: give 0 (normal scheduling) or a real-time priority "
            f"{PRIORITY_MIN}-{PRIORITY_MAX} (ros2_control uses 50)"
        )
    return priority


def make_thread_realtime(
    priority: int, what: str = "--rt-priority", *, inherit: bool = False, who: str = "the agent"
) -> None:
    """Run the calling thread ``SCHED_FIFO`` at ``priority`` (0: leave it alone).

    ``inherit``: threads it starts from now on inherit the priority (else they start
    normal). Raises :class:`FleetError` in one line when the system refuses, with the fix
    (``who`` is what to run as root)."""
    if check_priority(priority, what) == 0:
        return
    flags = os.SCHED_FIFO if inherit else os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    try:
        os.sched_setscheduler(0, flags, os.sched_param(priority))
    except PermissionError:
        raise FleetError(
            f"{what} {priority}: this user may not use real-time scheduling; run {who} "
            "as root, give python CAP_SYS_NICE (setcap cap_sys_nice+ep), or allow "
            f"it in /etc/security/limits.conf ('<user> - rtprio {priority}'), or leave "
            f"{what} out"
        ) from None
    except OSError as exc:
        reason = errno.errorcode.get(exc.errno or 0, str(exc.errno))
        raise FleetError(f"{what} {priority}: sched_setscheduler failed ({reason})") from None


def realtime_refusal(priority: int, what: str = "--rt-priority", who: str = "the agent") -> str:
    """Why this process may not run a thread ``SCHED_FIFO`` at ``priority`` (the one line
    :func:`make_thread_realtime` would raise), or ``""`` when it may. Tried on a thread
    of its own that ends at once, so nothing of the caller changes."""
    check_priority(priority, what)
    out: list[str] = []

    def probe() -> None:
        try:
            make_thread_realtime(priority, what, who=who)
            out.append("")
        except FleetError as exc:
            out.append(str(exc))

    t = threading.Thread(target=probe, name="rt-probe", daemon=True)
    t.start()
    t.join()
    return out[0] if out else f"{what} {priority}: the probe thread failed"


def make_process_realtime(priority: int, what: str = "--rt-all-threads") -> int:
    """Every thread of this process ``SCHED_FIFO`` at ``priority``, and the threads they
    start later too (no ``SCHED_RESET_ON_FORK``); how many were raised.

    Why a process-wide priority: a real-time loop thread that wakes while a normal
    thread of its process holds the interpreter lock waits for that thread, and a busy
    computer may not run it for tens of milliseconds (every thread of an agent process
    at one priority kept 32 robots' loops under 1 ms p99 on 2 cores; docs/scaling.md).
    Threads that end meanwhile are skipped; a refusal is one line, as for one thread."""
    if check_priority(priority, what) == 0:
        return 0
    raised = 0
    for task in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(task), os.SCHED_FIFO, os.sched_param(priority))
            raised += 1
        except ProcessLookupError:
            continue  # the thread ended
        except PermissionError:
            make_thread_realtime(priority, what)  # raises the one-line refusal
    return raised


def make_thread_normal() -> None:
    """Back to normal scheduling (``SCHED_OTHER``), for a thread that goes on after its
    real-time part (the agent run from a caller's thread)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def thread_policy() -> tuple[str, int]:
    """The calling thread's scheduling policy and priority, as ``("fifo", 10)`` or
    ``("other", 0)`` (for the diag)."""
    policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
    return names.get(policy, str(policy)), os.sched_getparam(0).sched_priority
