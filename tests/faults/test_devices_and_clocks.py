"""Device and clock faults on one running fleet (the paper's physical experiment, 4 agent
processes, netem links, recorded), injected through the emulator's control socket
(``fleet emulate --control-file``, :mod:`sim_hw.emulator_control`) and by restarting
agents on shifted clocks:

1. r1's motor board unplugged for 1.5 s while the fleet forms up, then plugged back in;
2. r2's UWB tag frozen for 2.5 s (it reads requests and never answers);
3. r3's UWB tag answering nothing but garbage for 2.5 s, then r4's every other answer
   for 3 s (the valid half still keeps it fresh);
4. r1's clock jumped +5 s and then r3's -5 s: each agent killed and started again with
   ``--clock-offset-ms`` (a robot whose clock was set while its agent was down: the
   running agent's stamps ignore a wall-clock step, see test_clock_step_in_process.py).

Each device fault must stop its robot (and it alone), count the hold, and let the robot
drive again by itself once the device is back; each clock jump must have the neighbours
re-learn the offset before they use the robot's States again, with no spike in their
consensus law.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import (
    BRAKE_S,
    WATCHDOG_BRAKE_S,
    FaultRun,
    Step,
    Ticks,
    fault_run,
    first_line,
    formation_series,
    leftovers,
    recorded_states,
    report,
    seq_gaps,
    still_between,
    true_law,
    wait_for,
    wall,
)

TIMEOUT_S = 420  # the whole run is in the first test's setup (about 30 s measured)
# Largest |u_law| (m/s^2) over what the true states ask for: the estimates' noise,
# 0.02-0.07 measured in steady state, 0.01 over the truth after a rejoin (3 runs).
SPIKE_MPS2 = 0.1
# (robot, offset ms, the robots that use its States)
CLOCK_JUMPS = (("r1", 5000.0, ("r2", "r3")), ("r3", -5000.0, ("r4",)))


def _device_fault(run: FaultRun, name: str, robot: str, device: str, on: dict[str, Any],
                  off: dict[str, Any], seconds: float) -> Step:
    before = run.emulator({"cmd": "list"})["robots"][robot][device]
    step = run.step(name)  # injected now: the fault acts before the reply comes back
    run.emulator({**on, "robot": robot, "device": device})
    time.sleep(seconds)
    run.emulator({**off, "robot": robot, "device": device})
    step.cleared = wall()
    step.data["robot"] = robot
    wait_for(lambda: run.all_driving(step.cleared or 0.0), 15.0, poll_s=0.2)
    after = run.emulator({"cmd": "list"})["robots"][robot][device]
    step.data["device_before"], step.data["device_after"] = before, after
    step.data["ended"] = wall()
    return step


def _clock_jump(run: FaultRun, robot: str, offset_ms: float) -> Step:
    step = run.step(f"clock_{offset_ms / 1e3:+g}s_{robot}")
    step.injected, status = run.kill(f"agent-{robot}")
    step.data |= {"robot": robot, "offset_ms": offset_ms, "exit_status": status}
    step.cleared = run.restart_agent(robot, clock_offset_ms=offset_ms)
    step.data["clock_offsets_s"] = dict(run.clock_offset_s)  # every robot's, from now on
    step.data["all_driving"] = wait_for(lambda: run.all_driving(step.cleared or 0.0), 40.0,
                                        poll_s=0.2)
    time.sleep(3.0)  # the neighbours drive on its States: the window judged for spikes
    step.data["diags"] = {r: run.latest_diag(r, wall() - 1.5) for r in run.ids}
    step.data["converged_at"] = run.wait_converged(step.cleared, 25.0)
    step.data["ended"] = wall()
    return step


def _analyse(run: FaultRun) -> dict[str, Any]:
    traj = run.truth.traj()
    err, _ = formation_series(traj, run.offsets)
    ticks = {r: run.all_ticks(r) for r in run.ids}
    for step in run.steps:
        t1 = min((step.cleared or step.injected) + 2.0, step.data.get("ended", math.inf))
        step.data["holds"] = {r: [h.as_dict() for h in ticks[r].holds(step.injected, t1)]
                              for r in run.ids}
        sel = (traj.t >= step.injected) & (traj.t <= t1)
        step.data["max_formation_error_m"] = float(err[sel].max()) if sel.any() else None
        conv = step.data.get("converged_at")
        step.data["reconverge_s"] = None if conv is None else max(0.0, conv - (step.cleared or 0))
    states, scans = recorded_states(run.recording_files(), run.cfg.key_prefix)
    return {
        "traj": traj, "ticks": ticks, "logs": {r: run.agent_log(r) for r in run.ids},
        "record": {"gaps": {r: seq_gaps(v) for r, v in states.items()},
                   "truncated": [s.truncated for s in scans],
                   "counts": {r: len(v) for r, v in states.items()}},
        "publish_minus_log_s": _publish_offsets(run),
    }


def _publish_offsets(run: FaultRun) -> dict[str, list[float]]:
    """Per robot, its recorded States' stamp minus their receive time, per agent run
    (median): the clock each run of its agent stamped with."""
    from fleet.recording.mcap_read import McapScan

    out: dict[str, list[float]] = {}
    for path in run.recording_files():
        runs: dict[str, list[list[float]]] = {}
        last_seq: dict[str, int] = {}
        for channel, message in McapScan(path).messages():
            topic = channel.topic
            if not (topic.startswith(run.cfg.key_prefix + "/") and topic.endswith("/state")):
                continue
            robot = topic.split("/")[-2]
            parts = runs.setdefault(robot, [[]])
            if robot in last_seq and message.sequence <= last_seq[robot]:
                parts.append([])  # a new run of its agent
            parts[-1].append((message.publish_time - message.log_time) / 1e9)
            last_seq[robot] = message.sequence
        for robot, parts in runs.items():
            out.setdefault(robot, []).extend(float(np.median(p)) for p in parts if p)
    return out


@pytest.fixture(scope="module")
def devices_run(module_dir: Path) -> dict[str, Any]:
    with fault_run(module_dir / "run") as run:
        up = run.wait_up(60.0)
        steps: dict[str, Step] = {}
        if up:
            steps["motor"] = _device_fault(run, "motor_unplugged_r1", "r1", "motor",
                                           {"cmd": "unplug"}, {"cmd": "replug"}, 1.5)
            steps["uwb_frozen"] = _device_fault(run, "uwb_frozen_r2", "r2", "uwb",
                                                {"cmd": "freeze"}, {"cmd": "thaw"}, 2.5)
            steps["uwb_garbage"] = _device_fault(
                run, "uwb_garbage_r3", "r3", "uwb", {"cmd": "garbage", "every": 1},
                {"cmd": "garbage", "every": 0}, 2.5)
            steps["uwb_half_garbage"] = _device_fault(
                run, "uwb_half_garbage_r4", "r4", "uwb", {"cmd": "garbage", "every": 2},
                {"cmd": "garbage", "every": 0}, 3.0)
            conv = run.wait_converged(steps["uwb_half_garbage"].cleared or 0.0, 25.0)
            steps["uwb_half_garbage"].data["converged_at"] = conv
            for robot, offset, _ in CLOCK_JUMPS:
                steps[f"clock_{robot}"] = _clock_jump(run, robot, offset)
    analysis = _analyse(run)
    analysis["leftovers"] = leftovers(run)
    report(run, "devices and clocks", {"up": up, "record": analysis["record"],
                                       "publish_minus_log_s": analysis["publish_minus_log_s"]})
    return {"run": run, "up": up, "steps": steps, **analysis}


def _step(devices_run: dict[str, Any], name: str) -> Step:
    assert devices_run["up"], "the fleet did not come up (see the run's logs)"
    return devices_run["steps"][name]  # type: ignore[no-any-return]


def _check_device_hold(devices_run: dict[str, Any], step: Step, reasons: tuple[str, ...],
                       after_s: tuple[float, float], brake_s: float) -> dict[str, float]:
    """The faulty robot, and it alone, held for one of ``reasons`` between ``after_s``
    after the fault, stood still, and drove again within 2 s of the device's return."""
    robot = step.data["robot"]
    assert step.cleared is not None
    ticks: Ticks = devices_run["ticks"][robot]
    holds = ticks.holds(step.injected, step.cleared + 2.0)
    assert holds, f"{robot} never held"
    first, last = holds[0], holds[-1]
    assert first.reasons[0].split(":")[0] in reasons, holds
    latency = first.start - step.injected
    assert after_s[0] <= latency <= after_s[1], (latency, holds)
    assert last.resumed is not None, holds
    recovered = last.resumed - step.cleared
    assert recovered < 2.0, (recovered, holds)
    still = still_between(devices_run["traj"], robot, first.start + brake_s, last.end)
    assert still["samples"] > 0 and still["max_speed_mps"] < 0.01, still
    assert still["moved_m"] < 0.01, still
    for other in devices_run["run"].ids:  # nobody else held for it
        if other != robot:
            assert devices_run["ticks"][other].holds(step.injected, step.cleared) == [], other
    # counted in the robot's diag
    run: FaultRun = devices_run["run"]
    key = first.reasons[0].split(":")[0]
    before = run.diags_of(robot, step.injected - 1.5, step.injected)
    after = run.diags_of(robot, step.cleared + 0.5, step.data["ended"] + 1.5)
    assert before and after, robot
    n0 = before[-1][1]["safety"]["reasons"].get(key, 0)
    n1 = after[-1][1]["safety"]["reasons"].get(key, 0)
    assert n1 == n0 + 1, (key, n0, n1)
    out = {"hold_after_s": latency, "drives_after_return_s": recovered,
           "held_s": last.end - first.start, **still}
    print(f"{step.name}: {out}, reasons {[h.reasons for h in holds]}")
    return out


@pytest.mark.timeout(TIMEOUT_S)
def test_an_unplugged_motor_board_stops_the_robot_until_it_is_back(
    devices_run: dict[str, Any],
) -> None:
    step = _step(devices_run, "motor")
    # The agent cannot reach the board: the board's own watchdog stops the wheels.
    _check_device_hold(devices_run, step, ("motor_lost", "motor_stale"), (0.0, 1.0),
                       WATCHDOG_BRAKE_S)
    assert first_line(devices_run["logs"]["r1"], "motor link lost", step.injected)
    run: FaultRun = devices_run["run"]
    diags = run.diags_of("r1", step.cleared or 0.0, step.data["ended"] + 1.5)
    assert diags and diags[-1][1]["motor"]["reconnects"] >= 1, diags[-1:]  # configured again
    assert step.data["device_before"]["plugged"] and step.data["device_after"]["plugged"]


@pytest.mark.timeout(TIMEOUT_S)
def test_a_frozen_uwb_tag_stops_the_robot_after_the_stale_limit(
    devices_run: dict[str, Any],
) -> None:
    step = _step(devices_run, "uwb_frozen")
    # It drives on its encoders until the last fix is uwb_stale_s (1 s) old.
    _check_device_hold(devices_run, step, ("uwb_stale",), (0.8, 1.8), BRAKE_S)
    assert first_line(devices_run["logs"]["r2"], "holding: uwb_stale", step.injected)
    before, after = step.data["device_before"], step.data["device_after"]
    assert after["requests"] > before["requests"]  # it was asked, and answered again after
    assert after["sent"] > before["sent"]


@pytest.mark.timeout(TIMEOUT_S)
def test_a_uwb_tag_sending_garbage_stops_the_robot_and_it_recovers(
    devices_run: dict[str, Any],
) -> None:
    step = _step(devices_run, "uwb_garbage")
    _check_device_hold(devices_run, step, ("uwb_stale",), (0.8, 1.8), BRAKE_S)
    before, after = step.data["device_before"], step.data["device_after"]
    assert after["corrupted"] - before["corrupted"] >= 10, (before, after)
    # the poller says why there are no fixes (once per kind of error)
    lines = [t for w, lvl, t in devices_run["logs"]["r3"]
             if step.injected <= w <= (step.cleared or 0) and lvl == "WARNING"
             and "holding" not in t]
    assert lines, "no warning about the tag's answers"
    print(f"r3's log while its tag sent garbage: {lines}")


@pytest.mark.timeout(TIMEOUT_S)
def test_a_uwb_tag_with_every_other_answer_garbage_does_not_stop_the_robot(
    devices_run: dict[str, Any],
) -> None:
    step = _step(devices_run, "uwb_half_garbage")
    assert step.cleared is not None
    before, after = step.data["device_before"], step.data["device_after"]
    corrupted = after["corrupted"] - before["corrupted"]
    sent = after["sent"] - before["sent"]
    assert corrupted >= 10 and corrupted <= sent, (before, after)
    assert devices_run["ticks"]["r4"].holds(step.injected, step.cleared) == []
    assert step.data.get("converged_at") is not None, "the fleet did not converge after"
    print(f"r4: {corrupted} of {sent} answers corrupted, no hold; the fleet converged "
          f"{step.data['reconverge_s']:.2f} s after")


@pytest.mark.timeout(TIMEOUT_S)
def test_bad_uwb_answers_are_counted_in_the_diag(devices_run: dict[str, Any]) -> None:
    run: FaultRun = devices_run["run"]
    for key, robot in (("uwb_garbage", "r3"), ("uwb_half_garbage", "r4")):
        step = _step(devices_run, key)
        corrupted = step.data["device_after"]["corrupted"] - step.data["device_before"][
            "corrupted"]
        assert corrupted >= 10, step.data
        diags = run.diags_of(robot, step.cleared or 0.0, step.data["ended"] + 1.5)
        assert diags, robot
        uwb = diags[-1][1]["uwb"]
        earlier = run.diags_of(robot, 0.0, step.injected)
        assert earlier, robot
        before = earlier[-1][1]["uwb"].get("errors", {})
        errors = sum(uwb.get("errors", {}).values()) - sum(before.values())
        print(f"{robot}: {corrupted} answers corrupted, {errors} failed polls counted "
              f"({uwb.get('errors')})")
        assert errors >= corrupted, (robot, corrupted, uwb)


def _check_clock_jump(devices_run: dict[str, Any], key: str) -> dict[str, Any]:
    step = _step(devices_run, key)
    run: FaultRun = devices_run["run"]
    robot, offset_ms = step.data["robot"], step.data["offset_ms"]
    users = next(u for r, _, u in CLOCK_JUMPS if r == robot)
    assert step.data["exit_status"] == -9 and step.data["all_driving"], step.data
    assert step.cleared is not None
    out: dict[str, Any] = {}
    clocks = step.data["clock_offsets_s"]

    def expected_ms(of: str, seen_by: str) -> float:
        return float(clocks[of] - clocks[seen_by]) * 1e3

    for user in users:
        ticks: Ticks = devices_run["ticks"][user]
        holds = ticks.holds(step.injected, step.data["ended"])
        reasons = [x for h in holds for x in h.reasons]
        assert reasons and reasons[0] == f"neighbour_gone:{robot}", holds
        # gone, then (as the new run comes up) no State yet or no offset yet
        waits = {f"neighbour_gone:{robot}", f"neighbour_stale:{robot}", f"clock_sync:{robot}"}
        assert set(reasons) <= waits, holds
        resumed = holds[-1].resumed
        assert resumed is not None, holds
        # The offset re-estimated: the user's diag and what it did with the States.
        diag = step.data["diags"][user]
        est = diag["neighbours"][robot]["offset_ms"]
        assert abs(est - expected_ms(robot, user)) < 5.0, (user, est)
        sel = (ticks.t >= resumed) & (ticks.t <= step.data["ended"]) & ticks.driving
        ages = ticks.ages[robot][sel]
        assert ages.size > 50 and np.all(np.isfinite(ages)), ages.size
        # every State used was as old as the link makes it (63-82 ms + a period + the
        # estimate's prediction): a 5 s stamp error, or any part of it, would show here
        assert ages.min() > 0.03 and ages.max() < 0.3, (ages.min(), ages.max())
        # No spike: the law asks no more than the robots' true states do (the neighbour
        # held or moved on while the robot was down, which the law rightly answers),
        # beyond the estimates' noise (UWB fixes of sigma 7 cm through the filter).
        u_after = ticks.max_u_law(resumed, step.data["ended"])
        truth = true_law(run.cfg, devices_run["traj"], user, ticks.t[sel])
        u_truth = float(np.linalg.norm(truth, axis=1).max())
        u_before = ticks.max_u_law(step.injected - 3.0, step.injected)
        assert u_after < u_truth + SPIKE_MPS2, (user, u_before, u_after, u_truth)
        out[user] = {"offset_ms": est, "resumed_after_restart_s": resumed - step.cleared,
                     "ages_ms": [round(ages.min() * 1e3, 1), round(ages.max() * 1e3, 1)],
                     "u_law_before": u_before, "u_law_after": u_after,
                     "u_truth_after": u_truth, "reasons": reasons}
    # the jumped robot sees its in-neighbours shifted the other way
    own = step.data["diags"][robot]
    for j, nb in own["neighbours"].items():
        assert abs(nb["offset_ms"] - expected_ms(j, robot)) < 5.0, (robot, j, nb["offset_ms"])
    # and it stamped its States with the new clock (the recording says so)
    stamped = devices_run["publish_minus_log_s"][robot]
    assert any(abs(s - offset_ms / 1e3) < 0.3 for s in stamped), stamped
    assert step.data["reconverge_s"] is not None
    print(f"{step.name}: {out}; re-converged {step.data['reconverge_s']:.2f} s after the "
          "restart")
    return out


@pytest.mark.timeout(TIMEOUT_S)
def test_a_clock_jumped_five_seconds_ahead_is_reestimated_without_a_spike(
    devices_run: dict[str, Any],
) -> None:
    _check_clock_jump(devices_run, "clock_r1")


@pytest.mark.timeout(TIMEOUT_S)
def test_a_clock_jumped_five_seconds_back_is_reestimated_without_a_spike(
    devices_run: dict[str, Any],
) -> None:
    _check_clock_jump(devices_run, "clock_r3")


@pytest.mark.timeout(TIMEOUT_S)
def test_no_state_is_lost_from_the_record(devices_run: dict[str, Any]) -> None:
    """The recorder ran throughout: every robot's seqs are contiguous, except where its
    own agent was restarted (the seq starts again)."""
    _step(devices_run, "clock_r3")
    rec = devices_run["record"]
    restarted = {r for r, _, _ in CLOCK_JUMPS}
    for robot, gaps in rec["gaps"].items():
        assert all(g["restart"] for g in gaps), (robot, gaps)
        assert len(gaps) == (1 if robot in restarted else 0), (robot, gaps)
    assert rec["truncated"] == [False]


@pytest.mark.timeout(TIMEOUT_S)
def test_the_run_left_nothing_behind(devices_run: dict[str, Any]) -> None:
    """Every process started (and restarted) by the run ended; every device path and
    the emulator's control file are gone."""
    _step(devices_run, "clock_r3")
    assert devices_run["leftovers"] == []
