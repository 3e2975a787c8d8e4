"""Zenoh's user/password authentication (security = "usrpwd"): intruders cannot
connect, the ACL lives in the router, and the password files.

A negative ("the stranger receives nothing") is only believed next to a positive on
the same sessions in the same window: the legitimate peer's traffic that did arrive,
or a message sent *after* the forged ones on the same link (Zenoh keeps one link's
order), whose arrival proves the forged ones would have arrived before it.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
import zenoh
from security_fleet import (
    FLEET,
    FORGED,
    IDS,
    PREFIX,
    Inbox,
    _close,
    _endpoint,
    _peers,
    _raw,
    _state,
    _wait,
    _zc,
)

from fleet.config import FleetConfig, parse_config
from fleet.errors import ConfigError
from fleet.net.bus import Bus
from fleet.net.messages import encode_state, state_key
from fleet.security.certs import make_passwords


def _usrpwd_fleet(d: Path, *, acl: bool = False, extra: str = "") -> FleetConfig:
    return parse_config(
        FLEET
        + f"""
[zenoh]
security = "usrpwd"
password_file = "{d}/{{id}}.pw"
dictionary = "{d}/users.txt"
acl = {"true" if acl else "false"}
operators = ["ops"]
routers = ["hub"]
{extra}
"""
    )


@pytest.fixture
def passwords(tmp_path: Path) -> Path:
    make_passwords(tmp_path, ["r1", "r2", "r3", "ops", "hub"])
    return tmp_path


@pytest.mark.timeout(60)
def test_usrpwd_wrong_password_cannot_connect(passwords: Path) -> None:
    cfg = _usrpwd_fleet(passwords)
    ep = _endpoint("tcp")
    r2_pw = (passwords / "r2.pw").read_text().strip()
    intruders = {
        "wrong password": {"transport/auth/usrpwd/user": "r2",
                           "transport/auth/usrpwd/password": r2_pw + "x"},
        "unknown user": {"transport/auth/usrpwd/user": "zz",
                         "transport/auth/usrpwd/password": r2_pw},
        "no credentials": {},
    }
    r1 = r2 = None
    sessions: dict[str, zenoh.Session] = {}
    heard = {label: Inbox() for label in intruders}
    got = Inbox()
    try:
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", listen=(ep,))).open()
        r1.subscribe_states(got.state, IDS, senders=["r2"])
        for label, entries in intruders.items():
            s = zenoh.open(_raw({**entries, "connect/endpoints": [ep]}))
            sessions[label] = s
            s.declare_subscriber(f"{PREFIX}/**", heard[label].sample,
                                 allowed_origin=zenoh.Locality.REMOTE)  # not its own puts
        r2 = Bus(PREFIX, "r2", _zc(cfg, "r2", connect=(ep,))).open()
        seq = iter(range(1, 1_000_000))

        def tick() -> None:
            r1.publish_state(_state("r1", next(seq)))
            r2.publish_state(_state("r2", next(seq)))
            for s in sessions.values():
                s.put(state_key(PREFIX, "r2"), encode_state(_state("r2", FORGED + next(seq))))

        assert _wait(lambda: len(got.seqs("r2")) >= 20, tick=tick)
        more = len(got.seqs("r2")) + 40
        assert _wait(lambda: len(got.seqs("r2")) >= more, tick=tick)
        for label, s in sessions.items():
            assert _peers(s) == 0, f"{label}: connected"
            assert heard[label].key_count() == 0, f"{label}: received the fleet's States"
        assert max(got.seqs("r2")) < FORGED
    finally:
        _close(*sessions.values(), r2, r1)


@pytest.mark.timeout(60)
def test_usrpwd_router_acl_stops_a_robot_publishing_as_another(passwords: Path) -> None:
    """Under usrpwd only the accepting side learns a user name, so the ACL lives in the
    router: r3 (a client) puts r2's State, and r1 (a client) never sees it."""
    cfg = _usrpwd_fleet(passwords, acl=True)
    ep = _endpoint("tcp")
    hub = r1 = None
    r3: zenoh.Session | None = None
    got = Inbox()
    try:
        hub = zenoh.open(_zc(cfg, None, listen=(ep,), mode="router"))  # identity: hub
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", connect=(ep,), mode="client")).open()
        r1.subscribe_states(got.state, IDS, senders=["r2", "r3"])
        r3 = zenoh.open(_zc(cfg, "r3", connect=(ep,), mode="client"))
        seq = iter(range(1, 1_000_000))
        own = state_key(PREFIX, "r3")
        assert _wait(lambda: bool(got.seqs("r3")),
                     tick=lambda: r3.put(own, encode_state(_state("r3", next(seq)))))
        for i in range(50):
            r3.put(state_key(PREFIX, "r2"), encode_state(_state("r2", FORGED + i)))
        last = FORGED * 3
        r3.put(own, encode_state(_state("r3", last)))
        assert _wait(lambda: last in got.seqs("r3"))
        assert got.seqs("r2") == []
    finally:
        _close(r3, r1, hub)


def test_usrpwd_acl_is_refused_where_zenoh_cannot_apply_it(passwords: Path) -> None:
    cfg = _usrpwd_fleet(passwords, acl=True)
    with pytest.raises(ConfigError, match=r"zenoh\.acl: .*only a router"):
        _zc(cfg, "r1", listen=(_endpoint("tcp"),))  # a peer
    with pytest.raises(ConfigError, match=r"zenoh\.acl: .*only a router"):
        _zc(cfg, None, connect=(_endpoint("tcp"),), mode="router")  # a router that connects


def test_usrpwd_config_reads_the_identitys_password(passwords: Path) -> None:
    cfg = _usrpwd_fleet(passwords)
    conf = _zc(cfg, "r2")
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "r2"
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == (
        (passwords / "r2.pw").read_text().strip()
    )
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(
        passwords / "users.txt"
    )
    lines = (passwords / "users.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in lines] == ["r1", "r2", "r3", "ops", "hub"]
    assert len({line.split(":", 1)[1] for line in lines}) == 5
    for path in passwords.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    (passwords / "r3.pw").write_text("")
    with pytest.raises(ConfigError, match=r"zenoh\.password_file: .*r3.pw.*one line"):
        _zc(cfg, "r3")
    os.chmod(passwords / "r1.pw", 0o644)
    with pytest.raises(ConfigError, match=r"zenoh\.password_file: .*other users.*chmod 600"):
        _zc(cfg, "r1")
    with pytest.raises(ConfigError, match=r"already exists; pass --force"):
        make_passwords(passwords, ["r1"])
