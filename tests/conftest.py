"""Shared pytest options: the device tests can run against real boards.

``pytest --motor-port DEV --uwb-port DEV tests/firmware_iface/test_hw_targets.py`` runs the
protocol conformance tests against a lab's own motor board and UWB tag (any
pyserial URL). Without the options the same tests run against the emulator.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

PHYSICAL_DEMO_S = 15.0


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
