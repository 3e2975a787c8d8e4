"""Online delay-margin arming: is the fleet stable with the delays it has now?

One verdict for the whole fleet, computed by one agent. The verdict is the one
``fleet monitor`` and ``fleet demo``'s summary give:
:func:`fleet.analysis.margin.analyze_measured` on each link's age at use (the loop as
built; each age less half a period is the link's transport delay), its margin searched
no further than :data:`MARGIN_CAP`. On loopback ages it costs 0.25 s of CPU for a ring of
4, 1.4 s for 16 and 6.8 s for 32; every agent computing it, as this module once did,
loaded a 16-robot fleet on 2 cores to 18-35.

Who computes it. The *elected* agent: the first robot of the fleet file's order
(``[[robots]]``; r1 of ``fleet demo --robots N``) whose agent is alive by its Zenoh
liveliness token, the agent itself counted. Every agent with ``arming`` other than
``"off"`` makes the same choice from the same tokens. The first robot is elected from the
start; a later one only once every robot before it has had no token for
:data:`TAKEOVER_S` (and, for a robot never seen, :data:`SETTLE_S` after the watch
started: the tokens of agents that start a little later must not make every agent
compute at once). The elected agent judges in a worker process (niced: the verdict may
wait, the control loops may not) and sends the result on ``<prefix>/<id>/verdict``
(:mod:`fleet.net.verdict`) at once when it changes and every :data:`VERDICT_PERIOD_S`
anyway. A new elected agent (its predecessor's token went) sends on the verdict it
heard last, which is for the delays as they were, until its own is due: the fleet
does not wait a whole verdict at a takeover. The first two robots of the order start
their worker with the agent (starting a process mid-run stalled a loop for 0.5 s);
the others only if they are ever elected.

What it judges. Every agent's diag carries, per in-link, ``age_ms``: the mean age at
use of that neighbour's States over the last second. A link counts as measured once it
has :data:`MIN_SAMPLES` such values, the first one (the second in which its receiver
started) left out: the ages of an agent's first seconds are a start-up transient (the
default demo's first ones on a loaded machine made it x1.4 over its margin, its
steady ages x1.25 inside). Each link's input is the mean of those values over the last
:data:`HOLD_S` seconds, or the median of the last three less one grid cell when larger
(a delay that grew counts within two seconds; one late second, or the seconds' jitter
about the mean, does not), rounded *up* to a geometric grid :data:`GRID_RATIO` apart
(of the age plus :data:`CELL_FLOOR_S`, so that small ages have cells of 1 ms or more).
On loopback links (``tools/bench/bench_arming.py``) the ages follow the drifting phase
between the sender's and the receiver's ticks, 0-20 ms at 50 Hz, across many cells:
the elected agent of 4 recomputes every 5 s there, at :data:`MIN_INTERVAL_S`. The worst
second but one of the window, which an earlier version took, held the default demo
(formed up) on a machine loaded to 11: r4->r1 at 129 ms, its mean over the run 93 ms,
x1.19 over the margin where the mean is x1.20 inside. A new verdict is computed when
some age rises to a higher cell or falls by more than two, or every :data:`REFRESH_S`;
at most every :data:`MIN_INTERVAL_S`, one at a time. A link whose receiver's last diag
is older than :data:`STALE_S` is unmeasured.

Start-up. Until every link has been measured once, the elected agent judges the
configured delays (``basis = "configured"``), once: a fleet whose file already puts it
outside the margin is held from the start and says so, and a fleet inside it need not
wait for the measurements, which only exist once every agent runs and hears its
neighbours. From the first full measurement on it judges the measured ages
(``"measured"``); a link unmeasured after that makes the verdict unknown again.

Freshness. An agent goes by its own verdict if it is the elected one, else by the
last verdict heard from the robot it elects, and only while that is at most
:data:`VERDICT_STALE_S` old (three missed periods); without one, by the freshest
verdict heard from any robot within that bound (the moment between two elected agents);
without any the verdict is unknown. A stable verdict is outdated, and no verdict, once
some link's fresh age has been above the one it judged for :data:`OUTDATED_S` with no
verdict computed since: each agent checks this on the ages it hears, so a fleet whose
elected agent cannot keep up (a busy computer) holds instead of driving on delays no
verdict judged.

``[safety] arming``:

* ``"strict"`` (the default): the robot does not start moving while the verdict is
  not "stable" (unknown counts as not stable), and holds (``margin:...``) if it is lost
  while moving; it resumes when it is back. The reasons: ``margin:no verdict yet``,
  ``margin:stale <id> <s> s`` (no fresh verdict), ``margin:unmeasured <link>``,
  ``margin:outdated <link> age <ms> ms, judged at <ms> ms, for <s> s``,
  ``margin:lost <link> ...`` (:func:`fleet.control.holds.describe` words them);
* ``"warn"``: the same verdict, only logged when lost and when back;
* ``"off"``: nothing is computed or read.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Literal

import zenoh

from firmware_iface.threads import ThreadRunner
from fleet.config import FleetConfig
from fleet.control.holds import MARGIN
from fleet.net.verdict import Basis, FleetVerdict
from fleet.runtime.procs import worker_init

__all__ = [
    "CELL_FLOOR_S",
    "GRID_RATIO",
    "MARGIN_CAP",
    "MIN_INTERVAL_S",
    "SETTLE_S",
    "TAKEOVER_S",
    "VERDICT_PERIOD_S",
    "VERDICT_STALE_S",
    "MarginVerdict",
    "MarginWatch",
    "elect",
    "quantize_up",
]

log = logging.getLogger(__name__)

Arming = Literal["strict", "warn", "off"]

GRID_RATIO = 1.05
MIN_INTERVAL_S = 5.0
HOLD_S = 10.0  # a link's age for the verdict: its mean over this long (_link_age)
REFRESH_S = 30.0  # a verdict at least this often while the delays are known
STALE_S = 5.0  # a link's measurement older than this is unknown again
CELL_FLOOR_S = 0.02  # the grid is on age + this: cells of at least 1 ms at small ages
MIN_SAMPLES = 5  # a link is measured once it has this many per-second ages
VERDICT_PERIOD_S = 1.0  # the elected agent sends its verdict at least this often
VERDICT_STALE_S = 3.0  # a verdict heard longer ago than this is no verdict
# a stable verdict that some link's age has outgrown this long, none computed since, is
# no verdict (module doc): longer than REFRESH_S plus a verdict's time on a busy machine,
# so that an elected agent whose ages sit a cell below another's never holds the fleet
OUTDATED_S = 60.0
TAKEOVER_S = 1.0  # the next robot is elected this long after a token went
SETTLE_S = 5.0  # a robot never seen alive counts as gone only after this long
STANDBY = 2  # the first robots of the order start their worker with the agent
WORKER_NICE = 10
_CHECK_S = 0.2
# The verdict's margin is searched no further than this delay scale (reported as this,
# read "at least"): whether a robot may move depends on scale 1 alone, and the walk
# above is where the cost is (32 robots at 50 Hz on loopback ages: 6.8 s to x2, 65 s
# to their margin of x10.7, one quiet core).
MARGIN_CAP = 2.0


def _link_age(values: list[float]) -> float:
    """A link's age at use for the verdict from its per-second means, oldest first: their
    mean (what ``fleet monitor`` and the demo's summary judge, over a longer window), or
    the median of the last three less one grid cell when that is larger, so that a delay
    that grew counts within two seconds while one late second (a hiccup), or the
    seconds' jitter about the mean, does not."""
    recent = sorted(values[-3:])[len(values[-3:]) // 2]
    below = (recent + CELL_FLOOR_S) / GRID_RATIO - CELL_FLOOR_S
    return max(sum(values) / len(values), below)


def quantize_up(tau_s: float) -> float:
    """The top of ``tau_s``'s cell on the geometric grid (>= tau_s; 0 stays 0)."""
    if tau_s <= 0.0:
        return 0.0
    k = math.ceil(math.log(tau_s) / math.log(GRID_RATIO) - 1e-9)
    return float(GRID_RATIO**k)


def elect(order: tuple[str, ...], me: str, alive: Callable[[str], bool]) -> str:
    """The first robot of ``order`` that is ``me`` or ``alive`` (``me`` if none is)."""
    for rid in order:
        if rid == me or alive(rid):
            return rid
    return me


@dataclass(frozen=True)
class MarginVerdict:
    """A verdict as an agent goes by it: ``stable`` None while some link is unmeasured;
    ``delays`` the transport delays it judged (s); ``computed_by`` the agent that
    computed it (``""``: this watch, without a robot)."""

    stable: bool | None
    delay_scale_margin: float | None
    delays: Mapping[tuple[str, str], float]
    missing: tuple[tuple[str, str], ...]
    basis: Basis = "measured"
    computed_by: str = ""
    rightmost_real: float | None = None

    def explain(self, robot_id: str) -> str:
        """Why ``robot_id`` may not move, naming its worst in-link, or ``""``."""
        if self.missing:
            src, dst = self.missing[0]
            return f"{MARGIN}:unmeasured {src}->{dst}"
        if self.stable:
            return ""
        if not self.delays:
            return f"{MARGIN}:lost (no delays judged)"
        mine = {k: v for k, v in self.delays.items() if k[1] == robot_id} or dict(self.delays)
        (src, dst), tau = max(mine.items(), key=lambda kv: kv[1])
        what = f"{MARGIN}:lost {src}->{dst} delay {tau * 1e3:.0f} ms ({self.basis})"
        s = self.delay_scale_margin
        if s is None:
            return what
        return (
            f"{what}, at most {s * tau * 1e3:.0f} ms with the others' proportions "
            f"(the fleet's delays are x{1 / s:.2f} over the margin)"
            if s > 0
            else f"{what} (unstable at any delay)"
        )


def _of_wire(v: FleetVerdict) -> MarginVerdict:
    return MarginVerdict(
        v.stable, v.delay_scale_margin, {(a, b): d for a, b, d in v.delays}, v.missing,
        v.basis, v.computed_by, v.rightmost_real,
    )


def _worker(parent_pid: int) -> None:
    worker_init(parent_pid)
    os.nice(WORKER_NICE)


def _warm() -> None:
    """Import the analysis in the worker while the fleet gets ready (no verdict)."""
    import fleet.analysis.margin  # noqa: F401


def _verdict_job(
    cfg: FleetConfig, ages: dict[tuple[str, str], float] | None
) -> tuple[bool | None, float | None, float | None]:
    """``(stable, delay_scale_margin, rightmost_real)`` for the ages at use (s) of every
    link; ``None``: the configured delays."""
    from fleet.analysis.analyze import analyze
    from fleet.analysis.margin import analyze_measured

    report = (analyze(cfg, margin_cap=MARGIN_CAP) if ages is None
              else analyze_measured(cfg, ages, "age_at_use", margin_cap=MARGIN_CAP))
    d = report["delays"]
    stable = d.get("stable")
    return (
        None if stable is None else bool(stable) and bool(report.get("spanning_tree", True)),
        None if d.get("delay_scale_margin") is None else float(d["delay_scale_margin"]),
        None if d.get("rightmost_real") is None else float(d["rightmost_real"]),
    )


@dataclass
class _Local:
    """The elected agent's own verdict and when it was computed (monotonic s)."""

    verdict: MarginVerdict
    computed_mono: float


class MarginWatch:
    """The fleet's measured ages at use and the verdict on them (thread-safe).

    ``robot_id``: the robot of this agent, with ``alive`` (whether a robot's liveliness
    token is present: :meth:`fleet.runtime.peers.Peers.is_alive`) for the election;
    without them the watch computes every verdict itself (a tool, a test). Feed it with
    :meth:`on_diag` (every robot's diag) and :meth:`on_verdict` (the verdicts heard);
    read :meth:`verdict` and :meth:`reason`. :meth:`start` runs the checking thread
    (``publish`` sends this agent's verdict while it is elected); :meth:`stop` ends it
    and the worker process.
    """

    def __init__(
        self,
        cfg: FleetConfig,
        mode: Arming,
        robot_id: str | None = None,
        alive: Callable[[str], bool] | None = None,
    ) -> None:
        self.cfg = cfg
        self.mode = mode
        self.robot_id = robot_id
        self._alive = alive if alive is not None else (lambda _rid: False)
        self.order = tuple(cfg.robot_ids)
        self.rank = 0 if robot_id is None else self.order.index(robot_id)
        self.links = tuple((d.source, d.target) for d in cfg.directed_links())
        self._half_period = 0.5 / cfg.fleet.rate_hz
        self._configured = {(d.source, d.target): d.delay for d in cfg.directed_links()}
        self._lock = threading.Lock()
        # link -> [(mono, age s)] over the last HOLD_S
        self._ages: dict[tuple[str, str], collections.deque[tuple[float, float]]] = {}
        self._ages_seen: set[tuple[str, str]] = set()
        self._heard: dict[str, tuple[FleetVerdict, MarginVerdict, float]] = {}  # id -> (v, mv, rx)
        self._local: _Local | None = None
        self._local_checked = -math.inf  # when the thread last confirmed _local
        self._leader: str | None = robot_id
        self._down_since: dict[str, float] = {}
        self._outgrown_since: float | None = None  # some age above the verdict's since
        self._outdated_why = ""  # margin:outdated ... while that has lasted OUTDATED_S
        self._seen_alive: set[str] = set()
        self._runner = ThreadRunner("margin-watch", self._run, what="margin watch", logger=log)
        self._pool: ProcessPoolExecutor | None = None
        self._publish: Callable[[FleetVerdict], None] | None = None
        self._started = time.monotonic()
        self._seq = 0
        self.computed = 0  # verdicts this watch computed
        self.durations_s: list[float] = []  # wall time of each (bench)

    # -- input (Zenoh threads) -----------------------------------------------------------

    def on_diag(self, robot: str, diag: Mapping[str, Any]) -> None:
        """Take ``robot``'s in-link ages at use (``neighbours[j].age_ms``) from its diag."""
        neighbours = diag.get("neighbours")
        if not isinstance(neighbours, Mapping):
            return
        now = time.monotonic()
        with self._lock:
            for j, nb in neighbours.items():
                age = nb.get("age_ms") if isinstance(nb, Mapping) else None
                if (
                    isinstance(age, int | float)
                    and not isinstance(age, bool)
                    and math.isfinite(age)
                    and age >= 0
                    and (j, robot) in self._configured
                ):
                    if (j, robot) not in self._ages_seen:
                        self._ages_seen.add((j, robot))  # the start-up transient
                        continue
                    q = self._ages.setdefault((j, robot), collections.deque())
                    q.append((now, float(age) / 1e3))
                    while q and now - q[0][0] > HOLD_S:
                        q.popleft()

    def on_verdict(self, v: FleetVerdict) -> None:
        """Keep a verdict another robot sent (the bus checked it and its key)."""
        if v.id == self.robot_id or v.id not in self.order:
            return
        mv = _of_wire(v)
        with self._lock:
            self._heard[v.id] = (v, mv, time.monotonic())

    # -- output (the loop, the diag) -----------------------------------------------------

    @property
    def leader(self) -> str | None:
        """The robot this agent elects now (itself, when elected)."""
        return self._leader

    def elected(self) -> bool:
        return self.robot_id is None or self._leader == self.robot_id

    def _current(self, now: float) -> tuple[MarginVerdict | None, float | None, str]:
        """(the verdict gone by, its age in s, the robot it is from)."""
        leader = self._leader
        with self._lock:
            if self.robot_id is None or leader == self.robot_id:
                local = self._local
                if local is None or now - self._local_checked > VERDICT_STALE_S:
                    return None, None, self.robot_id or ""
                return local.verdict, now - local.computed_mono, self.robot_id or ""
            assert leader is not None
            got = self._heard.get(leader)
            if got is None or now - got[2] > VERDICT_STALE_S:
                # between two elected agents: the freshest verdict heard from anyone
                fresh = [h for h in self._heard.values() if now - h[2] <= VERDICT_STALE_S]
                if not fresh:
                    return None, None if got is None else now - got[2], leader
                got = max(fresh, key=lambda h: h[2])
        return got[1], now - got[2] + got[0].age_s, got[0].id

    def verdict(self) -> MarginVerdict | None:
        """The fresh verdict this agent goes by (module doc), or None."""
        return self._current(time.monotonic())[0]

    def reason(self) -> str:
        """``""`` when the verdict is stable, else the ``margin:...`` reason to hold."""
        now = time.monotonic()
        v, age, source = self._current(now)
        if v is not None:
            # the outgrown ages are judged by the checking thread, not on the loop's tick
            return v.explain(self.robot_id or "") or self._outdated_why
        if age is not None:  # heard once, but not lately
            return f"{MARGIN}:stale {source} {age:.1f} s"
        if source and source != self.robot_id:
            return f"{MARGIN}:no verdict yet from {source}"
        return f"{MARGIN}:no verdict yet"

    def diag(self) -> dict[str, Any]:
        """The diag's ``margin`` map (docs/reference.md)."""
        now = time.monotonic()
        v, age, source = self._current(now)
        return {
            "arming": self.mode,
            "stable": None if v is None else v.stable,
            "delay_scale_margin": None if v is None else v.delay_scale_margin,
            "reason": "" if self.mode == "off" else self.reason(),
            "verdicts": self.computed,
            "elected": self._leader if self.mode != "off" else None,
            "computed_by": None if v is None else (v.computed_by or source),
            "basis": None if v is None else v.basis,
            "verdict_age_s": None if age is None or v is None else round(age, 2),
        }

    # -- lifecycle -----------------------------------------------------------------------

    def start(self, publish: Callable[[FleetVerdict], None] | None = None) -> MarginWatch:
        """Start the checking thread, and the worker process on the first robots of the
        order. Call it before the robot moves: starting a process mid-run stalled an
        agent's loop for half a second."""
        if self.mode == "off":
            return self
        self._publish = publish
        self._started = time.monotonic()
        if self.rank < STANDBY:
            self._ensure_pool()
        self._runner.start()
        return self

    def _ensure_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                1,
                mp_context=get_context("spawn"),
                initializer=_worker,
                initargs=(os.getpid(),),
            )
            self._pool.submit(_warm)
        return self._pool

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

    # -- the measured ages ---------------------------------------------------------------

    def current_delays(self) -> tuple[dict[tuple[str, str], float], tuple[tuple[str, str], ...]]:
        """The rounded-up fresh ages at use (s), and the links without a fresh one."""
        now = time.monotonic()
        with self._lock:
            ages = {
                k: _link_age([a for _, a in q])
                for k, q in self._ages.items()
                if len(q) >= MIN_SAMPLES and now - q[-1][0] <= STALE_S
            }
        fresh = {k: quantize_up(a + CELL_FLOOR_S) - CELL_FLOOR_S for k, a in ages.items()}
        missing = tuple(k for k in self.links if k not in fresh)
        return fresh, missing

    def _outgrowing(self, v: MarginVerdict, ages: dict[tuple[str, str], float]
                    ) -> tuple[tuple[str, str], float, float] | None:
        """A link whose fresh age at use (rounded up, as the elected agent judges them) is
        above the one ``v`` judged it at, with both ages; None when ``v`` covers them all
        (or judged no measured ages). ``ages``: :meth:`current_delays`'s."""
        if v.basis != "measured" or v.missing or not v.delays:
            return None
        for k, age in ages.items():
            judged = v.delays.get(k)
            # 1e-4: the judged delays on the wire are rounded to the µs
            if judged is not None and age > (judged + self._half_period) * (1 + 1e-4):
                return k, age, judged + self._half_period
        return None

    def _watch_outgrown(self, now: float, ages: dict[tuple[str, str], float]) -> None:
        """The checking thread: the reason to hold once the verdict gone by is outdated
        (``margin:outdated ...``): it is stable, but some age has been above the one it
        judged, with no verdict computed since, for :data:`OUTDATED_S`."""
        v, age, _source = self._current(now)
        over = None if v is None or not v.stable else self._outgrowing(v, ages)
        if v is None or age is None or over is None:
            self._outgrown_since, self._outdated_why = None, ""
            return
        if self._outgrown_since is None:
            self._outgrown_since = now
        # a verdict computed after the ages outgrew the last one judged older ages still
        # (the elected agent's may lag by a cell): it restarts the wait
        since = max(self._outgrown_since, now - age)
        if now - since < OUTDATED_S:
            self._outdated_why = ""
            return
        (src, dst), at_use, judged = over
        self._outdated_why = (f"{MARGIN}:outdated {src}->{dst} age {at_use * 1e3:.0f} ms, "
                              f"judged at {judged * 1e3:.0f} ms, for {now - since:.0f} s")

    @staticmethod
    def _needs_verdict(
        ages: dict[tuple[str, str], float], last: dict[tuple[str, str], float] | None
    ) -> bool:
        """A new verdict when some age rose to a higher cell or fell by more than two
        (the ages jitter across cell borders all the time, and each verdict costs a
        burst of CPU; an age that fell a little leaves a verdict for larger ones)."""
        if last is None:
            return True
        # 1e-4: the ages a verdict heard on the wire was for are rounded to the µs
        up = any(ages[k] > last.get(k, 0.0) * (1 + 1e-4) for k in ages)
        down = any(ages[k] < last.get(k, 0.0) / GRID_RATIO**2 * (1 - 1e-4) for k in ages)
        return up or down

    # -- the checking thread -------------------------------------------------------------

    def _elect(self, now: float) -> str | None:
        if self.robot_id is None:
            return None
        for rid in self.order:
            if rid == self.robot_id:
                return rid
            if self._alive(rid):
                self._down_since.pop(rid, None)
                self._seen_alive.add(rid)
                return rid
            if rid not in self._seen_alive:
                since, wait = self._started, SETTLE_S  # it may still be starting
            else:
                since, wait = self._down_since.setdefault(rid, now), TAKEOVER_S
            if now - since < wait:
                return rid  # not yet: it may still come (back)
        return self.robot_id

    def _run(self) -> None:
        job = _Job()
        was: bool | None = None
        last_pub = -math.inf
        while not self._runner.stop_event.wait(_CHECK_S):
            now = time.monotonic()
            leader = self._elect(now)
            if leader != self._leader and self.robot_id is not None:
                log.info("%s: the delay-margin verdict is computed by %s", self.robot_id, leader)
                if leader == self.robot_id:
                    self._adopt(job, now)
            self._leader = leader
            # once per check: the elected agent judges these, every agent checks its
            # verdict against them
            ages, missing = self.current_delays()
            if self.elected():
                changed = self._lead(job, now, ages, missing)
                if self._publish is not None and (changed or now - last_pub >= VERDICT_PERIOD_S):
                    self._send(now)
                    last_pub = now
            else:
                job.drop_if_done()
            self._watch_outgrown(now, ages)
            v = self.verdict()
            stable = None if v is None else v.stable
            if stable is not None and stable != was:
                assert v is not None
                then = ("the robot holds (arming strict)" if self.mode == "strict"
                        else "warning only")
                who = f"{self.robot_id}: " if self.robot_id else ""
                if stable is False:
                    log.warning("%sdelay margin lost: %s; %s", who,
                                v.explain(self.robot_id or ""), then)
                elif was is False:
                    grow = v.delay_scale_margin or 0.0
                    log.warning("%sdelay margin regained (delays may grow x%.2f%s)", who, grow,
                                " or more" if grow >= MARGIN_CAP else "")
                was = stable

    def _adopt(self, job: _Job, now: float) -> None:
        """Newly elected: go on with the freshest verdict heard (module doc)."""
        with self._lock:
            heard = [h for h in self._heard.values() if now - h[2] <= VERDICT_STALE_S]
        if not heard:
            return
        v, mv, rx = max(heard, key=lambda h: h[2] - h[0].age_s)
        computed = rx - v.age_s
        with self._lock:
            self._local = _Local(mv, computed)
            self._local_checked = now
        job.last_basis = v.basis
        job.measured_once = job.measured_once or v.basis == "measured"
        job.last = None if mv.missing else {
            k: d + self._half_period for k, d in mv.delays.items()}
        job.last_start = computed

    def _lead(self, job: _Job, now: float, ages: dict[tuple[str, str], float],
              missing: tuple[tuple[str, str], ...]) -> bool:
        """One check as the elected agent on this check's :meth:`current_delays`; True
        when the verdict changed."""
        job.measured_once = job.measured_once or not missing
        changed = False
        if job.pending is not None and job.pending.done():
            try:
                stable, margin, root = job.pending.result()
            except Exception:
                log.exception("the margin verdict failed")
                stable, margin, root = False, 0.0, None
            self.computed += 1
            self.durations_s.append(now - job.pending_at)
            self._set_local(MarginVerdict(stable, margin, job.pending_delays, (),
                                          job.pending_basis, self.robot_id or "", root),
                            job.pending_at)
            job.pending = None
            changed = True
        if missing and job.measured_once:
            v = MarginVerdict(None, None, {}, missing, "measured", self.robot_id or "")
            with self._lock:
                old = self._local
            if old is None or old.verdict.missing != missing:
                self._set_local(v, now)
                changed = True
            job.last, job.last_basis = None, "measured"
        else:
            basis: Basis = "configured" if missing else "measured"
            due = (
                basis != job.last_basis
                or (basis == "measured" and (
                    self._needs_verdict(ages, job.last) or now - job.last_start >= REFRESH_S))
            )
            first = job.last_basis is None or (basis == "measured" and job.last_basis != basis)
            if (due and job.pending is None
                    and (first or now - job.last_start >= MIN_INTERVAL_S)):
                pool = self._ensure_pool()
                try:
                    if basis == "configured":
                        job.submit(pool, self.cfg, None, dict(self._configured), basis, now)
                    else:
                        delays = {k: max(0.0, a - self._half_period) for k, a in ages.items()}
                        job.submit(pool, self.cfg, ages, delays, basis, now)
                        job.last = ages
                    job.last_basis = basis
                except BrokenProcessPool:
                    # the worker died (killed, out of memory): a new one next time
                    log.warning("the verdict worker process died; starting another")
                    self._pool = None
        with self._lock:
            self._local_checked = now
        return changed

    def _set_local(self, v: MarginVerdict, computed_mono: float) -> None:
        with self._lock:
            self._local = _Local(v, computed_mono)

    def _send(self, now: float) -> None:
        with self._lock:
            local = self._local
        if local is None or self.robot_id is None or self._publish is None:
            return
        v = local.verdict
        self._seq += 1
        msg = FleetVerdict(
            id=self.robot_id,
            seq=self._seq,
            t_ns=time.time_ns(),
            basis=v.basis,
            stable=None if v.missing else v.stable,
            delay_scale_margin=v.delay_scale_margin,
            rightmost_real=v.rightmost_real,
            computed_by=v.computed_by or self.robot_id,
            age_s=now - local.computed_mono,
            verdicts=self.computed,
            delays=tuple((a, b, d) for (a, b), d in v.delays.items()),
            missing=v.missing,
        )
        try:
            self._publish(msg)
        except (zenoh.ZError, RuntimeError) as exc:  # the bus closing under us
            log.debug("verdict not sent: %s", exc)


class _Job:
    """The elected agent's bookkeeping: what was judged last, and the verdict in the
    worker."""

    def __init__(self) -> None:
        self.pending: Future[tuple[bool | None, float | None, float | None]] | None = None
        self.pending_at = 0.0
        self.pending_delays: dict[tuple[str, str], float] = {}
        self.pending_basis: Basis = "measured"
        self.last: dict[tuple[str, str], float] | None = None  # the ages judged last
        self.last_basis: Basis | None = None
        self.last_start = -math.inf
        self.measured_once = False

    def submit(
        self,
        pool: ProcessPoolExecutor,
        cfg: FleetConfig,
        ages: dict[tuple[str, str], float] | None,
        delays: dict[tuple[str, str], float],
        basis: Basis,
        now: float,
    ) -> None:
        self.pending = pool.submit(_verdict_job, cfg, ages)
        self.pending_at = now
        self.pending_delays = delays
        self.pending_basis = basis
        self.last_start = now

    def drop_if_done(self) -> None:
        """Not elected: a verdict still in the worker is left to finish, unused."""
        if self.pending is not None and self.pending.done():
            self.pending = None
            self.last_basis = None
