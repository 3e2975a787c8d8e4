"""The ``fleet`` command as a user runs it: a real process, real files, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"

ANALYZE_KEYS = {
    "robots",
    "directed",
    "eigenvalues",
    "spanning_tree",
    "k0",
    "k0_paper",
    "k1_limit",
    "gains_ok",
    "paper_tau_max",
    "exact_tau_max",
    "delays",
}
SIM_KEYS = {
    "converged",
    "position_spread",
    "velocity_spread",
    "initial_position_spread",
    "max_abs_state",
    "final",
}

RING4 = """
[gains]
k1 = 1.0
k2 = 1.0
[[robots]]
id = "r1"
start = [1.0, 0.0]
[[robots]]
id = "r2"
start = [2.0, 0.0]
[[robots]]
id = "r3"
start = [3.0, 0.5]
[[robots]]
id = "r4"
start = [4.0, 0.0]
[[links]]
from = "r1"
to = "r2"
delay = {d}
both_ways = true
[[links]]
from = "r2"
to = "r3"
delay = {d}
both_ways = true
[[links]]
from = "r3"
to = "r4"
delay = {d}
both_ways = true
[[links]]
from = "r4"
to = "r1"
delay = {d}
both_ways = true
"""


def fleet(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fleet.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


def write(tmp_path: Path, text: str, name: str = "fleet.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_help_on_every_command() -> None:
    for args in ([], ["analyze"], ["sim"]):
        r = fleet(*args, "--help")
        assert r.returncode == 0, r.stderr
        assert "usage: fleet" in r.stdout


def test_no_command_is_usage_error() -> None:
    r = fleet()
    assert r.returncode == 2
    assert "COMMAND" in r.stderr


def test_analyze_json_stable_ring(tmp_path: Path) -> None:
    # 0.05 s: the loop as built (50 Hz, the wheels' lag, the filter) has margin x2 there;
    # at 0.1 s it is at its edge for zeta = 2 (the continuous model alone says x1.8)
    r = fleet("analyze", "--config", str(write(tmp_path, RING4.format(d=0.05))), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out.keys() >= ANALYZE_KEYS
    assert out["directed"] is False and out["spanning_tree"] is True
    assert out["k0"] is None  # no complex eigenvalue
    assert out["delays"]["stable"] is True
    assert out["delays"]["delay_scale_margin"] > 1.0
    assert sorted(round(e[0], 9) for e in out["eigenvalues"]) == [0.0, 2.0, 2.0, 4.0]


def test_analyze_exit_3_when_delays_too_long(tmp_path: Path) -> None:
    r = fleet("analyze", "--config", str(write(tmp_path, RING4.format(d=0.4))), "--json")
    assert r.returncode == 3, r.stderr
    out = json.loads(r.stdout)
    assert out["delays"]["stable"] is False
    assert out["delays"]["delay_scale_margin"] < 1.0


def test_analyze_table_output(tmp_path: Path) -> None:
    r = fleet("analyze", "--config", str(write(tmp_path, RING4.format(d=0.05))))
    assert r.returncode == 0, r.stderr
    assert "STABLE" in r.stdout and "delay scale margin" in r.stdout


def test_analyze_no_spanning_tree(tmp_path: Path) -> None:
    text = """
[[robots]]
id = "a"
[[robots]]
id = "b"
[[robots]]
id = "c"
[[links]]
from = "a"
to = "b"
"""
    r = fleet("analyze", "--config", str(write(tmp_path, text)), "--json")
    assert r.returncode == 3
    out = json.loads(r.stdout)
    assert out["spanning_tree"] is False
    assert out["delays"]["stable"] is None and out["exact_tau_max"] is None


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[[robots]]\nid = "r1"\ncolour = "red"\n', "robots[0]"),
        ('[[robots]]\nid = "r1"\n[[links]]\nfrom = "r1"\nto = "r9"\n', "r9"),
        ("[[robots]\n", "line 1"),
    ],
)
def test_bad_config_is_one_line_exit_2(tmp_path: Path, text: str, needle: str) -> None:
    path = write(tmp_path, text)
    for cmd in ("analyze", "sim"):
        r = fleet(cmd, "--config", str(path))
        assert r.returncode == 2, r.stderr
        assert r.stdout == ""
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0]
        assert "Traceback" not in r.stderr


def test_missing_config_and_bad_flag(tmp_path: Path) -> None:
    r = fleet("analyze", "--config", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "nope.toml" in r.stderr
    r = fleet("sim", "--config", str(tmp_path / "x.toml"), "--dt", "-1")
    assert r.returncode == 2 and "--dt" in r.stderr


def test_sim_json_and_plot(tmp_path: Path) -> None:
    cfg = write(tmp_path, RING4.format(d=0.1))
    png = tmp_path / "run.png"
    r = fleet("sim", "--config", str(cfg), "--json", "--duration", "40", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out.keys() >= SIM_KEYS
    assert out["converged"] is True
    assert set(out["final"]) == {"r1", "r2", "r3", "r4"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_exit_3_when_diverging(tmp_path: Path) -> None:
    cfg = write(tmp_path, RING4.format(d=0.1))
    r = fleet("sim", "--config", str(cfg), "--json", "--duration", "40", "--delay-scale", "4")
    assert r.returncode == 3, r.stderr
    assert json.loads(r.stdout)["converged"] is False


@pytest.mark.parametrize("name", ["paper_exp1.toml", "paper_exp2.toml", "paper_physical.toml"])
def test_examples_analyze(name: str) -> None:
    r = fleet("analyze", "--config", str(EXAMPLES / name), "--json")
    assert r.returncode in (0, 3), r.stderr
    out = json.loads(r.stdout)
    assert out["spanning_tree"] is True and len(out["robots"]) == 4
