"""The margin walk's cap may fall exactly on a breakpoint (16 x 0.005 s = 4 ticks at
50 Hz, the walk's cap of 16 on a fast link): the verdict is given, not a ValueError."""

from __future__ import annotations

from fleet.analysis.analyze import analyze
from fleet.config import parse_config

CONFIG = """[fleet]
name = "cap"
[[robots]]
id = "r1"
start = [1.0, 1.0]
[[robots]]
id = "r2"
start = [2.0, 1.0]
offset = [0.5, 0.0]
[[robots]]
id = "r3"
start = [1.5, 2.0]
offset = [0.2, 0.5]
[[links]]
from = "r1"
to = "r2"
both_ways = true
delay = 0.005
[[links]]
from = "r3"
to = "r1"
both_ways = true
delay = 0.03
"""


def test_a_breakpoint_on_the_cap_does_not_stop_the_verdict() -> None:
    report = analyze(parse_config(CONFIG, "cap.toml"))
    delays = report["delays"]
    assert delays["stable"] is True
    assert delays["delay_scale_margin"] is not None and delays["delay_scale_margin"] > 1.0
