"""fleet.recording.replay over real Zenoh sessions on loopback and real MCAP files.

Recordings are made by the real :class:`~fleet.recording.recorder.Recorder` (listening to a
publisher session), or written with :class:`~fleet.recording.mcap_sink.McapSink` in the same
layout when a test needs log times it chooses; what a file holds is read back with the
``mcap`` library's own reader, not with the code under test. A listener session
(listening on a free port, scouting off) takes everything the replayer (connected to
it) publishes. Timing is checked only at the scale of a recording's span (within 20 %
+ 50 ms), never at the scale of single messages, so a busy machine does not fail it.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from fleet.analysis.formation import ring_config
from fleet.config import FleetConfig
from fleet.errors import ConfigError
from fleet.net.bus import isolated_config
from fleet.net.messages import State, diag_key, encode_state, pose_key, state_key
from fleet.ops.launch import free_port
from fleet.recording.mcap_layout import JSON, MSGPACK, RAW_PREFIX, json_bytes, schema_for_key
from fleet.recording.mcap_read import McapScan, ReplayError, inspect_recording
from fleet.recording.mcap_sink import Compression, McapSink
from fleet.recording.recorder import Recorder, fleet_metadata
from fleet.recording.replay import DECLARE_SETTLE_S, Replayer, ReplayStats

T0 = 1_800_000_000 * 10**9  # log times of the synthetic recordings start here (ns)
MS = 1_000_000


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def _cfg(n: int = 3, name: str = "replaytest") -> FleetConfig:
    return ring_config(n, name=name, rate_hz=50.0)


def _tolerance(span_s: float) -> float:
    return 0.2 * span_s + 0.05


class Listener:
    """A session listening on ``endpoint`` that keeps every sample it hears:
    ``(perf_counter at receipt, key, payload)``."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.got: list[tuple[float, str, bytes]] = []
        self.cond = threading.Condition()
        self.on_count: Callable[[int], None] | None = None
        self.session = zenoh.open(isolated_config([endpoint], []))
        self.sub = self.session.declare_subscriber(
            "**", zenoh.handlers.Callback(self._on_sample, indirect=False))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        with self.cond:
            self.got.append((t, str(sample.key_expr), sample.payload.to_bytes()))
            n = len(self.got)
            self.cond.notify_all()
        if self.on_count is not None:
            self.on_count(n)

    def wait_for(self, n: int, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.got) >= n, timeout_s)

    def count(self) -> int:
        with self.cond:
            return len(self.got)

    def samples(self) -> list[tuple[float, str, bytes]]:
        with self.cond:
            return list(self.got)

    def close(self) -> None:
        self.sub.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def listener() -> Iterator[Listener]:
    lst = Listener(_endpoint())
    try:
        yield lst
    finally:
        lst.close()


def _replayer(path: Path, lst: Listener, **kw: object) -> Replayer:
    return Replayer(path, isolated_config([], [lst.endpoint]), wait_for_subscribers_s=5.0,
                    **kw)  # type: ignore[arg-type]


def _raw_messages(path: Path) -> list[tuple[str, bytes, int]]:
    """``(key, bytes, log_time)`` of every raw/ message, in log-time order, as the mcap
    library reads them."""
    out = []
    with open(path, "rb") as f:
        for _schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic.startswith(RAW_PREFIX):
                out.append((ch.topic[len(RAW_PREFIX):], msg.data, msg.log_time))
    return out


def _readable_raw(path: Path) -> list[tuple[str, bytes, int]]:
    """The raw/ messages the mcap library's stream reader gets from a torn file before
    it gives up (it reads whole chunks only)."""
    channels: dict[int, str] = {}
    out = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and channels[rec.channel_id].startswith(RAW_PREFIX):
                    out.append((channels[rec.channel_id][len(RAW_PREFIX):], rec.data,
                                rec.log_time))
        except Exception:  # a torn stream fails in several ways; what came before counts
            pass
    return out


def _state_bytes(rid: str, seq: int, t_ns: int) -> bytes:
    return encode_state(State(rid, seq, t_ns, (0.01 * seq, 0.5), (0.1, 0.0)))


def _synthetic(
    cfg: FleetConfig,
    seconds: float,
    *,
    hz: float = 50.0,
    diag_hz: float = 0.0,
    stagger: bool = True,
) -> list[tuple[str, int, bytes]]:
    """States of every robot at ``hz`` for ``seconds`` (tick phases staggered, so no two
    log times are equal), and a diag per robot at ``diag_hz``: ``(key, log_ns, bytes)``."""
    out = []
    n = len(cfg.robot_ids)
    period = round(1e9 / hz)
    for k in range(round(seconds * hz)):
        for j, rid in enumerate(cfg.robot_ids):
            lt = T0 + k * period + (j * period // n if stagger else 0) + 1000 * j
            out.append((state_key(cfg.key_prefix, rid), lt, _state_bytes(rid, k + 1, lt)))
    if diag_hz:
        dperiod = round(1e9 / diag_hz)
        for k in range(round(seconds * diag_hz)):
            for j, rid in enumerate(cfg.robot_ids):
                lt = T0 + k * dperiod + 7 * MS + 1000 * j
                body = msgpack.packb({"id": rid, "seq": k + 1, "t_ns": lt, "loop": {}})
                out.append((diag_key(cfg.key_prefix, rid), lt, body))
    out.sort(key=lambda m: m[1])
    return out


def _write(
    path: Path,
    cfg: FleetConfig | None,
    msgs: Sequence[tuple[str, int, bytes]],
    *,
    compression: Compression = "zstd",
    flush_every: int = 0,
    raw: bool = True,
    finish: bool = True,
) -> None:
    """A recording in the recorder's layout (json + raw channel per key), written with
    McapSink in the order given; ``flush_every`` closes a chunk every so many messages."""
    sink = McapSink(path, compression=compression,
                    metadata=fleet_metadata(cfg) if cfg is not None else None)
    for i, (key, lt, payload) in enumerate(msgs):
        obj = msgpack.unpackb(payload)
        pub, seq = obj.get("t_ns", lt), obj.get("seq", 0)
        sink.write(sink.channel(key, JSON, schema_for_key(key)), lt, pub, seq, json_bytes(obj))
        if raw:
            sink.write(sink.channel(RAW_PREFIX + key, MSGPACK, None), lt, pub, seq, payload)
        if flush_every and (i + 1) % flush_every == 0:
            sink.flush()
    sink.flush()
    on_disk = path.read_bytes()  # what a recorder killed now would leave
    sink.close({"recorder": {"drops": 0}})
    if not finish:
        path.write_bytes(on_disk)


def _check_span(got: Sequence[tuple[float, str, bytes]],
                expected: Sequence[tuple[str, bytes, int]], rate: float) -> None:
    """The received span, and the arrival of the middle message, against the recording's
    log times divided by ``rate``."""
    rec_span = (expected[-1][2] - expected[0][2]) / 1e9 / rate
    recv_span = got[-1][0] - got[0][0]
    assert abs(recv_span - rec_span) <= _tolerance(rec_span), (recv_span, rec_span)
    mid = len(expected) // 2
    rec_mid = (expected[mid][2] - expected[0][2]) / 1e9 / rate
    recv_mid = got[mid][0] - got[0][0]
    assert abs(recv_mid - rec_mid) <= _tolerance(rec_span), (recv_mid, rec_mid)


def _record_with_recorder(path: Path, cfg: FleetConfig, seconds: float) -> int:
    """Record ``seconds`` of States (every robot at 50 Hz, a pose every 5th tick) with the
    real Recorder listening to a publisher session; returns how many were published."""
    ep = _endpoint()
    pub_session = zenoh.open(isolated_config([ep], []))
    rec: Recorder | None = None
    publishers: list[zenoh.Publisher] = []
    published = 0
    try:
        states = {rid: pub_session.declare_publisher(state_key(cfg.key_prefix, rid))
                  for rid in cfg.robot_ids}
        poses = {rid: pub_session.declare_publisher(pose_key(cfg.key_prefix, rid))
                 for rid in cfg.robot_ids}
        publishers = [*states.values(), *poses.values()]
        rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [ep]), path).start()
        deadline = time.monotonic() + 10
        while not all(p.matching_status for p in publishers):
            assert time.monotonic() < deadline, "the recorder never subscribed"
            time.sleep(0.01)
        # A put right after declare_publisher is sometimes lost under load although
        # matching_status is true (seen 1 run in 5 with the CPUs busy): let the
        # declarations settle, as the replayer does (fleet.recording.replay.DECLARE_SETTLE_S).
        time.sleep(DECLARE_SETTLE_S)
        start = time.monotonic()
        for k in range(round(seconds * 50)):
            for rid in cfg.robot_ids:
                payload = _state_bytes(rid, k + 1, time.time_ns())
                states[rid].put(payload)
                published += 1
                if k % 5 == 0:
                    poses[rid].put(payload)
                    published += 1
            time.sleep(max(0.0, start + (k + 1) * 0.02 - time.monotonic()))
        deadline = time.monotonic() + 10
        while rec.stats.received < published and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        if rec is not None:
            rec.stop()
        for p in publishers:
            p.undeclare()  # type: ignore[no-untyped-call]
        pub_session.close()  # type: ignore[no-untyped-call]
    return published


# -- the replay itself ---------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_a_recorder_file_is_replayed_byte_identical_with_its_timing(
    tmp_path: Path, listener: Listener
) -> None:
    cfg = _cfg(3)
    path = tmp_path / "run.mcap"
    published = _record_with_recorder(path, cfg, 1.0)
    expected = _raw_messages(path)
    assert len(expected) == published

    stats = _replayer(path, listener).run(threading.Event())
    assert listener.wait_for(len(expected), 10)
    got = listener.samples()
    assert len(got) == len(expected)
    # Every message on its key, byte for byte, in the recording's order per key.
    for key in {k for k, _d, _t in expected}:
        assert [d for _t, k, d in got if k == key] == [d for k, d, _t in expected if k == key]
    _check_span(got, expected, 1.0)
    assert stats.messages == len(expected)
    assert stats.per_key == {k: sum(1 for e in expected if e[0] == k) for k, _d, _t in expected}
    assert stats.loops == 1 and not stats.stopped and not stats.truncated
    assert stats.error_p50_ms is not None and stats.error_max_ms is not None
    assert 0 <= stats.error_p50_ms <= stats.error_max_ms


@pytest.mark.timeout(60)
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_rate_scales_the_timeline_for_every_compression(
    tmp_path: Path, listener: Listener, compression: Compression
) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 2.0, diag_hz=2.0), compression=compression,
           flush_every=40)
    expected = _raw_messages(path)
    stats = _replayer(path, listener, rate=4.0).run(threading.Event())
    assert listener.wait_for(len(expected), 10)
    got = listener.samples()
    assert [(k, d) for _t, k, d in got] == [(k, d) for k, d, _t in expected]
    _check_span(got, expected, 4.0)
    assert stats.duration_s == pytest.approx(0.5, abs=_tolerance(0.5))


@pytest.mark.timeout(30)
def test_start_offset_skips_the_first_seconds(tmp_path: Path, listener: Listener) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 2.0), flush_every=25)
    everything = _raw_messages(path)
    cut = everything[0][2] + 1_200 * MS
    expected = [m for m in everything if m[2] >= cut]
    seen: list[float] = []
    _replayer(path, listener, rate=4.0, start_offset_s=1.2).run(
        threading.Event(), lambda pos, total: seen.append(pos))
    assert listener.wait_for(len(expected), 10)
    assert not listener.wait_for(len(expected) + 1, 0.2)
    got = listener.samples()
    assert [(k, d) for _t, k, d in got] == [(k, d) for k, d, _t in expected]
    _check_span(got, expected, 4.0)
    # The first message after the offset goes out at once, not 1.2 s / 4 later.
    assert seen and seen[0] == pytest.approx(1.2, abs=0.05)


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("kw", "want"),
    [
        ({"topics": ["fleet/replaytest/r1/state"]}, {"fleet/replaytest/r1/state"}),
        ({"topics": ["raw/fleet/replaytest/r2/diag", "fleet/replaytest/r1/diag"]},
         {"fleet/replaytest/r2/diag", "fleet/replaytest/r1/diag"}),
        ({"regex": r"/diag$"}, {"fleet/replaytest/r1/diag", "fleet/replaytest/r2/diag"}),
        ({"exclude": r"r1/"}, {"fleet/replaytest/r2/state", "fleet/replaytest/r2/diag"}),
        ({"regex": "state", "exclude": "r2"}, {"fleet/replaytest/r1/state"}),
    ],
)
def test_key_filters_pick_what_is_published(
    tmp_path: Path, listener: Listener, kw: dict[str, object], want: set[str]
) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 1.0, diag_hz=5.0))
    expected = [m for m in _raw_messages(path) if m[0] in want]
    stats = _replayer(path, listener, rate=10.0, **kw).run(threading.Event())
    assert listener.wait_for(len(expected), 10)
    assert not listener.wait_for(len(expected) + 1, 0.2)
    got = listener.samples()
    assert [(k, d) for _t, k, d in got] == [(k, d) for k, d, _t in expected]
    assert set(stats.per_key) == want


@pytest.mark.timeout(30)
def test_filters_that_match_nothing_name_the_recorded_keys(tmp_path: Path) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 0.2))
    with pytest.raises(ReplayError, match=r"no recorded key passes the regex 'nothing'.*"
                       r"fleet/replaytest/r1/state") as err:
        Replayer(path, isolated_config([], []), regex="nothing")
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.timeout(30)
def test_loop_plays_the_file_again(tmp_path: Path, listener: Listener) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 0.4), flush_every=10)
    expected = _raw_messages(path)
    n = len(expected)
    stop = threading.Event()
    # Stop a few messages into the third pass: two passes are complete then.
    listener.on_count = lambda count: stop.set() if count >= 2 * n + 3 else None
    stats = _replayer(path, listener, rate=2.0, loop=True).run(stop)
    assert listener.wait_for(2 * n + 3, 10)
    got = listener.samples()
    once = [(k, d) for k, d, _t in expected]
    assert [(k, d) for _t, k, d in got[:n]] == once
    assert [(k, d) for _t, k, d in got[n:2 * n]] == once
    assert stats.loops >= 2 and stats.stopped
    # The second pass follows the first: two spans, not one, end to end.
    rec_span = (expected[-1][2] - expected[0][2]) / 1e9 / 2.0
    assert got[2 * n - 1][0] - got[0][0] == pytest.approx(2 * rec_span,
                                                          abs=_tolerance(2 * rec_span))


@pytest.mark.timeout(30)
def test_pause_stops_the_clock_and_resume_goes_on_from_there(
    tmp_path: Path, listener: Listener
) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 1.0), flush_every=10)
    expected = _raw_messages(path)
    n = len(expected)
    rp = _replayer(path, listener, start_paused=True)
    stop = threading.Event()
    result: list[ReplayStats] = []
    thread = threading.Thread(target=lambda: result.append(rp.run(stop)), daemon=True)
    thread.start()
    try:
        assert not listener.wait_for(1, 0.5), "published while paused from the start"
        assert rp.paused
        rp.resume()
        assert listener.wait_for(10, 5)
        assert rp.toggle_pause() is True
        paused_at = time.perf_counter()
        at_pause = listener.count()
        assert not listener.wait_for(at_pause + 3, 0.2)  # what was in flight has landed
        settled = listener.count()
        assert not listener.wait_for(settled + 1, 0.6), "published while paused"
        assert settled < n
        assert rp.toggle_pause() is False
        paused_for = time.perf_counter() - paused_at
        assert listener.wait_for(n, 5)
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive()
    got = listener.samples()
    assert [(k, d) for _t, k, d in got] == [(k, d) for k, d, _t in expected]
    # Messages after the pause keep their spacing: the whole span is the recording's
    # plus the pause, and nothing was dumped at once on resume.
    rec_span = (expected[-1][2] - expected[0][2]) / 1e9
    assert got[-1][0] - got[0][0] == pytest.approx(rec_span + paused_for,
                                                   abs=_tolerance(rec_span))
    after = got[settled][0] - got[settled - 1][0]
    assert after >= paused_for - 0.1
    assert result[0].messages == n
    assert result[0].paused_s >= paused_for - 0.05


@pytest.mark.timeout(30)
def test_a_file_whose_summary_does_not_repeat_its_channels_is_replayed(
    tmp_path: Path, listener: Listener
) -> None:
    """The channel records are then only in the chunks (the official writer with
    repeat_channels=False): every chunk is read for them."""
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    msgs = _synthetic(cfg, 1.0, diag_hz=5.0)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096, repeat_channels=False)
        w.start()
        ids: dict[str, int] = {}
        for key, lt, payload in msgs:
            if key not in ids:
                ids[key] = w.register_channel(RAW_PREFIX + key, MSGPACK, 0)
            w.add_message(ids[key], lt, payload, lt, 0)
        w.finish()
    stats = _replayer(path, listener, rate=10.0).run(threading.Event())
    assert listener.wait_for(len(msgs), 10)
    assert [(k, d) for _t, k, d in listener.samples()] == [(k, d) for k, _lt, d in msgs]
    assert stats.messages == len(msgs) and not stats.truncated


# -- torn, damaged and wrong files ---------------------------------------------------------


@pytest.mark.timeout(60)
def test_a_recorder_killed_with_sigkill_replays_what_it_wrote(
    tmp_path: Path, listener: Listener
) -> None:
    cfg = _cfg(2, name="killtest")
    path = tmp_path / "killed.mcap"
    ep = _endpoint()
    script = textwrap.dedent(
        """
        import sys, time
        from fleet.net.bus import isolated_config
        from fleet.analysis.formation import ring_config
        from fleet.recording.recorder import Recorder
        cfg = ring_config(2, name="killtest", rate_hz=50.0)
        Recorder(cfg, isolated_config([], [sys.argv[1]]), sys.argv[2]).start()
        print("recording", flush=True)
        time.sleep(120)
        """
    )
    pub_session = zenoh.open(isolated_config([ep], []))
    proc = subprocess.Popen([sys.executable, "-c", script, ep, str(path)],
                            stdout=subprocess.PIPE, text=True)
    publishers = []
    sent: dict[str, list[bytes]] = {}
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "recording"
        publishers = [pub_session.declare_publisher(state_key(cfg.key_prefix, r))
                      for r in cfg.robot_ids]
        deadline = time.monotonic() + 15
        while not all(p.matching_status for p in publishers):
            assert time.monotonic() < deadline, "the recorder never subscribed"
            time.sleep(0.01)
        time.sleep(DECLARE_SETTLE_S)  # as in _record_with_recorder
        start = time.monotonic()
        for k in range(125):  # 2.5 s at 50 Hz: two chunks closed, the third open
            for rid, pub in zip(cfg.robot_ids, publishers, strict=True):
                payload = _state_bytes(rid, k + 1, time.time_ns())
                pub.put(payload)
                sent.setdefault(state_key(cfg.key_prefix, rid), []).append(payload)
            time.sleep(max(0.0, start + (k + 1) * 0.02 - time.monotonic()))
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
        for p in publishers:
            p.undeclare()  # type: ignore[no-untyped-call]
        pub_session.close()  # type: ignore[no-untyped-call]

    info = inspect_recording(path)
    assert info.truncated and not info.indexed
    readable = _readable_raw(path)
    assert len(readable) >= 2 * 40  # at least the first second's chunk
    stats = _replayer(path, listener, rate=10.0).run(threading.Event())
    assert listener.wait_for(stats.messages, 10)
    got = listener.samples()
    assert stats.truncated and stats.messages == len(got) >= len(readable)
    assert {(k, d) for _t, k, d in got} >= {(k, d) for k, d, _t in readable}
    for key, payloads in sent.items():
        mine = [d for _t, k, d in got if k == key]
        assert mine == payloads[:len(mine)]  # the first ones, in order, byte for byte
        assert len(mine) < len(payloads)  # the open chunk died with the recorder


@pytest.mark.timeout(30)
def test_a_file_cut_short_replays_its_readable_part(tmp_path: Path, listener: Listener) -> None:
    cfg = _cfg(2)
    full = tmp_path / "full.mcap"
    _write(full, cfg, _synthetic(cfg, 1.0, diag_hz=5.0), flush_every=30)
    everything = _raw_messages(full)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])
    readable = _readable_raw(cut)
    assert 0 < len(readable) < len(everything)

    rp = _replayer(cut, listener, rate=10.0)
    assert rp.info.truncated
    stats = rp.run(threading.Event())
    assert listener.wait_for(stats.messages, 10)
    got = [(k, d) for _t, k, d in listener.samples()]
    # What the library reads is replayed, and what is replayed is the start of the file.
    assert set(got) >= {(k, d) for k, d, _t in readable}
    assert got == [(k, d) for k, d, _t in everything[: len(got)]]
    assert len(got) < len(everything) and stats.truncated


def test_a_file_without_its_summary_is_read_in_the_same_order(tmp_path: Path) -> None:
    """Chunks overlap in time and messages are out of order inside them; the reader's
    order is the mcap library's log-time order, with or without the summary."""
    cfg = _cfg(3)
    order = _synthetic(cfg, 1.0, diag_hz=3.0)
    for i in range(19, len(order) - 1, 20):
        order[i], order[i + 1] = order[i + 1], order[i]  # neighbouring chunks overlap
    for i in range(0, len(order), 20):
        order[i:i + 20] = reversed(order[i:i + 20])  # and each is out of order inside
    full = tmp_path / "full.mcap"
    _write(full, cfg, order, flush_every=20)
    reference = _raw_messages(full)
    assert [t for _k, _d, t in reference] == sorted(m[1] for m in order)
    data = full.read_bytes()
    summary_start = int.from_bytes(data[-8 - 29 + 9: -8 - 29 + 17], "little")
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(data[:summary_start])
    for path, indexed in ((full, True), (bare, False)):
        info = inspect_recording(path)
        assert info.indexed is indexed and not info.truncated
        with McapScan(info, lambda ch: ch.raw_key is not None) as reader:
            mine = [(ch.topic[len(RAW_PREFIX):], m.data, m.log_time)
                    for ch, m in reader.messages()]
        assert mine == reference


@pytest.mark.timeout(10)
@pytest.mark.parametrize("compression", ["zstd", "lz4"])
@pytest.mark.parametrize("indexed", [True, False])
@pytest.mark.parametrize("where", ["records", "fields"])
def test_a_damaged_chunk_is_skipped_and_the_rest_read(
    tmp_path: Path, compression: Compression, indexed: bool, where: str
) -> None:
    cfg = _cfg(3)
    full = tmp_path / "full.mcap"
    _write(full, cfg, _synthetic(cfg, 2.0), compression=compression, flush_every=50)
    everything = _raw_messages(full)
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[len(chunks) // 2]
    data = bytearray(full.read_bytes())
    if where == "records":  # garbage inside its compressed records
        at = chunk.chunk_start_offset + chunk.chunk_length // 2
        data[at:at + 40] = b"\xff" * 40
    else:  # its compression name's length: the record's fields no longer add up
        at = chunk.chunk_start_offset + 9 + 28
        data[at:at + 4] = b"\xff" * 4
    if not indexed:
        summary_start = int.from_bytes(data[-8 - 29 + 9: -8 - 29 + 17], "little")
        data = data[:summary_start]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    info = inspect_recording(bad)
    assert info.indexed is indexed
    with McapScan(info, lambda ch: ch.raw_key is not None) as reader:
        got = [(ch.topic[len(RAW_PREFIX):], m.data) for ch, m in reader.messages()]
        assert reader.truncated and reader.read_error is not None
        assert f"the chunk at byte {chunk.chunk_start_offset} " in reader.read_error
    want = [(k, d) for k, d, _t in everything]
    assert 0 < len(got) < len(want) - 10
    assert got[0] == want[0] and got[-1] == want[-1]  # before and after the damage
    assert set(got) < set(want)


@pytest.mark.timeout(10)
@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"log line one\nlog line two\n", "not an MCAP file"),
        (b"", "not an MCAP file"),
        (None, "cannot read"),
    ],
)
def test_a_file_that_is_not_a_recording_gives_one_line(
    tmp_path: Path, content: bytes | None, match: str
) -> None:
    path = tmp_path / "run.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ReplayError, match=match) as err:
        Replayer(path, isolated_config([], []))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.timeout(10)
@pytest.mark.parametrize("finish", [True, False])
def test_a_recording_without_raw_channels_says_what_to_do(tmp_path: Path, finish: bool) -> None:
    cfg = _cfg(2)
    path = tmp_path / "json_only.mcap"
    _write(path, cfg, _synthetic(cfg, 0.5), raw=False, flush_every=10, finish=finish)
    with pytest.raises(ReplayError, match=r"raw/ channels.*fleet record") as err:
        Replayer(path, isolated_config([], []))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.timeout(10)
def test_a_recording_torn_before_its_first_chunk_holds_nothing(tmp_path: Path) -> None:
    path = tmp_path / "torn.mcap"
    _write(path, _cfg(2), [], finish=False)
    with pytest.raises(ReplayError, match="holds no messages"):
        Replayer(path, isolated_config([], []))


@pytest.mark.timeout(10)
@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        ({"rate": 0.0}, ConfigError, "rate: 0.0: must be a positive number"),
        ({"rate": float("nan")}, ConfigError, "rate"),
        ({"start_offset_s": -1.0}, ConfigError, "start offset"),
        ({"regex": "("}, ConfigError, "regex: \\(: not a regular expression"),
        ({"exclude": "[a"}, ConfigError, "exclude regex"),
        ({"start_offset_s": 5.0}, ReplayError, "past the end of the 1.0 s recording"),
    ],
)
def test_impossible_options_are_refused(
    tmp_path: Path, kw: dict[str, object], error: type[Exception], match: str
) -> None:
    cfg = _cfg(2)
    path = tmp_path / "run.mcap"
    _write(path, cfg, _synthetic(cfg, 1.02))
    with pytest.raises(error, match=match):
        Replayer(path, isolated_config([], []), **kw)  # type: ignore[arg-type]
