"""Starting ``fleet``: building its parser imports no library module and nothing heavy,
so that ``fleet --help`` and the light commands start quickly; each command imports what
it uses when it runs (tools/bench/bench_startup.py times the processes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fleet.cli import security as cli_security
from fleet.security import certs

ROOT = Path(__file__).resolve().parents[2]

# Each costs tens of milliseconds to import, or pulls in what does.
HEAVY = (
    "pydantic", "rich", "numpy", "zenoh", "matplotlib", "scipy", "cryptography", "sim_hw",
    "firmware_iface",
)
# The fleet modules building the parser may load: the package (__version__), the
# exception tree and the command's own modules.
ALLOWED_FLEET = ("fleet", "fleet.errors", "fleet.cli")

LIST_MODULES = """
import json, sys
from fleet.cli.main import build_parser
build_parser()
print(json.dumps(sorted(sys.modules)))
"""


def test_building_the_parser_imports_nothing_heavy() -> None:
    # A fresh interpreter: this one has imported half the package already.
    r = subprocess.run(
        [sys.executable, "-c", LIST_MODULES], capture_output=True, text=True, timeout=60,
        cwd=ROOT, check=False,
    )
    assert r.returncode == 0, r.stderr
    loaded: list[str] = json.loads(r.stdout)
    heavy = [m for m in loaded if m.split(".")[0] in HEAVY]
    assert not heavy, f"building the parser imported {heavy}"
    library = [
        m for m in loaded
        if m.split(".")[0] == "fleet"
        and m not in ALLOWED_FLEET and not m.startswith("fleet.cli.")
    ]
    assert not library, f"building the parser imported fleet's {library}"


def test_certs_days_defaults_are_the_librarys() -> None:
    # fleet.cli.security repeats them so as not to import cryptography for the parser.
    assert cli_security.CA_DAYS == certs.CA_DAYS
    assert cli_security.IDENTITY_DAYS == certs.IDENTITY_DAYS
