"""`fleet analyze --suggest --write F`: the suggested gains written into a new fleet
file that loads and judges as the suggestion said; refusals in one line."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from fleet.cli.main import main
from fleet.config import load_config

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"


def test_the_suggested_gains_are_written_to_a_new_file(tmp_path: Path) -> None:
    out_file = tmp_path / "tuned.toml"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        # the continuous model's search: the same writing, seconds instead of a minute
        main(["analyze", "-C", str(PHYSICAL), "--json", "--plant", "ideal", "--suggest",
              "--write", str(out_file)])
    report = json.loads(out.getvalue())
    best = report["suggested_gains"]["best"]
    assert best is not None and report["suggested_gains"]["written"] == str(out_file)
    tuned = load_config(out_file)
    original = load_config(PHYSICAL)
    assert (tuned.gains.k1, tuned.gains.k2) == (best["k1"], best["k2"])
    assert tuned.gains.k3 == original.gains.k3  # kept as configured
    assert tuned.robots == original.robots and tuned.links == original.links
    assert tuned.safety == original.safety


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--write", "{tmp}/x.toml"], "goes with --suggest"),
        (["--suggest", "--write", str(PHYSICAL)], "is the --config file itself"),
        (["--suggest", "--write", "{tmp}/missing/x.toml"], "does not exist"),
    ],
)
def test_write_refusals_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    argv = ["analyze", "-C", str(PHYSICAL), *[a.format(tmp=tmp_path) for a in args]]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err, err
