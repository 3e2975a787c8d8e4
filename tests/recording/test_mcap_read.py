"""fleet.recording.mcap_read on files written by the official ``mcap`` writer in every layout
it can produce, on torn, damaged and out-of-order files, and on files of other software.

The variant files hold what a fleet recording holds (json channels with the fleet's
schemas and their ``raw/`` msgpack twins, ``/poses``, metadata first and last, an
attachment) in the order the recorder writes it: log times never go back, and a key's
json and raw messages share theirs. Every variant must read as exactly the messages
written, in that order.
"""

from __future__ import annotations

import io
import itertools
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from fleet.analysis.formation import ring_config
from fleet.control.control_step import ControlCore, TickInput
from fleet.net.bus import isolated_config
from fleet.net.messages import State, encode_state, state_key
from fleet.recording.agent_log import AgentLog, agent_metadata
from fleet.recording.mcap_layout import JSON, MSGPACK, RAW_PREFIX, SCHEMAS, json_bytes
from fleet.recording.mcap_read import McapScan, ReplayError, inspect_recording, summary_of
from fleet.recording.mcap_sink import McapSink
from fleet.recording.recorder import fleet_metadata
from fleet.recording.replay import Replayer
from fleet.recording.replay_check import check_log
from fleet.recording.run_summary import summarize_recording

T0 = 1_800_000_000 * 10**9
MS = 1_000_000
PREFIX = "fleet/mcaptest"
ROBOTS = ("r1", "r2", "r3")
LATE_ROBOT = "r3"  # its channels are registered only after a few chunks
LATE_TICK = 30
TICKS = 100  # 2 s at 50 Hz

Written = list[tuple[str, int, bytes]]  # (topic, log time, bytes) in write order

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
INDEXES = {
    "all": IndexType.ALL,
    "chunk": IndexType.CHUNK,  # no message index, no metadata index
    "message": IndexType.MESSAGE | IndexType.METADATA | IndexType.ATTACHMENT,
    "none": IndexType.NONE,
}


@dataclass(frozen=True)
class Variant:
    """One way of laying out the same messages (mcap.writer.Writer's options)."""

    chunked: bool
    compression: str
    repeat_schemas: bool
    repeat_channels: bool
    indexes: str
    statistics: bool
    summary_offsets: bool
    crcs: bool

    @property
    def name(self) -> str:
        return "-".join([
            f"chunked_{self.compression}" if self.chunked else "unchunked",
            "rsch" if self.repeat_schemas else "no_rsch",
            "rch" if self.repeat_channels else "no_rch",
            f"idx_{self.indexes}",
            "stats" if self.statistics else "no_stats",
            "sumoff" if self.summary_offsets else "no_sumoff",
            "crc" if self.crcs else "no_crc",
        ])

    @property
    def has_summary(self) -> bool:
        return (self.repeat_schemas or self.repeat_channels or self.statistics
                or self.indexes != "none")


def _variants() -> Iterator[Variant]:
    flags = list(itertools.product([True, False], repeat=5))
    for compression, indexes in itertools.product(COMPRESSIONS, INDEXES):
        for rsch, rch, stats, sumoff, crcs in flags:
            yield Variant(True, compression, rsch, rch, indexes, stats, sumoff, crcs)
    for indexes in ("all", "none"):  # no chunks: nothing for chunk or message indexes
        for rsch, rch, stats, sumoff, crcs in flags:
            yield Variant(False, "none", rsch, rch, indexes, stats, sumoff, crcs)


VARIANTS = list(_variants())


def _schema_data(name: str) -> bytes:
    return json.dumps(SCHEMAS[name]).encode()


def _state(rid: str, k: int, lt: int) -> bytes:
    return encode_state(State(rid, k + 1, lt, (0.01 * k, 0.5), (0.1, 0.0)))


def _write_variant(out: io.BufferedIOBase | io.BytesIO, v: Variant,
                   ticks: int = TICKS) -> Written:
    """The fleet-like messages in layout ``v``; returns them as written."""
    w = Writer(out, chunk_size=2048, compression=COMPRESSIONS[v.compression],
               index_types=INDEXES[v.indexes], repeat_channels=v.repeat_channels,
               repeat_schemas=v.repeat_schemas, use_chunking=v.chunked,
               use_statistics=v.statistics, use_summary_offsets=v.summary_offsets,
               enable_crcs=v.crcs)
    w.start(library="test_mcap_read")
    w.add_metadata("fleet", {"prefix": PREFIX, "robots": json.dumps(ROBOTS)})
    state_schema = w.register_schema("omnifleet.State", "jsonschema",
                                     _schema_data("omnifleet.State"))
    poses_schema = w.register_schema("foxglove.PosesInFrame", "jsonschema",
                                     _schema_data("foxglove.PosesInFrame"))
    poses = w.register_channel("/poses", JSON, poses_schema)
    channels: dict[str, tuple[int, int]] = {}
    written: Written = []
    for k in range(ticks):
        for j, rid in enumerate(ROBOTS):
            if rid == LATE_ROBOT and k < LATE_TICK:
                continue
            key = state_key(PREFIX, rid)
            if rid not in channels:
                channels[rid] = (w.register_channel(key, JSON, state_schema),
                                 w.register_channel(RAW_PREFIX + key, MSGPACK, 0))
            lt = T0 + k * 20 * MS + j * 6 * MS
            raw = _state(rid, k, lt)
            as_json = json_bytes(msgpack.unpackb(raw))
            for cid, topic, data in ((channels[rid][0], key, as_json),
                                     (channels[rid][1], RAW_PREFIX + key, raw)):
                w.add_message(cid, lt, data, lt - 1000, k + 1)
                written.append((topic, lt, data))
        if k % 5 == 0:
            lt = T0 + k * 20 * MS + 19 * MS
            data = json_bytes({"frame_id": "world", "poses": [], "k": k})
            w.add_message(poses, lt, data, lt, k)
            written.append(("/poses", lt, data))
        if k == TICKS // 2:
            w.add_attachment(T0, T0 + k * 20 * MS, "note.txt", "text/plain", b"half way")
    w.add_metadata("recorder", {"drops": "0", "received": str(len(written))})
    w.finish()
    return written


def _read(path: Path) -> tuple[Written, McapScan]:
    scan = McapScan(path)
    got = [(ch.topic, m.log_time, m.data) for ch, m in scan.messages()]
    return got, scan


@pytest.mark.parametrize("variant", VARIANTS, ids=[v.name for v in VARIANTS])
def test_every_layout_reads_the_same_messages_in_log_time_order(
    tmp_path: Path, variant: Variant
) -> None:
    path = tmp_path / "run.mcap"
    with open(path, "wb") as f:
        written = _write_variant(f, variant)
    info = inspect_recording(path)
    assert info.indexed is (variant.chunked and variant.indexes in ("all", "chunk"))
    assert not info.truncated
    got, scan = _read(path)
    assert got == written
    assert not scan.truncated and scan.read_error is None
    assert scan.metadata_text["fleet"]["prefix"] == PREFIX
    assert scan.metadata["fleet"]["robots"] == list(ROBOTS)
    assert scan.metadata["recorder"] == {"drops": 0, "received": len(written)}
    assert {c.topic for c in scan.channels.values()} == {t for t, _lt, _d in written}


def _chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record, from the file's chunk index."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _stream_readable(data: bytes) -> Written:
    """What the mcap library's stream reader gets from a torn file before it gives up."""
    channels: dict[int, str] = {}
    out: Written = []
    try:
        for rec in StreamReader(io.BytesIO(data)).records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Message):
                out.append((channels[rec.channel_id], rec.log_time, rec.data))
    except Exception:  # a torn stream fails in several ways; what came before counts
        pass
    return out


@pytest.mark.parametrize("compression", list(COMPRESSIONS))
@pytest.mark.parametrize("where", ["mid_chunk", "chunk_header", "message_index"])
@pytest.mark.parametrize("which", [1, "middle", "last"])
def test_a_file_torn_inside_a_chunk_reads_up_to_the_tear(
    tmp_path: Path, compression: str, where: str, which: int | str
) -> None:
    v = Variant(True, compression, True, True, "all", True, True, True)
    buf = io.BytesIO()
    written = _write_variant(buf, v)
    data = buf.getvalue()
    chunks = _chunk_offsets(data)
    index = {1: 1, "middle": len(chunks) // 2, "last": len(chunks) - 1}[which]
    offset, length = chunks[index]
    cut_at = {"mid_chunk": offset + length // 2, "chunk_header": offset + 20,
              "message_index": offset + length + 5}[where]
    path = tmp_path / "torn.mcap"
    path.write_bytes(data[:cut_at])  # no summary, no footer: a recorder killed here
    info = inspect_recording(path)
    assert info.truncated and not info.indexed
    got, scan = _read(path)
    assert scan.truncated
    assert got == written[:len(got)]
    assert len(got) >= len(_stream_readable(data[:cut_at])) > 0
    # only a cut after the last chunk (in its message index) leaves every message
    assert len(got) < len(written) or (where, which) == ("message_index", "last")
    assert scan.metadata_text["fleet"]["prefix"] == PREFIX  # written before the messages


def test_a_file_without_chunks_torn_mid_message_reads_up_to_the_tear(tmp_path: Path) -> None:
    buf = io.BytesIO()
    written = _write_variant(buf, Variant(False, "none", True, True, "all", True, True, True))
    data = buf.getvalue()
    path = tmp_path / "torn.mcap"
    path.write_bytes(data[: len(data) * 2 // 3])
    got, scan = _read(path)
    assert scan.truncated
    assert got == written[:len(got)] and 0 < len(got) < len(written)


@pytest.mark.parametrize("summary", [True, False], ids=["summary", "no_summary"])
def test_chunks_out_of_time_order_still_read_in_log_time_order(
    tmp_path: Path, summary: bool
) -> None:
    """Chunk 3 starts before chunk 2 and chunk 4 overlaps both; with or without a
    chunk index, messages come out sorted by log time."""
    path = tmp_path / "unordered.mcap"
    spans = [(0, 100), (300, 400), (150, 250), (200, 500)]  # in ms, one chunk each
    written: Written = []
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20,
                   index_types=IndexType.ALL if summary else IndexType.NONE,
                   repeat_channels=summary, repeat_schemas=summary, use_statistics=summary)
        w.start()
        cid = w.register_channel(RAW_PREFIX + state_key(PREFIX, "r1"), MSGPACK, 0)
        for n, (lo, hi) in enumerate(spans):
            for t in range(lo, hi, 10):
                data = msgpack.packb({"chunk": n, "t": t})
                w.add_message(cid, T0 + t * MS, data, T0, 0)
                written.append((RAW_PREFIX + state_key(PREFIX, "r1"), T0 + t * MS, data))
            w.flush()
        w.finish()
    assert inspect_recording(path).indexed is summary
    got, _scan = _read(path)
    assert got == sorted(written, key=lambda m: m[1])


def test_memory_stays_at_a_few_chunks(tmp_path: Path) -> None:
    """A long file is never held whole: at most the messages of about two chunks wait
    in the reader at any time."""
    path = tmp_path / "long.mcap"
    with open(path, "wb") as f:
        written = _write_variant(f, Variant(True, "zstd", True, True, "all", True, True, True),
                                 ticks=1000)
    chunks = len(_chunk_offsets(path.read_bytes()))
    assert chunks > 50
    scan = McapScan(path)
    most = 0
    count = 0
    for _ch, _m in scan.messages():
        count += 1
        most = max(most, len(scan.heap))
    assert count == len(written)
    assert most < 3 * len(written) / chunks


def test_a_late_channel_not_repeated_in_the_summary_is_found_past_a_cutoff(
    tmp_path: Path,
) -> None:
    """The summary names chunks but not channels: every chunk must be read for its
    channel records, even those wholly before the cutoff."""
    path = tmp_path / "run.mcap"
    with open(path, "wb") as f:
        written = _write_variant(f, Variant(True, "zstd", False, False, "all", True, True, True))
    cutoff = T0 + (LATE_TICK + 20) * 20 * MS
    info = inspect_recording(path)
    assert info.indexed and not info.channels_complete and not info.channels
    scan = McapScan(info, lambda ch: ch.raw_key is not None)
    scan.cutoff_ns = cutoff
    got = [(ch.topic, m.log_time, m.data) for ch, m in scan.messages()]
    assert got == [m for m in written if m[0].startswith(RAW_PREFIX) and m[1] >= cutoff]
    assert any(t == RAW_PREFIX + state_key(PREFIX, LATE_ROBOT) for t, _lt, _d in got)


def test_a_chunk_that_fails_its_crc_is_left_out_and_the_rest_read(tmp_path: Path) -> None:
    buf = io.BytesIO()
    written = _write_variant(buf, Variant(True, "none", True, True, "all", True, True, True))
    data = bytearray(buf.getvalue())
    offset, length = _chunk_offsets(bytes(data))[3]
    at = offset + length - 3  # inside the last message's payload: it still parses
    data[at] ^= 0xFF
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    got, scan = _read(path)
    assert scan.truncated
    assert scan.read_error == f"the chunk at byte {offset} fails its CRC check"
    kept = set(got)
    assert got == [m for m in written if m in kept]  # in order, with one run left out
    lost = [i for i, m in enumerate(written) if m not in kept]
    assert lost and lost == list(range(lost[0], lost[-1] + 1))
    assert len(lost) < len(written) // 10 and got[-1] == written[-1]


def _rewrite(src: Path, dst: Path, **writer_options: bool) -> None:
    """``src`` written again by the official writer with ``writer_options`` (metadata
    first, then every message in file order)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, **writer_options)  # type: ignore[arg-type]
        w.start()
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(
                    ch.topic, ch.message_encoding, schemas.get(ch.schema_id, 0), ch.metadata)
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time,
                          msg.sequence)
        w.finish()


def _fleet_recording(path: Path, seconds: float = 3.0) -> None:
    """A recording in the recorder's layout (McapSink), three robots at 50 Hz."""
    cfg = ring_config(3, name="rewrite", rate_hz=50.0)
    sink = McapSink(path, metadata=fleet_metadata(cfg))
    for k in range(round(seconds * 50)):
        for j, rid in enumerate(cfg.robot_ids):
            lt = T0 + k * 20 * MS + j * 6 * MS
            raw = _state(rid, k, lt)
            key = state_key(cfg.key_prefix, rid)
            sink.write(sink.channel(key, JSON, "omnifleet.State"), lt, lt, k + 1,
                       json_bytes(msgpack.unpackb(raw)))
            sink.write(sink.channel(RAW_PREFIX + key, MSGPACK, None), lt, lt, k + 1, raw)
        if k % 50 == 49:
            sink.flush()
    sink.close({"recorder": {"received": 0, "drops": 0}})


@pytest.mark.parametrize("options", [
    {"repeat_channels": False},
    {"repeat_channels": False, "repeat_schemas": False},
    {"index_types": IndexType.CHUNK},
], ids=["no_rch", "no_rch-no_rsch", "idx_chunk"])
def test_a_recording_rewritten_by_the_official_writer_summarizes_and_replays_the_same(
    tmp_path: Path, options: dict[str, bool]
) -> None:
    original = tmp_path / "run.mcap"
    _fleet_recording(original)
    rewritten = tmp_path / "rewritten.mcap"
    _rewrite(original, rewritten, **options)
    before = summarize_recording(original)
    after = summarize_recording(rewritten)
    assert after["messages"] == before["messages"] == 3 * 150 * 2
    assert after["truncated"] is False
    assert {k: v for k, v in after.items() if k != "file"} == {
        k: v for k, v in before.items() if k != "file"}
    # the replay's own check of the file (raw channels present) passes
    Replayer(rewritten, isolated_config([], []))
    raw = [(ch.topic, m.data) for ch, m in McapScan(rewritten, lambda c: c.raw_key is not None)
           .messages()]
    assert raw == [(ch.topic, m.data) for ch, m in McapScan(original, lambda c: c.raw_key
                                                           is not None).messages()]
    assert summary_of(rewritten) is not None


@pytest.mark.parametrize("options", [
    {"repeat_channels": False, "repeat_schemas": False},
    {"index_types": IndexType.CHUNK},
], ids=["no_rch-no_rsch", "idx_chunk"])
def test_an_agent_log_rewritten_by_the_official_writer_checks_the_same(
    tmp_path: Path, options: dict[str, bool]
) -> None:
    cfg = ring_config(2, name="rewritelog", rate_hz=50.0)
    core = ControlCore.from_board(cfg, "r1", 0.05, 0.15)
    original = tmp_path / "r1.mcap"
    log = AgentLog(original, agent_metadata(cfg, "r1", 0.05, 0.15), flush_s=0.0)
    for k in range(1, 121):
        t = 100.0 + k / 50.0
        inp = TickInput(k, t, (1.0 + 0.001 * k, 1.0, 0.02, 0.0), 0.0,
                        {"r2": (t - 0.06, 2.0, 1.5, -0.01, 0.0)}, ((2.0, 1.5),), "")
        log.write(inp, core.tick(inp), T0 + k * 20 * MS)
    log.close()
    rewritten = tmp_path / "rewritten.mcap"
    _rewrite(original, rewritten, **options)
    before, after = check_log(original), check_log(rewritten)
    assert after.ticks == before.ticks == 120
    assert after.identical and after.complete


def _ros2_bag(path: Path, *, summary: bool) -> None:
    """What ``ros2 bag record`` writes: cdr messages with ros2msg schemas."""
    with open(path, "wb") as f:
        w = Writer(f, index_types=IndexType.ALL if summary else IndexType.NONE,
                   repeat_channels=summary, repeat_schemas=summary, use_statistics=summary)
        w.start(profile="ros2", library="rosbag2")
        tf = w.register_schema("tf2_msgs/msg/TFMessage", "ros2msg", b"...")
        scan = w.register_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"...")
        channels = [w.register_channel("/tf", "cdr", tf), w.register_channel("/scan", "cdr", scan)]
        for k in range(20):
            w.add_message(channels[k % 2], T0 + k * MS, b"\x00\x01\x00\x00" * 4, T0 + k * MS)
        w.finish()


@pytest.mark.parametrize("summary", [True, False], ids=["summary", "no_summary"])
def test_a_file_of_other_software_is_refused_in_one_line(tmp_path: Path, summary: bool) -> None:
    path = tmp_path / "ros.mcap"
    _ros2_bag(path, summary=summary)
    for attempt in (lambda: list(McapScan(path).messages()),
                    lambda: summarize_recording(path),
                    lambda: Replayer(path, isolated_config([], []))):
        with pytest.raises(ReplayError, match=r"2 channel\(s\) of other software") as err:
            attempt()
        text = str(err.value)
        assert str(path) in text and "\n" not in text
        assert "/tf (cdr, tf2_msgs/msg/TFMessage)" in text
        assert "fleet record or fleet demo" in text


def test_a_file_without_channels_reads_as_empty(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    sink = McapSink(path, metadata={"fleet": {"prefix": PREFIX}})
    sink.close({"recorder": {"received": 0, "drops": 3}})
    got, scan = _read(path)
    assert got == [] and not scan.truncated and scan.channels == {}
    assert scan.metadata["recorder"]["drops"] == 3


@pytest.mark.parametrize(("content", "match"), [
    (b"not mcap at all", r"not an MCAP file \(it does not start with the MCAP magic\); give a "
                         r"recording made by fleet record"),
    (None, "cannot read: No such file or directory; give the path of a recording"),
])
def test_a_file_that_is_not_mcap_keeps_its_error(
    tmp_path: Path, content: bytes | None, match: str
) -> None:
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ReplayError, match=match):
        McapScan(path)
