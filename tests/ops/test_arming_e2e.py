"""Strict arming, the default, end to end on `fleet demo`'s emulated fleet: the paper's
law at x3.0 of the physical experiment's delays (judged at zeta = 1) is held still and
says why; the default demo (the same experiment with velocity damping) is not held.

The fleet's one verdict comes from the elected agent (r1) over the bus
(fleet.runtime.arming); both runs go through the agents' real processes.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleet.analysis.formation import read_truth
from fleet.config import parse_config
from fleet.net.bus import Bus, isolated_config
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper_physical.toml"
sys.path.insert(0, str(Path(__file__).parent))
from test_demo import _assert_cleaned_up, _quiet  # noqa: E402
from test_say_why import _safety, _wait_for  # noqa: E402


def paper_law_x3() -> str:
    """examples/paper_physical.toml (k3 = 0) with every delay x3.0 and zeta = 1."""
    text = PAPER.read_text()
    text = re.sub(r"^delay = ([0-9.]+)", lambda m: f"delay = {float(m[1]) * 3.0:.3f}",
                  text, flags=re.M)
    return text.replace("noise_bound = 2.0", "noise_bound = 1.0")


@pytest.mark.timeout(150)
def test_the_paper_law_at_three_times_its_delays_is_held_and_says_why(tmp_path: Path) -> None:
    cfg = parse_config(paper_law_x3(), "paper_x3.toml")
    assert cfg.safety.arming == "strict" and cfg.gains.k3 == 0.0  # the defaults, nothing set
    seen: dict[str, dict[str, Any]] = {}

    def on_ready(fleet: LocalFleet) -> None:
        # until every robot holds on the margin (the configured delays' verdict, r1's)
        eps = list(json.loads(fleet.endpoints_path.read_text())["robots"].values())
        with Bus(cfg.key_prefix, None, isolated_config(["tcp/127.0.0.1:0"], eps)) as bus:
            bus.subscribe_diag(lambda rid, d: seen.__setitem__(rid, d))
            _wait_for(
                lambda: len(seen) == 4 and all(
                    _safety(d).get("reason", "").startswith("margin:lost")
                    for d in dict(seen).values()),
                60.0, lambda: json.dumps({r: _safety(d).get("reason") for r, d in seen.items()}),
            )
        for d in seen.values():
            assert d["margin"]["elected"] == "r1" and d["margin"]["computed_by"] == "r1", d

    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=8.0, console=_quiet(),
                       on_ready=on_ready)
    traj = read_truth(tmp_path / "run" / "truth.jsonl", cfg.robot_ids)
    speeds = np.linalg.norm(traj.vel, axis=-1)
    rms = float(np.sqrt((speeds**2).mean()))
    print(f"RMS speed {rms:.4f} m/s over {traj.t[-1] - traj.t[0]:.1f} s")
    assert rms < 0.05
    assert summary["converged"] is False
    assert summary["configured_delays_verdict"]["stable"] is False
    for rid, robot in summary["per_robot"].items():
        why = robot["why"]
        assert why is not None and why.startswith("never drove: held by the delay margin"), (
            rid, robot)
        assert "over the margin" in why and robot["drove"] is False, (rid, robot)
    _assert_cleaned_up(tmp_path / "run")


@pytest.mark.timeout(150)
def test_the_default_demo_is_not_held(physical_demo: tuple[Path, dict[str, Any]]) -> None:
    """The default demo's run (tests/conftest.py's, arming left at its default): every
    robot drove to the end, and no hold on the margin began while it drove."""
    run_dir, summary = physical_demo
    assert summary["converged"] is True
    for rid, robot in summary["per_robot"].items():
        assert robot["state"] == "driving" and robot["drove"] is True, (rid, robot)
        assert "margin" not in (robot["hold_reasons"] or {}), (rid, robot)
    logs = [(run_dir / "logs" / f"agent-{r}.log").read_text() for r in summary["per_robot"]]
    assert any("the delay-margin verdict is computed by r1" in t for t in logs)
