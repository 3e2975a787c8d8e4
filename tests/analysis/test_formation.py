"""Tests of fleet.analysis.formation: formation error, velocity spread, the convergence summary,
the truth-log reader and the demo's ring fleet."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.formation import (
    FORMATION_TOL_M,
    Trajectories,
    formation_error,
    read_truth,
    ring_config,
    summarize,
    velocity_spread,
)

# -- formation_error / velocity_spread ----------------------------------------------------

OFFSETS = np.array([[0.3, 0.3], [-0.3, 0.3], [0.3, -0.3], [-0.3, -0.3]])


def test_formation_error_zero_in_formation_anywhere() -> None:
    shifts = np.array([[0.0, 0.0], [1.5, -2.0], [-7.25, 3.0]])
    pos = OFFSETS[None, :, :] + shifts[:, None, :]  # (3, 4, 2)
    assert formation_error(pos, OFFSETS) == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)


def test_formation_error_hand_case() -> None:
    # offsets 0; positions (0,0), (0,0), (3,0): mean (1,0), deviations 1, 1, 2 ->
    # RMS sqrt((1 + 1 + 4)/3) = sqrt(2)
    pos = np.array([[[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]]])
    assert formation_error(pos, np.zeros((3, 2))) == pytest.approx([math.sqrt(2.0)])
    # the same shape shifted by offsets (1, 1), (2, 2), (3, 3) -> same error
    off = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    assert formation_error(pos + off, off) == pytest.approx([math.sqrt(2.0)])


def test_formation_error_two_robots_off_by_one() -> None:
    # 2 robots, r2 1 m right of its slot: rel (0,0), (1,0), deviations 0.5 each -> 0.5
    pos = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    off = np.array([[0.0, 0.0], [1.0, 0.0]])
    assert formation_error(pos, off) == pytest.approx([0.5])


def test_velocity_spread_hand_case() -> None:
    # velocities (0,0), (0,0), (3,0): mean (1,0), distances 1, 1, 2 -> 2
    # second sample: (1,1), (1,1), (1,1): all equal -> 0
    # third: (0,0), (0,4), (0,2): mean (0,2), distances 2, 2, 0 -> 2
    vel = np.array(
        [
            [[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]],
            [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]],
            [[0.0, 0.0], [0.0, 4.0], [0.0, 2.0]],
        ]
    )
    assert velocity_spread(vel) == pytest.approx([2.0, 0.0, 2.0])


# -- summarize ----------------------------------------------------------------------------

DT = 0.05
T0 = 1000.0  # wall clock of the first sample: times are not assumed to start at 0


def decaying(floor: float = 0.0, t_end: float = 10.0) -> Trajectories:
    """Two robots, offsets (0,0) and (1,0); r1 stays at the origin, r2 at rest at
    (1 + 2, 0) until 1 s, then at x = 1 + 2*e(t) with e = floor + (1 - floor)*exp(-(t-1)).

    The formation error is |2 e|/2 = e (deviations +-e), 1 m at the start. Velocities are
    zero (synthetic) so that only the error decides convergence."""
    t_rel = np.arange(round(t_end / DT) + 1) * DT
    e = np.where(t_rel <= 1.0, 1.0, floor + (1.0 - floor) * np.exp(-(t_rel - 1.0)))
    pos = np.zeros((t_rel.size, 2, 2))
    pos[:, 1, 0] = 1.0 + 2.0 * e
    return Trajectories(("r1", "r2"), T0 + t_rel, pos, np.zeros_like(pos))


OFF2 = np.array([[0.0, 0.0], [1.0, 0.0]])


def test_summarize_exponential_decay_converges_at_ln20() -> None:
    traj = decaying()
    assert formation_error(traj.pos, OFF2)[0] == pytest.approx(1.0)
    s = summarize(traj, OFF2)
    assert s.converged
    assert s.initial_error_m == pytest.approx(1.0)
    # first motion: the first sample after 1 s (r2 moved 2(1 - e^-0.05) = 9.75 cm > 5 mm)
    assert s.started_at == pytest.approx(T0 + 1.0 + DT)
    # error exp(-(t-1)) < 5 cm from t - 1 = ln 20 = 2.9957 s: first sample t - 1 = 3.00
    # (at 2.95: exp(-2.95) = 0.0523 >= 0.05). Measured from the first motion (1.05):
    # 4.00 - 1.05 = 2.95 s, within one sample of ln 20.
    assert s.time_to_converge_s == pytest.approx(math.log(20.0), abs=DT)
    assert s.time_to_converge_s == pytest.approx(2.95, abs=1e-9)
    # final window: t >= 9 s: error e^-8 .. e^-9 ~ 2e-4 m
    assert s.formation_error_m == pytest.approx(np.exp(-np.arange(8.0, 9.0001, DT)).mean())
    assert s.velocity_spread_mps == 0.0


def test_summarize_not_converged_with_6cm_final_error() -> None:
    s = summarize(decaying(floor=0.06, t_end=20.0), OFF2)
    assert not s.converged
    assert s.time_to_converge_s is None
    # final window t in [19, 20]: 0.06 + 0.94 e^-18.. ~= 0.06
    assert s.formation_error_m == pytest.approx(0.06, abs=1e-6)
    assert s.formation_error_m > FORMATION_TOL_M


def test_summarize_not_converged_on_velocity_spread() -> None:
    traj = decaying()
    vel = traj.vel.copy()
    vel[:, 1, 0] = 0.05  # spread |0.05 - 0.025| = 0.025 m/s >= 0.02
    s = summarize(Trajectories(traj.ids, traj.t, traj.pos, vel), OFF2)
    assert s.velocity_spread_mps == pytest.approx(0.025)
    assert not s.converged and s.time_to_converge_s is None


def test_summarize_already_in_formation() -> None:
    # in formation from the start and moving together: converged at once (0 s)
    t = T0 + np.arange(41) * DT
    pos = OFF2[None] + np.array([0.2, 0.0]) * (t - T0)[:, None, None]
    vel = np.full_like(pos, 0.0)
    vel[..., 0] = 0.2
    s = summarize(Trajectories(("a", "b"), t, pos, vel), OFF2)
    assert s.converged and s.time_to_converge_s == 0.0
    assert s.started_at == pytest.approx(T0 + DT)  # moved 1 cm > 5 mm at the first step


def test_the_centre_drift_and_travel_after_forming_up() -> None:
    # two robots close in on their offsets for 5 s, then slide together at 1 cm/s in x
    # and 2 cm/s in y for 25 s (ground truth at 20 Hz)
    t_rel = np.arange(0.0, 30.0 + 1e-9, 0.05)
    slide = np.clip(t_rel - 5.0, 0.0, None)[:, None] * np.array([0.01, 0.02])
    close = np.clip(1.0 - t_rel / 5.0, 0.0, None)
    pos = OFF2[None] + slide[:, None, :]
    pos[:, 1, 0] += 0.5 * close
    vel = np.gradient(pos, t_rel, axis=0)
    s = summarize(Trajectories(("a", "b"), T0 + t_rel, pos, vel), OFF2)
    # the last 20 s: the centre moved 20 s x (1, 2) cm/s
    assert s.centre_drift_mps == pytest.approx(math.hypot(0.01, 0.02), rel=1e-9)
    # formed up once the error is under 5 cm and the velocities agree within 2 cm/s:
    # at the first sample after the closing (5.05 s), then the slide to the end
    assert s.formed_at == pytest.approx(T0 + 5.05, abs=1e-9)
    assert s.centre_travel_m == pytest.approx(24.95 * math.hypot(0.01, 0.02), rel=1e-9)
    # never within the tolerances: no travel, a drift still
    apart = pos.copy()
    apart[:, 1, 0] += 1.0
    s2 = summarize(Trajectories(("a", "b"), T0 + t_rel, apart, vel), OFF2)
    assert s2.centre_travel_m is None and s2.formed_at is None
    assert s2.centre_drift_mps == pytest.approx(s.centre_drift_mps)


def test_summarize_empty() -> None:
    empty = Trajectories(("a",), np.zeros(0), np.zeros((0, 1, 2)), np.zeros((0, 1, 2)))
    s = summarize(empty, np.zeros((1, 2)))
    assert not s.converged
    assert s.formation_error_m is None and s.time_to_converge_s is None
    assert s.started_at is None and s.initial_error_m is None


def test_start_time_detection() -> None:
    t = np.array([5.0, 5.1, 5.2, 5.3, 5.4])
    pos = np.zeros((5, 2, 2))
    pos[:, 1, 1] = [0.0, 0.004, 0.005, 0.0051, 0.2]  # > 5 mm first at index 3
    traj = Trajectories(("a", "b"), t, pos, np.zeros_like(pos))
    assert traj.start_time() == pytest.approx(5.3)
    still = Trajectories(("a", "b"), t, np.zeros((5, 2, 2)), np.zeros((5, 2, 2)))
    assert still.start_time() is None
    assert (
        Trajectories((), np.zeros(0), np.zeros((0, 0, 2)), np.zeros((0, 0, 2))).start_time() is None
    )


# -- read_truth ---------------------------------------------------------------------------


def truth_line(t_ns: int, robots: dict[str, list[float]]) -> str:
    # the format of sim_hw/truth_log.py: {"t_ns", "world_s", "robots": {id: [x,y,th,vx,vy]}}
    return (
        json.dumps({"t_ns": t_ns, "world_s": t_ns / 1e9, "robots": robots}, separators=(",", ":"))
        + "\n"
    )


def test_read_truth_with_torn_last_line(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    lines = [
        truth_line(
            1_000_000_000, {"r1": [0.1, 0.2, 0.0, 0.5, -0.5], "r2": [1.0, 2.0, 1.57, 0.0, 0.25]}
        ),
        truth_line(
            1_050_000_000,
            {"r1": [0.125, 0.175, 0.01, 0.5, -0.5], "r2": [1.0, 2.0125, 1.57, 0.0, 0.25]},
        ),
    ]
    torn = truth_line(
        1_100_000_000, {"r1": [9.0, 9.0, 0.0, 0.0, 0.0], "r2": [9.0, 9.0, 0.0, 0.0, 0.0]}
    )
    path.write_text("".join(lines) + torn[: len(torn) // 2], encoding="utf-8")
    traj = read_truth(path)
    assert traj.ids == ("r1", "r2")
    assert len(traj) == 2
    assert traj.t.tolist() == [1.0, 1.05]
    assert traj.pos.shape == (2, 2, 2) and traj.vel.shape == (2, 2, 2)
    assert traj.pos[1].tolist() == [[0.125, 0.175], [1.0, 2.0125]]
    # theta (index 2) is skipped: vel is [vx, vy]
    assert traj.vel[0].tolist() == [[0.5, -0.5], [0.0, 0.25]]


def test_read_truth_ids_select_and_order(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    path.write_text(
        truth_line(2_000_000_000, {"r1": [1.0, 1.0, 0, 0, 0], "r2": [2.0, 2.0, 0, 0.1, 0.2]}),
        encoding="utf-8",
    )
    traj = read_truth(path, ids=["r2", "r1"])
    assert traj.ids == ("r2", "r1")
    assert traj.pos[0].tolist() == [[2.0, 2.0], [1.0, 1.0]]
    assert traj.vel[0].tolist() == [[0.1, 0.2], [0.0, 0.0]]


def test_read_truth_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    path.write_text('{"t_ns": 1', encoding="utf-8")  # only a torn line
    traj = read_truth(path)
    assert len(traj) == 0 and traj.ids == ()


# -- ring_config --------------------------------------------------------------------------


def check_ring(n: int, seed: int, spacing_tol: float) -> None:
    cfg = ring_config(n, seed=seed)
    assert cfg.robot_ids == tuple(f"r{k + 1}" for k in range(n))
    offs = [r.offset for r in cfg.robots]
    starts = [r.start for r in cfg.robots]
    # offsets evenly on one circle around the origin
    radii = [math.hypot(*o) for o in offs]
    assert max(radii) - min(radii) < 1e-3
    spacing = [math.dist(offs[k], offs[(k + 1) % n]) for k in range(n)]
    assert min(spacing) >= 0.45 - spacing_tol
    for a, b in itertools.combinations(starts, 2):
        assert math.dist(a, b) >= 0.45
    for x, y in starts:
        assert 0.45 <= x <= 3.55 and 0.45 <= y <= 4.55
    links = cfg.directed_links()
    pairs = {(d.source, d.target) for d in links}
    expected = {(f"r{k + 1}", f"r{(k + 1) % n + 1}") for k in range(n)}
    expected |= {(b, a) for a, b in expected}
    assert pairs == expected
    assert len(links) == (2 if n == 2 else 2 * n)
    assert all(d.delay == 0.05 and d.weight == 1.0 for d in links)


@pytest.mark.parametrize("n", [2, 3, 4, 8, 12, 20])
@pytest.mark.parametrize("seed", [0, 7])
def test_ring_config_geometry_and_links(n: int, seed: int) -> None:
    check_ring(n, seed, spacing_tol=0.0)


def test_ring_config_small_n_radius() -> None:
    # n = 4: 0.45/(2 sin(pi/4)) = 0.318 < 0.6 -> radius 0.6, offsets (0.6,0), (0,0.6), ...
    cfg = ring_config(4)
    assert [r.offset for r in cfg.robots] == [(0.6, 0.0), (0.0, 0.6), (-0.6, 0.0), (0.0, -0.6)]
    assert cfg.fleet.rate_hz == 50.0 and cfg.gains.k1 == 1.0 and cfg.gains.k2 == 1.4


def test_ring_config_neighbour_spacing_exactly_at_least_045() -> None:
    # n = 9 came out at 0.449948 m when the offsets were rounded after the radius was
    # chosen from exactly 0.45 m
    check_ring(9, 0, spacing_tol=0.0)


def test_ring_config_deterministic_for_a_seed() -> None:
    a, b = ring_config(6, seed=3), ring_config(6, seed=3)
    assert a == b
    assert [r.start for r in a.robots] != [r.start for r in ring_config(6, seed=4).robots]


def test_ring_config_too_few() -> None:
    with pytest.raises(ValueError, match="at least 2 robots, got 1"):
        ring_config(1)


def test_ring_config_too_many_names_the_max() -> None:
    # radius 0.45/(2 sin(pi/n)) <= 1.5 -> sin(pi/n) >= 0.15 -> n <= pi/asin(0.15) = 20.87
    ring_config(20)
    with pytest.raises(ValueError, match="use at most 20"):
        ring_config(21)
