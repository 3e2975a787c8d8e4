"""``fleet demo``: a whole fleet on emulated hardware, watched live, summed up, drawn.

:func:`run_demo` starts a :class:`~fleet.ops.launch.LocalFleet` (emulator, netem proxies
with the config's link delays, one ``fleet agent`` process per robot), joins its Zenoh
network as an observer (a session that publishes nothing), waits for every agent's
liveliness token, writes ``endpoints.json``, then runs for ``duration_s`` showing each
robot's estimated position, hold state and link ages. At the end (or on Ctrl-C) it
stops every process and judges the run on the emulator's ground truth
(:mod:`fleet.analysis.formation`), writes ``summary.json`` and ``plot.png`` into the run
directory and returns the summary (DESIGN.md "demo" keys, and more). By default the run
is recorded: ``fleet record`` into ``run.mcap``, each agent's ticks into
``agents/<id>.mcap``, both named in the summary.

The model check: the same config is simulated as built (:mod:`fleet.analysis.sim.ticks`:
the ticks at ``rate_hz``, the agents' controller with its [safety] speed and
acceleration limits, the wheels' lag, the Kalman filter, zeta = 1, no sensor noise) from
the robots' true positions when they started to move, with each link's transport delay
and clock error as the agents measured them (their diag: latency, clock offset) and
tick phases that reproduce the ages at use they saw
(:func:`fleet.analysis.sim.phase_fit.measured_timing`); ``model_rms_m`` is the RMS
distance between the true and the simulated positions over the run. The guard (fence,
separation) is not in the model: where it acts, the two part.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from fleet.analysis.formation import (
    FORMATION_TOL_M,
    VELOCITY_TOL_MPS,
    Trajectories,
    formation_error,
    read_truth,
    summarize,
    velocity_spread,
)
from fleet.config import FleetConfig
from fleet.errors import FleetError
from fleet.net.bus import Bus
from fleet.net.messages import State
from fleet.ops.launch import STOP_TIMEOUT_S, LocalFleet, machine_cores
from fleet.ops.why import (
    LagWatch,
    agent_log_text,
    holding_words,
    machine_report,
    print_why,
    robot_why,
    slow_suffix,
    state_words,
    too_slow_note,
    world_lag,
)
from fleet.runtime.procs import Interrupt

__all__ = ["DemoObserver", "run_demo", "simulate_like"]

log = logging.getLogger(__name__)

_ALIVE_TIMEOUT_S = 60.0
_REFRESH_S = 0.25
_LOG_EVERY_S = 5.0


class DemoObserver:
    """What the demo sees on the bus: latest State and diag per robot, link ages."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        self._lock = threading.Lock()
        self.states: dict[str, State] = {}
        self.diags: dict[str, dict[str, Any]] = {}
        # (from, to) -> every diag's mean age (ms) and transport latency p50 (ms)
        self.ages: dict[tuple[str, str], list[float]] = {}
        self.latencies: dict[tuple[str, str], list[float]] = {}
        self.offsets: dict[tuple[str, str], float] = {}  # latest estimate, ms

    def on_state(self, state: State) -> None:
        with self._lock:
            self.states[state.id] = state

    def on_diag(self, robot_id: str, diag: dict[str, Any]) -> None:
        with self._lock:
            self.diags[robot_id] = diag
            neighbours = diag.get("neighbours")
            if not isinstance(neighbours, dict):
                return
            for j, nb in neighbours.items():
                if not isinstance(nb, dict):
                    continue
                age = nb.get("age_ms")
                if isinstance(age, int | float) and math.isfinite(age):
                    self.ages.setdefault((j, robot_id), []).append(float(age))
                lat = nb.get("latency_ms")
                p50 = lat.get("p50") if isinstance(lat, dict) else None
                if isinstance(p50, int | float) and math.isfinite(p50):
                    self.latencies.setdefault((j, robot_id), []).append(float(p50))
                offset = nb.get("offset_ms")
                if isinstance(offset, int | float) and math.isfinite(offset):
                    self.offsets[(j, robot_id)] = float(offset)

    def snapshot(self) -> tuple[dict[str, State], dict[str, dict[str, Any]]]:
        with self._lock:
            return dict(self.states), dict(self.diags)

    def link_report(self) -> list[dict[str, Any]]:
        """Per configured link: its delay, and the age and latency the agents measured."""
        with self._lock:
            out = []
            for d in self.cfg.directed_links():
                ages = self.ages.get((d.source, d.target), [])
                lats = self.latencies.get((d.source, d.target), [])
                out.append(
                    {
                        "from": d.source,
                        "to": d.target,
                        "delay_s": d.delay,
                        "age_ms": round(float(np.mean(ages)), 3) if ages else None,
                        "latency_ms": round(float(np.median(lats)), 3) if lats else None,
                        # the receiver's estimate of the sender's clock minus its own
                        "clock_offset_ms": _round(self.offsets.get((d.source, d.target)), 3),
                    }
                )
            return out


def _live_view(
    cfg: FleetConfig, obs: DemoObserver, elapsed: float, duration: float,
    behind_s: float | None = None, source: str = "",
) -> Group:
    states, diags = obs.snapshot()
    t = Table(expand=False)
    for col in ("robot", "state", "x (m)", "y (m)", "vx (m/s)", "vy (m/s)", "link ages (ms)"):
        t.add_column(col, justify="right" if "(" in col else "left")
    ids = cfg.robot_ids
    for rid in ids:
        s, d = states.get(rid), diags.get(rid, {})
        what = Text(*state_words(d))  # driving, or what it waits for in words
        ages = []
        nbs = d.get("neighbours", {}) if isinstance(d.get("neighbours"), dict) else {}
        for j, nb in nbs.items():
            age = nb.get("age_ms") if isinstance(nb, dict) else None
            ages.append(f"{j}:{age:.0f}" if isinstance(age, int | float) else f"{j}:-")
        row = [f"{v:.3f}" for v in (*s.pos, *s.vel)] if s else ["-"] * 4
        t.add_row(rid, what, *row, " ".join(ages))
    head = Text(f"fleet demo: {elapsed:5.1f} / {duration:g} s", style="bold")
    if len(states) == len(ids):
        pos = np.array([[states[r].pos for r in ids]])
        vel = np.array([[states[r].vel for r in ids]])
        offsets = np.array([r.offset for r in cfg.robots])
        err = float(formation_error(pos, offsets)[0])
        spread = float(velocity_spread(vel)[0])
        ok = err < FORMATION_TOL_M and spread < VELOCITY_TOL_MPS
        head.append(
            f"   formation error {err * 100:5.1f} cm   velocity spread {spread * 100:4.1f} cm/s"
            " (estimates)",
            style="green" if ok else "",
        )
    slow = too_slow_note(behind_s, len(ids), source)
    return Group(head, t) if slow is None else Group(head, Text(slow, style="red"), t)


def simulate_like(
    cfg: FleetConfig,
    traj: Trajectories,
    delays: dict[tuple[str, str], float],
    links: list[dict[str, Any]] | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The model run of the module doc: ``(t, pos)`` on the truth's time grid from the
    first motion, or None when nothing moved. ``delays``: each link's mean age at use;
    ``links``: :meth:`DemoObserver.link_report` (its latencies and clock offsets; without
    it a link's transport delay is taken as its age less half a period)."""
    from fleet.analysis.sim import SimProblem
    from fleet.analysis.sim.phase_fit import measured_timing
    from fleet.analysis.sim.ticks import LoopSpec, RobotTiming, simulate_ticks

    start = traj.start_time()
    if start is None:
        return None
    k0 = int(np.searchsorted(traj.t, start))
    k0 = max(0, k0 - 1)  # the last sample at rest
    t = traj.t[k0:] - traj.t[k0]
    if t.size < 2 or t[-1] <= 0:
        return None
    problem = SimProblem.from_config(cfg)
    index, n, T = cfg.index, len(cfg.robots), 1.0 / cfg.fleet.rate_hz
    ages = {(index[dst], index[src]): age for (src, dst), age in delays.items()}
    seen = {(index[lk["to"]], index[lk["from"]]): lk for lk in links or ()}
    latencies = {k: lk["latency_ms"] / 1e3 for k, lk in seen.items()
                 if k in ages and isinstance(lk.get("latency_ms"), int | float)}
    offsets = {k: lk["clock_offset_ms"] / 1e3 for k, lk in seen.items()
               if isinstance(lk.get("clock_offset_ms"), int | float)}
    transport, clock_error, phases, _ = measured_timing(n, T, ages, latencies, offsets)
    d = problem.delays.copy()
    for (i, j), age in ages.items():
        d[i, j] = transport.get((i, j), max(0.0, age - 0.5 * T))
    problem = dataclasses.replace(
        problem, x0=traj.pos[k0].copy(), v0=traj.vel[k0].copy(), delays=d
    )
    # the encoder reports half a period before a tick, the tag's fix read by the 10 Hz
    # poller half its period after it was measured (both on clocks of their own)
    timing = [RobotTiming(float(p), 0.5 * T, 0, 0.25 * T, 0.05) for p in phases]
    result, _ = simulate_ticks(
        problem, LoopSpec.from_config(cfg), duration=float(t[-1]), timing=timing,
        clock_error=clock_error, output_dt=0.01,
    )
    sim_t = result.t
    pos = np.stack(
        [
            np.stack([np.interp(t, sim_t, result.x[0, :, i, a]) for a in (0, 1)], axis=-1)
            for i in range(len(cfg.robots))
        ],
        axis=1,
    )
    return t + traj.t[k0], pos


def run_demo(
    cfg: FleetConfig,
    *,
    run_dir: Path,
    duration_s: float,
    seed: int = 0,
    console: Console | None = None,
    source: str = "",
    agent_args: tuple[str, ...] = (),
    extra_agent_args: dict[str, tuple[str, ...]] | None = None,
    on_ready: Callable[[LocalFleet], None] | None = None,
    record: bool = True,
    foxglove: tuple[str, int] | None = None,
    secure: bool = False,
    interrupt: Interrupt | None = None,
) -> dict[str, Any]:
    """Run the demo (module doc) and return its summary; raises FleetError on failure.

    ``interrupt``: the command's Ctrl-C (:class:`~fleet.runtime.procs.Interrupt`),
    checked at every wait, so that one dropped on the way still stops the run.

    ``foxglove``: (host, port) of a Foxglove live view of the run
    (:class:`~fleet.ops.live_view.LiveView`, on the demo's own session), from the moment
    the agents start until they stop.

    ``record``: ``fleet record`` into ``run.mcap`` and every agent's tick log into
    ``agents/<id>.mcap`` (:class:`~fleet.ops.launch.LocalFleet`).

    ``secure``: TLS with a fleet CA, certificates and the ACL made for the run, for
    every agent, the recorder and the demo's own session
    (:mod:`fleet.ops.secure_run`); the summary's ``security`` says where they are.

    ``on_ready`` is called once every agent is alive (tests use it to act on the run).
    Ctrl-C ends the run early: the summary then has ``"interrupted": true``.
    """
    err = console if console is not None else Console(stderr=True)
    live_ok = err.is_terminal

    def progress(message: str) -> None:
        err.print(f"[dim]fleet demo:[/] {message}", highlight=False)

    # without the command's, one that no signal reaches: its checks never raise
    interrupt = interrupt or Interrupt()
    fleet = LocalFleet(
        cfg,
        run_dir,
        seed=seed,
        agent_args=agent_args,
        extra_agent_args=extra_agent_args or {},
        progress=progress,
        record=record,
        secure=secure,
        interrupt=interrupt,
    )
    obs = DemoObserver(cfg)
    lag = LagWatch(fleet.truth_path)  # the emulated world behind the wall clock
    interrupted = False
    started_at = time.monotonic()
    bus: Bus | None = None
    view: Any = None  # fleet.ops.live_view.LiveView, imported only when asked for
    ran_s = 0.0
    # the configured delays judged while the fleet starts: said before the run begins
    before = _ConfiguredVerdict(cfg, progress)
    pre_verdict: dict[str, Any] | None = None
    check = interrupt.check
    try:
        before.start()
        fleet.start()
        check()
        zconf = fleet.tool_zenoh_config()  # the run's operator when secured
        bus = Bus(cfg.key_prefix, None, zconf).open()
        # the 10 Hz poses: enough for a view, and no load on the agents' full-rate States
        bus.subscribe_states(obs.on_state, frozenset(cfg.robot_ids), kind="pose")
        bus.subscribe_diag(obs.on_diag)
        if foxglove is not None:
            from fleet.ops.live_view import LiveView

            view = LiveView.on_bus(cfg, bus, *foxglove).start()
            progress(f"Foxglove live view on {view.url}")
        try:
            _wait_alive(bus, fleet, cfg, progress, check)
        except FleetError as exc:  # an agent that gave up on its devices: say if slow
            raise FleetError(f"{exc}{slow_suffix(lag, len(cfg.robots), source)}") from None
        fleet.write_endpoints()
        progress(f"all {len(cfg.robots)} agents up; endpoints in {fleet.endpoints_path}")
        pre_verdict = before.report(check)
        if on_ready is not None:
            on_ready(fleet)
        started_at = time.monotonic()
        try:
            with Live(
                _live_view(cfg, obs, 0.0, duration_s),
                console=err,
                refresh_per_second=4,
                transient=False,
            ) if live_ok else _NoLive() as live:
                next_log = started_at + _LOG_EVERY_S
                while (ran_s := time.monotonic() - started_at) < duration_s:
                    check()
                    dead = [n for n in fleet.dead() if n.startswith("agent-") or n == "record"]
                    if dead:
                        name = dead[0]
                        raise FleetError(
                            f"{name} exited during the run: {fleet.tail(name, 1) or 'see its log'}"
                            + slow_suffix(lag, len(cfg.robots), source)
                        )
                    behind_s = lag.behind_s()
                    live.update(_live_view(cfg, obs, ran_s, duration_s, behind_s, source))
                    if not live_ok and time.monotonic() >= next_log:
                        next_log += _LOG_EVERY_S
                        progress(_one_line(cfg, obs, ran_s, behind_s))
                    time.sleep(_REFRESH_S)
        except KeyboardInterrupt:
            interrupted = True
            progress("interrupted: stopping the fleet")
            interrupt.handled()
    except KeyboardInterrupt:
        # Ctrl-C while the fleet starts: stop what has started, and still write the
        # summary of what ran (nothing, or the first seconds) and keep the recording.
        interrupted = True
        progress("interrupted while starting: stopping what has started")
        interrupt.handled()
    finally:
        ended_wall_s = time.time() if fleet.started else None
        if view is not None:
            try:
                view.stop()
            except Exception:  # the view failing must not cost the run its stop and summary
                log.exception("the Foxglove live view")
        stopping = time.monotonic()
        if bus is not None:
            bus.close()
        codes = fleet.stop()
        if interrupted:
            # the robots are still: said before the summary's work (verdict, model, plot)
            progress(f"the fleet stopped in {time.monotonic() - stopping:.1f} s; "
                     "writing the summary")
    return _finish(cfg, fleet, obs, codes, interrupted, ran_s, source, err, ended_wall_s,
                   pre_verdict)


# Up to this many robots the demo judges its configured delays on the loop as built
# before the run (about 0.5 s of CPU for 4 robots, 2 s for 8, 20 s for 16: beyond, it
# would compete with the agents for the CPU), above on the continuous model.
ASBUILT_PRECHECK_MAX = 8


class _ConfiguredVerdict:
    """``fleet analyze``'s verdict on the configured delays, worked out in a thread while
    the fleet starts, and said once it is up (:meth:`report`): a fleet outside its margin
    is run as asked, but the user is told before it starts that it will not settle."""

    def __init__(self, cfg: FleetConfig, progress: Callable[[str], None]) -> None:
        self.cfg = cfg
        self.progress = progress
        self.plant: Literal["as_built", "ideal"] = (
            "as_built" if len(cfg.robots) <= ASBUILT_PRECHECK_MAX else "ideal")
        self.result: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name="demo-precheck", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        from fleet.analysis.analyze import analyze

        try:
            self.result = analyze(self.cfg, plant=self.plant)
        except Exception as exc:  # the check must not stop the demo
            log.warning("the configured delays' verdict failed: %s", exc)

    def report(self, check: Callable[[], None], timeout_s: float = 30.0) -> dict[str, Any] | None:
        """Say the verdict (waiting for it up to ``timeout_s``, ``check`` called while
        waiting: the command's Ctrl-C); None if there is none."""
        deadline = time.monotonic() + timeout_s
        while self._thread.is_alive() and time.monotonic() < deadline:
            check()
            self._thread.join(min(0.2, max(0.0, deadline - time.monotonic())))
        r = self.result
        if r is None or r["delays"].get("stable") is None:
            return None
        d = r["delays"]
        model = "the loop as built" if self.plant == "as_built" else (
            f"the continuous model (the as-built check is for at most "
            f"{ASBUILT_PRECHECK_MAX} robots: see fleet analyze)")
        margin = d.get("delay_scale_margin")
        if d["stable"]:
            self.progress(f"configured delays inside the margin of {model}: x{margin:.2f}")
        else:
            self.progress(
                f"[yellow]the configured delays are outside the margin of {model}"
                + ("" if not margin else f" (they must shrink to x{margin:.2f})")
                + ": the fleet will not settle[/]")
        return {"stable": d["stable"], "delay_scale_margin": margin, "plant": self.plant}


class _NoLive:
    """Stands in for rich's Live when stderr is not a terminal (logs, CI)."""

    def __enter__(self) -> _NoLive:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, renderable: object) -> None:
        return None


def _one_line(
    cfg: FleetConfig, obs: DemoObserver, elapsed: float, behind_s: float | None = None
) -> str:
    states, diags = obs.snapshot()
    driving = sum(1 for d in diags.values() if isinstance(d.get("safety"), dict)
                  and d["safety"].get("driving"))
    text = f"{elapsed:5.1f} s: {driving}/{len(cfg.robots)} driving"
    if len(states) == len(cfg.robots):
        pos = np.array([[states[r].pos for r in cfg.robot_ids]])
        offsets = np.array([r.offset for r in cfg.robots])
        text += f", formation error {float(formation_error(pos, offsets)[0]) * 100:.1f} cm (est.)"
    holding = holding_words(diags)
    if holding:
        text += f"; not driving: {holding}"
    slow = too_slow_note(behind_s, len(cfg.robots))
    return text if slow is None else f"{text}; {slow}"


def _wait_alive(
    bus: Bus, fleet: LocalFleet, cfg: FleetConfig, progress: Callable[[str], None],
    check: Callable[[], None],
) -> None:
    want = set(cfg.robot_ids)
    deadline = time.monotonic() + _ALIVE_TIMEOUT_S
    while True:
        check()
        dead = fleet.dead()
        if dead:
            raise FleetError(f"{dead[0]} exited while starting: {fleet.tail(dead[0], 1)}")
        alive = bus.alive_peers(timeout_s=0.5)
        if want <= alive:
            return
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(want - alive))
            raise FleetError(
                f"agents {missing} did not come up within {_ALIVE_TIMEOUT_S:.0f} s; "
                f"see {fleet.log_dir}"
            )
        time.sleep(0.2)


def _finish(
    cfg: FleetConfig,
    fleet: LocalFleet,
    obs: DemoObserver,
    codes: dict[str, int | None],
    interrupted: bool,
    ran_s: float,
    source: str,
    err: Console,
    ended_wall_s: float | None,
    configured_verdict: dict[str, Any] | None,
) -> dict[str, Any]:
    from fleet.report.plotting import plot_demo

    offsets = np.array([r.offset for r in cfg.robots])
    if fleet.truth_path.exists():
        traj = read_truth(fleet.truth_path, cfg.robot_ids)
    else:  # interrupted before the emulator wrote its first line
        none = np.zeros((0, len(cfg.robots), 2))
        traj = Trajectories(tuple(cfg.robot_ids), np.zeros(0), none, none.copy())
    if ended_wall_s is not None:
        # After the agents are stopped the world keeps running at rest: not the run's.
        traj = traj.until(ended_wall_s)
    summ = summarize(traj, offsets)
    links = obs.link_report()
    # A negative mean age is no delay: a State stamped ahead of its receiver's clock (a
    # forgery in an open fleet) was used; the model and the verdict skip that link.
    measured = {
        (lk["from"], lk["to"]): lk["age_ms"] / 1e3
        for lk in links if lk["age_ms"] is not None and lk["age_ms"] >= 0
    }
    measured_verdict = _verdict_for(cfg, measured)
    model = simulate_like(cfg, traj, measured, links)
    model_rms = None
    model_diverged = False
    if model is not None:
        t_m, pos_m = model
        k0 = int(np.searchsorted(traj.t, t_m[0]))
        diff = traj.pos[k0 : k0 + t_m.size] - pos_m[: traj.t.size - k0]
        (x0, y0), (x1, y1) = cfg.room
        reach = 2.0 * max(x1 - x0, y1 - y0)
        model_diverged = not bool(np.all(np.isfinite(pos_m)) and np.abs(pos_m).max() < reach)
        if model_diverged:
            # The unstable model leaves any room: draw it only while it is in this one.
            inside = (
                (pos_m[..., 0] > x0 - 0.5) & (pos_m[..., 0] < x1 + 0.5)
                & (pos_m[..., 1] > y0 - 0.5) & (pos_m[..., 1] < y1 + 0.5)
            )
            pos_m = np.where(np.cumprod(inside, axis=0)[..., None] > 0, pos_m, np.nan)
            model = (t_m, pos_m)
        else:
            model_rms = round(float(np.sqrt((diff**2).sum(axis=2).mean())), 4)
    plot_path = fleet.run_dir / "plot.png"
    title = f"fleet demo: {source or cfg.fleet.name}, {len(cfg.robots)} robots"
    plot_demo(traj, offsets, cfg.room, plot_path, title=title, model=model)
    _, diags = obs.snapshot()
    lag = world_lag(fleet.truth_path, ended_wall_s)
    robots: dict[str, Any] = {}
    for rid in cfg.robot_ids:
        d = diags.get(rid, {})
        safety = d.get("safety", {}) if isinstance(d.get("safety"), dict) else {}
        loop = d.get("loop", {}) if isinstance(d.get("loop"), dict) else {}
        k = cfg.index[rid]
        robots[rid] = {
            "final_pos": [round(float(v), 4) for v in traj.pos[-1, k]] if len(traj) else None,
            "state": "driving" if safety.get("driving") else safety.get("reason"),
            "safety_stops": safety.get("stops"),
            "hold_reasons": safety.get("reasons"),
            # why it was not driving at the end, in words (None: it was driving)
            "why": robot_why(
                rid, diags, exit_code=codes.get(f"agent-{rid}"),
                log_text="" if rid in diags else agent_log_text(fleet.log_dir, rid),
                behind_s=None if lag is None else lag.behind_s,
            ),
            "drove": safety.get("drove"),
            "held_s": safety.get("held_s"),
            "guard_actions": safety.get("actions"),
            "drops": d.get("drops"),
            "jitter_ms": loop.get("jitter_ms"),
            "exit_code": codes.get(f"agent-{rid}"),
        }
    summary: dict[str, Any] = {
        "robots": len(cfg.robots),
        "converged": summ.converged and not interrupted,
        "formation_error_m": _round(summ.formation_error_m),
        "velocity_spread_mps": _round(summ.velocity_spread_mps),
        "time_to_converge_s": _round(summ.time_to_converge_s, 2),
        "initial_formation_error_m": _round(summ.initial_error_m),
        # the formation's centre on the truth: speed over the last 20 s, and the farthest
        # it got from where the fleet first formed up (fleet.analysis.formation)
        "centre_drift_mps": _round(summ.centre_drift_mps),
        "centre_travel_m": _round(summ.centre_travel_m),
        # None also when a Ctrl-C came before the recorder had opened its file
        "mcap": str(fleet.mcap_path) if fleet.record and fleet.mcap_path.exists() else None,
        "agent_logs": {r: str(fleet.agent_log(r)) for r in cfg.robot_ids} if fleet.record
        else None,
        "recording": _recording(fleet) if fleet.record else None,
        "plot": str(plot_path),
        # TLS, the CA and certificates of a --secure run (None: an open fleet)
        "security": None if fleet.security is None else fleet.security.report(),
        "run_dir": str(fleet.run_dir),
        "duration_s": round(ran_s, 2),
        "interrupted": interrupted,
        "model_rms_m": model_rms,
        "model_diverged": model_diverged,
        # fleet analyze's verdict for the ages the controllers actually saw
        # fleet analyze's verdict on the configured delays, said before the run
        "configured_delays_verdict": configured_verdict,
        "measured_delays_verdict": measured_verdict,
        "links": links,
        "per_robot": robots,
        # whether this computer kept up: the emulated world's lag, the loops' overruns
        "machine": machine_report(lag, diags, len(cfg.robots), source),
    }
    (fleet.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _print_summary(summary, err)
    return summary


def _recording(fleet: LocalFleet) -> dict[str, Any] | None:
    """The recorder's own account of the run (its ``recorder`` metadata) and each
    agent log's ticks and drops; None where a file has no summary."""
    from fleet.recording.mcap_read import summary_of

    got = summary_of(fleet.mcap_path)
    rec = None if got is None else got[1].get("recorder")
    logs = {}
    for rid in fleet.cfg.robot_ids:
        entry = summary_of(fleet.agent_log(rid))
        logs[rid] = None if entry is None else entry[1].get("agent_log")
    return {
        "messages": None if rec is None else rec.get("received"),
        "drops": None if rec is None else rec.get("drops"),
        "undecoded": None if rec is None else rec.get("undecoded"),
        "agent_logs": logs,
    }


def _verdict_for(
    cfg: FleetConfig, ages: dict[tuple[str, str], float]
) -> dict[str, Any] | None:
    """``fleet analyze``'s ``delays`` verdict with each link's delay replaced by the one
    its receiver's ages at use give (:mod:`fleet.analysis.margin`; links without a
    measurement keep their configured delay). The fleet has stopped by then: the
    verdict takes every core."""
    from fleet.analysis.margin import VERDICT_KEYS, analyze_measured

    if not ages:
        return None
    try:
        verdict = analyze_measured(cfg, ages, "age_at_use",
                                   workers=machine_cores()).get("delays")
    except FleetError:
        return None
    if not isinstance(verdict, dict):
        return None
    return {**{k: verdict.get(k) for k in VERDICT_KEYS}, "delay_input": "age_at_use",
            "plant": "as_built"}


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(value, digits)


def _print_summary(summary: dict[str, Any], err: Console) -> None:
    ok = summary["converged"]
    verdict = "[green]converged[/]" if ok else "[red]did not converge[/]"
    fe = summary["formation_error_m"]
    vs = summary["velocity_spread_mps"]
    ttc = summary["time_to_converge_s"]
    err.print(
        f"fleet demo: {summary['robots']} robots {verdict}: formation error "
        f"{'-' if fe is None else f'{fe * 100:.1f} cm'}, velocity spread "
        f"{'-' if vs is None else f'{vs * 100:.1f} cm/s'}"
        + ("" if ttc is None else f", within {FORMATION_TOL_M * 100:g} cm after {ttc:.1f} s")
        + (
            ""
            if summary["model_rms_m"] is None
            else f"; RMS distance from the model {summary['model_rms_m'] * 100:.1f} cm"
        ),
        highlight=False,
    )
    print_why(summary, err)  # the machine's note, and why robots were not driving
    t = Table(title="links: configured delay and what the agents saw")
    for col in ("link", "delay (ms)", "transport p50 (ms)", "age at use (ms)"):
        t.add_column(col, justify="right")
    for lk in summary["links"]:
        t.add_row(
            f"{lk['from']} -> {lk['to']}",
            f"{lk['delay_s'] * 1e3:.1f}",
            "-" if lk["latency_ms"] is None else f"{lk['latency_ms']:.1f}",
            "-" if lk["age_ms"] is None else f"{lk['age_ms']:.1f}",
        )
    err.print(t)
    v = summary.get("measured_delays_verdict")
    if v:
        margin = v.get("delay_scale_margin")
        err.print(
            "verdict on the ages at use (the loop as built, each link's age less half a "
            "period as its transport delay): "
            + ("[green]stable[/]" if v.get("stable") else "[red]not stable[/]")
            + ("" if margin is None else f", every delay may grow x{margin:.2f}"),
            highlight=False,
        )
    rec = summary.get("recording")
    if summary.get("mcap"):
        drops = None if rec is None else rec.get("drops")
        err.print(
            f"recording: {summary['mcap']} ({'?' if rec is None else rec.get('messages')} "
            f"messages, {'?' if drops is None else drops} dropped); agent logs in "
            f"{Path(summary['mcap']).parent / 'agents'}",
            highlight=False,
        )
        unfinished = [r for r, v in (rec or {}).get("agent_logs", {}).items() if v is None]
        if unfinished:
            err.print(
                f"[red]agent logs not finished[/] (no summary; readable up to the last "
                f"flush): {', '.join(unfinished)}; see logs/agent-<id>.log",
                highlight=False,
            )
    codes = {r: p["exit_code"] for r, p in summary["per_robot"].items()}
    never = [r for r, c in codes.items() if c is None]
    if never:  # interrupted before their process was started
        err.print(f"agents never started: {', '.join(never)}", highlight=False)
    bad = {r: c for r, c in codes.items() if c not in (0, None)}
    if bad:
        err.print(
            "[red]agents that did not exit cleanly[/] (exit code; -9: killed after "
            f"{STOP_TIMEOUT_S:.0f} s): "
            + ", ".join(f"{r} {c}" for r, c in bad.items()),
            highlight=False,
        )
    sec = summary.get("security")
    if sec:
        err.print(
            f"secured: TLS with mutual authentication and the generated ACL; CA {sec['ca']}, "
            f"certificates and keys of {', '.join(sec['identities'])} in {sec['certs']}, "
            f"ACL {sec['acl_file']}",
            highlight=False,
        )
    err.print(f"plot: {summary['plot']}   run: {summary['run_dir']}", highlight=False)
