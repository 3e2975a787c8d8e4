"""The fleet's Zenoh bus: one session per agent or tool, and the keys it uses.

``docs/reference.md`` ("Key expressions", "Wire messages") fixes
the layout; this module only wires it to Zenoh::

    <prefix>/<id>/state     a declared publisher (Bus.publish_state); an agent
                            subscribes to its in-neighbours' (Bus.subscribe_states)
    <prefix>/<id>/pose      the same States at ~10 Hz, which every agent subscribes
                            to (separation, fleet readiness) and tools watch
    <prefix>/<id>/diag      diagnostics once a second (fleet.net.diag)
    <prefix>/<id>/ping      a queryable answering PingQuery with PingReply
                            (t2 on receipt, t3 just before replying; Bus.ping asks)
    <prefix>/<id>/survey    the agent's link survey (fleet.net.survey declares it)
    <prefix>/<id>/alive     a liveliness token, held while the Bus is open
                            (Bus.alive_peers asks, Bus.subscribe_alive watches)
    <prefix>/<id>/verdict   the fleet's delay-margin verdict, from the agent elected
                            to compute it (fleet.net.verdict; Bus.publish_verdict,
                            Bus.subscribe_verdicts)

:func:`zenoh_config` builds the ``zenoh.Config`` from the ``[zenoh]`` section of
``fleet.toml``, an optional Zenoh config file (``-c``) and command-line flags
(``-m``, ``-e``, ``-l``, ``--no-multicast-scouting``), then applies the section's
``security`` (TLS with mutual authentication, or usrpwd) and ``acl`` for the
session's identity (:func:`fleet.security.zenoh_auth.apply_security`;
``docs/security.md``).

Threads: Zenoh runs subscriber, queryable, reply and liveliness callbacks on its
own threads (under the GIL). The callbacks given to :class:`Bus` are called on
those threads, possibly concurrently with each other and with the caller's
thread, so they must be short and thread-safe (decode, validate, store: see
DESIGN.md "Known pitfalls"). :class:`Bus`'s own shared state (the drop counters)
is guarded by a lock; ``open``/``close`` must not race with other calls.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence, Set
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, NamedTuple, Self

import zenoh

from fleet.config import FleetConfig, ZenohSection
from fleet.errors import ConfigError
from fleet.net.diag import decode_diag
from fleet.net.messages import (
    PingQuery,
    PingReply,
    Reason,
    State,
    WireError,
    alive_key,
    all_verdicts_key,
    decode_ping_query,
    decode_ping_reply,
    decode_state,
    diag_key,
    encode_ping_query,
    encode_ping_reply,
    encode_state,
    ping_delay_offset_ns,
    ping_key,
    pose_key,
    robot_of_key,
    state_key,
    state_of_sender,
    verdict_key,
)
from fleet.net.verdict import FleetVerdict, decode_verdict, encode_verdict
from fleet.security.zenoh_auth import apply_security

__all__ = [
    "CALLBACK_ERROR",
    "KEY_MISMATCH",
    "NOT_A_STATE_KEY",
    "Bus",
    "PingTimes",
    "isolated_config",
    "zenoh_config",
]

log = logging.getLogger(__name__)

KEY_MISMATCH = "key_mismatch"
"""Drop counter: a well-formed State whose ``id`` is not the robot of its key."""
NOT_A_STATE_KEY = "not_a_state_key"
"""Drop counter: a sample on a key that is not ``<prefix>/<id>/state``."""
BAD_DIAG = "bad_diag"
"""Drop counter: a diag sample that is not a msgpack map with an ``id``."""
BAD_VERDICT = "bad_verdict"
"""Drop counter: a verdict sample that breaks its contract, or whose ``id`` is not the
robot of its key."""
CALLBACK_ERROR = "callback_error"
"""Drop counter: the user's callback raised (logged, not propagated to Zenoh)."""


class PingTimes(NamedTuple):
    """The four timestamps of one PING exchange (ns): t1, t4 on the asker's clock, t2,
    t3 on the replier's."""

    t1: int
    t2: int
    t3: int
    t4: int


StateCallback = Callable[[State], object]
DiagCallback = Callable[[str, dict[str, Any]], object]
AliveCallback = Callable[[str, bool], object]
VerdictCallback = Callable[[FleetVerdict], object]


def _direct(fn: Callable[[Any], object]) -> Any:
    """``fn`` as a Zenoh callback run on the Zenoh thread that received the sample, query
    or reply (``indirect=False``). By default zenoh-python hands every message to one
    Python thread per subscriber/queryable/get and wakes it: a thread switch and a GIL
    hand-off per message, which measured 60-90 us of CPU and 0.05-0.1 ms of latency per
    State on a 2-core VM. The callbacks here only decode, check and store (DESIGN.md
    pitfalls), so running them in place is what keeps them short."""
    return zenoh.handlers.Callback(fn, indirect=False)


class StatePoll:
    """A polled State subscription (:meth:`Bus.poll_states`)."""

    def __init__(
        self, subscribers: Sequence[Any], on_sample: Callable[[zenoh.Sample], None]
    ) -> None:
        self._subscribers = subscribers
        self._on_sample = on_sample

    def drain(self) -> int:
        """Handle every sample waiting, oldest first (per key); how many there were."""
        n = 0
        for sub in self._subscribers:
            while (sample := sub.try_recv()) is not None:
                self._on_sample(sample)
                n += 1
        return n


def zenoh_config(
    section: ZenohSection,
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    multicast_scouting: bool | None = None,
    gossip_scouting: bool | None = None,
    identity: str | None = None,
    fleet: FleetConfig | None = None,
) -> zenoh.Config:
    """The session config, built in layers, each beating the one before:

    1. Zenoh's defaults, or the Zenoh config file ``config_file`` (``-c``);
    2. the ``[zenoh]`` section: ``mode`` if the file set it explicitly or there
       is no config file (its default, ``peer``, is Zenoh's too), ``connect`` and
       ``listen`` when not empty (empty means "the embedded defaults");
    3. the command-line overrides: ``mode`` (``-m``), ``connect`` (``-e``, each
       endpoint once) and ``listen`` (``-l``) when given, which *replace* the
       lists from the layers below; ``multicast_scouting`` /
       ``gossip_scouting`` when not ``None`` (``--no-multicast-scouting`` is
       ``multicast_scouting=False``);
    4. the section's ``security`` (:func:`~fleet.security.zenoh_auth.apply_security`),
       for the session of ``identity``: a robot id, an operator's or router's name;
       ``None`` is a tool (the first of ``[zenoh] operators``) or, in router mode, the
       first of ``routers``. With ``acl = true`` the access control generated from ``fleet``
       (:func:`fleet.security.acl.fleet_acl`), which must then be given. Under ``security =
       "none"`` the Zenoh file's own TLS, auth and ACL settings are left as they are.

    Zenoh checks the values; a bad one raises ``zenoh.ZError``. A security setting
    that cannot work (a missing or readable-by-others key file, a certificate of
    another identity or CA, an unencrypted endpoint under TLS) raises
    :class:`~fleet.errors.ConfigError` naming the ``[zenoh]`` key and the fix.
    """
    conf = zenoh.Config.from_file(config_file) if config_file is not None else zenoh.Config()
    if config_file is None or "mode" in section.model_fields_set:
        conf.insert_json5("mode", json.dumps(section.mode))
    if section.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(section.connect)))
    if section.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(section.listen)))
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(dict.fromkeys(connect))))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(dict.fromkeys(listen))))
    if multicast_scouting is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if gossip_scouting is not None:
        conf.insert_json5("scouting/gossip/enabled", json.dumps(gossip_scouting))
    if section.security != "none":
        apply_security(
            conf,
            section,
            identity=identity,
            fleet=fleet,
            default_listen=not (section.listen or listen)
            and conf.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"),
        )
    elif section.acl:  # not reachable through a validated section; kept as a guard
        raise ConfigError("zenoh.acl", "", "acl = true needs security = 'tls' or 'usrpwd'")
    return conf


def isolated_config(listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    """A peer session reached on ``listen`` that talks to ``connect`` only: no multicast
    or gossip scouting, so it learns no other endpoint (DESIGN.md pitfalls; how the demo,
    the tests and the benchmarks keep each link on its netem proxy)."""
    return zenoh_config(
        ZenohSection(),
        listen=tuple(listen),
        connect=tuple(connect),
        multicast_scouting=False,
        gossip_scouting=False,
    )


class Bus:
    """One robot's (or tool's) Zenoh session under the fleet prefix.

    ``Bus(prefix, robot_id, config)`` does nothing until :meth:`open` (or
    ``with Bus(...) as bus``), which opens the session and declares the State
    publisher, the ping queryable and the liveliness token; :meth:`close`
    undeclares everything and closes the session (idempotent).

    Thread safety: :meth:`publish_state`, :meth:`ping`, :meth:`alive_peers` and
    :meth:`drops` may be called from any thread once open. Callbacks passed to
    :meth:`subscribe_states` and :meth:`subscribe_alive` run on Zenoh threads.

    ``session``: use this open session instead of opening one (``config`` is then
    unused, and :meth:`close` leaves the session open): several robots' agents in one
    process, as a computer that emulates a fleet runs them. Their messages to each
    other are then delivered inside the process, so subscriptions take local
    publications too (a robot's own are skipped by key, as always).
    """

    def __init__(
        self,
        prefix: str,
        robot_id: str | None,
        config: zenoh.Config | None,
        *,
        clock: Callable[[], int] = time.time_ns,
        session: zenoh.Session | None = None,
    ) -> None:
        if config is None and session is None:
            raise ValueError("Bus needs a zenoh.Config or an open session")
        self.prefix = prefix
        # The wall clock (ns) that stamps ping exchanges: the agent's own clock, which
        # on a robot without NTP is off from its neighbours' by an offset ping measures.
        self.clock = clock
        self.robot_id = robot_id
        # robot_id None: a tool's session (demo, monitor, ping) that publishes no State,
        # answers no ping and holds no liveliness token, so no agent counts it as a robot.
        self._state_key = None if robot_id is None else state_key(prefix, robot_id)
        self._config = config
        self._shared = session
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._diag_publisher: zenoh.Publisher | None = None
        self._pose_publisher: zenoh.Publisher | None = None
        self._verdict_publisher: zenoh.Publisher | None = None
        self._declared: list[Any] = []  # subscribers, queryables, tokens, for close()
        self._lock = threading.Lock()
        self._drops: dict[str, int] = {}
        self._ping_drops: dict[str, int] = {}
        self._accepted = 0

    # -- lifecycle ---------------------------------------------------------------------

    def open(self) -> Self:
        """Open the session and declare the publisher, ping queryable and token."""
        if self._session is not None:
            raise RuntimeError("bus already open")
        if self._shared is not None:
            session = self._shared
        else:
            assert self._config is not None
            session = zenoh.open(self._config)
        self._session = session
        if self.robot_id is None or self._state_key is None:
            return self
        try:
            self._publisher = session.declare_publisher(self._state_key)
            self._diag_publisher = session.declare_publisher(diag_key(self.prefix, self.robot_id))
            self._pose_publisher = session.declare_publisher(pose_key(self.prefix, self.robot_id))
            self._verdict_publisher = session.declare_publisher(
                verdict_key(self.prefix, self.robot_id)
            )
            self._declared.append(
                session.declare_queryable(
                    ping_key(self.prefix, self.robot_id), _direct(self._on_ping)
                )
            )
            self._declared.append(
                session.liveliness().declare_token(alive_key(self.prefix, self.robot_id))
            )
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Undeclare everything and close the session; a second call does nothing."""
        session, self._session = self._session, None
        if session is None:
            return
        publisher, self._publisher = self._publisher, None
        diag, self._diag_publisher = self._diag_publisher, None
        pose, self._pose_publisher = self._pose_publisher, None
        verdict, self._verdict_publisher = self._verdict_publisher, None
        declared, self._declared = self._declared, []
        for entity in [*reversed(declared), publisher, diag, pose, verdict]:
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:  # the session may already be gone; close anyway
                    log.debug("undeclare failed", exc_info=True)
        if self._shared is None:
            session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def _open_session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("bus not open")
        return self._session

    # -- states ------------------------------------------------------------------------

    def publish_state(self, state: State, *, pose: bool = False) -> None:
        """Publish one of this robot's States (``pose``: on its pose key instead);
        another robot's id raises ``ValueError``, a non-finite number
        :class:`~fleet.net.messages.WireError`."""
        publisher = self._pose_publisher if pose else self._publisher
        if publisher is None:
            raise RuntimeError("bus not open")
        if state.id != self.robot_id:
            raise ValueError(f"state of {state.id!r} published by robot {self.robot_id!r}")
        publisher.put(encode_state(state))

    def subscribe_states(
        self,
        callback: StateCallback,
        known_ids: Set[str] | None,
        *,
        include_self: bool = False,
        senders: Iterable[str] | None = None,
        kind: Literal["state", "pose"] = "state",
    ) -> None:
        """Call ``callback(state)`` for every valid State on ``<prefix>/*/<kind>``, or
        only on the keys of ``senders`` (an agent needs its in-neighbours' full-rate
        States, and everyone's 10 Hz poses: subscribing to every robot's States costs
        every agent ~60 us of CPU per message, which grows with the square of the fleet).

        A sample is dropped, and counted in :meth:`drops`, when its payload fails
        :func:`~fleet.net.messages.decode_state` (counted by ``WireError.reason``, so
        ``unknown_robot`` for ids outside ``known_ids``), when its id is not the
        robot its key names (``key_mismatch``) or when it is a delete or on an odd
        key (``not_a_state_key``). This robot's own States are skipped (not
        counted) unless ``include_self``.

        ``callback`` runs on a Zenoh thread; an exception from it is logged and
        counted as ``callback_error``. Live until :meth:`close`.
        """
        on_sample = self._state_handler(callback, known_ids, include_self, kind)
        if senders is None:
            handlers = [(self._state_keys(None, kind)[0], on_sample)]
        else:
            chosen = list(senders)
            handlers = [
                (key, self._sender_handler(on_sample, callback, s, known_ids, include_self))
                for s, key in zip(chosen, self._state_keys(chosen, kind), strict=True)
            ]
        for key, handler in handlers:
            self._declared.append(
                self._open_session().declare_subscriber(
                    key, _direct(handler), allowed_origin=self._origin(include_self)
                )
            )

    def _sender_handler(
        self,
        general: Callable[[zenoh.Sample], None],
        callback: StateCallback,
        sender: str,
        known_ids: Set[str] | None,
        include_self: bool,
    ) -> Callable[[zenoh.Sample], None]:
        """The handler of ``sender``'s own key: a plainly valid State of ``sender``
        (:func:`~fleet.net.messages.state_of_sender`) goes straight to ``callback``; anything
        else to ``general``, which drops and counts it as on a shared key. Why: the
        sender is known, and every line of Python skipped on the Zenoh thread that has just
        woken up shortens the State's way to the controller (``tools/bench/README.md``)."""
        if (known_ids is not None and sender not in known_ids) or (
            sender == self.robot_id and not include_self
        ):
            return general
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            state = None
            if sample.kind == put:
                state = state_of_sender(sample.payload.to_bytes(), sender)
            if state is None:
                general(sample)
            else:
                self._deliver(callback, state)

        return on_sample

    def poll_states(
        self,
        callback: StateCallback,
        known_ids: Set[str] | None,
        *,
        capacity: int,
        kind: Literal["state", "pose"] = "pose",
        senders: Iterable[str] | None = None,
    ) -> StatePoll:
        """As :meth:`subscribe_states` (every sender or ``senders``, this robot's own
        skipped), but the samples wait in a ring of ``capacity`` per key (the oldest
        overwritten) until
        :meth:`StatePoll.drain` runs ``callback`` on them, on the caller's thread.

        Why: a callback runs on a Zenoh thread, which must take the GIL from the
        control loop for every sample; with everyone's poses that is ``10 (N - 1)``
        hand-offs a second per agent, and on a machine emulating a whole fleet the
        thread holding the GIL is often descheduled while the loop waits for it. A
        ring costs the Zenoh thread no Python at all, and the loop drains it once a
        tick. For data where only the latest matters and a tick's wait is nothing.
        """
        on_sample = self._state_handler(callback, known_ids, False, kind)
        subs = [
            self._open_session().declare_subscriber(
                key, zenoh.handlers.RingChannel(capacity), allowed_origin=self._origin(False)
            )
            for key in self._state_keys(senders, kind)
        ]
        self._declared.extend(subs)
        return StatePoll(subs, on_sample)

    def _origin(self, include_self: bool) -> Any:
        # This robot's own publications are skipped anyway; REMOTE spares their local
        # delivery (every agent takes every pose, its own included). On a shared session
        # the other robots of the process are local too.
        if include_self or self._shared is not None:
            return zenoh.Locality.ANY
        return zenoh.Locality.REMOTE

    def _state_keys(self, senders: Iterable[str] | None, kind: str) -> list[str]:
        if senders is None:
            return [f"{self.prefix}/*/{kind}"]
        key_of = state_key if kind == "state" else pose_key
        return [key_of(self.prefix, s) for s in senders]

    def _state_handler(
        self,
        callback: StateCallback,
        known_ids: Set[str] | None,
        include_self: bool,
        kind: str,
    ) -> Callable[[zenoh.Sample], None]:
        ids = None if known_ids is None else frozenset(known_ids)

        def on_sample(sample: zenoh.Sample) -> None:
            found = robot_of_key(self.prefix, str(sample.key_expr))
            if found is None or found[1] != kind or sample.kind != zenoh.SampleKind.PUT:
                self._count(self._drops, NOT_A_STATE_KEY)
                return
            sender = found[0]
            if sender == self.robot_id and not include_self:
                return
            try:
                state = decode_state(sample.payload.to_bytes(), ids)
            except WireError as err:
                self._count(self._drops, str(err.reason))
                return
            if state.id != sender:
                self._count(self._drops, KEY_MISMATCH)
                return
            self._deliver(callback, state)

        return on_sample

    def _deliver(self, callback: StateCallback, state: State) -> None:
        # counted after the callback, so that nothing runs before the receiver's stamp
        try:
            callback(state)
        except Exception:
            log.exception("state callback failed")
            self._count(self._drops, CALLBACK_ERROR)
        with self._lock:
            self._accepted += 1

    def publish_diag(self, payload: bytes) -> None:
        """Publish this robot's diagnostics (an encoded :mod:`fleet.net.diag` map)."""
        if self._diag_publisher is None:
            raise RuntimeError("bus not open")
        self._diag_publisher.put(payload)

    def subscribe_diag(self, callback: DiagCallback) -> None:
        """Call ``callback(robot_id, diag)`` for every decodable diag on
        ``<prefix>/*/diag`` (others are dropped and counted as ``bad_diag``)."""
        session = self._open_session()

        def on_sample(sample: zenoh.Sample) -> None:
            found = robot_of_key(self.prefix, str(sample.key_expr))
            if found is None or found[1] != "diag" or sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                diag = decode_diag(sample.payload.to_bytes())
            except ValueError:
                self._count(self._drops, BAD_DIAG)
                return
            try:
                callback(found[0], diag)
            except Exception:
                log.exception("diag callback failed")
                self._count(self._drops, CALLBACK_ERROR)

        self._declared.append(session.declare_subscriber(f"{self.prefix}/*/diag", on_sample))

    def publish_verdict(self, verdict: FleetVerdict) -> None:
        """Publish the fleet's verdict as this robot (the elected one); another robot's
        id raises ``ValueError``."""
        if self._verdict_publisher is None:
            raise RuntimeError("bus not open")
        if verdict.id != self.robot_id:
            raise ValueError(f"verdict of {verdict.id!r} published by robot {self.robot_id!r}")
        self._verdict_publisher.put(encode_verdict(verdict))

    def subscribe_verdicts(self, callback: VerdictCallback) -> None:
        """Call ``callback(verdict)`` for every valid verdict on ``<prefix>/*/verdict``
        from another robot whose ``id`` is the robot of its key (the rest are dropped
        and counted as ``bad_verdict``)."""
        session = self._open_session()

        def on_sample(sample: zenoh.Sample) -> None:
            found = robot_of_key(self.prefix, str(sample.key_expr))
            if found is None or found[1] != "verdict" or sample.kind != zenoh.SampleKind.PUT:
                return
            if found[0] == self.robot_id:
                return  # our own: the agent has it already
            try:
                verdict = decode_verdict(sample.payload.to_bytes())
            except WireError:
                self._count(self._drops, BAD_VERDICT)
                return
            if verdict.id != found[0]:
                self._count(self._drops, BAD_VERDICT)
                return
            try:
                callback(verdict)
            except Exception:
                log.exception("verdict callback failed")
                self._count(self._drops, CALLBACK_ERROR)

        self._declared.append(
            session.declare_subscriber(all_verdicts_key(self.prefix), _direct(on_sample))
        )

    def drops(self) -> dict[str, int]:
        """A copy of the State drop counters: reason -> count (absent = 0)."""
        with self._lock:
            return dict(self._drops)

    def ping_drops(self) -> dict[str, int]:
        """A copy of the ping-queryable drop counters: bad queries by ``WireError.reason``."""
        with self._lock:
            return dict(self._ping_drops)

    @property
    def accepted(self) -> int:
        """How many States have been passed to a state callback."""
        with self._lock:
            return self._accepted

    def _count(self, counters: dict[str, int], reason: str) -> None:
        with self._lock:
            counters[reason] = counters.get(reason, 0) + 1

    # -- ping --------------------------------------------------------------------------

    def _on_ping(self, query: zenoh.Query) -> None:
        t2 = self.clock()
        payload = query.payload
        try:
            if payload is None:
                raise WireError("ping query", Reason.MISSING_KEY, "", "no payload")
            asked = decode_ping_query(payload.to_bytes())
        except WireError as err:
            self._count(self._ping_drops, str(err.reason))
            query.reply_err(str(err))
            return
        reply = encode_ping_reply(PingReply(asked.t1_ns, t2, self.clock(), asked.pad))
        query.reply(query.key_expr, reply)

    def ping(self, peer_id: str, timeout_s: float = 1.0) -> tuple[float, float] | None:
        """One PING exchange with ``peer_id``: ``(delay_ns, offset_ns)`` as
        :func:`~fleet.net.messages.ping_delay_offset_ns` computes them (offset = peer's
        clock minus ours), or ``None`` without a valid reply within ``timeout_s``.
        Blocks the caller; t4 is taken on the Zenoh thread that delivers the reply.

        The query leaves during ``session.get()``, which takes 0.1-0.5 ms here, most of it
        before the query is on the wire (measured on one host: t1 -> t2 0.45 ms, reply leg
        0.25 ms): taking t1 before the call biased every offset by about +0.1 ms. So the
        offset uses the middle of the call, ``(t1 + t1b) / 2`` with t1b taken when get()
        returns, unless the reply came back before that (then t1, as before). The delay,
        by which the clock filter ranks exchanges, is still the whole round trip from t1.
        The query carries t1 on the wire, as DESIGN.md says.
        """
        times, t1b = self._ping_blocking(peer_id, timeout_s)
        if times is None:
            return None
        t1, t2, t3, t4 = times
        delay_ns, offset_ns = ping_delay_offset_ns(PingReply(t1, t2, t3), t4)
        if t1b < t4:
            offset_ns = ping_delay_offset_ns(PingReply((t1 + t1b) // 2, t2, t3), t4)[1]
        return delay_ns, offset_ns

    def _ping_blocking(self, peer_id: str, timeout_s: float) -> tuple[PingTimes | None, int]:
        """:meth:`ping_start`, waited for: the exchange's timestamps (or ``None``) and
        t1b, our clock when the ``get()`` call returned."""
        done = threading.Event()
        result: list[PingTimes | None] = []

        def finish(times: PingTimes | None) -> None:
            result.append(times)
            done.set()

        t1b = self.ping_start(peer_id, timeout_s, b"", finish)
        done.wait(timeout_s + 1.0)
        return (result[0] if result else None), t1b

    def ping_start(
        self,
        peer_id: str,
        timeout_s: float,
        pad: bytes,
        on_done: Callable[[PingTimes | None], object],
    ) -> int:
        """Send one PING to ``peer_id`` and return at once, with our clock when the
        ``get()`` call returned (t1b, see :meth:`ping`); ``on_done`` is called once, on a
        Zenoh thread: with the timestamps of the first valid reply, or with ``None`` when
        the query ends without one (timeout, no such peer). t4 is taken as the reply is
        delivered, so pings can be pipelined on a slow link. t1 is taken before the
        call, so the RTT includes the call's own 0.1-0.5 ms (conservative)."""
        session = self._open_session()
        lock = threading.Lock()
        called = [False]
        t1 = self.clock()

        def finish(times: PingTimes | None) -> None:
            with lock:
                if called[0]:
                    return
                called[0] = True
            on_done(times)

        def on_reply(reply: zenoh.Reply) -> None:
            t4 = self.clock()
            sample = reply.ok
            if sample is None:
                return
            try:
                answer = decode_ping_reply(sample.payload.to_bytes())
            except WireError as err:
                log.debug("bad ping reply from %s: %s", peer_id, err)
                return
            if answer.t1_ns == t1:
                finish(PingTimes(t1, answer.t2_ns, answer.t3_ns, t4))

        session.get(
            ping_key(self.prefix, peer_id),
            zenoh.handlers.Callback(on_reply, lambda: finish(None), indirect=False),
            payload=encode_ping_query(PingQuery(t1, pad)),
            timeout=timeout_s,
        )
        return self.clock()

    # -- other queryables ----------------------------------------------------------------

    def declare_queryable(self, key: str, callback: Callable[[zenoh.Query], object]) -> None:
        """Answer gets on ``key`` with ``callback`` (on a Zenoh thread), until :meth:`close`.
        The callback owns the query: it may reply later, from another thread."""
        self._declared.append(self._open_session().declare_queryable(key, callback))

    def query(
        self, key: str, payload: bytes, timeout_s: float
    ) -> list[tuple[str, bytes | None, str | None]]:
        """A get on ``key``, waiting at most ``timeout_s``: every reply as
        ``(key, payload, None)`` or, for an error reply, ``(key, None, message)``."""
        session = self._open_session()
        out: list[tuple[str, bytes | None, str | None]] = []
        for reply in session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None))
            elif reply.err is not None:
                out.append(("", None, reply.err.payload.to_string()))
        return out

    # -- liveliness ----------------------------------------------------------------------

    def _alive_pattern(self) -> str:
        return f"{self.prefix}/*/alive"

    def _robot_of_alive(self, key: str) -> str | None:
        found = robot_of_key(self.prefix, key)
        return found[0] if found is not None and found[1] == "alive" else None

    def alive_peers(self, timeout_s: float = 1.0) -> set[str]:
        """The ids of the other robots whose liveliness token is visible now (a query,
        waiting at most ``timeout_s``)."""
        session = self._open_session()
        peers: set[str] = set()
        for reply in session.liveliness().get(self._alive_pattern(), timeout=timeout_s):
            sample = reply.ok
            if sample is None:
                continue
            rid = self._robot_of_alive(str(sample.key_expr))
            if rid is not None and rid != self.robot_id:
                peers.add(rid)
        return peers

    def subscribe_alive(self, callback: AliveCallback, *, history: bool = True) -> None:
        """Call ``callback(robot_id, alive)`` when another robot's token appears
        (``True``) or disappears (``False``); with ``history`` the tokens already
        present are reported first. Runs on a Zenoh thread; live until :meth:`close`."""
        session = self._open_session()

        def on_sample(sample: zenoh.Sample) -> None:
            rid = self._robot_of_alive(str(sample.key_expr))
            if rid is None or rid == self.robot_id:
                return
            try:
                callback(rid, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed")

        self._declared.append(
            session.liveliness().declare_subscriber(
                self._alive_pattern(), on_sample, history=history
            )
        )
