"""fleet.net.bus over real Zenoh sessions on loopback.

Session A (robot r1) listens on tcp/127.0.0.1:<free port>; B (robot r2) and a raw
hostile session C connect to it. Multicast and gossip scouting are off, so the
sessions only know the endpoints given here (DESIGN.md "Known pitfalls"). In peer
mode B and C do not route for each other, so every exchange here involves A.
"""

from __future__ import annotations

import json
import math
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh

from fleet.config import ZenohSection
from fleet.net.bus import KEY_MISMATCH, Bus, isolated_config, zenoh_config
from fleet.net.messages import Reason, State, encode_state, state_key
from fleet.ops.launch import free_port

LOCALHOST = "127.0.0.1"
PREFIX = "fleet/bustest"
IDS = frozenset({"r1", "r2", "r3"})

pytestmark = pytest.mark.timeout(10)


def _config(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> zenoh.Config:
    return isolated_config(listen, connect)


def _wait(
    pred: Callable[[], bool], timeout_s: float = 5.0, tick: Callable[[], None] | None = None
) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if tick is not None:
            tick()
        time.sleep(0.01)
    return pred()


def _state(rid: str, seq: int) -> State:
    return State(id=rid, seq=seq, t_ns=time.time_ns(), pos=(1.0, 2.0), vel=(0.1, -0.2))


@pytest.fixture
def endpoint() -> str:
    return f"tcp/{LOCALHOST}:{free_port()}"


@pytest.fixture
def pair(endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    """A (r1, listening) and B (r2, connected to A), both open; closed in finally."""
    a = Bus(PREFIX, "r1", _config(listen=(endpoint,)))
    b = Bus(PREFIX, "r2", _config(connect=(endpoint,)))
    try:
        a.open()
        b.open()
        yield a, b
    finally:
        b.close()
        a.close()


# ---------------------------------------------------------------- config


def test_config_layers_cli_beats_section_beats_file(tmp_path: Path) -> None:
    conf_file = tmp_path / "zenoh.json5"
    conf_file.write_text(
        json.dumps({"mode": "client", "connect": {"endpoints": ["tcp/10.0.0.1:7447"]}})
    )
    section = ZenohSection(listen=("tcp/127.0.0.1:7448",))
    conf = zenoh_config(section, config_file=conf_file)
    # The section's mode is only its default, so the file's mode stays.
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]

    section = ZenohSection(mode="peer", connect=("tcp/10.0.0.2:7447",))
    conf = zenoh_config(
        section,
        config_file=conf_file,
        mode="router",
        connect=("tcp/10.0.0.3:7447", "tcp/10.0.0.4:7447", "tcp/10.0.0.3:7447"),
        multicast_scouting=False,
    )
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("connect/endpoints")) == [
        "tcp/10.0.0.3:7447",
        "tcp/10.0.0.4:7447",
    ]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False

    # Without a file the section's mode applies; scouting is left alone when None.
    conf = zenoh_config(ZenohSection(mode="client"), connect=("tcp/10.0.0.5:7447",))
    assert json.loads(conf.get_json("mode")) == "client"
    default = json.loads(zenoh.Config().get_json("scouting/multicast/enabled"))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) == default


def test_config_rejects_a_bad_mode() -> None:
    with pytest.raises(zenoh.ZError):
        zenoh_config(ZenohSection(), mode="satellite")


# ---------------------------------------------------------------- states


def test_states_arrive_decoded_and_hostile_payloads_are_counted(endpoint: str) -> None:
    got: list[State] = []
    lock = threading.Lock()

    def on_state(state: State) -> None:
        with lock:
            got.append(state)

    def ids() -> set[str]:
        with lock:
            return {s.id for s in got}

    a = Bus(PREFIX, "r1", _config(listen=(endpoint,)))
    b = Bus(PREFIX, "r2", _config(connect=(endpoint,)))
    raw: zenoh.Session | None = None
    try:
        a.open()
        a.subscribe_states(on_state, IDS)
        b.open()
        raw = sender = zenoh.open(_config(connect=(endpoint,)))
        seq = iter(range(1, 1_000_000))
        # Publish until the subscription has reached each sender.
        assert _wait(lambda: "r2" in ids(), tick=lambda: b.publish_state(_state("r2", next(seq))))
        r3 = state_key(PREFIX, "r3")
        assert _wait(
            lambda: "r3" in ids(),
            tick=lambda: sender.put(r3, encode_state(_state("r3", next(seq)))),
        )
        a.publish_state(_state("r1", 1))  # own States are skipped
        with lock:
            before = len(got)
            assert all(s.pos == (1.0, 2.0) and s.vel == (0.1, -0.2) for s in got)

        good = {"id": "r3", "seq": 1, "t_ns": 1, "pos": [0.0, 0.0], "vel": [0.0, 0.0]}
        hostile = [
            (r3, b"\xc1\x00garbage", Reason.MSGPACK),
            (r3, msgpack.packb({**good, "pos": [math.nan, 0.0]}), Reason.NON_FINITE),
            (
                state_key(PREFIX, "zz"),
                msgpack.packb({**good, "id": "zz"}),
                Reason.UNKNOWN_ROBOT,
            ),
            (r3, msgpack.packb({**good, "id": "r2"}), KEY_MISMATCH),
            (r3, msgpack.packb([1, 2, 3]), Reason.NOT_MAP),
        ]
        for key, payload, _ in hostile:
            sender.put(key, payload)
        expected = {str(reason): 1 for _, _, reason in hostile}
        assert _wait(lambda: a.drops() == expected), a.drops()
        time.sleep(0.05)  # anything late would show up in got
        with lock:
            assert len(got) == before
            assert all(s.id in {"r2", "r3"} for s in got)
            assert [s.seq for s in got if s.id == "r2"] == sorted(
                s.seq for s in got if s.id == "r2"
            )
        assert a.accepted == before
        with pytest.raises(ValueError):
            b.publish_state(_state("r3", 1))
    finally:
        if raw is not None:
            raw.close()  # type: ignore[no-untyped-call]
        b.close()
        a.close()


def test_polled_poses_wait_in_a_ring_until_drained(pair: tuple[Bus, Bus]) -> None:
    """Bus.poll_states: nothing runs until drain(); drain() hands every waiting pose to
    the callback on the caller's thread, oldest first; past its capacity the ring keeps
    the newest (the checks are subscribe_states's own code, tested above)."""
    a, b = pair
    got: list[tuple[State, threading.Thread]] = []
    poll = a.poll_states(lambda s: got.append((s, threading.current_thread())), IDS, capacity=8)
    seq = iter(range(1, 1_000_000))
    # until the subscription has reached B (the first puts may go nowhere)
    assert _wait(
        lambda: poll.drain() > 0,
        tick=lambda: b.publish_state(_state("r2", next(seq)), pose=True),
    )
    got.clear()
    first = next(seq)
    for n in range(first, first + 20):
        b.publish_state(_state("r2", n), pose=True)
    b.publish_state(_state("r2", 10**6))  # a State, not a pose: not this subscription's
    a.publish_state(_state("r1", 1), pose=True)  # own poses are skipped
    time.sleep(0.3)
    assert got == []  # nothing without a drain
    assert poll.drain() == 8
    assert [s.seq for s, _ in got] == list(range(first + 12, first + 20))  # the newest 8
    assert all(t is threading.current_thread() for _, t in got)
    assert poll.drain() == 0


def test_robots_sharing_a_session_hear_each_other_inside_the_process(endpoint: str) -> None:
    """Two robots' buses on one session (several agents in one process): States, polled
    poses, pings and liveliness reach the other robot of the process, a robot's own are
    still skipped, and closing a bus leaves the shared session to its owner."""
    session = zenoh.open(_config(listen=(endpoint,)))
    r1 = Bus(PREFIX, "r1", None, session=session)
    r2 = Bus(PREFIX, "r2", None, session=session)
    got: list[State] = []
    alive: list[tuple[str, bool]] = []
    try:
        r1.open()
        r2.open()
        r1.subscribe_states(got.append, IDS)
        r1.subscribe_alive(lambda rid, up: alive.append((rid, up)))
        poses: list[State] = []
        poll = r1.poll_states(poses.append, IDS, capacity=16)
        seq = iter(range(1, 1_000_000))
        assert _wait(lambda: bool(got), tick=lambda: r2.publish_state(_state("r2", next(seq))))
        r1.publish_state(_state("r1", 1))
        r2.publish_state(_state("r2", 10**6), pose=True)
        r1.publish_state(_state("r1", 2), pose=True)
        assert _wait(lambda: poll.drain() > 0 or bool(poses))
        time.sleep(0.05)
        poll.drain()
        assert {s.id for s in got} == {"r2"} and [(s.id, s.seq) for s in poses] == [("r2", 10**6)]
        sample = r1.ping("r2", 1.0)
        assert sample is not None and sample[0] > 0
        assert ("r2", True) in alive
        r2.close()
        assert _wait(lambda: ("r2", False) in alive)
        assert r1.ping("r2", 0.3) is None
        session.put(f"{PREFIX}/still-open", b"")  # r2's close left the session open
    finally:
        r2.close()
        r1.close()
        session.close()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------- ping


def test_ping_delay_positive_offset_bounded_by_delay(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    # The queryable's declaration has to reach A first.
    assert _wait(lambda: a.ping("r2", 0.5) is not None)
    samples = [a.ping("r2", 1.0) for _ in range(30)]
    assert all(s is not None for s in samples)
    delays = [s[0] for s in samples if s is not None]
    offsets = [s[1] for s in samples if s is not None]
    print(
        f"\nping r1->r2: delay p50 {statistics.median(delays) / 1e3:.1f} us, "
        f"max {max(delays) / 1e3:.1f} us; offset p50 {statistics.median(offsets) / 1e3:.1f} us, "
        f"max |offset| {max(map(abs, offsets)) / 1e3:.1f} us"
    )
    assert all(d > 0 for d in delays)
    # One clock for both ends: offset = (forward - backward one-way delay) / 2, so
    # |offset| <= delay for every exchange, whatever the scheduler does.
    assert all(abs(o) <= d for o, d in zip(offsets, delays, strict=True))
    # Typical loopback figures (DESIGN.md: ~0.15 ms one way); 2 ms leaves room for CI.
    assert statistics.median(delays) < 2e6
    assert abs(statistics.median(offsets)) < 1e6
    assert b.ping("r1", 1.0) is not None  # both ways


def test_ping_unknown_peer_times_out(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    t0 = time.monotonic()
    assert a.ping("nobody", 0.3) is None
    assert time.monotonic() - t0 < 1.5


# ------------------------------------------------------------- liveliness


def test_liveliness_shows_peer_and_its_disappearance(endpoint: str) -> None:
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_alive(rid: str, alive: bool) -> None:
        with lock:
            events.append((rid, alive))

    def seen(event: tuple[str, bool]) -> bool:
        with lock:
            return event in events

    a = Bus(PREFIX, "r1", _config(listen=(endpoint,)))
    b = Bus(PREFIX, "r2", _config(connect=(endpoint,)))
    try:
        a.open()
        b.open()
        assert _wait(lambda: a.alive_peers(0.5) == {"r2"})
        a.subscribe_alive(on_alive)  # history: r2 is reported at once
        assert _wait(lambda: seen(("r2", True)))
        assert b.alive_peers(0.5) == {"r1"}
        b.close()
        assert _wait(lambda: seen(("r2", False)))
        assert a.alive_peers(0.5) == set()
        with lock:
            assert all(rid == "r2" for rid, _ in events)
    finally:
        b.close()
        a.close()
    assert not a.is_open and not b.is_open
