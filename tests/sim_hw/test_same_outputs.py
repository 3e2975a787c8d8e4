"""The emulator's cheaper code paths give the very bits of the plain ones they replaced.

``World`` steps, ``World`` setpoint limits, the boards' encoder counts, the tags'
position fixes and their answers are computed in fewer numpy calls than they were
(issue 19: an emulator cheap enough for 32 robots). Each reference below is the plain
form, written as the code was before; a seeded run of each must agree with it bit for
bit (same seed, same bytes), on whatever machine runs the test, since both sides use
the same numpy and BLAS there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from firmware_iface.multilateration import Fix, MultilaterationError, multilaterate
from firmware_iface.uwb_tlv import (
    AnchorRange,
    LocationReport,
    Position,
    encode_loc_get_response,
)
from sim_hw.device_loop import _Slot, _Timers
from sim_hw.uwb_tag import EmulatedUwbTag
from sim_hw.world import DEFAULT_ANCHORS, World, WorldConfig

FloatArray = npt.NDArray[np.float64]

# ------------------------------------------------------------------ world, plain form


def _plain_limit(world: World, cmd: FloatArray, gain: FloatArray) -> FloatArray:
    cfg = world.config
    r = cfg.wheel_radius_m
    vx, vy, om = world._J_inv @ (cmd * r)
    speed = math.hypot(vx, vy)
    if speed > cfg.max_linear_speed_mps:
        vx, vy = vx * cfg.max_linear_speed_mps / speed, vy * cfg.max_linear_speed_mps / speed
    om = min(max(om, -cfg.max_angular_speed_rad_s), cfg.max_angular_speed_rad_s)
    w: FloatArray = (world._J @ np.array([vx, vy, om])) / r * gain
    peak = float(np.max(np.abs(w)))
    if peak > cfg.wheel_speed_limit_rad_s:
        w *= cfg.wheel_speed_limit_rad_s / peak
    return w


def _plain_wrap(a: FloatArray) -> FloatArray:
    out: FloatArray = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return out


def _plain_substep(world: World, s: dict[str, Any], h: float, decay: float,
                   mean_gap: float) -> None:
    cfg = world.config
    gap = s["wheel"] - s["target"]
    lagged = s["target"] + gap * decay
    lagged[s["braking"]] = 0.0
    change = lagged - s["wheel"]
    peak = np.max(np.abs(change), axis=1)
    allowed = cfg.max_wheel_accel_rad_s2 * h
    scale = np.minimum(1.0, allowed / np.maximum(peak, 1e-300))
    new_wheel = s["wheel"] + change * scale[:, None]
    ramped = (scale < 1.0) | s["braking"]
    mean_wheel = np.where(
        ramped[:, None], 0.5 * (s["wheel"] + new_wheel), s["target"] + gap * mean_gap
    )
    s["wheel"] = new_wheel
    s["angle"] += mean_wheel * h
    twist = (mean_wheel * cfg.wheel_radius_m) @ world._J_inv.T
    vx, vy, om = twist[:, 0], twist[:, 1], twist[:, 2]
    dth = om * h
    along = h * np.sinc(dth / np.pi)
    across = h * np.sin(0.5 * dth) * np.sinc(0.5 * dth / np.pi)
    dxb = along * vx - across * vy
    dyb = across * vx + along * vy
    th = s["pose"][:, 2]
    c, sn = np.cos(th), np.sin(th)
    s["pose"][:, 0] += c * dxb - sn * dyb
    s["pose"][:, 1] += sn * dxb + c * dyb
    s["pose"][:, 2] = _plain_wrap(th + dth)
    np.clip(s["pose"][:, :2], world._lo, world._hi, out=s["pose"][:, :2])


def _plain_ticks(angle: FloatArray, ticks_per_rev: int) -> list[int]:
    counts = np.floor(angle * (ticks_per_rev / (2.0 * math.pi))).astype(np.int64)
    return [int(x) for x in (counts + (1 << 31)) % (1 << 32) - (1 << 31)]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("tau", [0.05, 0.0])
def test_a_seeded_world_run_has_the_plain_forms_bits(tau: float) -> None:
    """Eight robots for 1.5 s at 1 kHz: commands over every limit, e-stops and releases,
    robots driven into the walls; poses, wheel speeds, angles and encoder counts must
    equal the plain form's bit for bit at every step."""
    cfg = WorldConfig(motor_time_constant_s=tau, wheel_gain_sigma=0.05, substep_s=0.0005)
    # The first and last a few millimetres from two walls each.
    starts = [(0.3 + 0.45 * k, 0.3 + 0.5 * k, 0.4 * k) for k in range(1, 7)]
    starts = [(0.12, 0.12, 0.0), *starts, (3.88, 4.88, 2.0)]
    world = World(cfg, starts, seed=11)
    ref: dict[str, Any] = {
        "pose": world._s.pose.copy(),
        "wheel": world._s.wheel.copy(),
        "target": world._s.target.copy(),
        "angle": world._s.angle.copy(),
        "braking": world._s.braking.copy(),
    }
    gain = world._s.gain.copy()
    rng = np.random.default_rng(5)
    dt = 0.001
    n_sub = max(1, math.ceil(dt / cfg.substep_s - 1e-9))
    h = dt / n_sub
    decay = math.exp(-h / tau) if tau > 0.0 else 0.0
    mean_gap = tau / h * (1.0 - decay) if tau > 0.0 else 0.0
    walls = 0
    for step in range(1500):
        if step % 20 == 0:
            for k in range(8):
                roll = rng.random()
                if roll < 0.05:
                    world.stop(k)
                    ref["target"][k] = 0.0
                    ref["braking"][k] = True
                else:
                    # Up to 3x the wheel limit: the body and wheel limits both bite.
                    cmd = rng.uniform(-120.0, 120.0, 3)
                    world.set_wheel_setpoints(k, *cmd.tolist())
                    ref["target"][k] = _plain_limit(world, cmd, gain[k])
                    ref["braking"][k] = False
        if step == 1200:
            world.stop_all()
            ref["target"][:] = 0.0
            ref["braking"][:] = True
        world.step(dt)
        for _ in range(n_sub):
            _plain_substep(world, ref, h, decay, mean_gap)
        for key in ("pose", "wheel", "target", "angle"):
            assert np.array_equal(getattr(world._s, key), ref[key]), (key, step)
        if step % 97 == 0:
            for k in range(8):
                want = _plain_ticks(ref["angle"][k], cfg.ticks_per_rev)
                assert list(world.encoder_counts(k)) == want
                assert [int(x) for x in world.encoder_ticks(k)] == want
                assert world.xy(k) == world.pose(k)[:2]
            walls += sum(s.at_wall for s in world.states())
    assert walls, "the run should have driven some robot into a wall"


def test_encoder_counts_wrap_as_int32_like_encoder_ticks() -> None:
    world = World(WorldConfig(), [(1.0, 1.0)])
    for angle in (0.0, -1e-9, 6.5e6, -6.5e6, 2.0**31 / 2000 * 2 * math.pi + 0.01):
        world._s.angle[0] = angle
        assert list(world.encoder_counts(0)) == [int(x) for x in world.encoder_ticks(0)]


# ------------------------------------------------------- multilateration, plain form


def _plain_rank(centred: FloatArray) -> tuple[int, FloatArray]:
    _, s, vt = np.linalg.svd(centred, full_matrices=True)
    scale = max(float(s[0]) if s.size else 0.0, 1e-12)
    return int(np.sum(s > 2e-3 * scale)), vt


def _plain_start(a: FloatArray, r: FloatArray, z: float | None, below: bool) -> FloatArray:
    if z is not None:
        h2 = r**2 - (z - a[:, 2]) ** 2
        q = a[:, :2]
        c = q - q.mean(axis=0)
        if _plain_rank(c)[0] < 2:
            raise MultilaterationError("collinear")
        qq = np.sum(q**2, axis=1)
        rhs = (h2 - h2.mean()) - (qq - qq.mean())
        xy, *_ = np.linalg.lstsq(-2.0 * c, rhs, rcond=None)
        return np.array([xy[0], xy[1], z])
    mean = a.mean(axis=0)
    c = a - mean
    rank, vt = _plain_rank(c)
    rr = r**2
    if rank == 3:
        aa = np.sum(c**2, axis=1)
        rhs = (rr - rr.mean()) - (aa - aa.mean())
        p, *_ = np.linalg.lstsq(-2.0 * c, rhs, rcond=None)
        return np.asarray(p + mean, dtype=np.float64)
    if rank < 2:
        raise MultilaterationError("collinear")
    basis, normal = vt[:2], vt[2]
    q = c @ basis.T
    qq = np.sum(q**2, axis=1)
    rhs = (rr - rr.mean()) - (qq - qq.mean())
    uv, *_ = np.linalg.lstsq(-2.0 * (q - q.mean(axis=0)), rhs, rcond=None)
    h = math.sqrt(max(float(np.mean(rr - np.sum((q - uv) ** 2, axis=1))), 0.0))
    if normal[2] > 0:
        normal = -normal
    side = 1.0 if below else -1.0
    if abs(normal[2]) < 1e-12:
        side = 1.0
    return np.asarray(mean + uv @ basis + side * h * normal, dtype=np.float64)


def _plain_distances(p: FloatArray, a: FloatArray) -> FloatArray:
    d = p - a
    out: FloatArray = np.sqrt(np.einsum("ij,ij->i", d, d))
    return out


def _plain_refine(a: FloatArray, r: FloatArray, p0: FloatArray, fixed_z: bool) -> tuple[
    FloatArray, int
]:
    free = slice(0, 2) if fixed_z else slice(0, 3)
    p = p0.copy()

    def cost(x: FloatArray) -> float:
        e = r - _plain_distances(x, a)
        return float(e @ e)

    current = cost(p)
    iterations = 0
    for iterations in range(1, 51):  # noqa: B007
        d = p - a
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        dist = np.where(dist < 1e-12, 1e-12, dist)
        residual = r - dist
        jac = -(d / dist[:, None])[:, free]
        jt = jac.T
        try:
            step = np.linalg.solve(jt @ jac, jt @ -residual)
        except np.linalg.LinAlgError:
            step, *_ = np.linalg.lstsq(jac, -residual, rcond=None)
        if not np.all(np.isfinite(step)):
            break
        full = np.zeros(3)
        full[free] = step
        size = math.sqrt(float(full @ full))
        if size < max(1e-9, 1e-12 * math.sqrt(float(p @ p))):
            break
        t = 1.0
        while t > 1e-6:
            trial = p + t * full
            trial_cost = cost(trial)
            if trial_cost <= current:
                break
            t *= 0.5
        else:
            break
        p, previous, current = trial, current, trial_cost
        if t * size < max(1e-9, 1e-12 * math.sqrt(float(p @ p))):
            break
        if previous - current <= 1e-30:
            break
    return p, iterations


def _plain_solve(a: FloatArray, r: FloatArray, z: float | None, below: bool) -> tuple[
    FloatArray, float, int
]:
    p, iterations = _plain_refine(a, r, _plain_start(a, r, z, below), z is not None)
    residual = r - _plain_distances(p, a)
    return p, float(np.sqrt(np.mean(residual**2))), iterations


def _plain_fix(a: FloatArray, r: FloatArray, z: float | None, below: bool,
               outlier: float | None) -> Fix:
    n = a.shape[0]
    p, rms, iterations = _plain_solve(a, r, z, below)
    used: tuple[int, ...] = tuple(range(n))
    dropped: tuple[int, ...] = ()
    flat_3d = z is None and _plain_rank(a - a.mean(axis=0))[0] < 3
    if outlier is not None and rms > outlier and n >= (2 if z is not None else 3) + 2 \
            and not flat_3d:
        best = None
        for k in range(n):
            keep = np.arange(n) != k
            try:
                pk, rk, ik = _plain_solve(a[keep], r[keep], z, below)
            except MultilaterationError:
                continue
            if r[k] - np.linalg.norm(pk - a[k]) <= 0.0:
                continue
            if best is None or rk < best[0]:
                best = (rk, k, pk, ik)
        if best is not None and best[0] <= 0.5 * rms:
            rms, k, p, iterations = best
            used, dropped = tuple(i for i in range(n) if i != k), (k,)
    residuals = r - np.linalg.norm(p - a, axis=1)
    return Fix((float(p[0]), float(p[1]), float(p[2])), rms,
               tuple(float(x) for x in residuals), used, dropped, iterations)


CEILING = np.array(DEFAULT_ANCHORS, dtype=np.float64)
MIXED = np.array(
    [(0, 0, 2.5), (4, 0, 1.0), (4, 5, 2.2), (0, 5, 0.5), (2, 2.5, 2.9), (1, 4, 1.7)],
    dtype=np.float64,
)


@pytest.mark.timeout(60)
def test_fixes_have_the_plain_forms_bits() -> None:
    """Ceiling anchors (coplanar: the emulated tags' case), three of them, six at mixed
    heights with a biased range (outlier rejection), known height, above the anchors."""
    rng = np.random.default_rng(3)
    compared = 0
    for trial in range(240):
        kind = trial % 4
        a = (CEILING, CEILING[rng.permutation(4)[:3]], MIXED, MIXED[:5])[kind]
        p = np.array([rng.uniform(0.2, 3.8), rng.uniform(0.2, 4.8), rng.uniform(0.0, 0.4)])
        r = np.linalg.norm(a - p, axis=1) + rng.normal(0.0, 0.07, len(a))
        if rng.random() < 0.4:
            r[rng.integers(len(a))] += rng.uniform(0.3, 1.0)
        r = np.maximum(np.round(r * 1000.0) / 1000.0, 0.0)
        for z, below, outlier in ((None, True, 0.1), (0.15, True, 0.1), (None, False, None)):
            try:
                want = _plain_fix(a, r, z, below, outlier)
            except MultilaterationError:
                with pytest.raises(MultilaterationError):
                    multilaterate(a, r, z=z, below_anchors=below, outlier_rms_m=outlier)
                continue
            got = multilaterate(a, r, z=z, below_anchors=below, outlier_rms_m=outlier)
            assert got == want, (trial, z, below)
            compared += 1
    assert compared > 600


# --------------------------------------------------------------- a tag's answers


def _plain_report(tag: EmulatedUwbTag, rng: np.random.Generator,
                  true: FloatArray) -> LocationReport:
    anchors = tag._anchors
    distances = np.linalg.norm(anchors - true, axis=1)
    n = len(distances)
    noise = rng.normal(0.0, tag.sigma_m, n)
    nlos = rng.random(n) < tag.nlos_probability
    bias = rng.uniform(tag.nlos_bias_m[0], tag.nlos_bias_m[1], n)
    los_q = rng.integers(85, 101, n)
    nlos_q = rng.integers(40, 80, n)
    measured = np.maximum(distances + noise + np.where(nlos, bias, 0.0), 0.0)
    chosen = np.argsort(distances, kind="stable")[: tag.max_ranges]
    measured_mm = np.round(measured * 1000.0) / 1000.0
    anchors_mm = np.round(anchors * 1000.0) / 1000.0
    fix = _plain_fix(anchors_mm[chosen], measured_mm[chosen], None, True, 0.1)
    quality = int(np.clip(round(100.0 - 400.0 * fix.residual_rms_m), 0, 100))
    ranges = tuple(
        AnchorRange(
            address=tag._addresses[i],
            distance_m=float(measured_mm[i]),
            quality=int(nlos_q[i] if nlos[i] else los_q[i]),
            anchor=Position(float(anchors_mm[i, 0]), float(anchors_mm[i, 1]),
                            float(anchors_mm[i, 2]), 100),
        )
        for i in chosen
    )
    return LocationReport(Position(*fix.position, quality=quality), ranges)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("anchors", [CEILING, MIXED])
def test_a_seeded_tags_answers_are_the_plain_forms_bytes(anchors: FloatArray) -> None:
    path = iter(
        (1.0 + 0.01 * k, 2.0 + 0.013 * k, 0.15) for k in range(200)
    )
    positions: list[tuple[float, float, float]] = []

    def source() -> tuple[float, float, float]:
        positions.append(next(path))
        return positions[-1]

    tag = EmulatedUwbTag(source, anchors.tolist(), seed=42, nlos_probability=0.2)
    rng = np.random.default_rng(42)
    for _ in range(200):
        got = encode_loc_get_response(tag.measure())
        want = encode_loc_get_response(_plain_report(tag, rng, np.array(positions[-1])))
        assert got == want


# ------------------------------------------------------------- the loop's timers


class _Dev:
    pass


def test_timers_give_each_due_slot_once_and_forget_stale_times() -> None:
    timers = _Timers()
    a, b, c = (_Slot(_Dev()) for _ in range(3))  # type: ignore[arg-type]
    timers.set(a, 100)
    timers.set(b, 50)
    timers.set(b, 300)  # moved later: its time 50 is stale
    timers.set(c, 100)
    assert timers.next_ns() == 100
    assert set(timers.pop_due(99)) == set()
    assert set(timers.pop_due(100)) == {a, c}
    # Taken slots have no time until their turn sets one, even the same one again.
    assert a.due_ns is None and c.due_ns is None
    timers.set(a, 100)
    assert timers.pop_due(200) == [a]
    c.alive = False
    timers.set(c, 250)
    assert timers.next_ns() == 300
    assert timers.pop_due(1000) == [b]
    assert timers.next_ns() is None


# ------------------------------------------------ a board reading many setpoints at once


class _NoLoop:
    """Stands in for a DeviceLoop that never runs: the test gives the board its turns."""

    running = True

    def __init__(self) -> None:
        self.devices: set[object] = set()

    def add(self, device: object) -> None:
        self.devices.add(device)

    def serves(self, device: object) -> bool:
        return device in self.devices

    def discard(self, device: object) -> None:
        self.devices.discard(device)

    def wake(self) -> None:
        pass


@pytest.mark.timeout(30)
def test_setpoints_read_at_once_leave_the_world_as_one_by_one() -> None:
    """A board that reads several setpoints in one chunk (a loop that fell behind) gives
    the world only the last, which leaves it exactly as applying each in turn would; an
    e-stop among them wins over the ones before it."""
    import os
    import tty

    from firmware_iface.motor_messages import Estop, EstopAction, Setpoint, encode_message
    from sim_hw.motor_board import EmulatedMotorBoard

    world = World(WorldConfig(wheel_gain_sigma=0.05), [(1.0, 1.0), (2.0, 2.0)], seed=2)
    plain = World(WorldConfig(wheel_gain_sigma=0.05), [(1.0, 1.0), (2.0, 2.0)], seed=2)
    board = EmulatedMotorBoard(world, 1)
    board.serve_on(_NoLoop())
    board.start()
    fd = os.open(board.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        speeds = [(10.0, -5.0, 3.0), (40.0, 40.0, -40.0), (-7.5, 2.25, 30.0)]
        frames = [encode_message(Setpoint(w), k + 1, 0) for k, w in enumerate(speeds)]
        os.write(fd, b"".join(frames))
        board._turn(True)
        for w in speeds:
            plain.set_wheel_setpoints(1, *w)
        assert np.array_equal(world.wheel_setpoints(1), plain.wheel_setpoints(1))
        assert board.last_command_seq == 3
        assert not world.state(1).estopped
        estop = encode_message(Estop(EstopAction.ENGAGE), 9, 0)
        os.write(fd, frames[0] + estop)
        board._turn(True)
        assert world.state(1).estopped
        assert np.array_equal(world.wheel_setpoints(1), np.zeros(3))
    finally:
        os.close(fd)
        board._loop = None
        board.stop()
