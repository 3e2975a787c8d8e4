"""The fleet of the security tests, and helpers for their real Zenoh sessions.

Sessions are real (eclipse-zenoh on loopback, free ports, multicast and gossip scouting
off, as :func:`fleet.net.bus.isolated_config` does) and every one is closed in
``finally``. The fleet of these tests: r1 uses the States of r2 and r3, r3 uses r1's;
so r3 may ping r1 and r1 may ping r2 and r3, while r2 may ping nobody. "ops" is an
operator, "hub" a router. Its PKI is the ``pki`` fixture of ``conftest.py``.

A negative ("the stranger receives nothing") is only believed next to a positive on
the same sessions in the same window: the legitimate peer's traffic that did arrive,
or a message sent *after* the forged ones on the same link (Zenoh keeps one link's
order), whose arrival proves the forged ones would have arrived before it.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from fleet.config import FleetConfig, parse_config
from fleet.net.bus import Bus, zenoh_config
from fleet.net.messages import State
from fleet.ops.launch import free_port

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


@dataclass(frozen=True)
class Pki:
    ca: Path  # the fleet's CA directory: ca.pem, ca.key, r1..r3, ops, hub
    other: Path  # another CA that issued its own "r2"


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
