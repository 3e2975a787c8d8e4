"""Tests of fleet.control.safety: the room geofence and the minimum separation of guard_velocity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.config import parse_config
from fleet.control.safety import FENCE, SEPARATION, Fence, guard_velocity

# Room [0, 4] x [0, 5] with a 0.25 m margin: the fence is [0.25, 3.75] x [0.25, 4.75].
FENCE_BOX = Fence.from_room(((0.0, 0.0), (4.0, 5.0)), 0.25)


def vec(x: float, y: float) -> np.ndarray:
    return np.array([x, y], dtype=float)


def fence_only(v: np.ndarray, pos: np.ndarray, brake: float = 2.0):
    return guard_velocity(v, pos, FENCE_BOX, [], 0.0, brake)


# -- Fence --------------------------------------------------------------------------------


def test_fence_from_room_shrinks_by_margin() -> None:
    assert FENCE_BOX.lo == (0.25, 0.25)
    assert FENCE_BOX.hi == (3.75, 4.75)
    assert FENCE_BOX.contains(vec(0.25, 4.75))  # the border is inside
    assert not FENCE_BOX.contains(vec(0.2, 2.0))
    assert not FENCE_BOX.contains(vec(2.0, 4.8))


def test_fence_from_room_rejects_a_margin_that_eats_the_room() -> None:
    # x extent 1 m: a 0.5 m margin leaves lo.x == hi.x == 0.5, nothing strictly inside.
    with pytest.raises(ValueError, match=r"margin of 0\.5 m leaves nothing"):
        Fence.from_room(((0.0, 0.0), (1.0, 3.0)), 0.5)
    with pytest.raises(ValueError, match="leaves nothing"):
        Fence.from_room(((0.0, 0.0), (4.0, 5.0)), 2.6)  # y: 2.6 > 5 - 2.6
    # just below the limit still works
    f = Fence.from_room(((0.0, 0.0), (1.0, 3.0)), 0.49)
    assert f.lo == pytest.approx((0.49, 0.49)) and f.hi == pytest.approx((0.51, 2.51))


def test_fence_from_config_room() -> None:
    cfg = parse_config(
        """
[[robots]]
id = "r1"
[safety]
room = [[-1.0, 0.0], [3.0, 2.0]]
fence_margin = 0.5
"""
    )
    f = Fence.from_room(cfg.room, cfg.safety.fence_margin)
    assert f.lo == (-0.5, 0.5) and f.hi == (2.5, 1.5)


# -- fence rule ---------------------------------------------------------------------------


def test_toward_wall_capped_at_brake_speed_other_axis_untouched() -> None:
    # d = 3.75 - 3.39 = 0.36 m to the +x fence, a = 2: cap sqrt(2*2*0.36) = 1.2 m/s.
    # y: 1.75 m to the lower fence (cap sqrt(7) = 2.65), 2.75 m to the upper: -0.5 kept.
    g = fence_only(vec(3.0, -0.5), vec(3.39, 2.0))
    assert g.v[0] == pytest.approx(1.2, abs=1e-12)
    assert g.v[1] == -0.5
    assert g.actions == frozenset({FENCE})


def test_toward_lower_wall_capped() -> None:
    # y = 0.25 + 0.0625 -> d = 0.0625, a = 2: cap sqrt(0.25) = 0.5 m/s toward -y.
    g = fence_only(vec(0.3, -4.0), vec(2.0, 0.3125))
    assert g.v[1] == pytest.approx(-0.5, abs=1e-12)
    assert g.v[0] == 0.3
    assert g.actions == frozenset({FENCE})


def test_below_cap_and_away_from_wall_untouched() -> None:
    pos = vec(3.39, 2.0)
    # toward the wall but under the 1.2 m/s cap
    g = fence_only(vec(1.1, 0.0), pos)
    assert np.array_equal(g.v, [1.1, 0.0]) and g.actions == frozenset()
    # away from the +x wall: 3.14 m to the -x fence, cap sqrt(2*2*3.14) = 3.54 > 3
    g = fence_only(vec(-3.0, 0.5), pos)
    assert np.array_equal(g.v, [-3.0, 0.5]) and g.actions == frozenset()


def test_input_velocity_not_mutated() -> None:
    v = vec(3.0, 0.0)
    fence_only(v, vec(3.39, 2.0))
    assert np.array_equal(v, [3.0, 0.0])


def test_on_the_fence_no_motion_outward() -> None:
    # exactly at hi.x: d = 0 -> cap 0; moving along the wall is still fine
    g = fence_only(vec(0.4, 0.3), vec(3.75, 2.0))
    assert np.array_equal(g.v, [0.0, 0.3])
    assert g.actions == frozenset({FENCE})


@pytest.mark.parametrize(
    ("pos", "v", "expected", "actions"),
    [
        # 0.35 m left of the fence (x = -0.1 < 0.25): moving further out is stopped ...
        ((-0.1, 2.0), (-0.5, 0.3), (0.0, 0.3), {FENCE}),
        # ... moving back in is allowed (3.85 m to hi.x: cap sqrt(2*2*3.85) = 3.92 > 0.5)
        ((-0.1, 2.0), (0.5, 0.3), (0.5, 0.3), set()),
        # above the fence in y (4.9 > 4.75): only -y motion allowed
        ((2.0, 4.9), (0.2, 0.7), (0.2, 0.0), {FENCE}),
        ((2.0, 4.9), (0.2, -0.7), (0.2, -0.7), set()),
        # outside on both axes (corner): both outward components stopped
        ((4.0, 5.0), (1.0, 1.0), (0.0, 0.0), {FENCE}),
    ],
)
def test_outside_the_fence_only_moving_back_in(pos, v, expected, actions) -> None:
    g = fence_only(vec(*v), vec(*pos))
    assert g.v == pytest.approx(np.array(expected), abs=1e-12)
    assert g.actions == frozenset(actions)


def test_no_fence_no_limit() -> None:
    g = guard_velocity(vec(10.0, -10.0), vec(100.0, -100.0), None, [], 0.0, 1.0)
    assert np.array_equal(g.v, [10.0, -10.0]) and g.actions == frozenset()
    assert g.nearest_m == math.inf


# -- separation ---------------------------------------------------------------------------


def test_head_on_capped_at_brake_speed_tangential_kept() -> None:
    # other 0.8 m to +x, min_sep 0.3, a = 0.5: closing cap sqrt(2*0.5*0.5) = sqrt(0.5)
    # = 0.70711. v = (1.0, 0.4): closing 1.0 -> 0.70711, the tangential 0.4 is kept.
    g = guard_velocity(vec(1.0, 0.4), vec(1.0, 2.0), None, [vec(1.8, 2.0)], 0.3, 0.5)
    assert g.v[0] == pytest.approx(math.sqrt(0.5), abs=1e-12)
    assert g.v[1] == pytest.approx(0.4, abs=1e-12)
    assert g.actions == frozenset({SEPARATION})
    assert g.nearest_m == pytest.approx(0.8)


def test_both_robots_of_a_head_on_pair_brake() -> None:
    # symmetric: the other robot, seeing the first at -x, is capped the same way
    a, b = vec(1.0, 2.0), vec(1.8, 2.0)
    ga = guard_velocity(vec(2.0, 0.0), a, None, [b], 0.3, 0.5)
    gb = guard_velocity(vec(-2.0, 0.0), b, None, [a], 0.3, 0.5)
    assert ga.v == pytest.approx([math.sqrt(0.5), 0.0], abs=1e-12)
    assert gb.v == pytest.approx([-math.sqrt(0.5), 0.0], abs=1e-12)


def test_diagonal_approach_closing_component_only() -> None:
    # other at (3, 4) relative: d = 5, unit away = (-0.6, -0.8). min_sep 0.5, a = 1:
    # cap sqrt(2*1*4.5) = 3.0. v = (3, 4) -> closing 5 -> remove 2 along "away":
    # v + 2*(-0.6, -0.8) = (1.8, 2.4); closing speed now (1.8*0.6 + 2.4*0.8) = 3.0.
    g = guard_velocity(vec(3.0, 4.0), vec(0.0, 0.0), None, [vec(3.0, 4.0)], 0.5, 1.0)
    assert g.v == pytest.approx([1.8, 2.4], abs=1e-12)
    assert g.nearest_m == pytest.approx(5.0)


@pytest.mark.parametrize("d", [0.3, 0.2])
def test_inside_min_separation_no_closing_motion_left(d: float) -> None:
    # pos at the origin so that the distance is exactly d (1.0 + 0.3 - 1.0 is not 0.3,
    # and sqrt(2*a*4e-17) = 9e-9 m/s would be left)
    pos, other = vec(0.0, 0.0), vec(d, 0.0)
    # toward the other: the closing x component is removed, y kept
    g = guard_velocity(vec(0.5, 0.25), pos, None, [other], 0.3, 1.0)
    assert g.v == pytest.approx([0.0, 0.25], abs=1e-12)
    assert g.actions == frozenset({SEPARATION})
    # moving away is allowed untouched
    g = guard_velocity(vec(-0.5, 0.25), pos, None, [other], 0.3, 1.0)
    assert np.array_equal(g.v, [-0.5, 0.25]) and g.actions == frozenset()


def test_min_separation_zero_disables_the_rule() -> None:
    g = guard_velocity(vec(1.0, 0.0), vec(1.0, 1.0), None, [vec(1.01, 1.0)], 0.0, 1.0)
    assert np.array_equal(g.v, [1.0, 0.0])
    assert g.actions == frozenset()


def test_coincident_robots_stop() -> None:
    g = guard_velocity(vec(0.3, -0.2), vec(1.0, 1.0), None, [vec(1.0, 1.0)], 0.3, 1.0)
    assert np.array_equal(g.v, [0.0, 0.0])
    assert g.actions == frozenset({SEPARATION})
    assert g.nearest_m == 0.0
    # already still: nothing to change, no action reported
    g = guard_velocity(vec(0.0, 0.0), vec(1.0, 1.0), None, [vec(1.0, 1.0)], 0.3, 1.0)
    assert g.actions == frozenset()


def test_nearest_is_the_minimum_over_others() -> None:
    others = [vec(4.0, 1.0), vec(1.0, 3.0), vec(-2.0, 5.0)]  # distances 3, 2, 5
    g = guard_velocity(vec(0.0, 0.0), vec(1.0, 1.0), None, others, 0.3, 1.0)
    assert g.nearest_m == pytest.approx(2.0)
    assert g.actions == frozenset()


def test_nearest_reported_even_with_separation_off() -> None:
    g = guard_velocity(vec(0.0, 0.0), vec(1.0, 1.0), None, [vec(1.0, 3.0)], 0.0, 1.0)
    assert g.nearest_m == pytest.approx(2.0)


def closing_and_cap(v, pos, other, min_sep, brake):
    r = pos - other
    d = float(np.hypot(*r))
    return -float(v @ (r / d)), math.sqrt(2.0 * brake * max(0.0, d - min_sep))


def test_two_others_at_right_angles_both_capped() -> None:
    # others 0.8 m to +x and 0.8 m to +y, min_sep 0.3, a = 1: each cap sqrt(2*0.5) = 1.0;
    # the corrections are orthogonal, so v = (3, 2) -> (1, 1) whatever the order
    pos = vec(1.0, 1.0)
    others = [vec(1.8, 1.0), vec(1.0, 1.8)]
    for order in (others, others[::-1]):
        g = guard_velocity(vec(3.0, 2.0), pos, None, order, 0.3, 1.0)
        assert g.v == pytest.approx([1.0, 1.0], abs=1e-12)


def test_separation_caps_hold_for_every_other_robot() -> None:
    # o1 0.4 m to +x: cap sqrt(2*1*0.1) = 0.447; v closes at 0.4, under the cap.
    # o2 0.35 m along (-0.6, 0.8): cap sqrt(2*1*0.05) = 0.316; v closes at
    # -(0.4*0.6 - 2.0*0.8) = 1.36 -> the correction adds 1.044*(0.6, -0.8) = (0.626, -0.835)
    # -> v = (1.026, 1.165), which now closes on o1 at 1.026 > 0.447.
    pos = vec(0.0, 0.0)
    others = [vec(0.4, 0.0), vec(-0.21, 0.28)]
    g = guard_velocity(vec(0.4, 2.0), pos, None, others, 0.3, 1.0)
    for other in others:
        closing, cap = closing_and_cap(g.v, pos, other, 0.3, 1.0)
        assert closing <= cap + 1e-9


def test_actions_name_exactly_the_rules_that_changed_v() -> None:
    pos = vec(3.39, 2.0)  # 0.36 m from the +x fence: cap 1.2 at a = 2
    other = vec(3.39, 1.0)  # 1 m below, min_sep 0.3: closing cap sqrt(2*2*0.7) = 1.673
    # neither rule binds
    g = guard_velocity(vec(1.0, -1.0), pos, FENCE_BOX, [other], 0.3, 2.0)
    assert g.actions == frozenset()
    # only the fence (x 1.5 -> 1.2); y -1.0 under the separation cap
    g = guard_velocity(vec(1.5, -1.0), pos, FENCE_BOX, [other], 0.3, 2.0)
    assert g.actions == frozenset({FENCE})
    assert g.v == pytest.approx([1.2, -1.0], abs=1e-12)
    # only separation (y -2.0 -> -1.673); x under the fence cap
    g = guard_velocity(vec(1.0, -2.0), pos, FENCE_BOX, [other], 0.3, 2.0)
    assert g.actions == frozenset({SEPARATION})
    assert g.v == pytest.approx([1.0, -math.sqrt(2.8)], abs=1e-12)
    # both
    g = guard_velocity(vec(1.5, -2.0), pos, FENCE_BOX, [other], 0.3, 2.0)
    assert g.actions == frozenset({FENCE, SEPARATION})
    assert g.v == pytest.approx([1.2, -math.sqrt(2.8)], abs=1e-12)


# -- property: the guarded robot can always brake before the fence ------------------------

_coord_x = st.floats(0.25, 3.75, allow_nan=False)
_coord_y = st.floats(0.25, 4.75, allow_nan=False)
_speed = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    x=_coord_x,
    y=_coord_y,
    vx=_speed,
    vy=_speed,
    brake=st.floats(0.1, 5.0),
    others=st.lists(st.tuples(_coord_x, _coord_y), max_size=3),
    min_sep=st.sampled_from([0.0, 0.3]),
)
def test_guarded_velocity_never_brakes_past_the_fence(x, y, vx, vy, brake, others, min_sep):
    pos = vec(x, y)
    g = guard_velocity(vec(vx, vy), pos, FENCE_BOX, [vec(*o) for o in others], min_sep, brake)
    for axis in (0, 1):
        v = float(g.v[axis])
        # braking at constant deceleration `brake` from v covers v^2/(2a) along the axis;
        # the guard's own tolerance (_EPS = 1e-9 m/s) adds at most |v|*1e-9/a to that.
        stop = float(pos[axis]) + math.copysign(v * v / (2.0 * brake), v)
        slack = 1e-9 + abs(v) * 1e-9 / brake
        assert FENCE_BOX.lo[axis] - slack <= stop <= FENCE_BOX.hi[axis] + slack


def test_slide_turns_the_removed_closing_speed_to_the_right() -> None:
    # Head-on at d = 0.3 = min_sep: the cap is 0, so the whole closing speed 0.5 is taken
    # away and, with slide = 1, given back turned 90 degrees clockwise from the direction
    # to the other robot (+x): to -y. The other robot, seeing this one at -x, slides +y:
    # the two turn around each other instead of stopping nose to nose. (1e-7: 1.3 - 1.0
    # is a hair over 0.3 in floats, which leaves a cap of ~1e-8 m/s.)
    pos, other = vec(1.0, 1.0), vec(1.3, 1.0)
    g = guard_velocity(vec(0.5, 0.0), pos, None, [other], 0.3, 1.0, slide=1.0)
    assert g.v == pytest.approx([0.0, -0.5], abs=1e-7)
    h = guard_velocity(vec(-0.5, 0.0), other, None, [pos], 0.3, 1.0, slide=1.0)
    assert h.v == pytest.approx([0.0, 0.5], abs=1e-7)
    # slide 0 (the default) only stops
    z = guard_velocity(vec(0.5, 0.0), pos, None, [other], 0.3, 1.0)
    assert z.v == pytest.approx([0.0, 0.0], abs=1e-7)


def test_pairs_and_arrays_give_the_same_guard() -> None:
    rng = np.random.default_rng(5)
    fence = Fence((0.3, 0.3), (3.7, 4.7))
    for _ in range(300):
        pos, v = rng.uniform(0, 4, size=2), rng.normal(size=2) * 0.5
        others = [pos + rng.normal(size=2) * 0.5 for _ in range(3)]
        a = guard_velocity(v, pos, fence, others, 0.4, 1.0, slide=1.0)
        b = guard_velocity(
            (float(v[0]), float(v[1])), (float(pos[0]), float(pos[1])), fence,
            [(float(o[0]), float(o[1])) for o in others], 0.4, 1.0, slide=1.0,
        )
        np.testing.assert_array_equal(a.v, b.v)
        assert a.actions == b.actions and a.nearest_m == b.nearest_m
