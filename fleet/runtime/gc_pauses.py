"""The garbage collector's pauses, as the control loop feels them.

A collection runs on whichever thread allocated last and holds the interpreter until it
ends, so it stops every thread of the process: the control loop, and every agent of a
process that runs several. :func:`watch` records each collection's generation and length
(one process-wide ``gc.callbacks`` entry); :func:`summary` gives the last window's counts
and longest pauses for the diag, beside the loop's jitter they may explain.

:func:`freeze` moves every object alive at the call into the collector's permanent
generation (``gc.freeze``): the modules, the config, Zenoh's and numpy's objects made
while an agent starts are then never traversed again, and an old-generation collection
during the run walks only what the run itself keeps.
"""

from __future__ import annotations

import gc
import threading
import time
from collections import deque
from typing import Any

GENERATIONS = 3
_RECENT = 4096  # pauses kept: an agent process makes 10-20 a minute (docs/scaling.md)

_lock = threading.Lock()
_pauses: deque[tuple[int, int, int]] = deque(maxlen=_RECENT)  # (end ns, generation, ns)
_started: dict[int, int] = {}  # thread id -> start ns of the collection it runs
_installed = False
_frozen = 0  # objects frozen by freeze(): counted there, once (the count walks them all)


def _on_gc(phase: str, info: dict[str, Any]) -> None:
    now = time.monotonic_ns()
    tid = threading.get_ident()
    if phase == "start":
        _started[tid] = now
        return
    begun = _started.pop(tid, None)
    if begun is not None:
        _pauses.append((now, int(info.get("generation", 0)), now - begun))


def watch() -> None:
    """Start recording collections (once per process; later calls do nothing)."""
    global _installed
    with _lock:
        if not _installed:
            gc.callbacks.append(_on_gc)
            _installed = True


def freeze() -> None:
    """Move everything alive now out of the collector's reach (see the module's text)."""
    global _frozen
    gc.freeze()
    # gc.get_freeze_count() walks the whole permanent generation: 1.7 ms for 53,000
    # objects, with the GIL held. Counted here, once, not in every diag.
    _frozen = gc.get_freeze_count()


def unfreeze() -> None:
    """Give the frozen objects back to the collector (a test's clean-up)."""
    global _frozen
    gc.unfreeze()
    _frozen = 0


def summary(window_s: float, now_ns: int | None = None) -> dict[str, Any]:
    """Collections ended in the last ``window_s``: ``count`` and ``max_ms`` per
    generation (lists of three), and ``total_ms``, the time the process was stopped."""
    now_ns = time.monotonic_ns() if now_ns is None else now_ns
    since = now_ns - int(window_s * 1e9)
    counts = [0] * GENERATIONS
    longest = [0] * GENERATIONS
    total = 0
    for end, gen, took in reversed(list(_pauses)):
        if end < since:
            break  # in order of their ends
        counts[gen] += 1
        longest[gen] = max(longest[gen], took)
        total += took
    return {
        "count": counts,
        "max_ms": [round(t / 1e6, 3) for t in longest],
        "total_ms": round(total / 1e6, 3),
        "frozen": _frozen,
    }
