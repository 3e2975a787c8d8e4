"""Shared pytest options: the device tests can run against real boards.

``pytest --motor-port DEV --uwb-port DEV tests/firmware_iface/test_hw_targets.py`` runs the
protocol conformance tests against a lab's own motor board and UWB tag (any
pyserial URL). Without the options the same tests run against the emulator.
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from _pytest.runner import runtestprotocol

PHYSICAL_DEMO_S = 15.0
TESTS = Path(__file__).resolve().parent

# The suite runs in three pytest-xdist workers (pyproject.toml: -n 3 --dist loadgroup),
# one group of tests each: "fleet" and "fleet-b" start fleets, sessions and ptys;
# "compute" (COMPUTE_ONLY) computes only (numbers, files, parsers, short CLI runs without
# timing), and its worker lowers its own CPU priority (nice 10: a tenth of a normal
# process's share when both want the CPU) before its first test, so it takes mostly the
# cycles the fleet tests leave idle. The two fleet workers run side by side, except the
# tests that judge a fleet's timing (TIMING: the margin's two sides, latencies, clock
# offsets, rates): each of those runs with no other fleet test beside it (a file lock,
# exclusive for them, shared for the others). Beside a second fleet they failed: a
# clock offset 1.12 ms off against 1 ms, the fleet at x1.15 of its margin decaying,
# 366 wheel reports where 400 come on a quiet core. A single process (-n 0) runs
# everything in turn.
COMPUTE_ONLY = frozenset({
    "analysis/test_asbuilt_cap.py", "analysis/test_damping.py",
    "analysis/test_formation.py", "analysis/test_gain_design.py",
    "analysis/test_loop_model.py", "analysis/test_margin_vs_sim.py",
    "analysis/test_paper_numbers.py", "analysis/test_simulate.py",
    "analysis/test_stability.py", "analysis/test_step_response.py",
    "cli/test_bad_input.py", "cli/test_cli.py", "cli/test_sim_says.py",
    "cli/test_suggest_write.py", "cli/test_unit_keys.py",
    "config/test_config.py", "config/test_write.py",
    "control/test_controller.py", "control/test_safety.py",
    "docs/test_reference.py",
    "firmware_iface/test_anchor_matching.py", "firmware_iface/test_c_protocol.py",
    "firmware_iface/test_framing.py",
    "net/test_messages.py",
    "ops/test_launch_plan.py",
    "recording/test_foxglove_schema_subset.py", "recording/test_mcap_read.py",
    "recording/test_replay_check.py",
    "report/test_plotting.py",
    "runtime/test_arming_outdated.py",
    "security/test_acl.py", "security/test_certs.py", "security/test_hostile_names.py",
    "security/test_security_cli.py", "security/test_zenoh_config.py",
    "test_layers.py", "test_suite_reruns.py",
})
FLEET_B = frozenset({
    "docs/test_hardware_guide.py",
    "faults/test_devices_and_clocks.py", "faults/test_emulator_control.py",
    "faults/test_links_and_processes.py",
    "firmware_iface/test_uwb.py", "firmware_iface/test_motor.py",
    "net/test_netns_router.py",
    "ops/test_doctor.py", "ops/test_identify.py", "ops/test_launch_layout.py",
    "ops/test_live_view.py", "ops/test_monitor.py", "ops/test_say_why.py",
    "recording/test_record_without_config.py", "recording/test_recorder.py",
    "recording/test_replay.py",
    "runtime/test_multi_agent.py", "runtime/test_startup_backoff.py",
    "security/test_demo_secure.py", "security/test_tls.py", "security/test_usrpwd.py",
    "sim_hw/test_emulator.py", "sim_hw/test_netem_control.py",
})
# Node ids, or their files: the tests that failed beside a second fleet, and those that
# judge a latency, a clock offset or a margin's side as they do. Any test on the shared
# physical demo (its latencies are judged) counts too: the first one runs it.
TIMING = (
    "faults/test_clock_step_in_process.py", "faults/test_devices_and_clocks.py",
    "net/test_survey.py", "net/test_clock_sync.py", "net/test_netns_router.py",
    "ops/test_asbuilt_boundary.py", "ops/test_verdicts_agree.py",
    "ops/test_demo.py::test_agent_with_an_offset_clock_still_converges",
    # the runtime against the model, 4 cm: the model's loop ticks on time; beside a second
    # fleet the agents' ticks were late by 11-17 ms at p99 (1 ms alone) and the RMS 2.3 cm
    # (1.4 alone), 5.3 cm in CI with the computations too
    "ops/test_demo.py::test_demo_agrees_with_fleet_sim",
    "ops/test_identify.py::test_identify_recovers_the_emulated_lag",
    # the live view's snapshot once a second and the agents' jitter, busy windows against
    # quiet: beside a second fleet (1.94 cores busy, 0.04 steal) a 6.6 s gap in CI, and
    # 1.4-4.0 s gaps with the emulator 1.5-3.6 s behind in two copies run side by side
    "ops/test_live_view.py::test_demo_with_clients",
    "ops/test_ping_e2e.py::test_ping_measures_the_physical_experiment",
    "runtime/test_agent.py::test_agents_run_together",
    "runtime/test_agent.py::test_run_together_keeps",
    "runtime/test_agent.py::test_a_missed_deadline",
    "runtime/test_gc_pauses.py", "runtime/test_realtime.py",
    # a proxy's added delay, to a few ms (beside a package build: 17.4 ms where 2-8 come)
    "sim_hw/test_netem.py::test_jitter_bounds_on_the_wire",
    # a delay to 1 ms: the backward one measured 14.96 ms for 12 beside a fleet and the
    # computations (2.00 cores busy, no steal), the fixed one 21.58 for 20 in another run
    "sim_hw/test_netem.py::test_fixed_delay_within_1ms",
    "sim_hw/test_netem.py::test_backward_delay_adds_up",
    "sim_hw/test_netem.py::test_loss_is_a_stall_not_a_gap",
)
_NICE = 10


def _relative(item: pytest.Item) -> str:
    try:
        return Path(str(item.path)).resolve().relative_to(TESTS).as_posix()
    except ValueError:
        return ""


def _compute_only(item: pytest.Item) -> bool:
    return _relative(item) in COMPUTE_ONLY


# The computations' hang guard: their worker yields the CPU to the fleet tests, so a
# test of 20 s of CPU can take minutes of wall time while a demo runs beside it.
COMPUTE_TIMEOUT_S = 900


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        compute = _compute_only(item)
        group = "compute" if compute else "fleet-b" if _relative(item) in FLEET_B else "fleet"
        item.add_marker(pytest.mark.xdist_group(group))
        if compute and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(COMPUTE_TIMEOUT_S))


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """A fleet test holds the run's lock file while it runs, set-up (a module's shared
    fleet too) and teardown included: exclusively if it judges timing, shared
    otherwise. Outermost hook: the wait comes before the test's timeout starts."""
    if _compute_only(item):
        # a fleet test's attempts read it themselves (pytest_runtest_protocol_again_under_steal)
        item.stash[_CPU_AT_START] = _cpu_jiffies()
    if not os.environ.get("PYTEST_XDIST_WORKER") or _compute_only(item):
        yield
        return
    mode = fcntl.LOCK_EX if _judges_timing(item) else fcntl.LOCK_SH
    with open(_lock_path(item.config), "a+b") as lock:
        fcntl.flock(lock, mode)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


# What the machine did while a test ran, printed with its failure: on this project's
# virtual machine the host has taken up to 0.67 of the 2 cores for seconds at a time
# (0.37 on average over one whole suite, against 0.01 idle), and a fleet whose latencies,
# clock offsets or margin side are judged to a millisecond then misses (5 and 7 timing
# failures in two such runs, none in a run the host left alone).
_CPU_AT_START = pytest.StashKey[tuple[int, int, int] | None]()


def _cpu_jiffies() -> tuple[int, int, int] | None:
    """(steal, busy, total) jiffies of the whole machine from /proc/stat, or None."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(x) for x in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    if len(fields) < 8:
        return None
    idle = fields[3] + fields[4]
    return fields[7], sum(fields) - idle - fields[7], sum(fields)


# A fleet test that failed while the hypervisor took at least STEAL_RERUN_CORES of the
# machine runs again, up to STEAL_RERUNS times; a failure with the machine to ourselves
# stands. Idle, the steal here is 0.01 cores; the timing failures of four suites on one
# day came with 0.23-0.60 (each failed test's "machine" section), the two that came with
# less (0.00 and 0.07) from our own load, since mended by running them alone. The failed
# attempts are reported as reruns ("R"), with the steal that excused them.
STEAL_RERUN_CORES = float(os.environ.get("OMNIFLEET_TEST_STEAL_RERUN_CORES", "0.15"))
STEAL_RERUNS = 2


def _shares(start: tuple[int, int, int] | None, now: tuple[int, int, int] | None,
            ) -> tuple[float, float] | None:
    """(steal, busy) cores between two /proc/stat readings, or None."""
    if start is None or now is None or now[2] <= start[2]:
        return None
    cores = os.cpu_count() or 1
    total = now[2] - start[2]
    return (now[0] - start[0]) / total * cores, (now[1] - start[1]) / total * cores


def _forget_failed_fixtures(item: pytest.Item) -> None:
    """A fixture whose set-up raised keeps its error for the next test that asks for it
    (a shared fleet that did not start): a rerun sets it up again instead."""
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info is not None else ()):
        for fixturedef in defs:
            cached = fixturedef.cached_result
            if cached is not None and cached[2] is not None:
                # finish() runs its finalizers (pytest's post-finalizer hook) and forgets
                # the error; of its request it reads only the node, for its messages
                fixturedef.finish(SimpleNamespace(node=item))  # type: ignore[arg-type]


def _rearm_timeout(item: pytest.Item) -> None:
    """pytest-timeout's timer covers the whole protocol: each attempt gets its own."""
    try:
        from pytest_timeout import _get_item_settings
    except ImportError:
        return
    settings = _get_item_settings(item)
    if settings.timeout and not settings.func_only:
        hook = item.config.hook
        hook.pytest_timeout_cancel_timer(item=item)
        hook.pytest_timeout_set_timer(item=item, settings=settings)


@pytest.hookimpl(tryfirst=True, specname="pytest_runtest_protocol")
def pytest_runtest_protocol_again_under_steal(
    item: pytest.Item, nextitem: pytest.Item | None
) -> bool | None:
    """Runs a fleet test, again if it failed while the host took the CPU (above)."""
    if _compute_only(item):
        return None  # pytest's own protocol
    ihook = item.ihook
    ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for attempt in range(STEAL_RERUNS + 1):
        if attempt:
            _forget_failed_fixtures(item)
            _rearm_timeout(item)
        start = item.stash[_CPU_AT_START] = _cpu_jiffies()
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
        shares = _shares(start, _cpu_jiffies())
        failed = any(r.failed for r in reports)
        if (not failed or attempt == STEAL_RERUNS or shares is None
                or shares[0] < STEAL_RERUN_CORES):
            break
        for r in reports:
            if r.failed:
                r.outcome = "rerun"  # type: ignore[assignment]
                r.sections.append(("rerun", (
                    f"attempt {attempt + 1} failed while the hypervisor took "
                    f"{shares[0]:.2f} of the cores (at least {STEAL_RERUN_CORES:g} "
                    "reruns it)")))
                ihook.pytest_runtest_logreport(report=r)
    for r in reports:
        ihook.pytest_runtest_logreport(report=r)
    ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


def pytest_report_teststatus(report: pytest.TestReport) -> tuple[str, str, str] | None:
    if report.outcome == "rerun":  # type: ignore[comparison-overlap]
        return "rerun", "R", "RERUN"
    return None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    shares = _shares(item.stash.get(_CPU_AT_START, None), _cpu_jiffies())
    if not report.failed or shares is None:
        return
    report.sections.append(("machine", (
        f"while this test ran (set-up included): the hypervisor took {shares[0]:.2f} of "
        f"the {os.cpu_count() or 1} cores (steal), everything here kept {shares[1]:.2f} "
        "busy")))


def _judges_timing(item: pytest.Item) -> bool:
    node = f"{_relative(item)}::{item.name}"
    return "physical_demo" in getattr(item, "fixturenames", ()) or any(
        node.startswith(t if "::" in t else f"{t}::") for t in TIMING)


def _lock_path(config: pytest.Config) -> Path:
    # each worker's base temp is <the run's>/<worker id>: the run's is shared, and pytest
    # removes it with the rest of an old run's temporary files
    factory: pytest.TempPathFactory = config._tmp_path_factory  # type: ignore[attr-defined]
    return factory.getbasetemp().parent / "fleet-tests.lock"


def pytest_runtest_setup(item: pytest.Item) -> None:
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return  # one process runs everything: nothing to keep apart
    niced = os.getpriority(os.PRIO_PROCESS, 0) >= _NICE
    if _compute_only(item):
        if not niced:
            os.setpriority(os.PRIO_PROCESS, 0, _NICE)
    elif niced:
        # A fleet test in the worker that ran computations (the two groups shared a
        # worker): back to normal priority, which needs the right to raise it.
        try:
            os.setpriority(os.PRIO_PROCESS, 0, 0)
        except PermissionError:
            pytest.fail("this worker runs at nice 10 and cannot go back for a fleet test: "
                        "run the suite with -n 3 --dist loadgroup, or in one process with -n 0")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("omnifleet hardware")
    group.addoption(
        "--motor-port",
        metavar="DEV",
        default=None,
        help="run the motor-board conformance tests against this device or pyserial URL "
        "(the wheels turn slowly: put the robot on a stand)",
    )
    group.addoption(
        "--uwb-port",
        metavar="DEV",
        default=None,
        help="run the UWB tag conformance tests against this device or pyserial URL "
        "(its update rate is set to 0.1 s / 1 s)",
    )


@pytest.fixture(scope="session")
def physical_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """One ``fleet demo --out DIR --duration 15 --json`` on the embedded physical
    experiment, run as a user runs it (from a fresh working directory), shared by the
    tests that read its summary and its files (tests/ops/test_demo.py, its recording in
    tests/recording/test_recording_e2e.py): each run costs 17-21 s of the suite. The run's
    directory and its parsed stdout; the tests only read them."""
    cwd = tmp_path_factory.mktemp("physical-demo")
    run_dir = cwd / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--out", str(run_dir), "--duration",
         f"{PHYSICAL_DEMO_S:g}", "--json"],
        capture_output=True, text=True, timeout=140, cwd=cwd,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, json.loads(proc.stdout)  # stdout is the JSON object and nothing else
