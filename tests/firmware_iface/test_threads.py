"""firmware_iface.threads: the lifecycle every background thread of the project runs on."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time

import pytest

from firmware_iface.threads import ThreadRunner, stop_all

pytestmark = pytest.mark.timeout(30)


def test_a_target_runs_until_stopped_and_stop_is_prompt() -> None:
    started, stop = threading.Event(), threading.Event()

    def loop() -> None:
        started.set()
        while not stop.wait(60.0):  # a long wait: the stop must cut it
            pass

    runner = ThreadRunner("test-loop", loop, stop_event=stop)
    assert runner.stop_event is stop
    with runner:
        assert started.wait(5.0)
        assert runner.running
        assert runner._thread is not None and runner._thread.daemon
        assert runner._thread.name == "test-loop"
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 1.0
    assert not runner.running


def test_a_crash_is_logged_when_it_happens_and_raised_by_stop(
    caplog: pytest.LogCaptureFixture,
) -> None:
    log = logging.getLogger("tests.threads")

    def broken() -> None:
        raise RuntimeError("loop broke")

    runner = ThreadRunner("test-broken", broken, what="the broken loop", logger=log)
    with caplog.at_level(logging.ERROR, logger="tests.threads"):
        runner.start()
        assert runner._thread is not None
        runner._thread.join(5.0)
    assert "the broken loop stopped by an error" in caplog.text
    with pytest.raises(RuntimeError, match="loop broke"):
        runner.stop()
    runner.stop()  # raised once; a second stop is quiet


def test_started_once_and_a_stop_before_start_is_harmless() -> None:
    stop = threading.Event()
    runner = ThreadRunner("test-once", stop.wait, stop_event=stop, what="the test loop")
    runner.stop()
    runner.start()
    with pytest.raises(RuntimeError, match="the test loop already started"):
        runner.start()
    runner.stop()


def test_wake_cuts_a_wait_that_is_not_on_the_stop_event() -> None:
    bell, stop = threading.Event(), threading.Event()

    def loop() -> None:
        while not stop.is_set():
            bell.wait(60.0)
            bell.clear()

    runner = ThreadRunner("test-bell", loop, stop_event=stop, wake=bell.set).start()
    t0 = time.monotonic()
    runner.stop()
    assert time.monotonic() - t0 < 1.0


def test_a_thread_that_does_not_stop_is_named_in_a_timeout() -> None:
    release = threading.Event()
    runner = ThreadRunner("test-stuck", release.wait, what="the stuck loop").start()
    with pytest.raises(TimeoutError, match=r"the stuck loop did not stop within 0\.1 s"):
        runner.stop(0.1)
    release.set()
    runner.stop()


def test_stop_all_asks_every_thread_first_and_raises_the_first_error() -> None:
    shared = threading.Event()

    def broken() -> None:
        shared.wait()
        raise ValueError("first")

    runners = [
        ThreadRunner("test-a", broken, stop_event=shared),
        ThreadRunner("test-b", shared.wait, stop_event=shared),
    ]
    for r in runners:
        r.start()
    with pytest.raises(ValueError, match="first"):
        stop_all(runners, 5.0)
    assert not any(r.running for r in runners)


def test_a_runner_needs_something_to_run() -> None:
    with pytest.raises(TypeError, match="needs a target or a _run"):
        ThreadRunner("test-nothing")

    class Subclass(ThreadRunner):
        def _run(self) -> None:
            self._stop.wait()

    Subclass("test-subclass").start().stop()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names: Linux")
def test_the_kernel_sees_the_threads_name() -> None:
    """``top -H`` and /proc show a runner's thread by its name (15 bytes), not as the
    program, so that a robot's CPU can be told apart by thread."""
    started = threading.Event()

    def comms() -> set[str]:
        out = set()
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError), open(f"/proc/self/task/{tid}/comm") as f:
                out.add(f.read().strip())
        return out

    def run() -> None:
        started.set()
        runner.stop_event.wait(5)

    runner = ThreadRunner("motor-rx /dev/ttyUSB0", run)
    with runner:
        assert started.wait(5)
        assert "motor-rx /dev/t" in comms()
    assert "motor-rx /dev/t" not in comms()
