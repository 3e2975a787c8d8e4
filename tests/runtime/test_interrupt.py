"""Ctrl-C is heard at the command's own waits (fleet.runtime.procs.Interrupt).

A handler that raised would raise wherever the main thread was, and Python drops an
exception raised where it cannot propagate: a fork handler in ``subprocess.Popen`` (a
demo interrupted while it started its agents ran on for its whole duration, its stderr
saying "Exception ignored in: <function _releaseLock>"), or a ``__del__``, used here.
"""

from __future__ import annotations

import gc
import signal
import sys

import pytest

from fleet.runtime.procs import Interrupt


class _SignalsWhenCollected:
    def __del__(self) -> None:
        signal.raise_signal(signal.SIGINT)


def test_a_ctrl_c_where_nothing_may_raise_is_raised_at_the_next_check() -> None:
    previous = signal.getsignal(signal.SIGINT)
    dropped: list[type[BaseException] | None] = []
    hook = sys.unraisablehook
    with Interrupt().installed() as interrupt:
        assert signal.getsignal(signal.SIGINT) is not previous
        interrupt.check()  # nothing came: no-op
        sys.unraisablehook = lambda u: dropped.append(u.exc_type)
        try:
            obj = _SignalsWhenCollected()
            del obj
            gc.collect()
        finally:
            sys.unraisablehook = hook
        assert dropped == []  # nothing raised inside the __del__ ...
        assert interrupt.pending  # ... and the signal is kept
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
        interrupt.handled()
        interrupt.check()  # handled: the cleanup's waits go on
        # a second Ctrl-C during the cleanup is the user insisting: at once
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is previous


def test_sigterm_is_heard_as_ctrl_c_is() -> None:
    with Interrupt().installed() as interrupt:
        signal.raise_signal(signal.SIGTERM)
        assert interrupt.pending
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
