"""``fleet identify``: measure one robot's actuator lag and dead time with a step test.

Why: the as-built verdict (``[plant]``, :mod:`fleet.analysis.loop_model`) models the
wheels as following their command after a dead time ``dead_time_s`` with a first-order
lag ``actuator_tau_s``. The defaults are the emulator's motor; a real board's are
measured here, on the robot itself, and can be written into its ``plant = {...}``.

The test. The robot spins in place (the three wheels at the same rim speed, so it needs
no room beyond its own footprint and all three wheels carry the same signal), stepping
0 -> +w -> 0 -> -w -> 0: four steps, each held ``hold_s``, after a short baseline at
rest. No step jumps from +w to -w, which would double the acceleration the drive is
asked for and could saturate it (then the response is no longer first-order). The
setpoint is re-sent every :data:`RESEND_S`, as the agent's loop does, to feed the
board's watchdog (:data:`~fleet.runtime.devices.WATCHDOG_MS`); the equal halves bring
the robot back to its starting heading. Whatever happens (an error, Ctrl-C) the wheels
are zeroed in a ``finally``, and once they have moved the e-stop is engaged too, unless
the test ran to its end, as the agent does (:func:`~fleet.runtime.devices.stop_motor`).

The setpoints' times are the host's (``time.monotonic_ns()`` around the write), put on
the board's clock by TIMESYNC (``PROTOCOL.md`` section 6, the least round trip of a few,
before and after the test, the offset interpolated between them). So the fitted dead
time runs from the host's write to the wheels' response: it includes the serial path,
about half a TIMESYNC round trip on a symmetric line, and the board's own latency, as the
agent's control loop sees them.

The measurement and the fit (each wheel's mean speed between encoder reports, the exact
model of that mean, the least squares and the checks that the fit is credible) are
:mod:`fleet.analysis.step_response`'s.

Refusals (:class:`IdentifyRefusedError`, ``fleet identify`` exits 2): an agent of the fleet
is running (:func:`check_fleet_idle` listens on the fleet's Zenoh, with the session
settings the monitor uses, for States, poses, diags and liveliness tokens), the fleet's
Zenoh cannot be opened for that check, the board's e-stop is engaged (without
``release_estop``), the motor port cannot be opened or is ``"sim"``.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import zenoh

from firmware_iface.errors import DeviceError, FirmwareError
from firmware_iface.motor import MotorBoard, TimeSync
from firmware_iface.motor_messages import EncoderReport, Info, NackCode, Status
from fleet.analysis.step_response import (
    DEAD_TIME_MAX_S,
    DRIVE_FAULTS,
    TAU_MAX_S,
    ResponseFit,
    encoder_speeds,
    fault_names,
    fit_response,
    problems,
)
from fleet.config import SIM_DEVICE, FleetConfig, config_from_dict, load_config, to_toml
from fleet.config.model import PlantOverride
from fleet.control.kinematics import OmniGeometry, body_to_wheels, wheels_to_body
from fleet.errors import FleetError
from fleet.net.bus import Bus
from fleet.runtime.devices import check_estop, first_contact, stop_motor

__all__ = [
    "BASELINE_S",
    "DEFAULT_HOLD_S",
    "DEFAULT_SPEED_MPS",
    "FLEET_CHECK_S",
    "REPORT_HZ",
    "FleetCheck",
    "Identification",
    "IdentifyRefusedError",
    "Recording",
    "check_fleet_idle",
    "identify_robot",
    "motor_url_of",
    "plan_steps",
    "record_step_test",
    "render",
    "to_json",
    "write_plant",
]

REPORT_HZ: Final = 200  # 5 ms intervals: ~10 samples in a 50 ms lag, well under 1000 Hz
RESEND_S: Final = 0.02  # the agent's 50 Hz: the watchdog (250 ms) never comes near
BASELINE_S: Final = 0.3  # at rest before the first step: the wheels' zero is seen
DEFAULT_SPEED_MPS: Final = 0.1  # rim speed: a step asks ~70 rad/s^2 of a 50 ms motor
DEFAULT_HOLD_S: Final = 0.75  # 15 lags of 50 ms, 5 of 150 ms
FLEET_CHECK_S: Final = 1.0  # an agent publishes its State at 50 Hz and a diag each second
SYNCS: Final = 5  # TIMESYNC exchanges before and after; the least round trip is used


class IdentifyRefusedError(FleetError):
    """The test was not started: the fleet runs, the port cannot be used, an e-stop is
    engaged... (``fleet identify`` exits 2 with the one-line message)."""


# ----------------------------------------------------------------------------- the plan


@dataclass(frozen=True, slots=True)
class StepPlan:
    """The wheel setpoints (rad/s) in order and how long each is held (s)."""

    levels: tuple[tuple[float, float, float], ...]
    durations_s: tuple[float, ...]
    speed_mps: float
    wheel_speed_rad_s: tuple[float, float, float]

    @property
    def duration_s(self) -> float:
        return float(sum(self.durations_s))

    @property
    def hold_s(self) -> float:
        return float(min(self.durations_s[1:]))


def plan_steps(geometry: OmniGeometry, speed_mps: float, hold_s: float) -> StepPlan:
    """Spin in place at rim speed ``speed_mps``: baseline 0, then +w, 0, -w, 0."""
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"speed must be a finite number > 0, got {speed_mps!r}")
    if not (math.isfinite(hold_s) and hold_s > 0):
        raise ValueError(f"hold must be a finite number > 0, got {hold_s!r}")
    omega = speed_mps / geometry.wheel_base_m
    w = body_to_wheels([0.0, 0.0, omega], geometry)
    up = (float(w[0]), float(w[1]), float(w[2]))
    down = (-up[0], -up[1], -up[2])
    zero = (0.0, 0.0, 0.0)
    return StepPlan(
        levels=(zero, up, zero, down, zero),
        durations_s=(BASELINE_S, hold_s, hold_s, hold_s, hold_s),
        speed_mps=speed_mps,
        wheel_speed_rad_s=up,
    )


# ------------------------------------------------------------------------ the recording


@dataclass
class Recording:
    """What one step test saw: every ENCODER_REPORT (ticks, u32 latch time), every
    setpoint change (host monotonic ns at the write, the wheel speeds), the TIMESYNCs."""

    reports: list[tuple[tuple[int, int, int], int]] = field(default_factory=list)
    changes: list[tuple[int, tuple[float, float, float]]] = field(default_factory=list)
    sync_before: TimeSync | None = None
    sync_after: TimeSync | None = None
    interrupted: bool = False
    status: Status | None = None
    lost_frames: int = 0
    queue_overflows: int = 0
    wall_s: float = 0.0

    @property
    def moved(self) -> bool:
        """Whether a setpoint other than zero was sent."""
        return any(any(w != 0.0 for w in level) for _, level in self.changes)


def _best_sync(motor: MotorBoard, n: int) -> TimeSync:
    """The TIMESYNC of least round trip of ``n``: its offset's error is at most half of
    that round trip."""
    syncs = [motor.time_sync() for _ in range(n)]
    return min(syncs, key=lambda s: s.round_trip_ns)


def record_step_test(
    motor: MotorBoard,
    plan: StepPlan,
    stop: threading.Event,
    recording: Recording,
    *,
    on_moving: Callable[[], object] | None = None,
) -> Recording:
    """Run ``plan`` on ``motor`` (configured, e-stop released), filling ``recording``
    (given by the caller, so that what was sent is known also when this raises).

    Each level is entered at its scheduled time from the start (no drift from the
    re-sends) and its setpoint re-sent every :data:`RESEND_S`. ``stop`` (Ctrl-C) ends
    the test early (``recording.interrupted``). A refused SETPOINT raises
    :class:`~fleet.errors.FleetError`. Stopping the wheels is the caller's (its
    ``finally``)."""
    recording.sync_before = _best_sync(motor, SYNCS)
    overflows0, lost0 = motor.queue_overflows, motor.lost_frames
    motor.drain_reports()  # reports from before the test belong to no step

    def collect() -> None:
        for rec in motor.drain_reports():
            msg = rec.message
            if isinstance(msg, EncoderReport):
                recording.reports.append((msg.ticks, msg.sample_time_us))

    started = time.monotonic()
    level_start = started
    for level, duration in zip(plan.levels, plan.durations_s, strict=True):
        t0 = time.monotonic_ns()
        seq = motor.set_wheel_speeds(*level)
        recording.changes.append(((t0 + time.monotonic_ns()) // 2, level))
        if on_moving is not None and any(level):
            on_moving()
            on_moving = None
        end = level_start + duration
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            if stop.wait(min(RESEND_S, left)):
                recording.interrupted = True
                break
            motor.set_wheel_speeds(*level)
            collect()
        nack = motor.nack_for(seq)
        if nack is not None:
            why = (
                "its e-stop is engaged (release it: --release-estop)"
                if nack.code == NackCode.ESTOPPED
                else f"{_code_name(nack.code)}"
            )
            raise FleetError(f"{motor.url}: the board refused the SETPOINT {level}: {why}")
        if recording.interrupted:
            break
        level_start = end
    recording.wall_s = time.monotonic() - started
    if not recording.interrupted:
        recording.sync_after = _best_sync(motor, SYNCS)
    collect()
    recording.status = motor.status.message if motor.status is not None else None
    recording.queue_overflows = motor.queue_overflows - overflows0
    recording.lost_frames = motor.lost_frames - lost0
    return recording


def _code_name(code: int) -> str:
    try:
        return NackCode(code).name
    except ValueError:
        return f"code {code}"


# ------------------------------------------------------------------------- the fleet


@dataclass(frozen=True, slots=True)
class FleetCheck:
    """What listening on the fleet's Zenoh before the test heard."""

    checked: bool
    running: tuple[str, ...] = ()
    listened_s: float = 0.0
    zenoh_nodes: int = 0  # peers and routers this session was connected to at the end
    mode: str = ""
    interrupted: bool = False


def check_fleet_idle(
    cfg: FleetConfig,
    zconf: zenoh.Config,
    stop: threading.Event,
    listen_s: float = FLEET_CHECK_S,
    *,
    why: str = "identify drives the wheels itself",
) -> FleetCheck:
    """Listen ``listen_s`` on the fleet's prefix for any robot's State, pose, diag or
    liveliness token; :class:`IdentifyRefusedError` when one is heard (its message ends
    with ``why``, the reason the fleet must be stopped), or when the session cannot be
    opened. In peer mode, a session that reaches no one opens fine and hears nothing:
    that cannot be told from a stopped fleet (``zenoh_nodes`` says how many Zenoh nodes
    it reached)."""
    try:
        session = zenoh.open(zconf)
    except zenoh.ZError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        first = first.split("  at ", 1)[0].rstrip()  # not the Rust source location
        raise IdentifyRefusedError(
            f"cannot join the fleet's Zenoh to check that no agent is running ({first}); "
            "fix the [zenoh] section or the Zenoh flags, or, with the fleet surely "
            "stopped, rerun with --no-fleet-check"
        ) from None
    heard: set[str] = set()
    lock = threading.Lock()

    def saw(robot_id: str) -> None:
        with lock:
            heard.add(robot_id)

    started = time.monotonic()
    try:
        with Bus(cfg.key_prefix, None, None, session=session) as bus:
            bus.subscribe_states(lambda s: saw(s.id), None, kind="state")
            bus.subscribe_states(lambda s: saw(s.id), None, kind="pose")
            bus.subscribe_diag(lambda rid, _diag: saw(rid))
            bus.subscribe_alive(lambda rid, up: saw(rid) if up else None, history=True)
            interrupted = stop.wait(listen_s)
            info = session.info
            nodes = len(list(info.peers_zid())) + len(list(info.routers_zid()))
    finally:
        session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated
    mode = json.loads(zconf.get_json("mode")) or "peer"  # unset: Zenoh's default, peer
    with lock:
        running = tuple(sorted(heard))
    if running:
        which = ", ".join(running)
        raise IdentifyRefusedError(
            f"{'robot' if len(running) == 1 else 'robots'} {which} of fleet "
            f"{cfg.key_prefix} {'is' if len(running) == 1 else 'are'} running (heard on "
            f"Zenoh); stop the fleet first: {why}"
        )
    return FleetCheck(True, (), time.monotonic() - started, nodes, mode, interrupted)


# -------------------------------------------------------------------------- the whole


def motor_url_of(cfg: FleetConfig, robot_id: str, override: str | None) -> str:
    """The motor port to use: ``override`` (``--motor``) or the robot's configured one;
    :class:`IdentifyRefusedError` for ``"sim"``, which names no port."""
    robot = next(r for r in cfg.robots if r.id == robot_id)
    url = override if override is not None else robot.motor
    if url == SIM_DEVICE:
        raise IdentifyRefusedError(
            f'robot {robot_id}\'s motor is "sim": give the emulated board\'s path with '
            "--motor (fleet emulate prints it)"
        )
    return url


@dataclass
class Identification:
    """One ``fleet identify`` run: the test, the fit and its verdict."""

    robot: str
    port: str
    plan: StepPlan
    info: Info
    recording: Recording
    fit: ResponseFit | None
    problems: list[str]
    configured: dict[str, float]  # the robot's plant now (plant_of)
    net_rotation_deg: float
    fleet_check: FleetCheck
    timesync_rtt_ms: float | None
    written: str | None = None  # the file --write rewrote

    @property
    def credible(self) -> bool:
        return self.fit is not None and not self.problems


def identify_robot(
    cfg: FleetConfig,
    robot_id: str,
    motor_url: str,
    stop: threading.Event,
    *,
    speed_mps: float = DEFAULT_SPEED_MPS,
    hold_s: float = DEFAULT_HOLD_S,
    release_estop: bool = False,
    fleet_check: FleetCheck | None = None,
    on_moving: Callable[[StepPlan], object] | None = None,
) -> Identification:
    """Open the board, run the step test, close it, fit. The wheels are zeroed in a
    ``finally`` (and the e-stop engaged once they have moved, unless the test ran to its
    end). :class:`IdentifyRefusedError` before anything moves; ``FleetError`` for a board
    that does not answer or refuses."""
    if speed_mps > cfg.safety.max_speed:
        raise IdentifyRefusedError(
            f"--speed {speed_mps:g} m/s is above [safety] max_speed {cfg.safety.max_speed:g}"
            " m/s; give a smaller --speed"
        )
    try:
        motor = MotorBoard(motor_url, timeout_s=0.1, queue_size=16_384)
    except DeviceError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        raise IdentifyRefusedError(
            f"{motor_url}: cannot open robot {robot_id}'s motor board ({cause}); check the "
            "cable and the path (or give it with --motor DEV), and that nothing else "
            "holds the port"
        ) from None
    recording = Recording()
    try:
        try:
            info, status = first_contact(motor, REPORT_HZ, robot_id, stop)
            if status.estopped and not release_estop:
                raise IdentifyRefusedError(
                    f"{motor_url}: robot {robot_id}'s e-stop is engaged; release it with "
                    "--release-estop once the robot is clear to spin in place"
                )
            if status.faults & DRIVE_FAULTS:
                raise IdentifyRefusedError(
                    f"{motor_url}: the board reports {fault_names(status.faults)}; clear "
                    "the fault first"
                )
            check_estop(motor, status, robot_id, release_estop)
            plan = plan_steps(OmniGeometry(info.wheel_radius_m, info.base_radius_m),
                              speed_mps, hold_s)
            announce = None if on_moving is None else (lambda: on_moving(plan))
            record_step_test(motor, plan, stop, recording, on_moving=announce)
        except FirmwareError as exc:  # no answer, a refusal, the board unplugged
            raise FleetError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                             ) from None
    except BaseException:
        # An error or Ctrl-C while the wheels may turn: stop them and engage the e-stop.
        stop_motor(motor, recording.moved, robot_id)
        motor.close()
        raise
    # Interrupted: the e-stop as the agent's Ctrl-C; the test's end: the wheels zeroed.
    stop_motor(motor, recording.moved and recording.interrupted, robot_id)
    motor.close()
    return _evaluate(cfg, robot_id, motor_url, plan, info, recording, fleet_check)


def _evaluate(
    cfg: FleetConfig,
    robot_id: str,
    port: str,
    plan: StepPlan,
    info: Info,
    recording: Recording,
    fleet_check: FleetCheck | None,
) -> Identification:
    plant = cfg.plant_of(robot_id)
    configured = {"actuator_tau_s": plant.actuator_tau_s, "dead_time_s": plant.dead_time_s}
    check = fleet_check if fleet_check is not None else FleetCheck(checked=False)
    sync = recording.sync_before
    rtt = None if sync is None else sync.round_trip_ns / 1e6
    if recording.sync_after is not None:
        rtt = max(rtt or 0.0, recording.sync_after.round_trip_ns / 1e6)
    result = Identification(robot_id, port, plan, info, recording, None, [], configured, 0.0,
                            check, rtt)
    if recording.interrupted:
        result.problems.append("interrupted before the test's end")
        return result
    if sync is None or len(recording.reports) < 10:
        result.problems.append(
            f"only {len(recording.reports)} encoder reports in {recording.wall_s:.1f} s "
            f"(asked for {REPORT_HZ} Hz): check the board's encoder reports"
        )
        return result
    t0, t1, speeds, angle = encoder_speeds(recording.reports, info.ticks_per_rev,
                                           sync.board_ns // 1000)
    geometry = OmniGeometry(info.wheel_radius_m, info.base_radius_m)
    result.net_rotation_deg = math.degrees(float(wheels_to_body(angle, geometry)[2]))
    ref = float(t0[0]) if t0.size else 0.0
    times = np.array([_board_us(ns, sync, recording.sync_after) for ns, _ in
                      recording.changes]) - ref
    levels = np.array([lv for _, lv in recording.changes], dtype=np.float64)
    try:
        fit = fit_response((t0 - ref) * 1e-6, (t1 - ref) * 1e-6, speeds, times * 1e-6, levels)
    except ValueError as exc:
        result.problems.append(str(exc))
        return result
    result.fit = fit
    result.problems.extend(problems(fit, plan.hold_s, recording.status))
    return result


def _board_us(host_ns: int, before: TimeSync, after: TimeSync | None) -> float:
    """A host monotonic time on the board clock (us), the offset interpolated between
    the TIMESYNCs before and after the test (two crystals drift apart by up to ~1e-4)."""
    mid_before = before.host_ns - before.round_trip_ns / 2
    offset = float(before.board_minus_host_ns)
    if after is not None:
        mid_after = after.host_ns - after.round_trip_ns / 2
        if mid_after > mid_before:
            frac = (host_ns - mid_before) / (mid_after - mid_before)
            offset += frac * (after.board_minus_host_ns - before.board_minus_host_ns)
    return (host_ns + offset) / 1000.0


# ----------------------------------------------------------------------------- writing


def written_values(fit: ResponseFit) -> dict[str, float]:
    """What ``--write`` stores: tau and the dead time, rounded to 0.1 ms, the dead time
    at least 0 (see :data:`~fleet.analysis.step_response.DEAD_TIME_MIN_S`)."""
    return {
        "actuator_tau_s": round(min(max(fit.tau_s, 0.0), TAU_MAX_S), 4),
        "dead_time_s": round(min(max(fit.dead_time_s, 0.0), DEAD_TIME_MAX_S), 4),
    }


def write_plant(path: str | os.PathLike[str], robot_id: str, values: dict[str, float]) -> None:
    """Set ``values`` (``[plant]`` keys) in robot ``robot_id``'s ``plant = {...}`` of the
    fleet file ``path``, its other plant keys and the rest of the config kept, rewritten
    by :func:`fleet.config.to_toml` (every key with its value; comments are not kept)
    atomically, and read back to check. Raises :class:`~fleet.errors.ConfigError`."""
    source = os.fspath(path)
    cfg = load_config(source)
    robots = []
    for robot in cfg.robots:
        if robot.id == robot_id:
            own = robot.plant.model_dump(exclude_none=True) if robot.plant is not None else {}
            robot = robot.model_copy(update={"plant": PlantOverride(**{**own, **values})})
        robots.append(robot)
    updated = cfg.model_copy(update={"robots": tuple(robots)})
    # through the loader's checks, so a value out of the model's range fails here
    checked = config_from_dict(updated.model_dump(by_alias=True, exclude_none=True), source)
    target = Path(source)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(to_toml(checked), encoding="utf-8")
        if target.exists():
            os.chmod(tmp, target.stat().st_mode & 0o7777)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    again = load_config(source)
    if again != checked:  # pragma: no cover - the writer's own promise
        raise FleetError(f"{source}: the file written does not read back as written")


# ----------------------------------------------------------------------------- output


def _r(x: float | None, digits: int = 6) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(x, digits)


def to_json(result: Identification) -> dict[str, Any]:
    """Everything as one JSON-able dict (``fleet identify --json``)."""
    fit = result.fit
    rec = result.recording
    out: dict[str, Any] = {
        "robot": result.robot,
        "port": result.port,
        "credible": result.credible,
        "problems": list(result.problems),
        "tau_s": _r(fit.tau_s) if fit else None,
        "tau_se_s": _r(fit.tau_se_s) if fit else None,
        "dead_time_s": _r(fit.dead_time_s) if fit else None,
        "dead_time_se_s": _r(fit.dead_time_se_s) if fit else None,
        "uncertainty": fit.uncertainty if fit else None,
        "spread_se": {"tau_s": _r(fit.tau_spread_se_s),
                      "dead_time_s": _r(fit.dead_time_spread_se_s)} if fit else None,
        "residual_se": {"tau_s": _r(fit.tau_residual_se_s),
                        "dead_time_s": _r(fit.dead_time_residual_se_s)} if fit else None,
        "wheel_gains": {str(k): _r(g, 4) for k, g in zip(fit.wheels, fit.gains, strict=True)}
        if fit else None,
        "step_dead_times_s": [_r(d) for d in fit.step_dead_times_s] if fit else [],
        "per_step": [{"step": f.step, "wheel": f.wheel, "tau_s": _r(f.tau_s),
                      "dead_time_s": _r(f.dead_time_s), "gain": _r(f.gain, 4)}
                     for f in fit.per_step] if fit else [],
        "steps": fit.steps if fit else 0,
        "samples": fit.samples if fit else 0,
        "reports": len(rec.reports),
        "report_rate_hz": REPORT_HZ,
        "residual_rms_rad_s": _r(fit.residual_rms_rad_s, 4) if fit else None,
        "residual_sigma_rad_s": _r(fit.residual_sigma_rad_s, 4) if fit else None,
        "residual_fraction": _r(fit.residual_fraction, 4) if fit else None,
        "speed_mps": result.plan.speed_mps,
        "wheel_speed_rad_s": _r(result.plan.wheel_speed_rad_s[0], 4),
        "hold_s": result.plan.hold_s,
        "duration_s": _r(rec.wall_s, 3),
        "timesync_rtt_ms": _r(result.timesync_rtt_ms, 4),
        "net_rotation_deg": _r(result.net_rotation_deg, 2),
        "lost_frames": rec.lost_frames,
        "configured": dict(result.configured),
        "fleet_check": {
            "checked": result.fleet_check.checked,
            "listened_s": _r(result.fleet_check.listened_s, 2),
            "zenoh_nodes": result.fleet_check.zenoh_nodes,
        },
        "written": result.written,
        "written_values": written_values(fit) if fit and result.written else None,
    }
    return out


def render(result: Identification, out: Any) -> None:
    """The result as a short table and its notes on the rich console ``out``."""
    from rich.table import Table

    fit = result.fit
    plan = result.plan
    rec = result.recording
    title = (f"robot {result.robot}: {fit.steps if fit else 0} steps of "
             f"±{plan.wheel_speed_rad_s[0]:.2f} rad/s")
    table = Table(title=title, title_justify="left")
    for col in ("plant key", "fitted", "± (SE)", "per-step range", "now"):
        table.add_column(col, justify="left" if col == "plant key" else "right")
    if fit is not None:
        per = fit.per_step
        for key, value, se, values in (
            ("actuator_tau_s", fit.tau_s, fit.tau_se_s, [f.tau_s for f in per]),
            ("dead_time_s", fit.dead_time_s, fit.dead_time_se_s, list(fit.step_dead_times_s)),
        ):
            spread = f"{min(values) * 1e3:.1f} .. {max(values) * 1e3:.1f} ms" if values else "—"
            table.add_row(key, f"{value * 1e3:.2f} ms", f"{se * 1e3:.2f} ms", spread,
                          f"{result.configured[key] * 1e3:g} ms")
    out.print(table)
    notes: list[str] = []
    if fit is not None:
        notes.append(
            f"± is the {fit.uncertainty}: tau {fit.tau_spread_se_s * 1e3:.2f} / "
            f"{fit.tau_residual_se_s * 1e3:.2f} ms, dead time "
            f"{fit.dead_time_spread_se_s * 1e3:.2f} / "
            f"{fit.dead_time_residual_se_s * 1e3:.2f} ms (spread / residuals)."
        )
        notes.append(f"Spinning in place at {plan.speed_mps:g} m/s rim speed on {result.port}: "
                     f"{fit.samples} speed samples ({fit.intervals} report intervals x "
                     f"{len(fit.wheels)} wheels at {REPORT_HZ} Hz) over {rec.wall_s:.1f} s; "
                     f"residual {fit.residual_sigma_rad_s:.3f} rad/s robust, "
                     f"{fit.residual_rms_rad_s:.3f} RMS ({fit.residual_fraction:.1%} of the "
                     "step); wheel gains "
                     + ", ".join(f"{g:.3f}" for g in fit.gains) + ".")
    rtt = result.timesync_rtt_ms
    notes.append("The dead time runs from the host's SETPOINT write to the wheels' response: "
                 "it includes the serial path and the host's and board's latency"
                 + (f" (TIMESYNC round trip {rtt:.2f} ms)." if rtt is not None else "."))
    if abs(result.net_rotation_deg) > 2.0:
        notes.append(f"The robot ended {result.net_rotation_deg:+.1f}° from its start "
                     "heading: place it at heading 0 again before starting its agent.")
    check = result.fleet_check
    notes.append(
        f"Fleet check: no agent heard in {check.listened_s:.1f} s (Zenoh {check.mode}, "
        f"{check.zenoh_nodes} node(s) reached)." if check.checked
        else "Fleet check skipped (--no-fleet-check)."
    )
    if result.written is not None and fit is not None:
        stored = written_values(fit)
        notes.append(f"Wrote actuator_tau_s = {stored['actuator_tau_s']:g}, dead_time_s = "
                     f"{stored['dead_time_s']:g} into robot {result.robot}'s plant in "
                     f"{result.written}.")
    elif result.credible:
        notes.append(f"--write stores them in robot {result.robot}'s plant = {{...}}.")
    for note in notes:
        out.print(note, highlight=False)
