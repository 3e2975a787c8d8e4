"""Real-time scheduling for the control loop's thread (``fleet agent --rt-priority``).

Why: the loop's period jitter on a loaded computer is mostly the time its thread waits
to be scheduled after its timer fires, behind every other runnable thread of the
computer. A ``SCHED_FIFO`` thread runs as soon as it is runnable (ahead of every normal
thread), which is what robot controllers on Linux do (ros2_control's control thread,
PREEMPT_RT setups). Only the calling thread is raised: the agent calls this from its
loop thread after its serial readers and Zenoh's threads exist, and with
``SCHED_RESET_ON_FORK`` any thread it starts later is a normal one again.

The loop sleeps most of each period, so a real-time loop cannot starve the computer;
the kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by
default) is the backstop.
"""

from __future__ import annotations

import errno
import os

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


def make_thread_realtime(priority: int, what: str = "--rt-priority") -> None:
    """Run the calling thread ``SCHED_FIFO`` at ``priority`` (0: leave it alone).

    Raises :class:`FleetError` in one line when the system refuses, with the fix."""
    if check_priority(priority, what) == 0:
        return
    try:
        os.sched_setscheduler(
            0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority)
        )
    except PermissionError:
        raise FleetError(
            f"{what} {priority}: this user may not use real-time scheduling; run the "
            "agent as root, give python CAP_SYS_NICE (setcap cap_sys_nice+ep), or allow "
            f"it in /etc/security/limits.conf ('<user> - rtprio {priority}'), or leave "
            f"{what} out"
        ) from None
    except OSError as exc:
        reason = errno.errorcode.get(exc.errno or 0, str(exc.errno))
        raise FleetError(f"{what} {priority}: sched_setscheduler failed ({reason})") from None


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
