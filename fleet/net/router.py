"""``fleet router``: a Zenoh router in this process, for fleets spread over hosts.

Agents on one host can run as peers; across hosts (lab Wi-Fi, several subnets, network
namespaces) they run as clients of a router (``fleet agent -m client -e tcp/ROUTER:7447``),
which routes every State, ping and survey between them and to tools. :class:`Router`
opens a zenoh-python session in ``router`` mode on the given endpoints and reports who
is connected, by watching the fleet's liveliness tokens through the router (each agent
holds ``<prefix>/<id>/alive`` while its session is open).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from fleet.config import FleetConfig
from fleet.errors import FleetError
from fleet.net.bus import zenoh_config
from fleet.net.messages import robot_of_key

__all__ = ["Router"]


class Router:
    """A router for the fleet of ``cfg`` listening on ``listen`` (the ``[zenoh]`` listen
    endpoints when empty); ``connect`` joins other routers (a router mesh)."""

    def __init__(
        self,
        cfg: FleetConfig,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        *,
        config_file: str | None = None,
        multicast_scouting: bool | None = False,
    ) -> None:
        self.cfg = cfg
        listen = tuple(listen) or cfg.zenoh.listen
        if not listen:
            raise FleetError("fleet router: give an endpoint to listen on with -l, e.g. "
                             "-l tcp/0.0.0.0:7447 (or [zenoh] listen in the config)")
        try:
            self.config: zenoh.Config = zenoh_config(
                cfg.zenoh, mode="router", listen=listen, connect=connect,
                config_file=config_file, multicast_scouting=multicast_scouting, fleet=cfg,
            )
        except zenoh.ZError as exc:
            raise FleetError(f"bad Zenoh settings: {exc}") from None
        self.listen = listen
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self._declared: list[Any] = []

    def start(self) -> Router:
        try:
            self._session = zenoh.open(self.config)
        except zenoh.ZError as exc:
            raise FleetError(
                f"cannot start the router on {', '.join(self.listen)}: {exc} (is the port "
                "taken by another router?)"
            ) from None
        self._declared.append(self._session.liveliness().declare_subscriber(
            f"{self.cfg.key_prefix}/*/alive", self._on_alive, history=True))
        return self

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = robot_of_key(self.cfg.key_prefix, str(sample.key_expr))
        if found is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(found[0])
            else:
                self.alive.discard(found[0])

    def robots(self) -> list[str]:
        with self._lock:
            return sorted(self.alive)

    def info(self) -> dict[str, Any]:
        """The router's Zenoh id and the ids of the sessions it is linked to."""
        session = self._session
        if session is None:
            return {}
        zinfo = session.info
        return {
            "zid": str(zinfo.zid()),
            "peers": sorted(str(z) for z in zinfo.peers_zid()),
            "routers": sorted(str(z) for z in zinfo.routers_zid()),
            "robots": self.robots(),
        }

    def stop(self) -> None:
        for d in self._declared:
            with contextlib.suppress(zenoh.ZError):
                d.undeclare()
        self._declared = []
        session, self._session = self._session, None
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Router:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
