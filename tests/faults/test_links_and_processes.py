"""Link and process faults on one running fleet: the paper's physical experiment (4 agent
processes on the emulator, netem links of 63-82 ms, recorded), injected one after the
other, each judged on the agents' tick logs, their text logs, the ground truth and the
recording.

1. the r1-r2 link (both directions) cut for 5 s while the fleet forms up (so that
   re-converging is work), then for 0.5 s once it has;
2. 20 % loss (a lost chunk stalls 200 ms, as a TCP retransmission) and +-50 ms jitter on
   the r3-r4 link, with `fleet monitor`'s verdict watched;
3. r4's agent killed with SIGKILL and started again as a supervisor would;
4. the recorder killed with SIGKILL and started again (it goes on in ``run_1.mcap``);
5. the r1-r2 link cut for 12 s, past Zenoh's 10 s session lease.

Netem sits between agents only: the recorder hears each agent directly, so no link
fault may lose a State from the record.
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
    converged_at,
    fault_run,
    first_line,
    formation_series,
    leftovers,
    recorded_states,
    report,
    seq_gaps,
    still_between,
    wait_for,
    wall,
)

CUT_LINK = "r1-r2"  # r1 uses r2's States and r2 uses r1's: both lose a neighbour
LOSSY_LINK = "r3-r4"  # r4 uses r3's States
LOSSY_DELAY_MS = 68.0  # its configured delay
KILLED = "r4"  # r1 and r2 use its States
LEASE_S = 10.0  # Zenoh's session lease (its default; the fleet does not set it)
LEASE_CUT_S = 12.0  # past it: the sessions close and must come back by themselves
TIMEOUT_S = 420  # the whole run is in the first test's setup (about 40 s measured)


def _hold_summary(ticks: Ticks, t0: float, t1: float) -> list[dict[str, Any]]:
    return [h.as_dict() for h in ticks.holds(t0, t1)]


def _cut(run: FaultRun, seconds: float) -> Step:
    step = run.step(f"cut_{seconds:g}s")
    run.netem({"cmd": "cut", "link": CUT_LINK})
    step.injected = wall()  # the cut is in force from the reply on
    time.sleep(seconds)
    run.netem({"cmd": "restore", "link": CUT_LINK})
    step.cleared = wall()
    # Held robots stand still in formation, so the truth can count as converged before
    # they drive again (seen in CI after the 12 s cut: the run then stopped with r1 and
    # r2 still held, their sessions just back): wait for them to drive first.
    step.data["all_driving"] = wait_for(lambda: run.all_driving(step.cleared), 40.0,
                                        poll_s=0.2)
    step.data["converged_at"] = run.wait_converged(step.cleared, 25.0)
    step.data["ended"] = wall()
    return step


def _loss_and_jitter(run: FaultRun) -> Step:
    monitor = run.start_monitor()
    try:
        time.sleep(3.0)  # two diags per robot: the verdict on the healthy links
        # The cut link restored just before may still show its backlog's ages for a diag
        # or two (one CI run: x1.5 over the margin 3 s in), as would a stall of the
        # machine: the healthy verdict is waited for, bounded, and the wait reported.
        waited = time.monotonic()
        wait_for(lambda: monitor.snapshot()["verdict"]["stable"] is True, 10.0, poll_s=0.25)
        waited = time.monotonic() - waited
        before = monitor.snapshot()["verdict"]
        step = run.step("loss_jitter")
        impaired = {"loss": 0.2, "jitter_ms": 50.0}
        run.netem({"cmd": "set", "link": LOSSY_LINK, "forward": impaired,
                   "backward": impaired})
        step.injected = wall()
        samples = []
        end = step.injected + 10.0
        while wall() < end:
            time.sleep(0.5)
            snap = monitor.snapshot()
            link = next(lk for lk in snap["links"] if (lk["from"], lk["to"]) == ("r3", "r4"))
            samples.append({"t": wall() - step.injected, "stable": snap["verdict"]["stable"],
                            "margin": snap["verdict"]["delay_scale_margin"],
                            "tau_r3_r4_ms": link["tau_ms"], "colour": link["colour"]})
        healthy = {"loss": 0.0, "jitter_ms": 0.0}
        run.netem({"cmd": "set", "link": LOSSY_LINK, "forward": healthy, "backward": healthy})
        step.cleared = wall()

        def healed() -> bool:
            snap = monitor.snapshot()
            link = next(lk for lk in snap["links"] if (lk["from"], lk["to"]) == ("r3", "r4"))
            tau = link["tau_ms"]
            return bool(snap["verdict"]["stable"] and tau is not None
                        and tau < LOSSY_DELAY_MS + 40.0)

        back = wait_for(healed, 10.0, poll_s=0.25)
        step.data |= {"monitor_before": before, "monitor_before_wait_s": waited,
                      "monitor": samples,
                      "monitor_after": monitor.snapshot()["verdict"],
                      "monitor_back_s": wall() - step.cleared if back else None}
    finally:
        run.stop_monitor()
    step.data["converged_at"] = run.wait_converged(step.cleared, 25.0)
    step.data["ended"] = wall()
    return step


def _kill_agent(run: FaultRun) -> Step:
    step = run.step(f"sigkill_agent_{KILLED}")
    step.injected, status = run.kill(f"agent-{KILLED}")
    step.data["exit_status"] = status
    time.sleep(1.5)  # a supervisor's restart delay; the neighbours hold meanwhile
    restarted = step.cleared = step.data["restarted"] = run.restart_agent(KILLED)
    step.data["all_driving"] = wait_for(lambda: run.all_driving(restarted), 40.0, poll_s=0.2)
    step.data["converged_at"] = run.wait_converged(restarted, 25.0)
    step.data["ended"] = wall()
    return step


def _kill_recorder(run: FaultRun) -> Step:
    # The agent restarted by the step before must be in the record before this kill:
    # a killed recorder loses its last chunk (about 1 s), and had the new agent's
    # States all been in it, its robot's record would end at its old run (seen once in
    # CI: r4's last recorded State 3.56 s before the kill, its seq from the old run).
    time.sleep(3.0)
    step = run.step("sigkill_recorder")
    step.injected, status = run.kill("record")
    step.data["exit_status"] = status
    run.fleet.restart("record")  # at once, as a supervisor would
    step.cleared = wall()
    time.sleep(4.0)  # the new recorder joins and records
    step.data["ended"] = wall()
    return step


def _analyse(run: FaultRun) -> dict[str, Any]:
    """What the tests judge, from the run's files (after it stopped)."""
    traj = run.truth.traj()
    err, spread = formation_series(traj, run.offsets)
    ticks = {r: run.all_ticks(r) for r in run.ids}
    runs_of = {r: run.ticks(r) for r in run.ids}
    logs = {r: run.agent_log(r) for r in run.ids}
    out: dict[str, Any] = {"ticks": ticks, "runs_of": runs_of, "logs": logs, "traj": traj}
    for step in run.steps:
        # up to 2 s after the fault, and never into the next step
        t0 = step.injected
        t1 = min((step.cleared or step.injected) + 2.0, step.data.get("ended", math.inf))
        step.data["holds"] = {r: _hold_summary(ticks[r], t0, t1) for r in run.ids}
        conv = step.data.get("converged_at")
        step.data["reconverge_s"] = None if conv is None else max(0.0, conv - (step.cleared or 0))
        sel = (traj.t >= t0) & (traj.t <= t1 + 3.0)
        step.data["max_formation_error_m"] = float(err[sel].max()) if sel.any() else None
        step.data["max_velocity_spread_mps"] = float(spread[sel].max()) if sel.any() else None
        # how still each robot was while it held (from BRAKE_S after the hold began)
        brake = WATCHDOG_BRAKE_S if step.name.startswith("sigkill_agent") else BRAKE_S
        still: dict[str, list[dict[str, float]]] = {}
        for r in run.ids:
            for h in ticks[r].holds(t0, t1):
                if h.end - h.start > brake:
                    still.setdefault(r, []).append(still_between(traj, r, h.start + brake, h.end))
        step.data["still_while_held"] = still
    files = run.recording_files()
    states, scans = recorded_states(files, run.cfg.key_prefix)
    out["record"] = {
        "files": [str(f) for f in files],
        "truncated": [s.truncated for s in scans],
        "gaps": {r: seq_gaps(v) for r, v in states.items()},
        "counts": {r: len(v) for r, v in states.items()},
        "states": states,
    }
    return out


@pytest.fixture(scope="module")
def links_run(module_dir: Path) -> dict[str, Any]:
    with fault_run(module_dir / "run") as run:
        up = run.wait_up(60.0)
        steps: dict[str, Step] = {}
        if up:
            # While the fleet forms up: r1 and r2 stop on the way and the rest wait on them
            steps["cut_long"] = _cut(run, 5.0)
            time.sleep(1.0)
            steps["cut_short"] = _cut(run, 0.5)
            time.sleep(1.0)
            steps["loss_jitter"] = _loss_and_jitter(run)
            steps["kill_agent"] = _kill_agent(run)
            steps["kill_recorder"] = _kill_recorder(run)
            steps["cut_past_lease"] = _cut(run, LEASE_CUT_S)
    analysis = _analyse(run)
    analysis["leftovers"] = leftovers(run)
    report(run, "links and processes", {
        "up": up, "record": {k: v for k, v in analysis["record"].items() if k != "states"},
    })
    return {"run": run, "up": up, "steps": steps, **analysis}


def _step(links_run: dict[str, Any], name: str) -> Step:
    assert links_run["up"], "the fleet did not come up (see the run's logs)"
    return links_run["steps"][name]  # type: ignore[no-any-return]


def _check_cut(links_run: dict[str, Any], step: Step, max_hold_after_s: float) -> None:
    ticks: dict[str, Ticks] = links_run["ticks"]
    assert step.cleared is not None
    lose = {"r1": "r2", "r2": "r1"}
    for robot, other in lose.items():
        holds = ticks[robot].holds(step.injected, step.cleared + 1.0)
        reasons = [x for h in holds for x in h.reasons]
        assert f"neighbour_stale:{other}" in reasons, (robot, holds)
        assert all(r.startswith(("neighbour_stale", "clock_sync")) for r in reasons), holds
        # held no earlier than the stale limit after the cut (the States in flight count)
        first = holds[0]
        assert first.start - step.injected > 0.3, first
        # and it drives again by itself soon after the link is back
        last = holds[-1]
        assert last.resumed is not None, (robot, last)
        assert last.resumed - step.cleared < max_hold_after_s, (robot, last)
        line = first_line(links_run["logs"][robot], f"holding: neighbour_stale:{other}",
                          step.injected)
        assert line is not None and line[0] - step.injected < 2.0, (robot, line)
        # a neighbour that is only slow is not gone: the session outlives a 5 s cut
        assert "neighbour_gone" not in " ".join(reasons)
    for robot in ("r3", "r4"):  # their links were not cut
        assert ticks[robot].holds(step.injected, step.cleared + 1.0) == [], robot
    for robot, windows in step.data["still_while_held"].items():
        for w in windows:
            assert w["max_speed_mps"] < 0.01 and w["moved_m"] < 0.01, (robot, w)
    assert step.data["reconverge_s"] is not None, "the fleet did not re-converge"
    print(f"{step.name}: re-converged {step.data['reconverge_s']:.2f} s after the restore; "
          f"holds {step.data['holds']}")


@pytest.mark.timeout(TIMEOUT_S)
def test_a_half_second_cut_holds_both_ends_briefly(links_run: dict[str, Any]) -> None:
    step = _step(links_run, "cut_short")
    _check_cut(links_run, step, max_hold_after_s=1.0)


@pytest.mark.timeout(TIMEOUT_S)
def test_a_five_second_cut_holds_still_and_the_fleet_reconverges(
    links_run: dict[str, Any],
) -> None:
    step = _step(links_run, "cut_long")
    _check_cut(links_run, step, max_hold_after_s=1.0)
    # a 5 s hold is long enough to judge "still" on the truth, for both robots
    assert set(step.data["still_while_held"]) == {"r1", "r2"}
    run: FaultRun = links_run["run"]
    assert step.cleared is not None
    for robot in ("r1", "r2"):
        before = [d for _, d in run.diags_of(robot, step.injected - 2.0, step.injected)]
        after = [d for _, d in run.diags_of(robot, step.cleared + 1.5, step.cleared + 10.0)]
        assert before and after, robot
        n0 = before[-1]["safety"]["reasons"].get("neighbour_stale", 0)
        n1 = after[0]["safety"]["reasons"].get("neighbour_stale", 0)
        assert n1 >= n0 + 1, (robot, n0, n1)  # counted in the diag


@pytest.mark.timeout(TIMEOUT_S)
def test_a_cut_past_the_session_lease_reconnects_and_drives_again(
    links_run: dict[str, Any],
) -> None:
    """12 s without a byte through the r1-r2 proxy: each end first holds on the stale
    States, then sees the other's token go when the session's lease runs out
    (``neighbour_gone``); once the proxy forwards again the sessions reconnect by
    themselves, the token comes back, and both drive again within 3 s."""
    step = _step(links_run, "cut_past_lease")
    ticks: dict[str, Ticks] = links_run["ticks"]
    assert step.cleared is not None
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        logs = links_run["logs"][robot]
        gone = first_line(logs, f"{other}'s liveliness token is gone", step.injected)
        assert gone is not None, robot
        assert LEASE_S - 1.0 < gone[0] - step.injected < step.cleared - step.injected, gone
        back = first_line(logs, f"{other} is back (liveliness)", step.cleared)
        assert back is not None and back[0] - step.cleared < 3.0, (robot, back)
        holds = ticks[robot].holds(step.injected, step.cleared + 5.0)
        reasons = [x for h in holds for x in h.reasons]
        assert f"neighbour_stale:{other}" in reasons and f"neighbour_gone:{other}" in reasons
        assert holds[-1].resumed is not None, (robot, holds[-1])
        assert holds[-1].resumed - step.cleared < 3.0, (robot, holds[-1])
        print(f"cut past the lease: {robot} saw {other} gone {gone[0] - step.injected:.1f} s "
              f"in, back {back[0] - step.cleared:.2f} s and driving "
              f"{holds[-1].resumed - step.cleared:.2f} s after the restore")
    for robot, windows in step.data["still_while_held"].items():
        for w in windows:
            assert w["max_speed_mps"] < 0.01 and w["moved_m"] < 0.01, (robot, w)
    assert step.data["reconverge_s"] is not None, "the fleet did not re-converge"


@pytest.mark.timeout(TIMEOUT_S)
def test_loss_and_jitter_on_one_link_is_seen_by_the_monitor(links_run: dict[str, Any]) -> None:
    step = _step(links_run, "loss_jitter")
    before, samples = step.data["monitor_before"], step.data["monitor"]
    print(f"loss+jitter: healthy verdict after {step.data['monitor_before_wait_s']:.1f} s more")
    assert before["stable"] is True, before
    taus = [s["tau_r3_r4_ms"] for s in samples if s["tau_r3_r4_ms"] is not None]
    assert taus and max(taus) > LOSSY_DELAY_MS + 150.0, samples  # a 200 ms stall shows
    verdicts = [s["stable"] for s in samples[4:]]  # after 2 s: the diags report it
    said_unstable = False in verdicts
    converged = converged_at(links_run["traj"].until(step.cleared), links_run["run"].offsets,
                             step.injected + 5.0) is not None
    print(f"loss+jitter: monitor verdicts {verdicts}, tau r3->r4 max {max(taus):.0f} ms, "
          f"converged during the fault: {converged}, holds {step.data['holds']}")
    # Within the margin it must still converge; outside it the monitor must say so.
    assert said_unstable or converged, samples
    assert step.data["monitor_after"]["stable"] is True, step.data["monitor_after"]
    assert step.data["reconverge_s"] is not None, "the fleet did not re-converge"


@pytest.mark.timeout(TIMEOUT_S)
def test_a_killed_agent_is_seen_gone_within_a_second_and_rejoins(
    links_run: dict[str, Any],
) -> None:
    step = _step(links_run, "kill_agent")
    ticks: dict[str, Ticks] = links_run["ticks"]
    assert step.data["exit_status"] == -9
    restarted = step.data["restarted"]
    seen: dict[str, float] = {}
    for robot in ("r1", "r2"):  # r4's out-neighbours
        line = first_line(links_run["logs"][robot], f"{KILLED}'s liveliness token is gone",
                          step.injected)
        assert line is not None, robot
        seen[robot] = line[0] - step.injected
        # never into the next step (a fast re-convergence puts the lease cut's hold
        # within 10 s of the restart)
        holds = ticks[robot].holds(step.injected, min(restarted + 10.0, step.data["ended"]))
        assert holds and holds[0].reasons[0] == f"neighbour_gone:{KILLED}", (robot, holds)
        assert holds[0].start - step.injected < 1.0, holds[0]
        assert holds[-1].resumed is not None, (robot, holds)
        seen[f"{robot}_resumed_after_restart_s"] = holds[-1].resumed - restarted
        diag = links_run["run"].latest_diag(robot)
        assert diag["liveliness_lost"].get(KILLED, 0) >= 1, diag["liveliness_lost"]
    line = first_line(links_run["logs"]["r3"], f"{KILLED}'s liveliness token is gone",
                      step.injected)
    assert line is not None  # not an in-neighbour, but it sees the token go too
    assert max(seen["r1"], seen["r2"]) < 1.0, seen
    # the killed robot: the board's watchdog stopped it; still until its new agent drove
    runs = links_run["runs_of"][KILLED]
    assert len(runs) == 2 and runs[0].truncated and not runs[1].truncated
    lost_s = step.injected - runs[0].t[-1]
    assert lost_s < 1.6, lost_s  # the killed run's tick log is readable to its last chunk
    drove = runs[1].first_driving_after(restarted)
    assert drove is not None, "the restarted agent never drove"
    still = still_between(links_run["traj"], KILLED, step.injected + WATCHDOG_BRAKE_S, drove)
    assert still["max_speed_mps"] < 0.01 and still["moved_m"] < 0.01, still
    # back without an operator: no e-stop left engaged, nothing to release (the run's
    # own stop, later, engages it)
    estop = first_line(links_run["logs"][KILLED], "e-stop", restarted)
    assert estop is None or estop[0] > step.data["ended"], estop
    assert step.data["all_driving"] and step.data["reconverge_s"] is not None
    print(f"SIGKILL {KILLED}: gone seen after {seen}; the new agent drove "
          f"{drove - restarted:.2f} s after its start; tick log lost {lost_s:.2f} s; "
          f"re-converged {step.data['reconverge_s']:.2f} s after the restart")


@pytest.mark.timeout(TIMEOUT_S)
def test_a_killed_recorder_leaves_a_readable_file_and_goes_on_in_a_new_one(
    links_run: dict[str, Any],
) -> None:
    step = _step(links_run, "kill_recorder")
    rec = links_run["record"]
    assert step.data["exit_status"] == -9 and step.cleared is not None
    assert len(rec["files"]) == 2 and rec["files"][1].endswith("run_1.mcap"), rec["files"]
    assert rec["truncated"] == [True, False]
    lost = {}
    for robot, states in rec["states"].items():
        first = [s for s in states if s.file == 0]
        second = [s for s in states if s.file == 1]
        assert first and second, robot
        lost[robot] = {"before_kill_s": step.injected - first[-1].log_s,
                       "until_new_file_s": second[0].log_s - step.cleared}
        assert lost[robot]["before_kill_s"] < 1.6, lost  # the documented last chunk
        # and then nothing while no recorder ran: its restart, a process start
        assert lost[robot]["until_new_file_s"] < 8.0, lost
        # Nothing of the fleet is lost meanwhile: every agent kept logging its ticks, its
        # in-neighbours' States with them (each robot here is someone's in-neighbour).
        ticks: Ticks = links_run["ticks"][robot]
        sel = (ticks.t >= step.injected - 1.0) & (ticks.t <= step.cleared + 2.0)
        assert sel.sum() > 100 and np.diff(ticks.t[sel]).max() < 0.2, robot
    print(f"recorder kill: per robot, {lost}")
    step.data["lost"] = lost


@pytest.mark.timeout(TIMEOUT_S)
def test_no_state_is_lost_from_the_record_but_the_killed_recorders_chunk(
    links_run: dict[str, Any],
) -> None:
    """Per robot, the recorded seqs run on without a gap, except where that robot's own
    agent restarted (its seq starts again) and across the recorder's restart."""
    _step(links_run, "kill_recorder")
    rec = links_run["record"]
    for robot, gaps in rec["gaps"].items():
        for gap in gaps:
            across_files = gap["files"] == (0, 1)
            own_restart = robot == KILLED and gap["restart"]
            assert across_files or own_restart, (robot, gap)
        between = [g for g in gaps if g["files"] == (0, 1)]
        assert len(between) == 1, (robot, gaps)
        # and what is missing there is no more than 50 Hz makes while nothing was written
        expected = (between[0]["to_s"] - between[0]["from_s"]) * 50.0 - 1.0
        assert between[0]["missing"] <= expected + 5.0, (robot, between[0], expected)
        restarts = sum(1 for g in gaps if g["restart"])
        assert restarts == (1 if robot == KILLED else 0), (robot, gaps)
    assert min(rec["counts"].values()) > 50 * 30, rec["counts"]


@pytest.mark.timeout(TIMEOUT_S)
def test_the_run_left_nothing_behind(links_run: dict[str, Any]) -> None:
    """Every process started (and restarted) by the run ended, every device path and
    the emulator's control file are gone."""
    _step(links_run, "kill_recorder")
    assert links_run["leftovers"] == []
