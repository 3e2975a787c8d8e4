"""``fleet monitor``: the running fleet, live: each link's share of the stability margin,
the formation error, every robot's safety and arming state.

:class:`FleetMonitor` joins the fleet as a tool (a :class:`~fleet.net.bus.Bus` without a
robot id: it publishes nothing), keeps the latest diag (``<prefix>/<id>/diag``, once a
second, :mod:`fleet.net.diag`) and the latest pose (``<prefix>/<id>/pose``, ~10 Hz) of every
robot, and once a second, in its own thread (never in a Zenoh callback: the as-built
verdict is ~0.4 s of CPU for 4 robots, more for large fleets), judges the fleet's
measured delays with :func:`fleet.analysis.margin.analyze_measured`, as ``fleet ping`` and
``fleet demo`` do. :meth:`FleetMonitor.snapshot` is everything as one JSON-able dict
(``fleet monitor --json``); :func:`render` and :func:`one_line` draw it.

The delays. Each agent's diag carries, per in-link j -> i, ``age_ms``: the mean age at
use of j's States over the last second, and ``tau_ms``: the largest age plus the agent's
own step time (p99), the effective delay the agents' arming check judges
(:mod:`fleet.runtime.arming`). The verdict here takes the mean age as an age at use (the
transport delay is it less half a period: ``delay_ms``) on the loop as built, and is
judged again only when some link's age moves by :data:`REJUDGE_S`. A link is
*unmeasured* until its receiver has reported an age, and again when the receiver's last
diag is older than :data:`STALE_S`; while any link is unmeasured the verdict is unknown
(``stable`` null), as strict arming counts it.

The share of the margin, per link. The verdict gives ``delay_scale_margin`` s for the
measured vector of delays: every delay may grow by the same factor s before the fleet
is unstable, so each link's delay tau_ij is the fraction 1/s of its value at the
stability boundary along that ray, tau_ij / (s tau_ij). That exact *share* = 1/s is
therefore the same on every link: it is the fleet's, and it is what the verdict line
shows. What it cannot say is which link uses the margin up. For that each link also
carries ``uniform_share`` = tau_ij / exact_tau_max, exact_tau_max being the exact margin
if every link had one and the same delay (``fleet analyze``'s, from the same report; it
depends on the graph and the gains only): the share of the margin this link would use
were every link as slow as it is. It is a heuristic for a heterogeneous fleet (the paper's
physical experiment is stable with delays up to 182 ms against a uniform margin of 158
ms), so neither number alone colours a link: a link is coloured by
``max(share, uniform_share)`` (``colour_share``), green below :data:`YELLOW_AT` (0.7),
yellow below 1, red from 1 up. A link is thus never shown greener than the fleet's exact
verdict, and among the links of one fleet the slow ones stand out. Unmeasured links are
``"unknown"``; while the verdict is unknown the measured ones are coloured by their
``uniform_share`` alone. A fleet unstable at any delay (s = 0, or no spanning tree) is
red on every link. The verdict is recomputed every second (and at once when the last
unmeasured link gets its delay), so the shares may be up to a second older than the
``tau_ms`` shown next to them; ages that moved less than :data:`REJUDGE_S` are not
judged again.

Hostile input is ignored, never used: a diag that is not a map or has no string id
(dropped by the bus), one whose id is not the robot of its key or not in the fleet, and
a tau that is not a finite number in [0, :data:`MAX_TAU_MS`] (counted in the snapshot's
``drops``).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self

import numpy as np
import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from firmware_iface.threads import ThreadRunner
from fleet.analysis.formation import formation_error, velocity_spread
from fleet.config import FleetConfig
from fleet.control.holds import describe
from fleet.net.bus import Bus
from fleet.net.messages import State

__all__ = [
    "MAX_TAU_MS",
    "RED_AT",
    "STALE_S",
    "YELLOW_AT",
    "FleetMonitor",
    "colour_of",
    "one_line",
    "render",
    "wait_complete",
    "watch",
]

log = logging.getLogger(__name__)

YELLOW_AT = 0.7
RED_AT = 1.0
VERDICT_EVERY_S = 1.0
STALE_S = 5.0  # a robot's diag older than this: its in-links are unmeasured again
MAX_TAU_MS = 10_000.0  # a "delay" over 10 s is not one (agents hold at 0.5 s): dropped
_TEXT_MAX = 120  # strings from the bus are cut to this


def colour_of(share: float | None) -> str:
    """``green`` below :data:`YELLOW_AT`, ``yellow`` below :data:`RED_AT`, else ``red``;
    ``unknown`` without a share."""
    if share is None:
        return "unknown"
    if share < YELLOW_AT:
        return "green"
    return "yellow" if share < RED_AT else "red"


def _num(x: object) -> float | None:
    """A finite number from the bus, or None (bools are not numbers here)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _text(x: object) -> str:
    return x[:_TEXT_MAX] if isinstance(x, str) else ""


def _get(d: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    v = d.get(key)
    return v if isinstance(v, Mapping) else {}


def _r(x: float | None, digits: int = 3) -> float | None:
    return None if x is None else round(x, digits)


@dataclass
class _RobotDiag:
    """What the monitor keeps of one robot's latest diag, checked."""

    rx_mono: float
    taus_s: dict[str, float]  # in-neighbour -> tau (s)
    ages_s: dict[str, float]  # in-neighbour -> mean age at use over a second (s)
    driving: bool | None
    reason: str
    stops: int | None
    arming: dict[str, Any]
    jitter_p99_ms: float | None
    processing_p99_ms: float | None
    why: str = ""  # the reason in words (the agent's ``safety.why``)
    drove: bool | None = None  # whether it has driven since its loop began


# A verdict is judged again only when some link's age at use has moved by this much
# since: the mean age wanders by a fraction of a millisecond from second to second, and
# the as-built verdict costs about 0.4 s of CPU for 4 robots.
REJUDGE_S = 1e-3


def _same_delays(a: Mapping[tuple[str, str], float], b: Mapping[tuple[str, str], float]) -> bool:
    return a.keys() == b.keys() and all(abs(a[k] - b[k]) < REJUDGE_S for k in a)


@dataclass
class _Verdict:
    stable: bool | None = None
    delay_scale_margin: float | None = None
    rightmost_real: float | None = None
    unmeasured: tuple[tuple[str, str], ...] = ()
    for_tau_s: dict[tuple[str, str], float] = field(default_factory=dict)
    computed_mono: float | None = None
    reason: str = "no verdict yet"


class FleetMonitor:
    """The live picture of a running fleet (module doc). Thread-safe.

    ``FleetMonitor(cfg, zconf).start()`` opens a tool session with ``zconf`` (or uses
    ``bus``, already open, which the caller then closes), subscribes to every robot's
    diag and pose and starts the verdict thread; :meth:`stop` ends both (also as a
    context manager). :meth:`update_verdict` judges the current delays at once.
    """

    def __init__(
        self,
        cfg: FleetConfig,
        zconf: zenoh.Config | None = None,
        *,
        bus: Bus | None = None,
        clock: Callable[[], float] = time.monotonic,
        verdict_nice: int = 0,
        verdict_every_s: float = VERDICT_EVERY_S,
    ) -> None:
        if (zconf is None) == (bus is None):
            raise ValueError("give a Zenoh config or an open bus, not both")
        from fleet.analysis.analyze import analyze

        self.cfg = cfg
        self._zconf = zconf
        self._bus = bus
        self._own_bus = bus is None
        self._clock = clock
        # the verdict thread's niceness (fleet.ops.live_view sets it where the monitor
        # shares the fleet's computer: the verdict then takes only CPU the fleet leaves)
        self.verdict_nice = verdict_nice
        # how often moved ages are judged again (the first verdict on measured ages comes
        # at once): each is ~0.4 s of CPU for the physical experiment
        self.verdict_every_s = verdict_every_s
        self.ids = cfg.robot_ids
        self.links = tuple((d.source, d.target) for d in cfg.directed_links())
        self.configured = {(d.source, d.target): d.delay for d in cfg.directed_links()}
        self._in = {i: {j for j, t in self.links if t == i} for i in self.ids}
        self.offsets = np.array([r.offset for r in cfg.robots], dtype=float)
        # the uniform-delay margin depends on the graph and gains only, not the delays
        base = analyze(cfg, plant="ideal")
        self.spanning_tree = bool(base["spanning_tree"])
        self.exact_tau_max: float | None = base["exact_tau_max"]
        self._lock = threading.Lock()
        self._compute_lock = threading.Lock()
        self._diags: dict[str, _RobotDiag] = {}
        self._poses: dict[str, tuple[State, float]] = {}
        self._drops: dict[str, int] = {}
        self._counts: dict[str, int] = {}  # diags accepted per robot
        self._verdict = _Verdict()
        self.verdicts = 0
        # called, on the Zenoh thread, with each accepted pose and diag (fleet.ops.live_view:
        # a tap must only hand the message on, never block)
        self.pose_taps: list[Callable[[State], None]] = []
        self.diag_taps: list[Callable[[str, Mapping[str, Any]], None]] = []
        self._runner = ThreadRunner(
            "fleet-monitor", self._run, what="monitor verdict thread", logger=log
        )
        self.started_mono = clock()

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> Self:
        if self._bus is None:
            assert self._zconf is not None
            self._bus = Bus(self.cfg.key_prefix, None, self._zconf).open()
        try:
            self._bus.subscribe_diag(self.on_diag)
            self._bus.subscribe_states(self.on_pose, frozenset(self.ids), kind="pose")
        except BaseException:
            self.stop()
            raise
        self.started_mono = self._clock()
        self._runner.start()
        return self

    def stop(self) -> None:
        """End the verdict thread (re-raising its crash) and close the bus it opened."""
        try:
            self._runner.stop(10.0)
        finally:
            if self._own_bus and self._bus is not None:
                self._bus.close()
                self._bus = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- input (Zenoh threads) ---------------------------------------------------------

    def _count(self, reason: str) -> None:
        self._drops[reason] = self._drops.get(reason, 0) + 1

    def on_diag(self, robot: str, diag: Mapping[str, Any]) -> None:
        """Keep ``robot``'s diag (decoded, from its key) after checking what is used."""
        now = self._clock()
        with self._lock:
            if robot not in self._in:
                self._count("not_in_fleet")
                return
            if diag.get("id") != robot:
                self._count("key_mismatch")
                return
            taus: dict[str, float] = {}
            ages: dict[str, float] = {}
            for j, nb in _get(diag, "neighbours").items():
                if j not in self._in[robot] or not isinstance(nb, Mapping):
                    continue
                for key, into in (("tau_ms", taus), ("age_ms", ages)):
                    raw = nb.get(key)
                    if raw is None:
                        continue  # not measured yet
                    value = _num(raw)
                    if value is None or not 0.0 <= value <= MAX_TAU_MS:
                        self._count("bad_tau")
                        continue
                    into[j] = value / 1e3
            self._counts[robot] = self._counts.get(robot, 0) + 1
            safety, margin = _get(diag, "safety"), _get(diag, "margin")
            driving = safety.get("driving")
            stops = safety.get("stops")
            mode = margin.get("arming")
            stable = margin.get("stable")
            self._diags[robot] = _RobotDiag(
                rx_mono=now,
                taus_s=taus,
                ages_s=ages,
                driving=driving if isinstance(driving, bool) else None,
                reason=_text(safety.get("reason")),
                stops=stops if isinstance(stops, int) and not isinstance(stops, bool) else None,
                arming={
                    "mode": mode if mode in ("strict", "warn", "off") else None,
                    "stable": stable if isinstance(stable, bool) else None,
                    "delay_scale_margin": _num(margin.get("delay_scale_margin")),
                    "reason": _text(margin.get("reason")),
                },
                jitter_p99_ms=_num(_get(_get(diag, "loop"), "jitter_ms").get("p99")),
                processing_p99_ms=_num(_get(diag, "processing_ms").get("p99")),
                why=_text(safety.get("why")) or describe(_text(safety.get("reason"))),
                drove=drove if isinstance(drove := safety.get("drove"), bool) else None,
            )
        for tap in self.diag_taps:
            tap(robot, diag)

    def on_pose(self, state: State) -> None:
        with self._lock:
            self._poses[state.id] = (state, self._clock())
        for tap in self.pose_taps:
            tap(state)

    # -- the verdict -------------------------------------------------------------------

    def measured(self) -> tuple[dict[tuple[str, str], float], tuple[tuple[str, str], ...]]:
        """The fresh tau (s) of every measured link, and the links without one."""
        now = self._clock()
        with self._lock:
            taus: dict[tuple[str, str], float] = {}
            for i, d in self._diags.items():
                if now - d.rx_mono <= STALE_S:
                    taus.update({(j, i): t for j, t in d.taus_s.items()})
        return taus, tuple(k for k in self.links if k not in taus)

    def measured_ages(self) -> tuple[dict[tuple[str, str], float],
                                     tuple[tuple[str, str], ...]]:
        """The fresh mean age at use (s) of every measured link, and the links without
        one: the verdict's input (:func:`fleet.analysis.margin.transport_delays`)."""
        now = self._clock()
        with self._lock:
            ages: dict[tuple[str, str], float] = {}
            for i, d in self._diags.items():
                if now - d.rx_mono <= STALE_S:
                    ages.update({(j, i): a for j, a in d.ages_s.items()})
        return ages, tuple(k for k in self.links if k not in ages)

    def silent(self, min_diags: int = 1) -> list[str]:
        """The robots not heard from (fewer than ``min_diags`` diags yet, or none for
        :data:`STALE_S`)."""
        now = self._clock()
        with self._lock:
            return [r for r in self.ids
                    if self._counts.get(r, 0) < min_diags or now - self._diags[r].rx_mono > STALE_S]

    def update_verdict(self) -> None:
        """Judge the current measured delays now (the thread does this every second)."""
        from fleet.analysis.margin import analyze_measured

        with self._compute_lock:
            taus, missing = self.measured_ages()
            now = self._clock()
            if missing:
                src, dst = missing[0]
                v = _Verdict(unmeasured=missing, for_tau_s=taus, computed_mono=now,
                             reason=f"{len(missing)} link(s) unmeasured, first {src}->{dst}")
            elif not self.spanning_tree:
                v = _Verdict(stable=False, for_tau_s=taus, computed_mono=now,
                             reason="no spanning tree: the fleet never agrees")
            else:
                with self._lock:
                    last = self._verdict
                if last.stable is not None and _same_delays(last.for_tau_s, taus):
                    # kept for the ages it judged, so that a slow drift is judged again
                    v = _Verdict(last.stable, last.delay_scale_margin, last.rightmost_real,
                                 (), last.for_tau_s, now, last.reason)
                else:
                    try:
                        d = analyze_measured(self.cfg, taus, "age_at_use")["delays"]
                        s = _num(d.get("delay_scale_margin"))
                        stable = d.get("stable")
                        v = _Verdict(
                            stable=bool(stable) if stable is not None else None,
                            delay_scale_margin=s,
                            rightmost_real=_num(d.get("rightmost_real")),
                            for_tau_s=taus,
                            computed_mono=now,
                            reason="" if stable else "the measured delays are over the margin",
                        )
                    except Exception as exc:  # a verdict failing must not end the monitor
                        log.exception("the verdict failed")
                        v = _Verdict(stable=None, for_tau_s=taus, computed_mono=now,
                                     reason=f"verdict failed: {type(exc).__name__}: {exc}")
                    self.verdicts += 1
            with self._lock:
                self._verdict = v

    def _run(self) -> None:
        if self.verdict_nice:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.verdict_nice)
        last = -math.inf
        while not self._runner.stop_event.wait(0.1):
            now = self._clock()
            with self._lock:
                waiting = bool(self._verdict.unmeasured) or self._verdict.computed_mono is None
            # every verdict_every_s, and at once when the last unmeasured link gets its delay
            if now - last >= self.verdict_every_s or (waiting and not self.measured_ages()[1]):
                last = now
                try:
                    self.update_verdict()
                except Exception:
                    log.exception("monitor verdict thread")

    # -- the picture -------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything, JSON-able: ``robots``, ``links``, ``formation``, ``verdict``,
        ``silent``, ``drops`` (module doc for the shares)."""
        now = self._clock()
        taus, _ = self.measured()
        ages, missing = self.measured_ages()
        half_period = 0.5 / self.cfg.fleet.rate_hz
        with self._lock:
            v = self._verdict
            diags = dict(self._diags)
            poses = dict(self._poses)
            drops = dict(self._drops)
        if self._bus is not None:
            for k, n in self._bus.drops().items():
                drops[k] = drops.get(k, 0) + n
        s = v.delay_scale_margin
        share = None
        if v.stable is not None and s is not None:
            share = round(1.0 / s, 4) if s > 0 else None
        unstable_any = v.stable is False and share is None  # s = 0: unstable at any delay
        etm = self.exact_tau_max
        links = []
        for src, dst in self.links:
            tau = taus.get((src, dst))
            uniform = None if tau is None or not etm else round(tau / etm, 4)
            if tau is None:
                cshare = None
            elif unstable_any:
                cshare = math.inf
            else:
                cshare = max(x for x in (share, uniform, 0.0) if x is not None)
            links.append({
                "from": src,
                "to": dst,
                "configured_s": self.configured[(src, dst)],
                "tau_ms": None if tau is None else round(tau * 1e3, 3),
                "age_ms": None if (a := ages.get((src, dst))) is None else round(a * 1e3, 3),
                # the transport delay the verdict judged: the age less the mean wait for
                # the receiver's tick (fleet.analysis.margin)
                "delay_ms": None if a is None else round(max(0.0, a - half_period) * 1e3, 3),
                "share": share if tau is not None else None,
                "uniform_share": uniform,
                "colour_share": None if cshare is None or math.isinf(cshare) else cshare,
                "colour": "red" if cshare is not None and math.isinf(cshare)
                else colour_of(cshare),
            })
        robots: dict[str, Any] = {}
        for rid in self.ids:
            d, p = diags.get(rid), poses.get(rid)
            if d is None:
                state = "silent"
            elif now - d.rx_mono > STALE_S:
                state = "stale"
            else:
                state = "driving" if d.driving else "hold"
            robots[rid] = {
                "pos": None if p is None else [round(x, 4) for x in p[0].pos],
                "vel": None if p is None else [round(x, 4) for x in p[0].vel],
                "state": state,
                "reason": "" if d is None else d.reason,
                "why": "" if d is None else d.why,
                "drove": None if d is None else d.drove,
                "safety_stops": None if d is None else d.stops,
                "arming": None if d is None else dict(d.arming),
                "jitter_p99_ms": None if d is None else d.jitter_p99_ms,
                "processing_p99_ms": None if d is None else d.processing_p99_ms,
                "diag_age_s": None if d is None else round(now - d.rx_mono, 3),
                "pose_age_s": None if p is None else round(now - p[1], 3),
            }
        # the formation from fresh poses only (a pose older than STALE_S is missing)
        formation: dict[str, Any] = {"error_m": None, "velocity_spread_mps": None,
                                     "missing": [r for r in self.ids if r not in poses
                                                 or now - poses[r][1] > STALE_S]}
        if not formation["missing"]:
            pos = np.array([[poses[r][0].pos for r in self.ids]], dtype=float)
            vel = np.array([[poses[r][0].vel for r in self.ids]], dtype=float)
            formation["error_m"] = _r(float(formation_error(pos, self.offsets)[0]), 4)
            formation["velocity_spread_mps"] = _r(float(velocity_spread(vel)[0]), 4)
        verdict = {
            "stable": v.stable,
            "delay_input": "age_at_use",
            "plant": "as_built",
            "delay_scale_margin": _r(s, 4),
            "share": share,
            "exact_tau_max": _r(etm, 5),
            "rightmost_real": _r(v.rightmost_real, 4),
            "colour": "red" if unstable_any else colour_of(share) if v.stable is not None
            else "unknown",
            "unmeasured": [f"{a}->{b}" for a, b in (v.unmeasured if v.unmeasured else ())],
            "reason": v.reason,
            "age_s": None if v.computed_mono is None else round(now - v.computed_mono, 3),
            "verdicts": self.verdicts,
            # the ages this verdict judged: the links' ages above are newer by up to a
            # second, and an age that moved less than REJUDGE_S is not judged again
            "judged": [{"from": a, "to": b, "age_ms": round(t * 1e3, 3)}
                       for (a, b), t in sorted(v.for_tau_s.items())],
        }
        return {
            "fleet": self.cfg.fleet.name,
            "prefix": self.cfg.key_prefix,
            "t_ns": time.time_ns(),
            "uptime_s": round(now - self.started_mono, 3),
            "robots": robots,
            "links": links,
            "formation": formation,
            "verdict": verdict,
            "silent": [r for r, x in robots.items() if x["state"] in ("silent", "stale")],
            "unmeasured": [f"{a}->{b}" for a, b in missing],
            "drops": drops,
        }


def wait_complete(
    monitor: FleetMonitor, timeout_s: float, *, min_diags: int = 2, poll_s: float = 0.1
) -> bool:
    """Wait until every robot has sent ``min_diags`` diags and every link is measured
    (then judge them at once: the verdict is for those delays); False at ``timeout_s``.

    Two by default: a robot's first diag covers the second in which the monitor joined,
    and its joining (a new session on every agent, the tool's own start-up on a shared
    CPU) shows in the ages at use of that second."""
    deadline = time.monotonic() + timeout_s
    while True:
        if not monitor.silent(min_diags) and not monitor.measured()[1]:
            monitor.update_verdict()
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


# -- drawing -------------------------------------------------------------------------------

_STYLE = {"green": "green", "yellow": "yellow", "red": "bold red", "unknown": "dim"}


def _f(x: Any, fmt: str, none: str = "-") -> str:
    return none if not isinstance(x, int | float) else format(x, fmt)


def verdict_text(snap: Mapping[str, Any]) -> Text:
    v = snap["verdict"]
    style = _STYLE[v["colour"]]
    t = Text("fleet verdict: ", style="bold")
    etm = v["exact_tau_max"]
    if v["stable"] is None:
        t.append(f"unknown ({v['reason']})", style="dim")
    elif v["stable"]:
        t.append("stable", style=style)
        t.append(f": every delay may grow x{_f(v['delay_scale_margin'], '.2f')} "
                 f"(share {_f(v['share'], '.2f')} of the margin)")
    else:
        t.append("NOT STABLE", style="bold red")
        s = v["delay_scale_margin"]
        t.append(f": the delays are x{1 / s:.2f} over the margin" if isinstance(s, float)
                 and s > 0 else f": {v['reason']}")
    if etm is not None:
        t.append(f"   uniform margin {etm * 1e3:.1f} ms", style="dim")
    return t


def render(snap: Mapping[str, Any], title: str = "fleet monitor") -> Group:
    """The robots table, the links table, the verdict line and the formation error."""
    head = Text(f"{title}: {snap['fleet']} ({snap['prefix']})   {snap['uptime_s']:.0f} s",
                style="bold")
    form = snap["formation"]
    if form["error_m"] is not None:
        head.append(f"   formation error {form['error_m'] * 100:5.1f} cm   velocity spread "
                    f"{form['velocity_spread_mps'] * 100:4.1f} cm/s (estimates)")
    else:
        head.append(f"   formation: no fresh pose from {', '.join(form['missing'])}", style="dim")
    rt = Table(title="robots", expand=False)
    for col in ("robot", "state", "x (m)", "y (m)", "arming", "jitter p99 (ms)",
                "step p99 (ms)", "seen (s ago)"):
        rt.add_column(col, justify="right" if "(" in col else "left")
    for rid, r in snap["robots"].items():
        if r["state"] == "driving":
            what = Text("driving", style="green")
        elif r["state"] == "hold":
            why = r.get("why") or r["reason"] or "?"
            waits = r.get("drove") is False  # it never drove yet
            what = Text(why if waits and why.startswith("waiting") else
                        f"{'waiting' if waits else 'hold'}: {why}", style="yellow")
        else:
            what = Text(r["state"], style="dim")
        arm = r["arming"]
        if arm is None:
            arming = Text("-", style="dim")
        else:
            ok = arm["stable"]
            arming = Text(
                f"{arm['mode'] or '?'}: "
                + ("stable" if ok else "unknown" if ok is None else "not stable"),
                style="green" if ok else "dim" if ok is None else "red",
            )
        pos = r["pos"] or [None, None]
        seen = r["diag_age_s"]
        rt.add_row(rid, what, _f(pos[0], ".3f"), _f(pos[1], ".3f"), arming,
                   _f(r["jitter_p99_ms"], ".1f"), _f(r["processing_p99_ms"], ".2f"),
                   Text(_f(seen, ".1f"), style="red" if r["state"] == "stale" else ""))
    lt = Table(title="links (colour: max of the fleet's share 1/s and tau / uniform margin)",
               expand=False)
    for col in ("link", "configured (ms)", "tau (ms)", "share", "tau/uniform"):
        lt.add_column(col, justify="right")
    for lk in snap["links"]:
        style = _STYLE[lk["colour"]]
        lt.add_row(
            Text(f"{lk['from']} -> {lk['to']}", style=style),
            f"{lk['configured_s'] * 1e3:.1f}",
            Text(_f(lk["tau_ms"], ".1f", "unmeasured"), style=style),
            _f(lk["share"], ".2f"),
            Text(_f(lk["uniform_share"], ".2f"), style=style),
        )
    return Group(head, rt, lt, verdict_text(snap))


def one_line(snap: Mapping[str, Any]) -> str:
    """The picture in one line (stderr not a terminal)."""
    robots = snap["robots"].values()
    driving = sum(1 for r in robots if r["state"] == "driving")
    text = f"{snap['uptime_s']:5.1f} s: {driving}/{len(snap['robots'])} driving"
    if snap["silent"]:
        text += f", silent {','.join(snap['silent'])}"
    err = snap["formation"]["error_m"]
    if err is not None:
        text += f", formation error {err * 100:.1f} cm (est.)"
    taus = [lk["tau_ms"] for lk in snap["links"] if lk["tau_ms"] is not None]
    if taus:
        text += f", tau {min(taus):.0f}-{max(taus):.0f} ms"
    return text + ", " + verdict_text(snap).plain


def watch(
    monitor: FleetMonitor,
    console: Console,
    duration_s: float | None,
    refresh_s: float = 0.5,
) -> tuple[dict[str, Any], bool]:
    """Show the fleet on ``console`` (rich Live on a terminal, else a line a second)
    for ``duration_s`` (None: until Ctrl-C); returns the last snapshot and whether
    Ctrl-C ended it."""
    started = time.monotonic()
    interrupted = False
    snap = monitor.snapshot()
    live_ok = console.is_terminal
    try:
        if live_ok:
            with Live(render(snap), console=console, refresh_per_second=4,
                      transient=False) as live:
                while duration_s is None or time.monotonic() - started < duration_s:
                    time.sleep(refresh_s)
                    snap = monitor.snapshot()
                    live.update(render(snap))
        else:
            next_line = started + 1.0
            while duration_s is None or time.monotonic() - started < duration_s:
                time.sleep(min(refresh_s, max(0.0, next_line - time.monotonic())))
                snap = monitor.snapshot()
                if time.monotonic() >= next_line:
                    next_line += 1.0
                    console.print(one_line(snap), highlight=False, markup=False,
                                  soft_wrap=True)
    except KeyboardInterrupt:
        interrupted = True
    snap = monitor.snapshot()
    return snap, interrupted
