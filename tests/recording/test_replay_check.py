"""fleet.recording.replay_check on agent logs written by the real AgentLog from a real ControlCore
(synthetic ticks, no agent): identical re-runs, gaps, cut-off files, wrong files."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from fleet.config import FleetConfig, parse_config
from fleet.control.control_step import ControlCore, TickInput
from fleet.errors import FleetError
from fleet.recording.agent_log import AgentLog, agent_metadata
from fleet.recording.mcap_sink import McapSink
from fleet.recording.replay_check import check_log

CFG = """
[fleet]
name = "chk"
rate_hz = 50
[gains]
k1 = 1.0
k2 = 1.4
[[robots]]
id = "r1"
offset = [0.0, 0.0]
start = [1.0, 1.0]
[[robots]]
id = "r2"
offset = [0.5, 0.0]
start = [2.0, 1.5]
[[links]]
from = "r1"
to = "r2"
both_ways = true
"""
RADIUS, BASE = 0.05, 0.15


@pytest.fixture
def cfg() -> FleetConfig:
    return parse_config(CFG, "test")


def _inputs(n: int, skip: set[int] = frozenset()) -> list[TickInput]:  # type: ignore[assignment]
    out = []
    for k in range(1, n + 1):
        t = 100.0 + k / 50.0
        hold = "clock_sync:r2" if k < 5 or 40 <= k < 43 else ""
        est = (1.0 + 0.01 * math.sin(k), 1.0, 0.02 * math.cos(k), 0.0)
        nb = {"r2": (t - 0.06, 2.0 - 0.005 * k, 1.5, -0.01, 0.0)}
        if k not in skip:
            out.append(TickInput(k, t, est, 0.001 * k, nb, ((2.0, 1.5),), hold))
    return out


def _write_log(path: Path, cfg: FleetConfig, inputs: list[TickInput]) -> None:
    core = ControlCore.from_board(cfg, "r1", RADIUS, BASE)
    # chunks closed at every batch, as a long run closes them every second
    log = AgentLog(path, agent_metadata(cfg, "r1", RADIUS, BASE), flush_s=0.0)
    for inp in inputs:
        log.write(inp, core.tick(inp), 1_000_000_000 + inp.tick)
        if inp.tick % 100 == 0:
            time.sleep(0.12)
    log.close()
    assert log.error is None and log.drops == 0


@pytest.mark.timeout(30)
def test_a_fresh_log_checks_identical_and_a_changed_config_does_not(
    tmp_path: Path, cfg: FleetConfig
) -> None:
    path = tmp_path / "r1.mcap"
    _write_log(path, cfg, _inputs(100))
    report = check_log(path)
    assert report.identical and report.ticks == 100 and report.complete
    other = parse_config(CFG.replace("k2 = 1.4", "k2 = 1.5"), "changed")
    report = check_log(path, other, config_name="changed")
    assert not report.identical
    assert report.first is not None and report.first["tick"] == 5  # the first driving tick
    assert set(report.first["fields"]) >= {"u_law", "u", "v_cmd", "wheels"}
    assert report.divergent == 100 - 4 - 3  # every driving tick
    # a hold re-seeds the controller, so the held ticks agree: zero wheels either way
    assert report.max_deviation["wheels"] > 0


@pytest.mark.timeout(30)
def test_a_gap_in_the_ticks_stops_the_check_there(tmp_path: Path, cfg: FleetConfig) -> None:
    path = tmp_path / "r1.mcap"
    _write_log(path, cfg, _inputs(60, skip={30, 31}))
    report = check_log(path)
    assert report.ticks == 29 and not report.complete
    assert "ticks 30..31 are missing" in report.note
    assert report.identical


@pytest.mark.timeout(30)
def test_a_cut_off_log_checks_its_complete_ticks(tmp_path: Path, cfg: FleetConfig) -> None:
    path = tmp_path / "r1.mcap"
    _write_log(path, cfg, _inputs(500))
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    report = check_log(cut)
    assert not report.complete and "ends early" in report.note
    assert 0 < report.ticks < 500 and report.identical


@pytest.mark.timeout(30)
def test_not_an_agent_log_is_one_clear_error(tmp_path: Path) -> None:
    other = tmp_path / "other.mcap"
    sink = McapSink(other, metadata={"fleet": {"x": 1}})
    sink.write(sink.channel("t", "json", "omnifleet.Any"), 1, 1, 0, b"{}")
    sink.close()
    with pytest.raises(FleetError, match="no agent log in it"):
        check_log(other)
    text = tmp_path / "text.mcap"
    text.write_text("hello")
    with pytest.raises(FleetError, match="not an MCAP file"):
        check_log(text)


def test_a_log_from_before_k3_is_checked_on_the_paper_law() -> None:
    """Agent logs store the whole fleet file; one written before ``[gains] k3`` existed
    ran the paper's law, so its missing k3 means 0, not today's default of 1."""
    from fleet.config import load_config, to_toml
    from fleet.recording.replay_check import _logged_config

    root = Path(__file__).resolve().parents[2]
    text = to_toml(load_config(root / "fleet" / "examples" / "paper_physical.toml"))
    assert "k3 = 1.0" in text
    assert _logged_config(text, "new log").gains.k3 == 1.0
    old = "\n".join(ln for ln in text.splitlines() if not ln.startswith("k3 ="))
    assert _logged_config(old, "old log").gains.k3 == 0.0
