"""Several agents' control loops on one thread: :func:`run_together`."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence

from fleet.errors import FleetError
from fleet.runtime.agent import Agent
from fleet.runtime.loop import DIAG_PERIOD_S

__all__ = ["run_together"]


def run_together(
    agents: Sequence[Agent], stop: threading.Event, duration_s: float | None = None
) -> None:
    """Run several agents' control loops on the calling thread, each in its own slot of
    the period, until ``stop`` is set (or for ``duration_s``).

    For a host that emulates several robots in one process: its K loops never wait for
    one another's interpreter lock. Each runs in a slot of its own, ``k / K`` of the
    period after the first, so that no step moves another's start. Each agent opens as in
    :meth:`Agent.run <fleet.runtime.agent.Agent.run>`, in order, and closes in the
    reverse order; an error in one ends them all, each with its e-stop engaged.
    """
    if not agents:
        raise ValueError("run_together needs at least one agent")
    rates = sorted({a.cfg.fleet.rate_hz for a in agents})
    if len(rates) != 1:
        raise FleetError(f"run_together runs agents of one rate_hz, got {rates}")
    with contextlib.ExitStack() as stack:
        loops = [stack.enter_context(a.running(stop)) for a in agents]
        start = time.monotonic()
        slot = loops[0].parts.view.period_s / len(loops)
        for k, loop in enumerate(loops):
            # Each loop in a slot of its own in the period, so that one's step does not
            # move the next one's start; and their diags (about a millisecond each) in
            # different periods.
            loop.begin(start + k * slot, None if duration_s is None else duration_s - k * slot)
            loop.next_diag += DIAG_PERIOD_S * k / len(loops)
        while not stop.is_set():
            loop = min(loops, key=lambda lp: lp.next_t)
            wait = loop.next_t - time.monotonic()
            if wait > 0.0 and stop.wait(wait):
                return
            if not loop.iterate(time.monotonic()):
                for done in loops:
                    done.finished = True
                return
