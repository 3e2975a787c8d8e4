"""Security of the fleet's Zenoh bus: TLS with mutual authentication, usrpwd, the
generated access control, the checks an open fleet relies on, and hostile names.

Sessions are real (eclipse-zenoh on loopback, free ports, multicast and gossip scouting
off, as :func:`fleet.net.bus.isolated_config` does) and every one is closed in ``finally``.
The fleet of these tests: r1 uses the States of r2 and r3, r3 uses r1's; so r3 may
ping r1 and r1 may ping r2 and r3, while r2 may ping nobody. "ops" is an operator.

A negative ("the stranger receives nothing") is only believed next to a positive on
the same sessions in the same window: the legitimate peer's traffic that did arrive,
or a message sent *after* the forged ones on the same link (Zenoh keeps one link's
order), whose arrival proves the forged ones would have arrived before it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import stat
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fleet import cli
from fleet.cli import security as cli_security
from fleet.config import FleetConfig, Robot, ZenohSection, parse_config, to_toml
from fleet.errors import ConfigError
from fleet.net.bus import KEY_MISMATCH, Bus, session_identity, zenoh_config
from fleet.net.messages import (
    Reason,
    SeqFilter,
    SeqVerdict,
    State,
    WireError,
    encode_state,
    ping_key,
    robot_of_key,
    state_key,
)
from fleet.ops.launch import free_port
from fleet.security.acl import MESSAGES, acl_document, check_acl_names, fleet_acl, in_neighbours
from fleet.security.certs import (
    CertError,
    check_identity,
    init_ca,
    issue,
    make_passwords,
)

LOCALHOST = "127.0.0.1"
NAME = "sectest"
PREFIX = f"fleet/{NAME}"
IDS = frozenset({"r1", "r2", "r3"})
FLEET = f"""
[fleet]
name = "{NAME}"

[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"

[[links]]
from = "r2"
to = "r1"
[[links]]
from = "r3"
to = "r1"
[[links]]
from = "r1"
to = "r3"
"""


# ------------------------------------------------------------------ helpers


@dataclass(frozen=True)
class Pki:
    ca: Path  # the fleet's CA directory: ca.pem, ca.key, r1..r3, ops, hub
    other: Path  # another CA that issued its own "r2"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    fleet_dir = tmp_path_factory.mktemp("pki")
    init_ca(fleet_dir)
    for rid in sorted(IDS):
        issue(fleet_dir, rid)
    issue(fleet_dir, "ops", kind="operator")
    issue(fleet_dir, "hub", kind="router")
    other = tmp_path_factory.mktemp("other-ca")
    init_ca(other)
    issue(other, "r2")
    return Pki(ca=fleet_dir, other=other)


def tls_fleet(d: Path, *, acl: bool = True, extra: str = "") -> FleetConfig:
    return parse_config(
        FLEET
        + f"""
[zenoh]
security = "tls"
ca = "{d}/ca.pem"
cert = "{d}/{{id}}.pem"
key = "{d}/{{id}}.key"
acl = {"true" if acl else "false"}
operators = ["ops"]
{extra}
"""
    )


def _endpoint(proto: str = "tls") -> str:
    return f"{proto}/{LOCALHOST}:{free_port()}"


def _zc(
    cfg: FleetConfig,
    identity: str | None,
    *,
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    mode: str | None = None,
) -> zenoh.Config:
    return zenoh_config(
        cfg.zenoh,
        identity=identity,
        fleet=cfg,
        listen=listen,
        connect=connect,
        mode=mode,
        multicast_scouting=False,
        gossip_scouting=False,
    )


def _raw(entries: dict[str, object]) -> zenoh.Config:
    """A session config from Zenoh keys alone: what a stranger writes for itself."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    for key, value in entries.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _wait(pred: Callable[[], bool], timeout_s: float = 8.0,
          tick: Callable[[], None] | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if tick is not None:
            tick()
        time.sleep(0.02)
    return pred()


def _state(rid: str, seq: int, t_ns: int | None = None, pos: float = 1.0) -> State:
    return State(id=rid, seq=seq, t_ns=time.time_ns() if t_ns is None else t_ns,
                 pos=(pos, 2.0), vel=(0.1, -0.2))


def _peers(session: zenoh.Session) -> int:
    return len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))


class Inbox:
    """States (or keys) collected from Zenoh threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[State] = []
        self.keys: list[str] = []

    def state(self, state: State) -> None:
        with self._lock:
            self.items.append(state)

    def sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def seqs(self, rid: str) -> list[int]:
        return [s.seq for s in self.of(rid)]

    def of(self, rid: str) -> list[State]:
        with self._lock:
            return [s for s in self.items if s.id == rid]

    def key_count(self) -> int:
        with self._lock:
            return len(self.keys)


def _close(*things: Bus | zenoh.Session | None) -> None:
    for thing in things:
        if thing is not None:
            thing.close()


FORGED = 10_000  # seqs of forged States start here, far above any real one


# ------------------------------------------- (1) TLS: strangers cannot connect


@pytest.mark.timeout(60)
def test_tls_mutual_auth_refuses_strangers_while_the_fleet_talks(pki: Pki) -> None:
    cfg = tls_fleet(pki.ca, acl=False)
    ep = _endpoint()
    d, o = pki.ca, pki.other
    strangers = {
        # a TLS client that trusts the fleet CA but shows no certificate
        "no certificate": {"transport/link/tls/root_ca_certificate": str(d / "ca.pem")},
        # a certificate named like a robot, from another CA
        "other CA": {
            "transport/link/tls/root_ca_certificate": str(d / "ca.pem"),
            "transport/link/tls/connect_certificate": str(o / "r2.pem"),
            "transport/link/tls/connect_private_key": str(o / "r2.key"),
            "transport/link/tls/enable_mtls": True,
        },
        # the same, trusting its own CA
        "other CA, own trust": {
            "transport/link/tls/root_ca_certificate": str(o / "ca.pem"),
            "transport/link/tls/connect_certificate": str(o / "r2.pem"),
            "transport/link/tls/connect_private_key": str(o / "r2.key"),
            "transport/link/tls/enable_mtls": True,
        },
    }
    r1 = r2 = None
    sessions: dict[str, zenoh.Session] = {}
    heard = {label: Inbox() for label in [*strangers, "tcp"]}
    got = Inbox()
    try:
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", listen=(ep,))).open()
        r1.subscribe_states(got.state, IDS, senders=["r2"])
        for label, entries in strangers.items():
            sessions[label] = zenoh.open(_raw({**entries, "connect/endpoints": [ep]}))
        # plain TCP to the TLS port
        sessions["tcp"] = zenoh.open(_raw({"connect/endpoints": ["tcp/" + ep.split("/")[1]]}))
        for label, s in sessions.items():
            s.declare_subscriber(f"{PREFIX}/**", heard[label].sample,
                                 allowed_origin=zenoh.Locality.REMOTE)  # not its own puts
        r2 = Bus(PREFIX, "r2", _zc(cfg, "r2", connect=(ep,))).open()
        seq = iter(range(1, 1_000_000))

        def tick() -> None:
            r1.publish_state(_state("r1", next(seq)))
            r2.publish_state(_state("r2", next(seq)))
            for s in sessions.values():
                s.put(state_key(PREFIX, "r2"), encode_state(_state("r2", FORGED + next(seq))))

        # the fleet's own link works: r1 hears r2...
        assert _wait(lambda: len(got.seqs("r2")) >= 20, tick=tick), got.seqs("r2")
        # ...and keeps hearing it for a further second, while the strangers retry
        more = len(got.seqs("r2")) + 40
        assert _wait(lambda: len(got.seqs("r2")) >= more, tick=tick)
        for label, s in sessions.items():
            assert _peers(s) == 0, f"{label}: connected"
            assert heard[label].key_count() == 0, f"{label}: received the fleet's States"
        assert max(got.seqs("r2")) < FORGED, "a stranger's State reached r1"
    finally:
        _close(*sessions.values(), r2, r1)


# ----------------------------- (2) ACL: r3's credentials cannot publish as r2


@pytest.mark.timeout(60)
@pytest.mark.parametrize("acl", [True, False], ids=["acl", "control-no-acl"])
def test_a_robot_cannot_publish_another_robots_state(pki: Pki, acl: bool) -> None:
    """r3 holds valid fleet credentials and puts r2's State: with the ACL in r1's session
    it never reaches r1's subscriber, while r3's own States do; without it (control) the
    forgery is accepted, since its id matches its key: only the ACL tells them apart."""
    cfg = tls_fleet(pki.ca, acl=acl)
    attacker_cfg = tls_fleet(pki.ca, acl=False)  # an attacker picks its own settings
    ep = _endpoint()
    got = Inbox()
    r1 = r2 = None
    r3: zenoh.Session | None = None
    try:
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", listen=(ep,))).open()
        r1.subscribe_states(got.state, IDS, senders=["r2", "r3"])
        r2 = Bus(PREFIX, "r2", _zc(cfg, "r2", connect=(ep,))).open()
        r3 = zenoh.open(_zc(attacker_cfg, "r3", connect=(ep,)))
        seq = iter(range(1, 1_000_000))
        r3_own = state_key(PREFIX, "r3")
        assert _wait(lambda: bool(got.seqs("r3")),
                     tick=lambda: r3.put(r3_own, encode_state(_state("r3", next(seq)))))
        assert _wait(lambda: bool(got.seqs("r2")),
                     tick=lambda: r2.publish_state(_state("r2", next(seq))))
        for i in range(50):
            r3.put(state_key(PREFIX, "r2"), encode_state(_state("r2", FORGED + i, pos=-9.0)))
        # a State sent after the forgeries on the same link: once it is in, they would be
        last = next(seq) + FORGED * 2
        r3.put(r3_own, encode_state(_state("r3", last)))
        assert _wait(lambda: last in got.seqs("r3"))
        forged = [s for s in got.seqs("r2") if s >= FORGED]
        if acl:
            assert forged == []
            assert r1.drops() == {}  # dropped by Zenoh before the bus saw anything
            # the real r2 still gets through after the attempt
            n = len(got.seqs("r2"))
            assert _wait(lambda: len(got.seqs("r2")) > n,
                         tick=lambda: r2.publish_state(_state("r2", next(seq))))
        else:
            assert len(forged) == 50
    finally:
        _close(r3, r2, r1)


@pytest.mark.timeout(60)
def test_acl_lets_each_identity_do_its_job_and_no_more(pki: Pki) -> None:
    """Pings only to in-neighbours, liveliness, an operator's recording and survey
    queries, and an operator's puts refused: each through r1's ACL."""
    cfg = tls_fleet(pki.ca)
    ep = _endpoint()
    r1 = r2 = r3 = None
    ops: zenoh.Session | None = None
    recorded = Inbox()
    got = Inbox()
    try:
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", listen=(ep,))).open()
        r1.subscribe_states(got.state, IDS, senders=["r2", "r3"])
        r2 = Bus(PREFIX, "r2", _zc(cfg, "r2", connect=(ep,))).open()
        r3 = Bus(PREFIX, "r3", _zc(cfg, "r3", connect=(ep,))).open()
        ops = zenoh.open(_zc(cfg, None, connect=(ep,)))  # a tool: the first operator
        ops.declare_subscriber(f"{PREFIX}/**", recorded.sample)
        # r3 uses r1's States, so it may ping r1; r1 may ping its in-neighbours
        assert _wait(lambda: r3.ping("r1", 0.5) is not None)
        assert _wait(lambda: r1.ping("r2", 0.5) is not None)
        assert _wait(lambda: r1.ping("r3", 0.5) is not None)
        # r2 uses nobody's States: its query never reaches r1's queryable
        assert r2.ping("r1", 0.5) is None
        assert r1.ping_drops() == {}
        assert _wait(lambda: r1.alive_peers(0.5) == {"r2", "r3"})
        alive: list[tuple[str, bool]] = []
        r2.subscribe_alive(lambda rid, up: alive.append((rid, up)))  # history: r1 at once
        assert _wait(lambda: ("r1", True) in alive)
        r3.close()  # its token goes, and r1's subscribers hear of it
        assert _wait(lambda: r1.alive_peers(0.5) == {"r2"})
        # the operator records what r1 publishes and surveys (queries) r1
        seq = iter(range(1, 1_000_000))
        assert _wait(lambda: recorded.key_count() > 0,
                     tick=lambda: r1.publish_state(_state("r1", next(seq))))
        replies = list(ops.get(ping_key(PREFIX, "r1"), payload=msgpack.packb({"t1_ns": 1}),
                               timeout=2.0))
        assert any(r.ok is not None for r in replies)
        # ...but publishes nothing: its puts of r2's State are dropped. A query sent
        # after them on the same link is answered only once r1 has taken them in.
        for i in range(20):
            ops.put(state_key(PREFIX, "r2"), encode_state(_state("r2", FORGED + i)))
        replies = list(ops.get(ping_key(PREFIX, "r1"), payload=msgpack.packb({"t1_ns": 2}),
                               timeout=2.0))
        assert any(r.ok is not None for r in replies)
        assert all(s < FORGED for s in got.seqs("r2"))
        assert _wait(lambda: bool(got.seqs("r2")),
                     tick=lambda: r2.publish_state(_state("r2", next(seq))))
    finally:
        _close(ops, r3, r2, r1)


@pytest.mark.timeout(60)
def test_tls_router_topology_under_the_acl(pki: Pki) -> None:
    """Robots as clients of a router "hub", every session holding the ACL: the router
    relays States and pings as the rules allow and drops r3's forgery of r2's State."""
    cfg = tls_fleet(pki.ca, extra='routers = ["hub"]')
    ep = _endpoint()
    hub = r1 = None
    r3: zenoh.Session | None = None
    got = Inbox()
    try:
        hub = zenoh.open(_zc(cfg, None, listen=(ep,), mode="router"))  # identity: hub
        r1 = Bus(PREFIX, "r1", _zc(cfg, "r1", connect=(ep,), mode="client")).open()
        r1.subscribe_states(got.state, IDS, senders=["r2", "r3"])
        r3_bus = Bus(PREFIX, "r3", _zc(cfg, "r3", connect=(ep,), mode="client")).open()
        try:
            assert _wait(lambda: r3_bus.ping("r1", 0.5) is not None)  # r3 uses r1's States
            assert _wait(lambda: r1.ping("r3", 0.5) is not None)
        finally:
            r3_bus.close()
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


# ------------------------------------------------------------ (3) usrpwd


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


# --------------------------- (4) an open fleet: the id/key and seq checks


@pytest.mark.timeout(30)
def test_open_fleet_strangers_states_are_dropped_and_counted() -> None:
    """Without authentication anyone reaching an endpoint may put on the fleet's keys.
    The bus drops States of unknown robots and States whose id is not their key's robot
    (tests/net/test_bus.py covers malformed payloads); the agent's SeqFilter drops replays
    and old States; all are counted. What is left: a forger who invents a newer seq for
    a fleet id on its own key gets through, which only authentication can stop (test 2)."""
    cfg = parse_config(FLEET)
    ep = _endpoint("tcp")
    seq_filter = SeqFilter()
    verdicts: dict[str, int] = {}
    accepted = Inbox()
    lock = threading.Lock()

    def on_state(state: State) -> None:  # what fleet.runtime.agent does with each State
        with lock:  # Zenoh threads; SeqFilter is not thread-safe (the agent locks too)
            verdict = seq_filter.check_state(state)
            verdicts[str(verdict)] = verdicts.get(str(verdict), 0) + 1
        if verdict.accepted:
            accepted.state(state)

    r1 = r2 = None
    stranger: zenoh.Session | None = None
    try:
        r1 = Bus(PREFIX, "r1", zenoh_config(cfg.zenoh, listen=(ep,), multicast_scouting=False,
                                           gossip_scouting=False)).open()
        r1.subscribe_states(on_state, IDS)
        r2 = Bus(PREFIX, "r2", zenoh_config(cfg.zenoh, connect=(ep,), multicast_scouting=False,
                                           gossip_scouting=False)).open()
        stranger = zenoh.open(_raw({"connect/endpoints": [ep]}))
        t0 = time.time_ns()
        seq = iter(range(1, 1_000_000))

        def publish() -> None:
            n = next(seq)
            r2.publish_state(_state("r2", n, t0 + 1000 * n))

        assert _wait(lambda: len(accepted.seqs("r2")) >= 3, tick=publish)
        real = accepted.of("r2")
        first, newest = real[0], real[-1]

        def put(key_id: str, state: State) -> None:
            stranger.put(state_key(PREFIX, key_id), encode_state(state))

        put("zz", _state("zz", 1))  # not a robot of the fleet: unknown_robot
        put("r3", _state("r2", newest.seq + 100))  # r2's State on r3's key: key_mismatch
        put("r2", newest)  # a replay of r2's last State: duplicate
        put("r2", first)  # a replay of an older one: old
        put("r2", _state("r2", newest.seq - 1, newest.t_ns - 1))  # an older seq: old
        put("r3", _state("r3", 1))  # sent last on the stranger's link
        assert _wait(lambda: 1 in accepted.seqs("r3"))
        assert r1.drops() == {str(Reason.UNKNOWN_ROBOT): 1, KEY_MISMATCH: 1}
        with lock:
            assert verdicts.get(str(SeqVerdict.DUPLICATE)) == 1, verdicts
            assert verdicts.get(str(SeqVerdict.OLD)) == 2, verdicts
        assert accepted.of("r2") == real
        # the limit of an open fleet: a fresh seq on r2's own key is believed
        put("r2", _state("r2", FORGED, newest.t_ns + 10**9, pos=-9.0))
        assert _wait(lambda: FORGED in accepted.seqs("r2"))
    finally:
        _close(stranger, r2, r1)


# ------------------------------------------- (5) hostile ids and key expressions

HOSTILE_IDS = ["*", "**", "$*", "r$*", "r*", "..", "r1/..", "../r1", "/r1", "r1/", "r1/r2",
               "", "R1", "r 1", "r1\n", "a" * 33, "r1#", "r1?"]
HOSTILE_PREFIXES = ["fleet/*", "fleet/**", "$*", "fleet/$*x", "fleet/../x", "/fleet",
                    "fleet/", "fleet//x", "fleet/.", "fleet/a b", "fleet/x?", "fleet/#"]


@pytest.mark.parametrize("bad", HOSTILE_IDS)
def test_hostile_robot_ids_are_refused_everywhere(bad: str) -> None:
    text = f'[[robots]]\nid = {json.dumps(bad)}\n'
    with pytest.raises(ConfigError) as info:
        parse_config(text)
    assert info.value.key == "robots[0].id"
    with pytest.raises(WireError) as wire:
        state_key(PREFIX, bad)
    assert wire.value.reason is Reason.BAD_ID
    assert robot_of_key(PREFIX, f"{PREFIX}/{bad}/state") is None
    zenoh_text = f"{FLEET}\n[zenoh]\noperators = [{json.dumps(bad)}]\n"
    with pytest.raises(ConfigError) as op:
        parse_config(zenoh_text)
    assert op.value.key == "zenoh.operators[0]"
    # a config that skipped validation still yields no rule for it
    cfg = parse_config(FLEET + '\n[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n')
    forged = cfg.model_copy(update={"robots": (*cfg.robots, Robot.model_construct(id=bad))})
    with pytest.raises(ConfigError, match=r"robots\[3\]\.id"):
        fleet_acl(forged)


@pytest.mark.parametrize("bad", HOSTILE_PREFIXES)
def test_hostile_prefixes_are_refused(bad: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(f'[fleet]\nprefix = {json.dumps(bad)}\n[[robots]]\nid = "r1"\n')
    assert info.value.key == "fleet.prefix"
    cfg = tls_fleet(Path("/nonexistent"))
    forged = cfg.model_copy(
        update={"fleet": cfg.fleet.model_copy(update={"prefix": bad})}
    )
    with pytest.raises(ConfigError, match=r"fleet\.prefix"):
        check_acl_names(forged)


@pytest.mark.parametrize("key", [
    f"{PREFIX}/*/state", f"{PREFIX}/**/state", f"{PREFIX}/**", f"{PREFIX}/$*/state",
    f"{PREFIX}/r$*/state", f"{PREFIX}/../state", f"{PREFIX}/r1/../state",
    f"{PREFIX}//r1/state", f"{PREFIX}/r1/state/", f"{PREFIX}/r1//state", f"/{PREFIX}/r1/state",
    f"{PREFIX}x/r1/state", f"{PREFIX}/r1/state/x", f"{PREFIX}/R1/state", f"{PREFIX}/r1/cmd",
    "fleet/*/r1/state", f"{PREFIX}/r1",
])
def test_robot_of_key_refuses_wildcards_and_escapes(key: str) -> None:
    assert robot_of_key(PREFIX, key) is None


def test_generated_key_expressions_stay_in_the_prefix_with_only_the_planned_wildcards(
    pki: Pki,
) -> None:
    # ids that look like the generator's own separators and Zenoh's specials
    text = FLEET.replace('"r1"', '"-"').replace('"r2"', '"_x"').replace('"r3"', '"a-b"')
    cfg = parse_config(text + '\n[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n'
                       'operators = ["ops"]\nrouters = ["hub"]\n')
    acl = fleet_acl(cfg)
    head = len(PREFIX.split("/"))
    ids = set(cfg.robot_ids)
    for rule in acl["rules"]:
        for ke in rule["key_exprs"]:
            assert str(zenoh.KeyExpr.autocanonize(ke)) == ke  # canonical, as Zenoh keeps it
            assert ke.startswith(PREFIX + "/"), ke
            chunks = ke.split("/")[head:]
            assert "$" not in ke and ".." not in ke and "" not in chunks
            if chunks == ["**"]:
                continue  # <prefix>/** for operators' recording and routers
            assert len(chunks) == 2, ke
            who, what = chunks
            assert who == "*" or who in ids, ke
            assert what in ("**", "state", "pose", "diag", "alive", "ping", "survey"), ke
            assert what != "**" or who in ids, ke
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    assert len({s["id"] for s in acl["subjects"]}) == len(acl["subjects"])
    zenoh.Config().insert_json5("access_control", json.dumps(acl))  # the schema Zenoh has


def _allowed(acl: dict[str, Any], subject: str) -> set[tuple[str, str, str]]:
    """(message, flow, key expression) triples the policy of ``subject`` allows."""
    rules = {r["id"]: r for r in acl["rules"]}
    out: set[tuple[str, str, str]] = set()
    for policy in acl["policies"]:
        if subject in policy["subjects"]:
            for rid in policy["rules"]:
                rule = rules[rid]
                assert rule["permission"] == "allow"
                out |= {(m, f, k) for m in rule["messages"] for f in rule["flows"]
                        for k in rule["key_exprs"]}
    return out


def test_acl_rules_per_role(pki: Pki) -> None:
    cfg = tls_fleet(pki.ca, extra='routers = ["hub"]')
    acl = fleet_acl(cfg)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["robot:r3"] == {"id": "robot:r3", "cert_common_names": ["r3"]}
    assert subjects["operator:ops"] == {"id": "operator:ops", "cert_common_names": ["ops"]}
    assert in_neighbours(cfg, "r1") == ("r2", "r3")
    assert in_neighbours(cfg, "r2") == ()
    r3 = _allowed(acl, "robot:r3")
    ingress = {(m, k) for m, f, k in r3 if f == "ingress"}
    assert {k for m, k in ingress if m == "put"} == {f"{PREFIX}/r3/**"}
    assert {k for m, k in ingress if m == "query"} == {f"{PREFIX}/r1/ping", f"{PREFIX}/r1/survey"}
    assert {k for m, k in ingress if m == "declare_queryable"} == {
        f"{PREFIX}/r3/ping", f"{PREFIX}/r3/survey"}
    assert {k for m, k in ingress if m == "liveliness_token"} == {f"{PREFIX}/r3/alive"}
    assert {k for m, k in ingress if m == "declare_subscriber"} == {
        f"{PREFIX}/*/state", f"{PREFIX}/*/pose", f"{PREFIX}/*/diag"}
    assert not {m for m, _ in ingress} & {"delete"}
    r2 = _allowed(acl, "robot:r2")
    assert not {k for m, f, k in r2 if m == "query" and f == "ingress"}  # nobody to ask
    ops = _allowed(acl, "operator:ops")
    assert not {k for m, f, k in ops if m == "put" and f == "ingress"}  # publishes nothing
    assert ("declare_subscriber", "ingress", f"{PREFIX}/**") in ops
    assert ("query", "ingress", f"{PREFIX}/*/survey") in ops
    hub = _allowed(acl, "router:hub")
    assert hub == {(m, f, f"{PREFIX}/**") for m in MESSAGES for f in ("ingress", "egress")}
    usr = fleet_acl(cfg, security="usrpwd")
    assert {"id": "robot:r3", "usernames": ["r3"]} in usr["subjects"]


def test_acl_refuses_what_would_blur_identities(pki: Pki) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.security: is 'none'.*set security"):
        fleet_acl(parse_config(FLEET))
    cfg = tls_fleet(pki.ca).model_copy()
    clash = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"operators": ("r2",)})})
    with pytest.raises(ConfigError, match=r"zenoh\.operators\[0\]: 'r2' is also a robot id"):
        fleet_acl(clash)
    with pytest.raises(ConfigError, match=r"zenoh\.routers\[0\]: 'a' is both an operator"):
        parse_config(FLEET + '[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n'
                     'operators = ["a"]\nrouters = ["a"]\n')


# --------------------------------------------------------- certificates


def test_certs_files_modes_names_and_chain(tmp_path: Path) -> None:
    ca = init_ca(tmp_path / "pki")
    got = issue(tmp_path / "pki", "r1", hosts=["192.168.1.21", "Robot1.Lab", "127.0.0.1"])
    assert stat.S_IMODE(ca.key.stat().st_mode) == 0o600
    assert stat.S_IMODE(got.key.stat().st_mode) == 0o600
    assert stat.S_IMODE(got.cert.stat().st_mode) == 0o644
    cert = x509.load_pem_x509_certificate(got.cert.read_bytes())
    root = x509.load_pem_x509_certificate(ca.cert.read_bytes())
    cert.verify_directly_issued_by(root)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "r1"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "robot1.lab"}
    assert {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1", "192.168.1.21"}
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
    assert root.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert cert.not_valid_after_utc - datetime.datetime.now(datetime.UTC) > datetime.timedelta(
        days=800)
    key = serialization.load_pem_private_key(got.key.read_bytes(), password=None)
    assert key.public_key() == cert.public_key()
    check_identity(ca.cert, got.cert, got.key, "r1")


def test_certs_refuse_to_overwrite_and_force_replaces(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    init_ca(d)
    first = issue(d, "r1")
    old_key = first.key.read_bytes()
    with pytest.raises(ConfigError, match=r"r1\.pem: already exists; pass --force"):
        issue(d, "r1")
    with pytest.raises(ConfigError, match=r"ca\.pem: already exists; pass --force"):
        init_ca(d)
    assert first.key.read_bytes() == old_key
    again = issue(d, "r1", force=True)
    assert again.key.read_bytes() != old_key
    assert stat.S_IMODE(again.key.stat().st_mode) == 0o600
    assert [p.name for p in d.iterdir() if p.name.startswith(".")] == []  # no temp files
    with pytest.raises(ConfigError, match=r"--robot: 'R1' is not an identity name"):
        issue(d, "R1")
    with pytest.raises(ConfigError, match=r"--robot: 'ca' names the fleet CA"):
        issue(d, "ca")
    with pytest.raises(ConfigError, match=r"--host: 'a b' is neither"):
        issue(d, "r2", hosts=["a b"])
    with pytest.raises(ConfigError, match=r"no fleet CA here; run fleet certs init --dir"):
        issue(tmp_path / "empty", "r1")


def test_check_identity_names_the_mistake(pki: Pki) -> None:
    d, o = pki.ca, pki.other
    with pytest.raises(CertError, match=r"r2\.pem is the certificate of 'r2', not of 'r1'") as info:
        check_identity(d / "ca.pem", d / "r2.pem", d / "r2.key", "r1")
    assert info.value.key == "cert"
    with pytest.raises(CertError, match=r"was not issued by the fleet CA") as info:
        check_identity(d / "ca.pem", o / "r2.pem", o / "r2.key", "r2")
    assert info.value.key == "cert"
    with pytest.raises(CertError, match=r"r1\.key is not the key of") as info:
        check_identity(d / "ca.pem", d / "r2.pem", d / "r1.key", "r2")
    assert info.value.key == "key"


# ------------------------------------------------------ [zenoh] and zenoh_config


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


# ------------------------------------------------------------------- CLI


@pytest.fixture
def run_cli(monkeypatch: pytest.MonkeyPatch) -> Callable[..., int]:
    """``fleet ...`` through fleet.cli.main, with this module's parsers registered as
    fleet/cli.py will register them (once it does, they are not added twice)."""
    original = cli.build_parser

    def build() -> argparse.ArgumentParser:
        parser = original()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        if "certs" not in sub.choices:
            cli_security.add_parsers(sub)
        return parser

    monkeypatch.setattr(cli, "build_parser", build)
    return lambda *argv: cli.main([str(a) for a in argv])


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


def test_acl_document_is_valid_json5_for_zenoh(pki: Pki) -> None:
    cfg = tls_fleet(pki.ca, extra='routers = ["hub"]')
    text = acl_document(cfg, source="lab.toml")
    assert "generated by fleet acl from lab.toml" in text
    conf = zenoh.Config.from_json5(text)
    assert json.loads(conf.get_json("access_control")) is not None
    assert json.loads(acl_document(cfg, comments=False))["access_control"] == fleet_acl(cfg)


@pytest.fixture(autouse=True)
def _no_stray_identity(pki: Pki) -> Iterator[None]:
    """Tests share the module's PKI: none may leave an identity behind in it."""
    before = sorted(p.name for p in pki.ca.iterdir())
    yield
    assert sorted(p.name for p in pki.ca.iterdir()) == before


# ------------------------------------------------------------------ agents under TLS


@pytest.mark.timeout(90)
def test_real_agents_drive_a_fleet_under_tls_and_the_acl(tmp_path: Path) -> None:
    """The whole agent, not just sessions: three `fleet.runtime.agent.Agent`s on emulated boards
    and tags, each a TLS peer with its own certificate and the generated ACL (their
    States, poses, liveliness, clock-sync pings and diags all pass the rules), form up;
    an operator session records their States; a session with another CA's "r2"
    certificate gets nothing."""
    import numpy as np

    from fleet.runtime.agent import Agent
    from sim_hw.emulator import EmulatedRobot, FleetEmulator

    d = tmp_path / "pki"
    d.mkdir()
    init_ca(d)
    for name in ("r1", "r2", "r3"):
        issue(d, name)
    issue(d, "ops", kind="operator")
    other = tmp_path / "other"
    other.mkdir()
    init_ca(other)
    issue(other, "r2")
    text = FLEET.replace('id = "r1"', 'id = "r1"\noffset = [0.0, 0.0]\nstart = [1.2, 1.8]')
    text = text.replace('id = "r2"', 'id = "r2"\noffset = [0.5, 0.0]\nstart = [2.3, 2.0]')
    text = text.replace('id = "r3"', 'id = "r3"\noffset = [0.25, 0.4]\nstart = [1.6, 2.6]')
    text = text.replace('[fleet]\nname = "sectest"',
                        '[fleet]\nname = "sectest"\nrate_hz = 50\n')
    # r2 uses r1's States too, so that every robot moves
    text += '[[links]]\nfrom = "r1"\nto = "r2"\n'
    cfg = parse_config(text + _zenoh_tls_section(d), "tls agents")
    ends = {rid: _endpoint() for rid in ("r1", "r2", "r3")}
    emu = FleetEmulator([EmulatedRobot(r.id, r.start) for r in cfg.robots],
                        [(a.id, a.pos) for a in cfg.uwb.anchors], seed=3)
    emu.start()
    stop = threading.Event()
    threads: list[threading.Thread] = []
    errors: dict[str, BaseException] = {}
    ops: Bus | None = None
    stranger: zenoh.Session | None = None
    try:
        devices = emu.devices()
        agents = {}
        for i, rid in enumerate(("r1", "r2", "r3")):
            earlier = tuple(ends[r] for r in ("r1", "r2", "r3")[:i])
            agents[rid] = Agent(cfg, rid, motor_url=devices[rid]["motor"],
                                uwb_url=devices[rid]["uwb"],
                                zenoh=_zc(cfg, rid, listen=(ends[rid],), connect=earlier),
                                freeze_gc=False)  # in the test's process: not frozen

        def run(rid: str) -> None:
            try:
                agents[rid].run(stop)
            except BaseException as exc:  # reported below
                errors[rid] = exc

        for rid in agents:
            t = threading.Thread(target=run, args=(rid,), name=f"tls agent {rid}")
            t.start()
            threads.append(t)
        got = Inbox()
        ops = Bus(cfg.key_prefix, None, _zc(cfg, "ops", listen=(_endpoint(),),
                                           connect=tuple(ends.values()))).open()
        ops.subscribe_states(got.state, IDS, include_self=True)
        assert _wait(lambda: all(not a.stats.stopped for a in agents.values()), 30.0), {
            r: a.stats.stop_reason for r, a in agents.items()}

        def error() -> float:
            pts = np.array([np.array(emu.world.pose(k)[:2]) - np.array(r.offset)
                            for k, r in enumerate(cfg.robots)])
            return float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))

        start_error = error()
        assert _wait(lambda: error() < 0.05, 40.0), error()
        stranger_cfg = _raw({
            "mode": "peer",
            "connect/endpoints": [ends["r1"]],
            "listen/endpoints": [],
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
            "transport/link/tls/root_ca_certificate": str(other / "ca.pem"),
            "transport/link/tls/connect_private_key": str(other / "r2.key"),
            "transport/link/tls/connect_certificate": str(other / "r2.pem"),
            "transport/link/tls/enable_mtls": True,
        })
        stranger = zenoh.open(stranger_cfg)
        heard: list[bytes] = []
        sub = stranger.declare_subscriber(f"{PREFIX}/**", lambda s: heard.append(b""))
        time.sleep(1.0)
        sub.undeclare()
        assert heard == []
        counts = {rid: len(got.of(rid)) for rid in ("r1", "r2", "r3")}
        assert all(n > 50 for n in counts.values()), counts
        # a tool joins the TLS fleet by its endpoints.json, as the operator
        toml = tmp_path / "fleet.toml"
        toml.write_text(to_toml(cfg))
        endpoints = tmp_path / "endpoints.json"
        endpoints.write_text(json.dumps({"robots": ends}))
        import subprocess
        import sys

        mon = subprocess.run(
            [sys.executable, "-m", "fleet.cli", "monitor", "--config", str(toml),
             "--endpoints", str(endpoints), "--once", "--json", "--timeout", "30"],
            capture_output=True, text=True, timeout=60,
        )
        assert mon.returncode in (0, 3), mon.stderr
        snap = json.loads(mon.stdout)
        assert set(snap["robots"]) == {"r1", "r2", "r3"} and snap["silent"] == []
        print(f"formation error {start_error:.3f} m -> {error():.4f} m under TLS + ACL; "
              f"ops received {counts} States")
    finally:
        stop.set()
        for t in threads:
            t.join(15)
        _close(ops, stranger)
        emu.stop()
    assert errors == {}, errors
    assert all(not t.is_alive() for t in threads)


def _zenoh_tls_section(d: Path) -> str:
    return f"""
[zenoh]
security = "tls"
ca = "{d}/ca.pem"
cert = "{d}/{{id}}.pem"
key = "{d}/{{id}}.key"
acl = true
operators = ["ops"]
"""
