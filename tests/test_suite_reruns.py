"""The suite's own rule for reruns (tests/conftest.py): a fleet test that failed while
the hypervisor took CPU runs again, its set-up and its timeout fresh; one that fails
with the machine to itself fails. Run here on a few throwaway tests, with the steal
threshold forced to either side (``OMNIFLEET_TEST_STEAL_RERUN_CORES``)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

THROWAWAY = '''
import time
from pathlib import Path

import pytest

def _count(name):
    mark = Path(__file__).with_name(name)
    n = int(mark.read_text()) if mark.exists() else 0
    mark.write_text(str(n + 1))
    return n

@pytest.fixture(scope="session")
def shared_fleet():
    time.sleep(0.3)  # a fleet takes seconds to start; a rerun needs a measured attempt
    assert _count("fleet") >= 1, "the shared fleet did not start"

def test_fails_once():
    time.sleep(0.3)
    assert _count("once") >= 1

def test_always_fails():
    time.sleep(0.3)
    assert False

def test_on_a_fleet_that_failed_once(shared_fleet):
    pass

@pytest.mark.timeout(2)
def test_each_attempt_has_its_timeout():
    time.sleep(1.5)  # three attempts: 4.5 s, past one timeout of 2 s
    assert _count("slow") >= 2
'''


def _run(tmp: Path, threshold: str, *workers: str) -> tuple[dict[str, str], str]:
    """Each throwaway test's final outcome, and the summary line."""
    for name in ("fleet", "once", "slow"):
        (tmp / name).unlink(missing_ok=True)
    env = {**os.environ, "OMNIFLEET_TEST_STEAL_RERUN_CORES": threshold}
    env.pop("PYTEST_XDIST_WORKER", None)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA", *workers, str(tmp)],
        capture_output=True, text=True, timeout=120, cwd=tmp, env=env)
    outcomes = {test: outcome for outcome, test in re.findall(
        r"^(PASSED|FAILED|ERROR) \S*::(\w+)", proc.stdout, re.M)}
    return outcomes, proc.stdout.strip().splitlines()[-1]


@pytest.fixture
def throwaway(tmp_path: Path) -> Path:
    shutil.copy(TESTS / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_throwaway.py").write_text(THROWAWAY)
    return tmp_path


@pytest.mark.timeout(300)
@pytest.mark.parametrize("workers", [("-n", "0"), ("-n", "2")])
def test_a_failure_under_steal_runs_again(throwaway: Path, workers: tuple[str, str]) -> None:
    outcomes, summary = _run(throwaway, "-1", *workers)  # any steal counts
    assert outcomes == {
        "test_fails_once": "PASSED", "test_always_fails": "FAILED",
        "test_on_a_fleet_that_failed_once": "PASSED",
        "test_each_attempt_has_its_timeout": "PASSED"}, summary
    # once, twice (then it stands), once, twice
    assert re.search(r"\b6 rerun\b", summary), summary


@pytest.mark.timeout(120)
def test_a_failure_without_steal_stands(throwaway: Path) -> None:
    outcomes, summary = _run(throwaway, "99", "-n", "0")  # no machine has 99 cores stolen
    assert outcomes == {
        "test_fails_once": "FAILED", "test_always_fails": "FAILED",
        "test_on_a_fleet_that_failed_once": "ERROR",
        "test_each_attempt_has_its_timeout": "FAILED"}, summary
    assert "rerun" not in summary, summary
