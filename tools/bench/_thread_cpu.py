"""Where a worker process's CPU goes, thread by thread (the benchmark workers' own).

``/proc/self/task/<tid>/schedstat`` gives every thread's on-CPU time in nanoseconds,
Zenoh's native threads included, which a Python profiler does not see. Threads are
grouped by kind: a Python thread by its name up to the first space or dash-digit
(``motor-rx /dev/...`` is ``motor-rx``, ``agent r1`` is ``agent``), a native thread by
its ``comm`` without trailing digits (Zenoh's ``rx-3`` is ``rx``).
"""

from __future__ import annotations

import contextlib
import os
import re
import threading

_TRAIL = re.compile(r"[-_ ]?\d+$")


def _kind(name: str) -> str:
    head = name.split(" ", 1)[0]
    if head.startswith("log-"):
        return "log"
    return _TRAIL.sub("", head) or name


def snapshot() -> dict[int, tuple[str, int]]:
    """``{tid: (kind, on-CPU ns)}`` for every live thread of this process."""
    python_names = {t.native_id: t.name for t in threading.enumerate() if t.native_id}
    out: dict[int, tuple[str, int]] = {}
    for task in os.listdir("/proc/self/task"):
        tid = int(task)
        with contextlib.suppress(OSError, ValueError, IndexError):
            with open(f"/proc/self/task/{task}/schedstat") as fh:
                ns = int(fh.read().split()[0])
            name = python_names.get(tid)
            if name is None:
                with open(f"/proc/self/task/{task}/comm") as fh:
                    name = "native:" + fh.read().strip()
            out[tid] = (_kind(name), ns)
    return out


Snapshot = dict[int, tuple[str, int]]


def by_kind(before: Snapshot, after: Snapshot) -> dict[str, float]:
    """Seconds of CPU per thread kind between two snapshots (threads born since count
    from 0; threads gone since are lost, which the workers' long-lived threads are not)."""
    out: dict[str, float] = {}
    for tid, (kind, ns) in after.items():
        start = before.get(tid, (kind, 0))[1]
        out[kind] = out.get(kind, 0.0) + (ns - start) / 1e9
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))
