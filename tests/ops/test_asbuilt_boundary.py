"""The as-built verdict against the emulated fleet, on both sides of its margin.

The paper's physical experiment at zeta = 1 (the runtime runs zeta = 1: it adds no
noise), with every delay at 0.85 and at 1.15 times the as-built delay-scale margin:
below it the emulated robots' oscillation decays, above it it does not (judged on the
emulator's ground truth, :func:`fleet.analysis.formation.settling`). Where the boundary
lies more exactly is measured by ``tools/bench/bench_boundary.py`` (docs/analysis.md).
The paper's continuous model puts the margin at x4.05 here: 1.15 times the as-built one
is well inside what it calls stable.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.analysis.asbuilt import asbuilt_verdict, plants_of
from fleet.analysis.formation import read_truth, settling
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig, load_config, to_toml

PHYSICAL = Path(__file__).resolve().parents[2] / "examples" / "paper_physical.toml"
DURATION_S = 40.0
WINDOW_S = 12.0


def _at_zeta_one() -> FleetConfig:
    cfg = load_config(PHYSICAL)
    fleet = cfg.fleet.model_copy(update={"noise_bound": 1.0, "noise_floor": 1.0})
    # arming off: above the margin strict arming (the default) would hold the fleet
    # still, and the test is about what the loop itself does there
    safety = cfg.safety.model_copy(update={"arming": "off"})
    return cfg.model_copy(update={"fleet": fleet, "safety": safety})


@pytest.fixture(scope="module")
def margin() -> float:
    cfg = _at_zeta_one()
    v = asbuilt_verdict(Topology.from_config(cfg), cfg.gains.k1, cfg.gains.k2, (1.0, 1.0),
                        plants_of(cfg), cfg.fleet.self_delay)
    # the continuous model says x4.05; the loop as built much less
    assert 2.5 < v.delay_scale_margin < 3.0
    return v.delay_scale_margin


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("share", "decays"), [(0.85, True), (1.15, False)])
def test_the_emulated_fleet_settles_below_the_margin_and_not_above(
    margin: float, share: float, decays: bool, tmp_path: Path
) -> None:
    cfg_path = tmp_path / "fleet.toml"
    cfg_path.write_text(to_toml(_at_zeta_one().scaled_delays(share * margin)))
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--config", str(cfg_path), "--duration",
         f"{DURATION_S:g}", "--out", str(run_dir), "--json", "--no-record"],
        capture_output=True, text=True, timeout=200, cwd=tmp_path,
    )
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    judged = settling(read_truth(run_dir / "truth.jsonl"), WINDOW_S)
    print(f"x{share * margin:.3f}: {judged}; converged {summary.get('converged')}")
    # what the robots did, with the failure: once in CI the limit cycle at x1.15 fell from
    # 0.373 to 0.223 m/s RMS in the last window (no steal, 0.67 cores busy), where two
    # runs just after kept it (0.368 and 0.372), and its files were gone by then
    evidence = {"machine": summary.get("machine"), **{
        rid: {k: r.get(k) for k in ("state", "hold_reasons", "held_s", "guard_actions",
                                     "safety_stops", "drops", "jitter_ms")}
        for rid, r in summary.get("per_robot", {}).items()}}
    assert judged.decays is decays, (judged, evidence)
    # below the margin the fleet also converges in the demo's sense; above it does not
    assert (proc.returncode == 0) is decays
