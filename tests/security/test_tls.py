"""TLS with mutual authentication on real sessions: strangers (no certificate, another
CA's certificate, plain TCP) cannot connect while the fleet talks, and real agents
drive a fleet under TLS and the generated ACL.

A negative ("the stranger receives nothing") is only believed next to a positive on
the same sessions in the same window: the legitimate peer's traffic that did arrive,
or a message sent *after* the forged ones on the same link (Zenoh keeps one link's
order), whose arrival proves the forged ones would have arrived before it.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh
from security_fleet import (
    FLEET,
    FORGED,
    IDS,
    PREFIX,
    Inbox,
    Pki,
    _close,
    _endpoint,
    _peers,
    _raw,
    _state,
    _wait,
    _zc,
    tls_fleet,
)

from fleet.config import parse_config, to_toml
from fleet.net.bus import Bus
from fleet.net.messages import encode_state, state_key
from fleet.security.certs import init_ca, issue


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
