"""Online delay-margin monitoring: is the fleet stable with the delays it measures now?

Every agent publishes, in its diag, the effective delay tau_ij of each in-link: the
largest age at use of j's States over the last second (transport, waiting for the
step, with the clock offset applied) plus its own step time (p99). The verdict takes
each link's worst but one of the last :data:`HOLD_S` seconds' values (a single late
State is a hiccup, not the link's delay: it made strict arming hold the paper's
physical experiment, whose margin is x1.6-1.9 on its measured delays, in 1 run of 6).
:class:`MarginWatch` collects those for the whole fleet from everyone's diag and runs
the exact heterogeneous-delay verdict of the continuous model on them (not yet the
as-built one the tools use: see :func:`_verdict_job`), so each agent knows whether the
fleet as it runs now is inside the margin.

``[safety] arming``:

* ``"strict"``: the robot does not start moving while the verdict is not "stable"
  (unknown counts as not stable: some link has not been measured yet), and holds
  (``margin:...``) if the margin is lost while moving; it resumes when it is back;
* ``"warn"``: it only logs a warning when the margin is lost (and when it is back);
* ``"off"``: no verdict is computed.

The verdict is recomputed only when a delay rises to a higher cell of a geometric grid
(:data:`GRID_RATIO` apart, each delay rounded *up* to its cell's top, so the verdict is
for delays at least as large as measured) or falls by more than two cells, or every
:data:`REFRESH_S`; at most every :data:`MIN_INTERVAL_S`. It runs
in a worker process: it is ~0.1 s of CPU for 4 robots (more for large fleets), and in a
thread it would hold the GIL against the control loop.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Literal

from firmware_iface.threads import ThreadRunner
from fleet.config import FleetConfig
from fleet.runtime.procs import worker_init

__all__ = ["GRID_RATIO", "MIN_INTERVAL_S", "MarginVerdict", "MarginWatch", "quantize_up"]

log = logging.getLogger(__name__)

Arming = Literal["strict", "warn", "off"]

GRID_RATIO = 1.05
MIN_INTERVAL_S = 5.0
HOLD_S = 10.0  # a link's delay for the verdict: its worst but one over this long
REFRESH_S = 30.0  # a verdict at least this often while the delays are known
STALE_S = 5.0  # a link's measurement older than this is unknown again


def _worst_but_one(values: list[float]) -> float:
    """The second largest of five or more per-second worst delays (else the largest): one
    late State in ten seconds (a scheduling hiccup) is not the link's delay, while a
    delay that really grew shows in every second."""
    if len(values) < 5:
        return max(values)
    return sorted(values)[-2]


def quantize_up(tau_s: float) -> float:
    """The top of ``tau_s``'s cell on the geometric grid (>= tau_s; 0 stays 0)."""
    if tau_s <= 0.0:
        return 0.0
    k = math.ceil(math.log(tau_s) / math.log(GRID_RATIO) - 1e-9)
    return float(GRID_RATIO**k)


@dataclass(frozen=True)
class MarginVerdict:
    """The latest verdict: ``stable`` None while some link is unmeasured."""

    stable: bool | None
    delay_scale_margin: float | None
    delays: Mapping[tuple[str, str], float]  # the (rounded-up) delays it is for, s
    missing: tuple[tuple[str, str], ...]  # links without a (fresh) measurement

    def explain(self, robot_id: str) -> str:
        """Why ``robot_id`` may not move, naming its worst in-link, or ``""``."""
        if self.missing:
            src, dst = self.missing[0]
            return f"margin:unmeasured {src}->{dst}"
        if self.stable:
            return ""
        mine = {k: v for k, v in self.delays.items() if k[1] == robot_id} or dict(self.delays)
        (src, dst), tau = max(mine.items(), key=lambda kv: kv[1])
        s = self.delay_scale_margin
        if s is None:
            return f"margin:lost {src}->{dst} tau {tau * 1e3:.0f} ms"
        return (
            f"margin:lost {src}->{dst} tau {tau * 1e3:.0f} ms, at most {s * tau * 1e3:.0f} ms "
            f"with the others' proportions (the fleet's delays are x{1 / s:.2f} over the margin)"
            if s > 0
            else f"margin:lost {src}->{dst} tau {tau * 1e3:.0f} ms (unstable at any delay)"
        )


def _verdict_job(cfg: FleetConfig, delays: dict[tuple[str, str], float]) -> tuple[bool, float]:
    from fleet.analysis.analyze import analyze
    from fleet.analysis.margin import with_delays

    # The continuous model on the effective delays (age at use plus the step time):
    # each agent runs this every second, and the as-built verdict costs about 0.4 s
    # of CPU; it moves to one verdict for the fleet with strict arming.
    d = analyze(with_delays(cfg, delays), plant="ideal")["delays"]
    return bool(d["stable"]), float(d["delay_scale_margin"] or 0.0)


class MarginWatch:
    """The fleet's measured delays and the verdict on them (thread-safe).

    Feed it with :meth:`on_diag` (every robot's diag, from the bus); read
    :meth:`verdict`. :meth:`start` runs the checking thread; :meth:`stop` ends it
    and the worker process.
    """

    def __init__(self, cfg: FleetConfig, mode: Arming) -> None:
        self.cfg = cfg
        self.mode = mode
        self.links = tuple((d.source, d.target) for d in cfg.directed_links())
        self._lock = threading.Lock()
        # link -> [(mono, tau s)] over the last HOLD_S: the verdict is for each link's
        # worst recent delay, which moves far less than each second's worst
        self._tau: dict[tuple[str, str], collections.deque[tuple[float, float]]] = {}
        self._verdict: MarginVerdict | None = None
        self._runner = ThreadRunner("margin-watch", self._run, what="margin watch", logger=log)
        self._pool: ProcessPoolExecutor | None = None
        self.computed = 0

    def on_diag(self, robot: str, diag: Mapping[str, Any]) -> None:
        """Take robot's in-link delays (``neighbours[j].tau_ms``) from its diag."""
        neighbours = diag.get("neighbours")
        if not isinstance(neighbours, Mapping):
            return
        now = time.monotonic()
        with self._lock:
            for j, nb in neighbours.items():
                tau = nb.get("tau_ms") if isinstance(nb, Mapping) else None
                if (
                    isinstance(tau, int | float)
                    and math.isfinite(tau)
                    and tau >= 0
                    and (j, robot) in self.links
                ):
                    q = self._tau.setdefault((j, robot), collections.deque())
                    q.append((now, float(tau) / 1e3))
                    while q and now - q[0][0] > HOLD_S:
                        q.popleft()

    def verdict(self) -> MarginVerdict | None:
        with self._lock:
            return self._verdict

    def start(self) -> MarginWatch:
        """Start the worker process and the checking thread. Call it before the robot
        moves: starting a process mid-run stalled an agent's loop for half a second."""
        if self.mode == "off":
            return self
        self._pool = ProcessPoolExecutor(
            1,
            mp_context=get_context("spawn"),
            initializer=worker_init,
            initargs=(os.getpid(),),
        )
        # the worker imports numpy and the analysis now, while the fleet gets ready
        self._pool.submit(_verdict_job, self.cfg, {})
        self._runner.start()
        return self

    def stop(self, wait: bool = True) -> None:
        """Stop checking; ``wait``: for the thread (re-raising its crash), and let the
        worker process go."""
        if not wait:
            self._runner.request_stop()
            return
        try:
            self._runner.stop(5.0)
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)

    def current_delays(self) -> tuple[dict[tuple[str, str], float], tuple[tuple[str, str], ...]]:
        """The rounded-up fresh delays, and the links without a fresh measurement."""
        now = time.monotonic()
        with self._lock:
            taus = {
                k: _worst_but_one([t for _, t in q])
                for k, q in self._tau.items()
                if q and now - q[-1][0] <= STALE_S
            }
        fresh = {k: quantize_up(t) for k, t in taus.items()}
        missing = tuple(k for k in self.links if k not in fresh)
        return fresh, missing

    def _needs_verdict(
        self, delays: dict[tuple[str, str], float], last: dict[tuple[str, str], float] | None
    ) -> bool:
        """A new verdict when some delay rose to a higher cell or fell by more than two
        (the delays jitter across cell borders all the time, and each verdict costs a
        burst of CPU; a delay that fell a little leaves a verdict for larger delays)."""
        if last is None:
            return True
        up = any(delays[k] > last.get(k, 0.0) * (1 + 1e-9) for k in delays)
        down = any(delays[k] < last.get(k, 0.0) / GRID_RATIO**2 * (1 - 1e-9) for k in delays)
        return up or down

    def _run(self) -> None:
        last: dict[tuple[str, str], float] | None = None
        pending: Future[tuple[bool, float]] | None = None
        pending_for: dict[tuple[str, str], float] = {}
        last_start = -math.inf
        while not self._runner.stop_event.wait(0.2):
            delays, missing = self.current_delays()
            if missing:
                self._publish(MarginVerdict(None, None, delays, missing))
                last = None
                continue
            if pending is not None:
                if not pending.done():
                    continue
                try:
                    stable, margin = pending.result()
                except Exception:
                    log.exception("the margin verdict failed")
                    stable, margin = False, 0.0
                pending = None
                self.computed += 1
                self._publish(MarginVerdict(stable, margin, pending_for, ()))
            now = time.monotonic()
            due = self._needs_verdict(delays, last) or now - last_start >= REFRESH_S
            if due and now - last_start >= MIN_INTERVAL_S:
                assert self._pool is not None
                pending = self._pool.submit(_verdict_job, self.cfg, delays)
                pending_for = delays
                last, last_start = delays, now

    def _publish(self, v: MarginVerdict) -> None:
        with self._lock:
            old, self._verdict = self._verdict, v
        if v.stable is not None:
            was = None if old is None else old.stable
            then = "the robot holds (arming strict)" if self.mode == "strict" else "warning only"
            if v.stable is False and was is not False:
                log.warning("delay margin lost: %s; %s", v.explain(""), then)
            elif v.stable and was is False:
                log.warning("delay margin regained (delays may grow x%.2f)", v.delay_scale_margin)
