"""fleet.runtime.gc_pauses: the collector's pauses are recorded per generation and summarised
over a window; freezing takes the objects alive at the call out of its reach."""

from __future__ import annotations

import gc
import time

import pytest

from fleet.runtime import gc_pauses


@pytest.mark.timeout(20)
def test_a_full_collection_is_counted_with_its_length_and_leaves_the_window() -> None:
    gc_pauses.watch()
    gc_pauses.watch()  # a second agent of the process: still one callback
    assert gc.callbacks.count(gc_pauses._on_gc) == 1
    garbage = [[i] for i in range(200_000)]  # something for it to walk
    gc.disable()  # no automatic collection inside the measured span
    try:
        t0 = time.monotonic_ns()
        gc.collect(2)
        took_ns = time.monotonic_ns() - t0
    finally:
        gc.enable()
    del garbage
    window = gc_pauses.summary((time.monotonic_ns() - t0) / 1e9)
    assert window["count"] == [0, 0, 1]
    assert 0 < window["max_ms"][2] <= took_ns / 1e6
    assert window["total_ms"] == window["max_ms"][2]
    assert gc_pauses.summary(60.0)["count"][2] >= 1
    # a minute later it is out of the window
    later = gc_pauses.summary(60.0, now_ns=time.monotonic_ns() + int(61e9))
    assert later["count"] == [0, 0, 0] and later["total_ms"] == 0


@pytest.mark.timeout(20)
def test_freeze_moves_the_live_objects_out_of_the_collected_generations(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    kept = [[i] for i in range(10_000)]
    try:
        gc_pauses.freeze()
        assert gc.get_freeze_count() >= len(kept)
        # the diag's summary must not count them again: gc.get_freeze_count() walks the
        # whole permanent generation with the GIL held (1.7 ms for an agent's 53,000
        # objects, once a second in every agent of a process)
        monkeypatch.setattr(gc, "get_freeze_count", _walks)
        assert gc_pauses.summary(1.0)["frozen"] >= len(kept)
    finally:
        monkeypatch.undo()
        gc_pauses.unfreeze()  # the rest of the session collects as usual
    assert gc.get_freeze_count() == 0 and gc_pauses.summary(1.0)["frozen"] == 0


def _walks() -> int:
    raise AssertionError("summary() walked the permanent generation")
