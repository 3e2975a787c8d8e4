"""Physical JSON keys also under a name with their unit; the old name kept beside it
(docs/reference.md, "Keys with units")."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path
from typing import Any

from fleet.cli.common import UNIT_KEYS, with_unit_keys
from fleet.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"


def _json(*argv: str) -> dict[str, Any]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main(list(argv))
    return json.loads(out.getvalue())  # type: ignore[no-any-return]


def _pairs(obj: Any) -> list[tuple[str, Any, Any]]:
    """(old name, its value, the new name's value) in every map of ``obj``."""
    found = []
    if isinstance(obj, dict):
        for old, new in UNIT_KEYS.items():
            if old in obj:
                found.append((old, obj[old], obj.get(new, "missing")))
        for v in obj.values():
            found += _pairs(v)
    elif isinstance(obj, list):
        for v in obj:
            found += _pairs(v)
    return found


def test_analyze_and_sim_carry_both_names_with_the_same_value() -> None:
    seen: set[str] = set()
    for out in (_json("analyze", "-C", str(PHYSICAL), "--json"),
                _json("sim", "-C", str(PHYSICAL), "--json", "--duration", "1")):
        pairs = _pairs(out)
        assert pairs
        for old, value, new_value in pairs:
            assert new_value == value, old
            seen.add(old)
    # every analyze/sim key of the table was seen at least once
    assert {"exact_tau_max", "rightmost_real", "margin_frequency", "max_delay",
            "position_spread", "t_end", "dt", "duration"} <= seen


def test_the_copy_leaves_the_callers_map_alone_and_keeps_the_order() -> None:
    src = {"a": 1, "exact_tau_max": 0.2, "nested": [{"dt": 0.001}], "z": None}
    out = with_unit_keys(src)
    assert list(out) == ["a", "exact_tau_max", "exact_tau_max_s", "nested", "z"]
    assert out["nested"] == [{"dt": 0.001, "dt_s": 0.001}]
    assert "exact_tau_max_s" not in src and src["nested"] == [{"dt": 0.001}]


def test_the_reference_lists_every_alias() -> None:
    text = (ROOT / "docs" / "reference.md").read_text()
    section = text.split("### Keys with units", 1)[1].split("\n### ", 1)[0]
    listed = dict(re.findall(r"^\| `([a-z0-9_]+)` \| `([a-z0-9_]+)` \|$", section, re.M))
    assert listed == UNIT_KEYS
