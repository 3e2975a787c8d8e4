"""The generated ACL enforced by Zenoh on real TLS sessions: r3's credentials cannot
publish as r2, each identity (robot, operator) does its job and no more, and a router
relays only what the rules allow.

A negative ("the stranger receives nothing") is only believed next to a positive on
the same sessions in the same window: the legitimate peer's traffic that did arrive,
or a message sent *after* the forged ones on the same link (Zenoh keeps one link's
order), whose arrival proves the forged ones would have arrived before it.
"""

from __future__ import annotations

import msgpack
import pytest
import zenoh
from security_fleet import (
    FORGED,
    IDS,
    PREFIX,
    Inbox,
    Pki,
    _close,
    _endpoint,
    _state,
    _wait,
    _zc,
    tls_fleet,
)

from fleet.net.bus import Bus
from fleet.net.messages import encode_state, ping_key, state_key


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
