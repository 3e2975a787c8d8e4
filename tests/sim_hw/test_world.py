"""Physics of the hardware emulator: kinematics, motor model, limits, encoders, walls, clock."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_hw.world import (
    World,
    WorldClock,
    WorldConfig,
    forward_kinematics,
    inverse_kinematics,
    run_realtime,
)

R = 0.029
L = 0.1
# Ideal motors apart from the lag: the cases that compare with closed-form solutions.
FREE = WorldConfig(max_wheel_accel_rad_s2=math.inf)

finite = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False)


def run(world: World, seconds: float, dt: float = 0.01) -> None:
    for _ in range(round(seconds / dt)):
        world.step(dt)


# --------------------------------------------------------------------------- kinematics


@settings(max_examples=200, deadline=None)
@given(finite, finite, finite)
def test_inverse_then_forward_is_identity(vx: float, vy: float, om: float) -> None:
    twist = np.array([vx, vy, om])
    back = forward_kinematics(inverse_kinematics(twist))
    np.testing.assert_allclose(back, twist, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(finite, finite, finite, st.floats(0.0, 2.0 * math.pi))
def test_forward_then_inverse_is_identity_any_layout(
    w1: float, w2: float, w3: float, offset: float
) -> None:
    angles = (offset, offset + 2.0, offset + 4.2)
    w = np.array([w1, w2, w3])
    twist = forward_kinematics(w, wheel_radius_m=0.05, wheel_base_m=0.2, wheel_angles_rad=angles)
    back = inverse_kinematics(twist, wheel_radius_m=0.05, wheel_base_m=0.2, wheel_angles_rad=angles)
    np.testing.assert_allclose(back, w, atol=1e-9)


def test_kinematics_vectorised_over_leading_axes() -> None:
    twists = np.arange(24.0).reshape(2, 4, 3) / 10.0
    wheels = inverse_kinematics(twists)
    assert wheels.shape == (2, 4, 3)
    np.testing.assert_allclose(wheels[1, 2], inverse_kinematics(twists[1, 2]))


def test_wheel_patterns_of_pure_motions() -> None:
    s3 = math.sqrt(3.0) / 2.0
    np.testing.assert_allclose(inverse_kinematics([1.0, 0.0, 0.0]), [0.0, -s3 / R, s3 / R])
    np.testing.assert_allclose(inverse_kinematics([0.0, 1.0, 0.0]), [1 / R, -0.5 / R, -0.5 / R])
    np.testing.assert_allclose(inverse_kinematics([0.0, 0.0, 1.0]), [L / R] * 3)


def test_bad_wheel_layout_rejected() -> None:
    with pytest.raises(ValueError, match="span"):
        inverse_kinematics([1.0, 0.0, 0.0], wheel_angles_rad=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="axis of 3"):
        forward_kinematics([1.0, 2.0])


# --------------------------------------------------------------------------- motion


def test_step_response_matches_first_order_lag() -> None:
    world = World(FREE, [(1.0, 2.5)])
    world.set_body_velocity(0, 0.3, 0.0, 0.0)
    tau = FREE.motor_time_constant_s
    for t_end in (0.02, 0.1, 0.5, 1.5):
        run(world, t_end - world.time_s, dt=0.01)
        x, y, th = world.pose(0)
        expected = 1.0 + 0.3 * (t_end - tau * (1.0 - math.exp(-t_end / tau)))
        assert x == pytest.approx(expected, abs=1e-9)
        assert y == pytest.approx(2.5, abs=1e-12)
        assert th == pytest.approx(0.0, abs=1e-12)
    vx, vy, om = world.true_velocity(0)
    assert vx == pytest.approx(0.3, abs=1e-9)
    assert abs(vy) < 1e-12 and abs(om) < 1e-12


def test_step_size_does_not_change_the_answer() -> None:
    a, b = World(FREE, [(1.0, 1.0)]), World(FREE, [(1.0, 1.0)])
    for w in (a, b):
        w.set_body_velocity(0, 0.2, -0.1, 0.5)
    run(a, 1.0, dt=0.001)
    run(b, 1.0, dt=0.1)
    np.testing.assert_allclose(a.poses(), b.poses(), atol=1e-9)


def test_default_motors_reach_commanded_speed() -> None:
    world = World(starts=[(1.0, 2.5)])
    world.set_body_velocity(0, 0.3, 0.0, 0.0)
    run(world, 1.0)
    assert world.true_velocity(0) == pytest.approx((0.3, 0.0, 0.0), abs=1e-6)


def test_heading_rotates_body_velocity_into_world() -> None:
    world = World(FREE, [(2.0, 2.0, math.pi / 2.0)])
    world.set_body_velocity(0, 0.3, 0.0, 0.0)
    run(world, 1.0)
    vx, vy, _ = world.true_velocity(0)
    assert vx == pytest.approx(0.0, abs=1e-9) and vy == pytest.approx(0.3, abs=1e-9)
    x, y, _ = world.pose(0)
    assert x == pytest.approx(2.0, abs=1e-9) and y > 2.2


def test_translating_while_turning_traces_the_exact_arc() -> None:
    v, om = 0.3, 1.0
    world = World(FREE, [(2.0, 2.5)])
    world.set_body_velocity(0, v, 0.0, om)
    run(world, 1.0)  # let the lag settle, then the twist is constant
    x0, y0, th0 = world.pose(0)
    span = 2.0
    run(world, span, dt=0.02)
    bx, by = (v / om) * math.sin(om * span), (v / om) * (1.0 - math.cos(om * span))
    x, y, th = world.pose(0)
    assert x == pytest.approx(x0 + math.cos(th0) * bx - math.sin(th0) * by, abs=1e-8)
    assert y == pytest.approx(y0 + math.sin(th0) * bx + math.cos(th0) * by, abs=1e-8)
    assert math.remainder(th - th0 - om * span, 2.0 * math.pi) == pytest.approx(0.0, abs=1e-8)
    assert -math.pi < th <= math.pi


# --------------------------------------------------------------------------- limits


def test_translation_limit_keeps_direction() -> None:
    world = World(starts=[(2.0, 2.5)])
    world.set_body_velocity(0, 3.0, 4.0, 0.0)
    w_max = world.config.wheel_speed_limit_rad_s
    peak_speed = 0.0
    for _ in range(100):
        world.step(0.01)
        vx, vy, _ = world.true_velocity(0)
        peak_speed = max(peak_speed, math.hypot(vx, vy))
        assert np.all(np.abs(world.wheel_speeds(0)) <= w_max * (1 + 1e-12))
    vx, vy, om = world.true_velocity(0)
    assert abs(om) < 1e-9
    assert peak_speed <= 1.2 + 1e-9
    assert math.hypot(vx, vy) == pytest.approx(1.2, abs=1e-6)
    assert math.atan2(vy, vx) == pytest.approx(math.atan2(4.0, 3.0), abs=1e-9)


def test_rotation_limit() -> None:
    world = World(starts=[(2.0, 2.5)])
    world.set_body_velocity(0, 0.0, 0.0, -20.0)
    run(world, 1.0)
    assert world.true_velocity(0)[2] == pytest.approx(-6.6, abs=1e-6)


def test_wheel_saturation_scales_all_wheels_together() -> None:
    cfg = replace(FREE, max_wheel_speed_rad_s=10.0)
    world = World(cfg, [(2.0, 2.5)])
    world.set_body_velocity(0, 0.0, 1.0, 0.0)  # wheel 1 would need 34 rad/s
    target = world.wheel_setpoints(0)
    np.testing.assert_allclose(target, [10.0, -5.0, -5.0])
    run(world, 1.0)
    assert world.true_velocity(0) == pytest.approx((0.0, 10.0 * R, 0.0), abs=1e-6)


def test_acceleration_limit_holds() -> None:
    world = World(starts=[(2.0, 2.5)])
    a_max = world.config.max_wheel_accel_rad_s2
    dt = 0.002
    world.set_body_velocity(0, 1.0, 0.0, 2.0)
    prev = world.wheel_speeds(0)
    rates = []
    for k in range(400):
        if k == 200:
            world.set_body_velocity(0, -1.0, 0.5, 0.0)  # a hard reversal
        world.step(dt)
        now = world.wheel_speeds(0)
        rates.append(np.max(np.abs(now - prev)) / dt)
        prev = now
    assert max(rates) <= a_max * (1 + 1e-9)
    assert max(rates) == pytest.approx(a_max)  # the limit actually binds


def test_estop_brakes_at_the_acceleration_limit() -> None:
    world = World(starts=[(2.0, 2.5)])
    world.set_body_velocity(0, 0.5, 0.0, 0.0)
    run(world, 1.0)
    w0 = float(np.max(np.abs(world.wheel_speeds(0))))
    world.stop(0)
    assert world.state(0).estopped
    a_max = world.config.max_wheel_accel_rad_s2
    world.step(0.5 * w0 / a_max)
    assert float(np.max(np.abs(world.wheel_speeds(0)))) == pytest.approx(0.5 * w0, rel=1e-6)
    run(world, 1.0)
    assert world.true_velocity(0) == (0.0, 0.0, 0.0)
    world.set_wheel_setpoints(0, 1.0, 1.0, 1.0)
    assert not world.state(0).estopped


# --------------------------------------------------------------------------- encoders


def test_encoder_ticks_follow_wheel_angle() -> None:
    world = World(FREE, [(2.0, 2.5)])
    tpr = FREE.ticks_per_rev
    tau = FREE.motor_time_constant_s
    cmd = np.array([7.0, -3.5, 12.25])
    world.set_wheel_setpoints(0, *cmd)
    for _ in range(50):
        run(world, 0.013, dt=0.013)
        t = world.time_s
        angle = cmd * (t - tau * (1.0 - math.exp(-t / tau)))
        ticks = world.encoder_ticks(0)
        assert ticks.dtype == np.int32 and ticks.shape == (3,)
        assert np.all(np.abs(ticks - angle / (2.0 * math.pi) * tpr) <= 1.0)


def test_encoder_ticks_wrap_as_int32() -> None:
    tpr = 1 << 30  # two revolutions overflow a signed 32-bit counter
    world = World(replace(FREE, ticks_per_rev=tpr), [(2.0, 2.5)])
    world.set_wheel_setpoints(0, 10.0, -10.0, 10.0)
    seen_wrap = False
    for _ in range(30):
        world.step(0.1)
        ticks = world.encoder_ticks(0).astype(np.int64)
        counts = np.floor(world.wheel_angles(0) / (2.0 * math.pi) * tpr).astype(np.int64)
        assert np.all((ticks - counts) % (1 << 32) == 0)
        seen_wrap |= bool(np.any(counts != ticks))
    assert seen_wrap
    assert world.state(0).encoder_ticks == tuple(int(t) for t in world.encoder_ticks(0))


# --------------------------------------------------------------------------- walls


def test_wall_stops_robot_and_encoders_keep_counting() -> None:
    cfg = WorldConfig()
    world = World(cfg, [(0.5, 2.5)])
    world.set_body_velocity(0, -0.5, 0.0, 0.0)
    run(world, 2.0)
    x, y, _ = world.pose(0)
    assert x == cfg.body_radius_m
    assert y == pytest.approx(2.5, abs=1e-9)
    assert world.true_velocity(0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    state = world.state(0)
    assert state.at_wall and state.vx == 0.0
    before = world.encoder_ticks(0)
    run(world, 0.5)
    assert world.pose(0)[0] == cfg.body_radius_m
    assert np.any(world.encoder_ticks(0) != before)  # wheels slip on the floor
    world.set_body_velocity(0, 0.5, 0.0, 0.0)
    run(world, 1.0)
    assert world.pose(0)[0] > 0.45 and world.true_velocity(0)[0] == pytest.approx(0.5)


def test_robot_slides_along_wall() -> None:
    cfg = WorldConfig()
    world = World(cfg, [(3.7, 4.5)])
    world.set_body_velocity(0, 0.6, 0.6, 0.0)  # into the corner at x = 4, y = 5
    run(world, 0.2)
    world.set_body_velocity(0, 0.5, -0.3, 0.0)
    run(world, 2.0)
    x, _, _ = world.pose(0)
    assert x == cfg.room_width_m - cfg.body_radius_m
    vx, vy, _ = world.true_velocity(0)
    assert vx == 0.0 and vy == pytest.approx(-0.3, abs=1e-6)


def test_every_robot_stays_in_the_room() -> None:
    cfg = WorldConfig(wheel_gain_sigma=0.1)
    starts = [(0.83, 2.20), (0.35, 1.74), (0.67, 0.88), (0.56, 0.48)]
    world = World(cfg, starts, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        for i in range(4):
            world.set_body_velocity(i, *rng.uniform(-1.5, 1.5, 3))
        run(world, 0.25, dt=0.05)
        p = world.poses()
        assert np.all(p[:, 0] >= cfg.body_radius_m)
        assert np.all(p[:, 0] <= cfg.room_width_m - cfg.body_radius_m)
        assert np.all(p[:, 1] >= cfg.body_radius_m)
        assert np.all(p[:, 1] <= cfg.room_length_m - cfg.body_radius_m)


# --------------------------------------------------------------------------- determinism


def _scripted_run(seed: int) -> np.ndarray:
    cfg = WorldConfig(wheel_gain_sigma=0.05)
    world = World(cfg, [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0), (1.0, 4.0)], seed=seed)
    for i in range(4):
        world.set_body_velocity(i, 0.2, -0.1 * i, 0.3)
    run(world, 1.0)
    return np.concatenate([world.poses().ravel(), *[world.encoder_ticks(i) for i in range(4)]])


def test_deterministic_under_seed() -> None:
    a, b, c = _scripted_run(7), _scripted_run(7), _scripted_run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_no_mismatch_means_seed_is_irrelevant() -> None:
    a = World(FREE, [(1.0, 1.0)], seed=1)
    b = World(FREE, [(1.0, 1.0)], seed=2)
    for w in (a, b):
        w.set_body_velocity(0, 0.3, 0.1, 0.2)
        run(w, 0.5)
    np.testing.assert_array_equal(a.poses(), b.poses())


# --------------------------------------------------------------------------- validation


def test_bad_parameters_and_arguments_rejected() -> None:
    with pytest.raises(ValueError, match="wheel_radius_m"):
        WorldConfig(wheel_radius_m=0.0)
    with pytest.raises(ValueError, match="ticks_per_rev"):
        WorldConfig(ticks_per_rev=0)
    with pytest.raises(ValueError, match="does not fit"):
        WorldConfig(room_width_m=0.2)
    with pytest.raises(ValueError, match="robot 1"):
        World(starts=[(1.0, 1.0), (0.05, 1.0)])
    world = World(starts=[(1.0, 1.0)])
    with pytest.raises(IndexError):
        world.pose(1)
    with pytest.raises(IndexError):
        world.pose(-1)
    with pytest.raises(ValueError, match="finite"):
        world.set_wheel_setpoints(0, math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="dt"):
        world.step(-0.1)


def test_anchor_ranges() -> None:
    world = World(starts=[(0.5, 0.5)])
    ranges = world.anchor_ranges(0)
    dz = 2.0 - world.config.tag_height_m
    assert ranges.shape == (4,)
    assert ranges[0] == pytest.approx(math.sqrt(0.5 + dz * dz))
    assert ranges[2] == pytest.approx(math.sqrt(3.5**2 + 4.5**2 + dz * dz))


# --------------------------------------------------------------------------- real time


def test_clock_advances_monotonically_and_stops() -> None:
    world = World(starts=[(2.0, 2.5)])
    with WorldClock(world, rate_hz=500.0, speed=50.0) as clock:
        assert clock.running
        seen = []
        for k in range(1, 6):
            assert world.wait_for_time(0.05 * k, timeout=10.0)
            seen.append(world.time_s)
        world.set_body_velocity(0, 0.3, 0.0, 0.0)  # from another thread while it runs
        # Half a second of world time from the command, not from the last wait: at 50x a
        # 10 ms delay of this thread (one CI run) is 0.5 s of world time gone already.
        assert world.wait_for_time(world.time_s + 0.5, timeout=10.0)
    assert not clock.running
    assert clock._thread is not None and not clock._thread.is_alive()
    assert seen == sorted(seen)
    assert world.time_s == pytest.approx(clock.ticks / 500.0)
    assert world.pose(0)[0] > 2.0
    frozen = world.time_s
    assert not world.wait_for_time(frozen + 1.0, timeout=0.05)  # nothing steps it now


def test_run_realtime_unpaced_in_a_thread() -> None:
    world = World(starts=[(2.0, 2.5)])
    stop = threading.Event()
    result: list[int] = []
    thread = threading.Thread(
        target=lambda: result.append(run_realtime(world, 1000.0, stop, speed=math.inf))
    )
    thread.start()
    assert world.wait_for_time(0.2, timeout=10.0)
    stop.set()
    thread.join(timeout=5.0)
    assert not thread.is_alive()
    assert result and world.time_s == pytest.approx(result[0] / 1000.0)


def test_clock_reraises_loop_error() -> None:
    class Broken(World):
        def step(self, dt: float) -> None:
            raise RuntimeError("physics broke")

    clock = WorldClock(Broken(starts=[(2.0, 2.5)]), rate_hz=100.0)
    clock.start()
    assert clock._thread is not None
    clock._thread.join(timeout=5.0)
    with pytest.raises(RuntimeError, match="physics broke"):
        clock.stop()
    assert not clock.running


def test_clock_rejects_bad_rates() -> None:
    world = World()
    with pytest.raises(ValueError):
        WorldClock(world, rate_hz=0.0)
    with pytest.raises(ValueError):
        WorldClock(world, speed=-1.0)
    with pytest.raises(ValueError):
        run_realtime(world, 100.0, threading.Event(), speed=0.0)
