"""fleet.runtime.realtime: the control loop's thread alone runs SCHED_FIFO, and a refusal is one
line with the fix. Real scheduler calls; the refusal runs in a child that gave up root."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from fleet.errors import FleetError
from fleet.runtime.realtime import (
    check_priority,
    make_thread_normal,
    make_thread_realtime,
    thread_policy,
)

pytestmark = pytest.mark.timeout(30)


def _can_realtime() -> bool:
    out: list[bool] = []

    def probe() -> None:
        try:
            make_thread_realtime(1)
            out.append(True)
            make_thread_normal()
        except FleetError:
            out.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return out[0]


@pytest.mark.skipif(not _can_realtime(), reason="this user may not use SCHED_FIFO")
def test_only_the_calling_thread_is_raised_and_its_new_threads_are_normal() -> None:
    seen: dict[str, tuple[str, int]] = {}

    def loop() -> None:
        make_thread_realtime(10)
        seen["loop"] = thread_policy()
        child = threading.Thread(target=lambda: seen.__setitem__("child", thread_policy()))
        child.start()
        child.join()
        make_thread_normal()
        seen["after"] = thread_policy()

    t = threading.Thread(target=loop)
    t.start()
    t.join()
    assert seen == {"loop": ("fifo", 10), "child": ("other", 0), "after": ("other", 0)}
    assert thread_policy() == ("other", 0)  # this thread was never touched


@pytest.mark.parametrize("bad", [-1, 100, 1000])
def test_a_priority_out_of_range_is_refused_naming_it(bad: int) -> None:
    with pytest.raises(FleetError, match=f"--rt-priority {bad}: give 0"):
        check_priority(bad)
    assert check_priority(0) == 0 and check_priority(99) == 99


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to become an unprivileged user")
def test_an_unprivileged_user_gets_one_line_with_the_fix() -> None:
    # The package is imported before the privileges are dropped: what is under test is
    # the scheduling refusal, and a checkout in a private (0700) folder is not readable
    # by the unprivileged user.
    code = (
        "import os, resource, sys\n"
        "from fleet.errors import FleetError\n"
        "from fleet.runtime.realtime import make_thread_realtime\n"
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
        "os.setgroups([]); os.setgid(65534); os.setuid(65534)\n"
        "try:\n"
        "    make_thread_realtime(20)\n"
        "except FleetError as exc:\n"
        "    print(exc)\n"
        "    sys.exit(7)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=20,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert proc.returncode == 7, proc.stderr
    line = proc.stdout.strip()
    assert "\n" not in line
    assert line.startswith("--rt-priority 20: this user may not use real-time scheduling")
    assert "CAP_SYS_NICE" in line and "rtprio" in line
