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


def _ring(n: int, delay: float) -> str:
    robots = "".join(f'[[robots]]\nid = "r{i}"\nstart = [{1.0 + 0.4 * i}, 1.0]\n'
                     f"offset = [{0.4 * i}, 0.0]\n" for i in range(n))
    links = "".join(f'[[links]]\nfrom = "r{i}"\nto = "r{(i + 1) % n}"\nboth_ways = true\n'
                    f"delay = {delay}\n" for i in range(n))
    return f'[fleet]\nname = "ring{n}"\n{robots}{links}'


def test_a_margin_cap_below_the_margin_reports_the_cap_and_above_it_changes_nothing() -> None:
    """``margin_cap`` (the agents' arming searches no further than x2): below the margin
    the verdict at the delays is the same and the margin reads the cap, ``capped``; above
    it the report is the uncapped one, on the dense walk (3 robots) and the tick-domain
    one (a ring of 5)."""
    for text, name in ((CONFIG, "cap.toml"), (_ring(5, 0.03), "ring5.toml")):
        cfg = parse_config(text, name)
        full = analyze(cfg)["delays"]
        margin = full["delay_scale_margin"]
        assert full["stable"] is True and 1.5 < margin < 19.0, (name, margin)
        low = analyze(cfg, margin_cap=0.5 * (1.0 + margin))["delays"]
        assert low["delay_scale_margin"] == 0.5 * (1.0 + margin) and low["capped"] is True
        for key in ("stable", "spectral_radius", "rightmost_real", "worst_zeta", "worst_timing"):
            assert low[key] == full[key], (name, key)
        high = analyze(cfg, margin_cap=margin + 0.5)["delays"]
        assert high == full, name
