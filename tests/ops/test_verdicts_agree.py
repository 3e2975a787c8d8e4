"""One fleet, one verdict: `fleet analyze`, `fleet ping`, `fleet monitor` and the demo's
summary judge the running default demo on the same model, each on its own input.

`fleet analyze` takes the configured delays, `fleet ping` its default one-way estimate
(half the round trip), the monitor and the demo the agents' mean ages at use; each turns
its measurement into transport delays (fleet.analysis.margin) and the as-built verdict
adds the rest. Measured on this machine (the physical experiment, zeta in [1, 2]):
configured x1.147, ping x1.061, monitor x1.102, demo x1.118; the whole round trip would
give x0.52.
"""

from __future__ import annotations

import json
import subprocess
import sys
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from fleet.analysis.analyze import analyze
from fleet.config import load_config
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_demo import _assert_cleaned_up
from test_ping_e2e import _wait_links_up

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "fleet" / "examples" / "paper_physical.toml"  # what `fleet demo` runs


def _tool(fleet: LocalFleet, *args: str) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", *args, "--config", str(fleet.config_path),
         "--endpoints", str(fleet.endpoints_path), "--json"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode in (0, 3), proc.stderr
    out: dict[str, Any] = json.loads(proc.stdout)
    return out


@pytest.mark.timeout(170)
def test_the_tools_agree_on_one_running_default_demo(tmp_path: Path) -> None:
    cfg = load_config(DEFAULT)
    seen: dict[str, dict[str, Any]] = {}

    def on_ready(fleet: LocalFleet) -> None:
        _wait_links_up(fleet)
        seen["ping"] = _tool(fleet, "ping", "--no-suggest")
        seen["monitor"] = _tool(fleet, "monitor", "--once")

    summary = run_demo(cfg, run_dir=tmp_path / "run", duration_s=15.0,
                       console=Console(file=StringIO(), width=120), on_ready=on_ready)
    configured = analyze(cfg)
    ping, monitor = seen["ping"], seen["monitor"]["verdict"]
    demo = summary["measured_delays_verdict"]
    assert configured["delay_input"] == "configured"
    assert (ping["delay_estimate"], ping["delay_input"]) == ("half_rtt", "one_way")
    assert ping["plant"]["model"] == "as_built"
    assert (monitor["delay_input"], monitor["plant"]) == ("age_at_use", "as_built")
    assert (demo["delay_input"], demo["plant"]) == ("age_at_use", "as_built")
    margins = {
        "configured": configured["delays"]["delay_scale_margin"],
        "ping": ping["delay_scale_margin"],
        "monitor": monitor["delay_scale_margin"],
        "demo": demo["delay_scale_margin"],
    }
    assert configured["delays"]["stable"] and ping["stable"]
    assert monitor["stable"] and demo["stable"], margins
    assert max(margins.values()) <= 1.15 * min(margins.values()), margins
    _assert_cleaned_up(tmp_path / "run")
