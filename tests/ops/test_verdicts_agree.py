"""One fleet, one verdict: `fleet analyze`, `fleet ping`, `fleet monitor` and the demo's
summary judge the running default demo on the same model, each on its own input.

`fleet analyze` takes the configured delays, `fleet ping` its default one-way estimate
(half the mean round trip), the monitor and the demo the agents' mean ages at use; each
turns its measurement into transport delays (fleet.analysis.margin) and the as-built
verdict adds the rest.

The model is one: each tool's margin is the as-built verdict on the delays it reports
having judged. The inputs differ by what this computer adds: on an idle machine the
margins were configured x1.147, ping x1.061, monitor x1.102, demo x1.118 (k3 = 0); on
the CI machine with the other test worker busy, configured x1.309, ping x1.030 (one
round trip stalled by the scheduler was the worst sample, which ping then took; beside
a package build, x0.934, unsafe: ping takes the mean now), monitor x1.181, demo x1.178
(k3 = 1). So the test holds the model to the digit and each input to a band around the
configured delay, not the margins to one another.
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
from fleet.analysis.margin import with_delays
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
    print("margins:", {k: round(v, 4) for k, v in margins.items()})
    assert configured["delays"]["stable"] and ping["stable"]
    assert monitor["stable"] and demo["stable"], margins
    configured_s = {(d.source, d.target): d.delay for d in cfg.directed_links()}
    half_period = 0.5 / cfg.fleet.rate_hz
    judged = {
        "ping": {(r["from"], r["to"]): r["delay_s"] for r in ping["link_delays"]},
        # the mean ages at use, less the mean wait for the tick (fleet.analysis.margin)
        **{tool: {(r["from"], r["to"]): max(0.0, r["age_ms"] / 1e3 - half_period)
                  for r in rows}
           for tool, rows in (("demo", summary["links"]),
                              ("monitor", seen["monitor"]["verdict"]["judged"]))},
    }
    extra_ms: dict[str, dict[tuple[str, str], float]] = {}
    for tool, delays in judged.items():
        assert set(delays) == set(configured_s), tool
        # one model: the margin is the as-built verdict on the delays the tool judged
        again = analyze(with_delays(cfg, delays))["delays"]["delay_scale_margin"]
        # (the monitor's: the ages its verdict judged; its links' ages are newer, which
        # put x1.180 beside its x1.2345 once)
        assert again == pytest.approx(margins[tool], rel=2e-3), (tool, margins)
        extra_ms[tool] = {k: round((d - configured_s[k]) * 1e3, 1) for k, d in delays.items()}
    # Each input is the configured delay plus what the machine adds. A mean age less the
    # mean wait for the tick is off by up to half a period on a link whose two robots
    # tick in a fixed phase. Ping's mean half round trip is never below the mean of the
    # pair's two delays (r2 -> r1 82 ms, r1 -> r2 77 ms: 79.5 ms either way). A wrong
    # conversion (the whole round trip: 63-82 ms more) falls outside.
    tick_ms = half_period * 1e3
    for tool, extra in extra_ms.items():
        for (src, dst), e in extra.items():
            if tool == "ping":
                d = configured_s[(src, dst)]
                pair_ms = (configured_s.get((dst, src), d) - d) / 2 * 1e3
                low, high = min(0.0, pair_ms) - 1.0, max(0.0, pair_ms) + 25.0
            else:
                low, high = -tick_ms - 1.0, tick_ms + 12.0
            assert low <= e <= high, (tool, src, dst, extra_ms)
    # more delay, less margin: no tool judges the fleet much safer than configured (a
    # little is the luck of the ticks' phases on the link that limits the margin)
    assert max(margins.values()) <= 1.05 * margins["configured"], margins
    _assert_cleaned_up(tmp_path / "run")
