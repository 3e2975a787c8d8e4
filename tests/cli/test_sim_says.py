"""`fleet sim` says which zeta it simulated and why a fleet without a spanning tree
cannot converge (a user comparing it with `fleet analyze` must see why they differ)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
EXP1 = ROOT / "examples" / "paper_exp1.toml"

NO_TREE = """
[fleet]
name = "two-leaders"
[[robots]]
id = "r1"
start = [1.0, 1.0]
[[robots]]
id = "r2"
start = [2.0, 1.0]
[[robots]]
id = "r3"
start = [2.0, 2.0]
[[links]]
from = "r1"
to = "r2"
[[links]]
from = "r3"
to = "r2"
"""


def _sim(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fleet.cli", "sim", *args],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "200"})


def test_sim_states_zeta_and_the_range_analyze_judges() -> None:
    out = _sim("-C", str(EXP1), "--duration", "5")
    text = " ".join(out.stdout.split())
    assert "zeta = 1 (--noise none)" in text, out.stdout
    assert "fleet analyze judges every zeta in [1, 2] ([fleet] noise_floor, noise_bound)" in text
    constant = _sim("-C", str(EXP1), "--duration", "5", "--noise", "constant", "--json")
    zeta = json.loads(constant.stdout)["zeta"]
    assert zeta == {"noise": "constant", "min": 2.0, "max": 2.0, "analyzed": [1.0, 2.0]}


def test_sim_names_a_missing_spanning_tree(tmp_path: Path) -> None:
    cfg = tmp_path / "split.toml"
    cfg.write_text(NO_TREE)
    out = _sim("-C", str(cfg), "--duration", "5")
    assert out.returncode == 3, out.stderr
    text = " ".join(out.stdout.split())
    assert "the links have no spanning tree" in text, out.stdout
    assert "add [[links]] until one robot reaches all the others" in text
    js = json.loads(_sim("-C", str(cfg), "--duration", "5", "--json").stdout)
    assert js["spanning_tree"] is False and js["converged"] is False
