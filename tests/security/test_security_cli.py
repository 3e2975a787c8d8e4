"""The `fleet certs` and `fleet acl` commands, through fleet.cli.main."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from security_fleet import FLEET

from fleet.cli.main import main
from fleet.config import parse_config
from fleet.security.acl import fleet_acl


@pytest.fixture
def run_cli() -> Callable[..., int]:
    """``fleet ...`` through fleet.cli.main.main, in this process."""
    return lambda *argv: main([str(a) for a in argv])


def test_cli_certs_and_acl(run_cli: Callable[..., int], tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "certs"
    assert run_cli("certs", "init", "--dir", d) == 0
    assert run_cli("certs", "init", "--dir", d) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists; pass --force" in err
    assert run_cli("certs", "issue", "--dir", d, "--robot", "r1", "--host", "10.0.0.7") == 0
    assert "10.0.0.7" in capsys.readouterr().out
    assert run_cli("certs", "issue", "--dir", d, "--operator", "ops") == 0
    assert run_cli("certs", "issue", "--dir", d, "--robot", "R1") == 2
    with pytest.raises(SystemExit) as usage:  # who? argparse's own usage error
        run_cli("certs", "issue", "--dir", d)
    assert usage.value.code == 2
    capsys.readouterr()
    for help_argv in (["certs"], ["certs", "init"], ["certs", "issue"], ["certs", "passwords"],
                      ["acl"]):
        with pytest.raises(SystemExit) as done:
            run_cli(*help_argv, "--help")
        assert done.value.code == 0
        assert len(capsys.readouterr().out) > 200
    fleet_toml = tmp_path / "fleet.toml"
    fleet_toml.write_text(FLEET + f'\n[zenoh]\nsecurity = "tls"\nca = "{d}/ca.pem"\n'
                          f'cert = "{d}/{{id}}.pem"\nkey = "{d}/{{id}}.key"\n'
                          'operators = ["ops"]\n')
    assert run_cli("acl", "--config", fleet_toml) == 0
    text = capsys.readouterr().out
    assert text.startswith("// Zenoh access control")
    loaded = zenoh.Config.from_json5(text)  # Zenoh reads it as a config file
    assert json.loads(loaded.get_json("access_control/default_permission")) == "deny"
    assert run_cli("acl", "--config", fleet_toml, "--json") == 0
    assert json.loads(capsys.readouterr().out)["access_control"] == fleet_acl(
        parse_config(fleet_toml.read_text()))
    plain = tmp_path / "plain.toml"
    plain.write_text(FLEET)
    assert run_cli("acl", "--config", plain) == 2
    assert "set security = 'tls'" in capsys.readouterr().err
    assert run_cli("acl", "--config", plain, "--security", "usrpwd") == 0
    assert '"usernames"' in capsys.readouterr().out
    assert run_cli("certs", "passwords", "--config", plain, "--dir", tmp_path / "pw") == 0
    assert sorted(p.name for p in (tmp_path / "pw").iterdir()) == [
        "r1.pw", "r2.pw", "r3.pw", "users.txt"]
    assert run_cli("certs", "passwords", "--config", plain, "--dir", tmp_path / "pw") == 2
