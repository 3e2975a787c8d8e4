"""The [zenoh] security settings of fleet.toml and the session config
:func:`fleet.net.bus.zenoh_config` builds from them: errors that name the key and
the fix, the round trip through to_toml, and TLS applied for an identity.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from security_fleet import FLEET, Pki, _endpoint, _zc, tls_fleet

from fleet.config import ZenohSection, parse_config, to_toml
from fleet.errors import ConfigError
from fleet.net.bus import zenoh_config
from fleet.security.certs import issue
from fleet.security.zenoh_auth import session_identity


@pytest.mark.parametrize(("extra", "key", "words"), [
    ('security = "tls"\nca = "c"\ncert = "c"\n', "zenoh.key",
     ["needs key", 'key = "certs/{id}.key"']),
    ('security = "usrpwd"\n', "zenoh.password_file", ["needs password_file", "{id}.pw"]),
    ('ca = "certs/ca.pem"\n', "zenoh.ca", ["for security = 'tls'", "security is 'none'"]),
    ('security = "tls"\nca = "c"\ncert = "c"\nkey = "k"\npassword_file = "p"\n',
     "zenoh.password_file", ["for security = 'usrpwd'"]),
    ('security = "tls"\nca = "c"\ncert = "c"\nkey = "k"\nconnect = ["tcp/10.0.0.1:7447"]\n',
     "zenoh.connect[0]", ["not encrypted", "'tls/10.0.0.1:7447'"]),
    ('acl = true\n', "zenoh.acl", ["security = 'tls'"]),
    ('security = "tls"\nca = "c"\ncert = "certs/{robot}.pem"\nkey = "k"\n', "zenoh.cert",
     ["placeholder other than {id}"]),
    ('security = "tls"\nca = ""\ncert = "c"\nkey = "k"\n', "zenoh.ca", ["must not be empty"]),
    ('security = "tls"\nca = "c"\ncert = "c"\nkey = "k"\noperators = ["ops", "ops"]\n',
     "zenoh.operators[1]", ["listed twice"]),
    ('security = "kerberos"\n', "zenoh.security", ["'none', 'tls' or 'usrpwd'"]),
    ('acl = "yes"\n', "zenoh.acl", ["true or false"]),
])
def test_zenoh_section_errors_name_the_key_and_the_fix(extra: str, key: str,
                                                        words: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(FLEET + "\n[zenoh]\n" + extra, "f.toml")
    assert info.value.key == key, str(info.value)
    for w in words:
        assert w in info.value.reason, str(info.value)
    assert "\n" not in str(info.value)


def test_security_settings_round_trip_through_to_toml(pki: Pki) -> None:
    cfg = tls_fleet(pki.ca, extra='routers = ["hub"]')
    assert parse_config(to_toml(cfg)) == cfg
    plain = parse_config(FLEET)
    assert parse_config(to_toml(plain)) == plain
    assert "security = \"none\"" in to_toml(plain)


def test_zenoh_config_applies_tls_for_the_identity(pki: Pki) -> None:
    cfg = tls_fleet(pki.ca)
    conf = _zc(cfg, "r2")

    def get(key: str) -> object:
        return json.loads(conf.get_json(key))

    d = pki.ca
    assert get("transport/link/tls/root_ca_certificate") == str(d / "ca.pem")
    assert get("transport/link/tls/listen_certificate") == str(d / "r2.pem")
    assert get("transport/link/tls/connect_private_key") == str(d / "r2.key")
    assert get("transport/link/tls/enable_mtls") is True
    assert get("transport/link/protocols") == ["tls", "quic"]
    assert get("listen/endpoints") == {"router": ["tls/[::]:7447"], "peer": ["tls/[::]:0"]}
    assert get("access_control/enabled") is True
    # a tool is the first operator; a router session the first router
    assert session_identity(cfg.zenoh, None, "peer") == "ops"
    hub = tls_fleet(d, extra='routers = ["hub"]')
    assert session_identity(hub.zenoh, None, "router") == "hub"
    # the existing callers' call, without the new arguments, is unchanged
    plain = zenoh_config(ZenohSection(connect=("tcp/10.0.0.1:7447",)))
    assert json.loads(plain.get_json("transport/link/tls/root_ca_certificate")) is None
    assert json.loads(plain.get_json("access_control/enabled")) is False


def test_zenoh_config_errors_name_the_key_and_the_fix(pki: Pki, tmp_path: Path) -> None:
    cfg = tls_fleet(pki.ca)
    with pytest.raises(ConfigError, match=r"zenoh\.cert: .*nobody\.pem.*does not exist; run "
                       r"fleet certs issue"):
        zenoh_config(cfg.zenoh, identity="nobody")
    with pytest.raises(ConfigError, match=r"zenoh\.connect: 'tcp/127\.0\.0\.1:1' .*not "
                       r"encrypted.*'tls/127\.0\.0\.1:1'"):
        _zc(cfg, "r1", connect=("tcp/127.0.0.1:1",))
    with pytest.raises(ValueError, match="fleet="):
        zenoh_config(cfg.zenoh, identity="r1")  # acl = true, but no fleet to build it from
    no_ops = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"operators": ()})})
    with pytest.raises(ConfigError, match=r"zenoh\.operators: a tool's session .*needs an "
                       r"identity; add operators"):
        _zc(no_ops, None)
    with pytest.raises(ConfigError, match=r"zenoh\.routers: a client"):
        _zc(cfg, "r1", mode="client", connect=(_endpoint(),))
    # a key others can read, and a certificate that is not the identity's
    leaky = tmp_path / "pki"
    leaky.mkdir()
    for name in ("ca.pem", "r1.pem", "r1.key", "r2.pem", "r2.key"):
        (leaky / name).write_bytes((pki.ca / name).read_bytes())
        os.chmod(leaky / name, 0o600 if name.endswith(".key") else 0o644)
    moved = tls_fleet(leaky)
    os.chmod(leaky / "r1.key", 0o640)
    with pytest.raises(ConfigError, match=r"zenoh\.key: .*r1\.key.*other users \(mode "
                       r"0640\); run chmod 600"):
        _zc(moved, "r1")
    os.chmod(leaky / "r1.key", 0o600)
    (leaky / "r1.pem").write_bytes((pki.ca / "r2.pem").read_bytes())
    with pytest.raises(ConfigError, match=r"zenoh\.cert: .*certificate of 'r2', not of 'r1'"):
        _zc(moved, "r1")
    (leaky / "ca.key").write_bytes((pki.ca / "ca.key").read_bytes())
    os.chmod(leaky / "ca.key", 0o600)
    issue(leaky, "zz")  # a valid certificate of the fleet CA, for no member of the fleet
    with pytest.raises(ConfigError, match=r"zenoh\.acl: 'zz' is not a robot, operator"):
        _zc(moved, "zz")
