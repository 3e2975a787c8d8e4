"""Reading the fleet's MCAP files: the one reader of the project.

:func:`inspect_recording` looks at a file without reading its messages (its summary if
it has one, else its top-level records); :class:`McapScan` then reads the messages in
log-time order, a slice at a time, in bounded memory, finished or cut short. Replay
(``fleet replay``), the run summary (``--summary``, ``--plot``), the controller check
(``--check``) and the demo's run summary (:func:`summary_of`) all read through here.

Every legal layout reads: chunked or not, compressed with zstd, lz4 or not at all,
with or without a summary, with or without the schemas and channels repeated in it,
with or without chunk and message indexes, statistics, summary offsets and CRCs.

* A file whose summary has chunk indexes is read in chunk order through them
  (``indexed``). When the summary repeats every channel, chunks holding none of the
  wanted channels, or only messages before the start offset, are not even
  decompressed; when it does not, every chunk is read, since the channel records are
  only in the chunks.
* Any other file is walked from the start, record by record; a chunk's messages are
  released in log-time order using the start times of the chunks still ahead (known
  from :func:`inspect_recording`'s pass over the top-level records).
* A file cut short (a recorder killed with SIGKILL) reads up to its last complete
  record and says so (``truncated``). A damaged chunk (its fields do not add up, its
  compressed bytes do not decompress) is skipped from the damage on, one whose CRC
  does not match is left out whole; the rest of the file is still read, and the first
  damage named in ``read_error``.

Why not the ``mcap`` library's reader (``make_reader`` / ``SeekingReader`` /
``NonSeekingReader`` and their ``iter_messages(log_time_order=True)``), which this
module uses for the summary and for the rare records (schemas, channels, metadata)?
Measured with mcap 1.6 on this 2-core machine (tools/bench/bench_replay.py prints it
per case): its log-time ``iter_messages`` costs 10-17 us of CPU per message, this
reader 2.3-4.1; it decompresses and parses a whole chunk in one call (66-116 ms for a
second of 16 robots at 100 Hz, the machine shared), where this reader works in slices
of 0.2 ms, and a replay at ten times the speed puts a message every 60 us. On a torn
file its seeking reader fails on the missing footer, and its stream reader, asked for
log-time order, sorts the whole file in memory and then raises at the tear, yielding
nothing; its seeking reader also raises ``KeyError`` on a summary that does not repeat
the channels. So this reader walks the records itself (a 9-byte opcode/length header
each) and decompresses a chunk a piece at a time with the streaming APIs of
``zstandard`` and ``lz4`` (those ``mcap`` itself uses). Memory stays at a few chunks
(:data:`LOOKAHEAD_NS` of the recording read ahead), whatever the file's length.
Messages of the same log time come in file order, as the library gives them.

Files of other software are refused: a file whose channels include none the fleet
writes (:func:`is_fleet_channel`), a ROS 2 bag for instance, is a :class:`ReplayError`
naming what it holds. A file without any channel reads (it holds no messages).
"""

from __future__ import annotations

import bisect
import heapq
import io
import json
import logging
import math
import os
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Metadata, Schema
from mcap.summary import Summary

from fleet.errors import FleetError
from fleet.recording.mcap_layout import JSON, MSGPACK, RAW_PREFIX, SCHEMAS

__all__ = [
    "LOOKAHEAD_NS",
    "ChannelInfo",
    "McapScan",
    "RecordedMessage",
    "RecordingInfo",
    "ReplayError",
    "inspect_recording",
    "is_fleet_channel",
    "metadata_values",
    "summary_of",
]

log = logging.getLogger(__name__)

MAGIC: Final = b"\x89MCAP0\r\n"
LOOKAHEAD_NS: Final = 2_000_000_000  # read ahead this much of the recording, no more
PIECE: Final = 8 * 1024  # decompressed bytes taken at a time (about 10 us)
_INF: Final = 1 << 64  # later than any log time (uint64 ns)
_WALK_BUDGET: Final = 1024  # top-level messages read in one step (files without chunks)

_HEADER: Final = struct.Struct("<BQ")  # record opcode, content length
_MESSAGE: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK: Final = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_U64: Final = struct.Struct("<Q")
_MESSAGE_OP: Final = int(Opcode.MESSAGE)
_CHANNEL_OP: Final = int(Opcode.CHANNEL)
_SCHEMA_OP: Final = int(Opcode.SCHEMA)
_CHUNK_OP: Final = int(Opcode.CHUNK)
_RECORD_ERRORS: Final = (McapError, struct.error, UnicodeDecodeError, ValueError)
# what the records of a damaged chunk raise (lz4 raises RuntimeError on bad data)
_CHUNK_ERRORS: Final = (*_RECORD_ERRORS, zstandard.ZstdError, RuntimeError)


class ReplayError(FleetError):
    """A file the fleet cannot read as a recording or agent log; ``str()`` is one line
    naming the file and what to do."""


# -- what a file holds ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """One MCAP channel: its id, topic, message encoding and schema id (0: none)."""

    id: int
    topic: str
    encoding: str
    schema_id: int = 0

    @property
    def raw_key(self) -> str | None:
        """The Zenoh key of a ``raw/K`` channel (``K``), else ``None``."""
        return self.topic[len(RAW_PREFIX):] if self.topic.startswith(RAW_PREFIX) else None


class RecordedMessage(NamedTuple):
    """One message as :meth:`McapScan.messages` yields it (with its channel)."""

    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def is_fleet_channel(channel: ChannelInfo, schema_name: str | None) -> bool:
    """Whether ``channel`` (whose schema is named ``schema_name``) is one the fleet
    writes (:mod:`fleet.recording.mcap_layout`): JSON with one of the fleet's schemas,
    or the msgpack wire bytes of a ``raw/`` channel."""
    if channel.encoding == MSGPACK:
        return channel.topic.startswith(RAW_PREFIX)
    return channel.encoding == JSON and schema_name in SCHEMAS


def metadata_values(meta: dict[str, str]) -> dict[str, Any]:
    """A metadata record's values with the JSON ones decoded (strings stay strings)."""
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


@dataclass(frozen=True, slots=True)
class _ChunkHead:
    start_ns: int
    end_ns: int
    offset: int  # of the chunk record in the file
    usize: int = 0  # its records' uncompressed size
    compression: str = ""
    data: bytes = b""
    torn: bool = False  # the file ends inside this chunk
    channels: frozenset[int] | None = None  # channels with messages in it (summary), if known
    crc: int = 0  # of the uncompressed records; 0: not written


@dataclass
class RecordingInfo:
    """What :func:`inspect_recording` learns about a file without reading its messages.

    ``indexed``: the file has a summary with chunk indexes (a finished recording), read
    in chunk order through them; otherwise the records are walked from the start.
    ``truncated``: the data section is cut short (a recorder that was killed, or a copy
    cut short): records may be missing. A file whose data is whole but whose summary is
    torn is not indexed and not truncated. ``start_ns``/``end_ns``: log times of its
    first and last message (any channel; ``None`` without messages). ``channels``: those
    known before reading the chunks; ``channels_complete``: that is all of them (an
    indexed file whose summary repeats its channels). ``schemas``: id -> name, those
    known so far. ``metadata``: name -> string map, as written. ``chunks``: the
    chunks in reading order (indexed) or in file order (walked).
    """

    path: Path
    indexed: bool
    truncated: bool
    start_ns: int | None
    end_ns: int | None
    channels: dict[int, ChannelInfo]
    metadata: dict[str, dict[str, str]]
    message_counts: dict[int, int] | None = None  # per channel id, from the summary
    chunks: list[_ChunkHead] = field(default_factory=list, repr=False)
    channels_complete: bool = False
    schemas: dict[int, str] = field(default_factory=dict)
    toplevel_messages: int = 0  # messages outside chunks (walked files)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def _open(path: Path) -> IO[bytes]:
    try:
        f = open(path, "rb")  # noqa: SIM115  # the caller closes it
    except OSError as exc:
        raise ReplayError(
            f"{path}: cannot read: {exc.strerror or exc}; give the path of a recording"
        ) from None
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise ReplayError(
            f"{path}: not an MCAP file (it does not start with the MCAP magic); give a "
            "recording made by fleet record"
        )
    return f


def _channel(body: bytes) -> ChannelInfo:
    rec = Channel.read(ReadDataStream(io.BytesIO(body)))
    return ChannelInfo(rec.id, rec.topic, rec.message_encoding, rec.schema_id)


def _schema(body: bytes) -> tuple[int, str]:
    rec = Schema.read(ReadDataStream(io.BytesIO(body)))
    return rec.id, rec.name


def _foreign(path: Path, channels: list[ChannelInfo], schemas: dict[int, str]) -> ReplayError:
    """The refusal of a file whose channels are none of the fleet's."""
    shown = []
    for c in channels[:4]:
        schema = schemas.get(c.schema_id)
        shown.append(f"{c.topic} ({c.encoding}{', ' + schema if schema else ''})")
    more = f" and {len(channels) - 4} more" if len(channels) > 4 else ""
    return ReplayError(
        f"{path}: holds {len(channels)} channel(s) of other software, none of them the "
        f"fleet's: {', '.join(shown)}{more}; fleet replay reads recordings made by fleet "
        "record or fleet demo (and, with --check, agent logs of fleet agent --log)"
    )


def _refuse_if_foreign(path: Path, channels: Iterable[ChannelInfo],
                       schemas: dict[int, str]) -> None:
    """Raise :func:`_foreign` when there are channels and none is the fleet's."""
    listed = list(channels)
    if listed and not any(is_fleet_channel(c, schemas.get(c.schema_id)) for c in listed):
        raise _foreign(path, listed, schemas)


def inspect_recording(path: str | os.PathLike[str]) -> RecordingInfo:
    """Look at ``path``: its summary if it has one, else its top-level records (chunk
    times, metadata) without decompressing anything. Raises :class:`ReplayError` if it
    cannot be read, is not MCAP, or holds only channels of other software."""
    p = Path(path)
    f = _open(p)
    try:
        info = _from_summary(p, f)
        if info is None:
            info = _from_walk(p, f)
        return info
    finally:
        f.close()


def _read_summary(path: Path, f: IO[bytes]) -> tuple[Summary, dict[str, dict[str, str]]] | None:
    """The summary section and the file's metadata; None without a summary, or when it
    is torn or damaged."""
    try:
        f.seek(0)
        reader = SeekingReader(f)
        summary = reader.get_summary()
        if summary is None:
            return None
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception:  # a torn or damaged end, however it fails: no summary to trust
        return None
    stats = summary.statistics
    if not summary.metadata_indexes and (stats is None or stats.metadata_count):
        # metadata written but not indexed: they are top-level records of the data
        # section, found without decompressing anything
        walker = _Walker(path, f, read_chunks=False, on_metadata=metadata.__setitem__)
        while walker.next() is not None:
            pass
    return summary, metadata


def _from_summary(path: Path, f: IO[bytes]) -> RecordingInfo | None:
    """The info from the summary section, or None when there is none to use."""
    got = _read_summary(path, f)
    if got is None or not got[0].chunk_indexes:
        return None
    summary, metadata = got
    stats = summary.statistics
    schemas = {sid: s.name for sid, s in summary.schemas.items()}
    channels = {cid: ChannelInfo(cid, c.topic, c.message_encoding, c.schema_id)
                for cid, c in summary.channels.items()}
    indexed_ids = {cid for ci in summary.chunk_indexes for cid in ci.message_index_offsets}
    complete = (
        (bool(channels) or (stats is not None and stats.channel_count == 0))
        and (stats is None or stats.channel_count <= len(channels))
        and indexed_ids <= channels.keys()
    )
    if complete and all(c.encoding != JSON or c.schema_id == 0 or c.schema_id in schemas
                        for c in channels.values()):
        _refuse_if_foreign(path, channels.values(), schemas)
    chunks = sorted(
        (
            _ChunkHead(
                ci.message_start_time,
                ci.message_end_time,
                ci.chunk_start_offset,
                channels=frozenset(ci.message_index_offsets) or None,
            )
            for ci in summary.chunk_indexes
        ),
        key=lambda h: (h.start_ns, h.offset),
    )
    counts = dict(stats.channel_message_counts) if stats is not None else None
    if stats is not None and stats.message_count:
        start, end = stats.message_start_time, stats.message_end_time
    else:
        start = min(h.start_ns for h in chunks)
        end = max(h.end_ns for h in chunks)
    empty = stats is not None and stats.message_count == 0
    return RecordingInfo(path, True, False, None if empty else start, None if empty else end,
                         channels, metadata, counts, chunks, complete, schemas)


def _from_walk(path: Path, f: IO[bytes]) -> RecordingInfo:
    channels: dict[int, ChannelInfo] = {}
    schemas: dict[int, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    walker = _Walker(path, f, read_chunks=False,
                     on_channel=lambda ch: channels.setdefault(ch.id, ch),
                     on_schema=schemas.__setitem__, on_metadata=metadata.__setitem__)
    chunks: list[_ChunkHead] = []
    toplevel = 0
    start: int | None = None
    end: int | None = None
    while (item := walker.next()) is not None:
        if isinstance(item, _ChunkHead):
            if not (item.start_ns or item.end_ns):  # an empty chunk has 0, 0
                continue
            chunks.append(item)
            lo, hi = item.start_ns, item.end_ns
        else:
            toplevel += 1
            lo = hi = item[0]
        start = lo if start is None else min(start, lo)
        end = hi if end is None else max(end, hi)
    return RecordingInfo(path, False, walker.truncated, start, end, channels, metadata, None,
                         chunks, False, schemas, toplevel)


class _Walker:
    """The top-level records of an MCAP file, in file order, from just after the magic.

    :meth:`next` returns the next chunk (a :class:`_ChunkHead`, with its compressed
    bytes when ``read_chunks``) or top-level message ``(log, publish, seq, cid, data)``
    (``data`` empty unless ``read_chunks``); it hands schemas, channels and metadata to
    the ``on_*`` callbacks and skips everything else (message indexes are seeked over,
    never parsed). ``None`` at the end of the data section or of the file; a record cut
    short by the end of the file sets ``truncated``.
    """

    def __init__(
        self,
        path: Path,
        f: IO[bytes],
        *,
        read_chunks: bool,
        on_channel: Callable[[ChannelInfo], object] | None = None,
        on_schema: Callable[[int, str], object] | None = None,
        on_metadata: Callable[[str, dict[str, str]], object] | None = None,
    ) -> None:
        self.path = path
        self.f = f
        self.read_chunks = read_chunks
        self.on_channel = on_channel
        self.on_schema = on_schema
        self.on_metadata = on_metadata
        self.size = os.fstat(f.fileno()).st_size
        self.truncated = False
        self.damaged: list[int] = []  # offsets of chunk records that make no sense
        self.done = False
        self.offset = 0  # of the last record returned
        f.seek(len(MAGIC))

    def _end(self, truncated: bool) -> None:
        self.done = True
        self.truncated = self.truncated or truncated

    def next(self) -> _ChunkHead | tuple[int, int, int, int, bytes] | None:
        f = self.f
        while not self.done:
            offset = f.tell()
            header = f.read(_HEADER.size)
            if len(header) < _HEADER.size:
                self._end(True)
                break
            op, length = _HEADER.unpack(header)
            whole = offset + _HEADER.size + length <= self.size
            self.offset = offset
            if op == _CHUNK_OP:
                head = _read_chunk(f, offset, length, self.read_chunks, self.size)
                if head is not None and not head.torn:
                    f.seek(offset + _HEADER.size + length)
                    return head
                if head is None and whole:  # its fields contradict its length: skip it
                    self.damaged.append(offset)
                    f.seek(offset + _HEADER.size + length)
                    continue
                self._end(True)
                return head  # what a torn chunk holds is still read
            if not whole:
                self._end(True)
                break
            if op in (Opcode.DATA_END, Opcode.FOOTER):
                self._end(False)
                break
            if op == _MESSAGE_OP:
                if length < _MESSAGE.size:
                    f.seek(length, io.SEEK_CUR)
                    continue
                fixed = f.read(_MESSAGE.size)
                cid, seq, lt, pt = _MESSAGE.unpack(fixed)
                rest = length - _MESSAGE.size
                if self.read_chunks:
                    return lt, pt, seq, cid, f.read(rest)
                f.seek(rest, io.SEEK_CUR)
                return lt, pt, seq, cid, b""
            self._other(op, length)
        return None

    def _other(self, op: int, length: int) -> None:
        """A top-level record that is neither a chunk nor a message (nor the end)."""
        f = self.f
        try:
            if op == _CHANNEL_OP and self.on_channel is not None:
                self.on_channel(_channel(f.read(length)))
            elif op == _SCHEMA_OP and self.on_schema is not None:
                self.on_schema(*_schema(f.read(length)))
            elif op == Opcode.METADATA and self.on_metadata is not None:
                md = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
                self.on_metadata(md.name, dict(md.metadata))
            else:
                f.seek(length, io.SEEK_CUR)
        except _RECORD_ERRORS:
            pass  # a damaged record: the next one is found by this one's length


def _read_chunk(
    f: IO[bytes], offset: int, length: int, with_data: bool, size: int
) -> _ChunkHead | None:
    """The chunk record at ``offset`` whose content is ``length`` bytes; with its
    compressed records when ``with_data``. A record the end of the file cuts short keeps
    what is there and is ``torn``; ``None`` if its fixed fields are not all there or
    contradict ``length`` (a damaged record)."""
    f.seek(offset + _HEADER.size)
    fixed = f.read(_CHUNK.size)
    if len(fixed) < _CHUNK.size:
        return None
    start, end, usize, crc, clen = _CHUNK.unpack(fixed)
    if clen > 16 or _CHUNK.size + clen + _U64.size > length:  # "zstd", "lz4", ""
        return None
    comp = f.read(clen)
    size_field = f.read(_U64.size)
    if len(comp) < clen or len(size_field) < _U64.size:
        return None
    (records_len,) = _U64.unpack(size_field)
    if _CHUNK.size + clen + _U64.size + records_len > length or start > end:
        return None
    body_start = offset + _HEADER.size + _CHUNK.size + clen + _U64.size
    torn = body_start + records_len > size or offset + _HEADER.size + length > size
    data = b""
    if with_data:
        data = f.read(records_len)
        torn = torn or len(data) < records_len
    try:
        compression = comp.decode()
    except UnicodeDecodeError:
        return None
    return _ChunkHead(start, end, offset, usize, compression, data, torn, crc=crc)


class _Lz4Pieces:
    """``read(n)`` over an lz4 frame, decompressed ``n`` bytes at a time."""

    def __init__(self, data: bytes) -> None:
        import lz4.frame  # type: ignore[import-untyped]  # no stubs; comes with mcap

        self._d = lz4.frame.LZ4FrameDecompressor()
        self._data: bytes | None = data

    def read(self, n: int) -> bytes:
        data, self._data = self._data, None
        if data is not None:
            return bytes(self._d.decompress(data, max_length=n))
        if self._d.eof or self._d.needs_input:
            return b""
        return bytes(self._d.decompress(b"", max_length=n))


def _pieces(path: Path, compression: str, data: bytes) -> Callable[[int], bytes]:
    """A ``read(n)`` of the decompressed records of a chunk."""
    if compression == "":
        return io.BytesIO(data).read
    if compression == "zstd":
        return zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)).read
    if compression == "lz4":
        return _Lz4Pieces(data).read
    raise ReplayError(
        f"{path}: chunk compression {compression!r} is not supported; convert the file "
        "to zstd, lz4 or no compression first (e.g. with the mcap CLI's compress command)"
    )


# -- reading messages in log-time order ----------------------------------------------------

# log time, place in the file, channel id, publish time, sequence, data; the place,
# (chunk or record offset << 32) + index in the chunk, orders messages of the same log
# time as the file does (as the mcap library does)
_Item = tuple[int, int, int, int, int, bytes]


_Bound = tuple[int, int]  # (log time, place): every message not read yet comes after it
_END: Final[_Bound] = (_INF, 0)


def _bound(head: _ChunkHead) -> _Bound:
    """What a chunk not read yet (or being read) may still hold is at or after this."""
    return head.start_ns, head.offset << 32


def _suffix_min(values: list[_Bound]) -> list[_Bound]:
    """``out[i] = min(values[i:])``, and one more: ``out[len(values)]`` is the end."""
    out = [*values, _END]
    for i in range(len(values) - 1, -1, -1):
        out[i] = min(out[i], out[i + 1])
    return out


class McapScan:
    """The messages of the MCAP file ``source`` (a path, or its
    :func:`inspect_recording`) in log-time order, read a slice at a time.

    ``want(channel)`` picks the channels whose messages are kept (decided once per
    channel; ``on_channel`` is told of each kept one as it is found). Either iterate
    :meth:`messages` (which closes the file at its end), or, in a loop that has other
    things to do in time (the replay), call :meth:`pump` with a deadline and take
    :meth:`peek` / :meth:`pop` while :meth:`ready`. ``cutoff_ns``: messages logged
    before it are dropped when read (a start offset). :meth:`close` (or ``with``)
    closes the file. :attr:`channels`, :attr:`schemas` and the metadata fill in as
    the reading goes (all known at the end; the fleet's writers put their first
    metadata before any message): :attr:`metadata_text` as written (string -> string
    maps), :attr:`metadata` with the JSON values decoded. After the end, ``truncated``
    says whether the file was torn or damaged and ``read_error`` what was damaged, if
    anything was. Raises :class:`ReplayError` for a file that cannot be read, is not
    MCAP, or whose channels are all of other software (found out at the latest when
    the reading ends).
    """

    def __init__(
        self,
        source: str | os.PathLike[str] | RecordingInfo,
        want: Callable[[ChannelInfo], bool] | None = None,
        *,
        on_channel: Callable[[ChannelInfo], None] | None = None,
    ) -> None:
        info = source if isinstance(source, RecordingInfo) else inspect_recording(source)
        self.info = info
        self.path = info.path
        self._want_fn = want
        self._on_channel = on_channel
        self.channels: dict[int, ChannelInfo] = {}
        self.schemas: dict[int, str] = dict(info.schemas)
        self.metadata_text: dict[str, dict[str, str]] = {}
        self.metadata: dict[str, dict[str, Any]] = {}
        for name, values in info.metadata.items():
            self._add_metadata(name, values)
        self._want: dict[int, bool] = {}
        self._fleet_seen = False  # a channel the fleet writes has been found
        self.cutoff_ns = 0
        self.truncated = info.truncated
        self.read_error: str | None = None
        self.heap: list[_Item] = []
        self.done = False  # every record has been read (the heap may still hold some)
        self._order = 0  # place in the file of the last message parsed (see _Item)
        self._f: IO[bytes] | None = _open(info.path)
        self._size = os.fstat(self._f.fileno()).st_size
        self._walker: _Walker | None = None
        self._chunk_index = 0  # the next chunk to read (indexed)
        # walked: the chunks of the file by offset and the earliest start at or after
        # each, so that a message is released only when no chunk ahead can hold an
        # earlier one, however the chunks overlap
        self._offsets = [h.offset for h in info.chunks]
        self._later = _suffix_min([_bound(h) for h in info.chunks])
        self._walked_to = -1  # offset of the last chunk the walk has reached
        self._toplevel_left = info.toplevel_messages
        self._walk_ns = 0  # log time of the last top-level message read (walk)
        self._cur: _ChunkHead | None = None  # the chunk being parsed
        self._read: Callable[[int], bytes] | None = None
        self._buf = b""
        self._pos = 0
        self._crc = 0  # of the chunk's records parsed so far
        self._safe: _Bound = (0, 0)  # see _bound_now; kept up to date by pump
        try:
            if info.indexed:
                for ch in info.channels.values():
                    self._register(ch)
            else:
                self._walker = _Walker(info.path, self._f, read_chunks=True,
                                       on_channel=self._register, on_schema=self._add_schema,
                                       on_metadata=self._add_metadata)
            self._advance()
            self._safe = self._bound_now()
        except BaseException:
            self.close()
            raise

    # -- lifecycle

    def close(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            f.close()
        self._read = None
        self._cur = None
        self.done = True
        self._safe = _END

    def __enter__(self) -> McapScan:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what the file defines

    def _register(self, ch: ChannelInfo) -> None:
        if ch.id in self.channels:
            return
        self.channels[ch.id] = ch
        if not self._fleet_seen and is_fleet_channel(ch, self.schemas.get(ch.schema_id)):
            self._fleet_seen = True
        keep = self._want_fn(ch) if self._want_fn is not None else True
        self._want[ch.id] = keep
        if keep and self._on_channel is not None:
            self._on_channel(ch)

    def _add_schema(self, schema_id: int, name: str) -> None:
        self.schemas.setdefault(schema_id, name)

    def _add_metadata(self, name: str, values: dict[str, str]) -> None:
        self.metadata_text[name] = values
        self.metadata[name] = metadata_values(values)

    def _reached_end(self) -> None:
        """Every record has been read: now it is known whether the file is the fleet's."""
        self.done = True
        self._cur = None
        self._read = None
        if not self._fleet_seen:
            _refuse_if_foreign(self.path, self.channels.values(), self.schemas)

    # -- order

    def _bound_now(self) -> _Bound:
        """Every message not read yet comes after this (log time, place): a message
        before it is the next one in log-time order."""
        if self.done:
            return _END
        low = _bound(self._cur) if self._cur is not None else _END
        if self.info.indexed:
            chunks = self.info.chunks
            if self._chunk_index < len(chunks):  # sorted by bound: the rest come later
                low = min(low, _bound(chunks[self._chunk_index]))
            return low
        ahead = bisect.bisect_right(self._offsets, self._walked_to)
        low = min(low, self._later[ahead])
        if self._toplevel_left > 0 and self._walker is not None:
            low = min(low, (self._walk_ns, (self._walker.offset << 32) + 1))
        return low

    def ready(self) -> bool:
        """The heap's first message is the next one in log-time order."""
        heap = self.heap
        return bool(heap) and heap[0] < self._safe

    def finished(self) -> bool:
        return self.done and not self.heap

    def wants_more(self) -> bool:
        """Reading on would help: not at the end, and less than LOOKAHEAD_NS read ahead
        (which bounds the memory to a few chunks)."""
        if self.done:
            return False
        heap = self.heap
        return not heap or self._safe[0] < heap[0][0] + LOOKAHEAD_NS

    def peek(self) -> _Item:
        return self.heap[0]

    def pop(self) -> _Item:
        return heapq.heappop(self.heap)

    def messages(self) -> Iterator[tuple[ChannelInfo, RecordedMessage]]:
        """``(channel, message)`` of every wanted message in log-time order (reading as
        it goes); the file is closed at the end."""
        heap = self.heap
        pop = heapq.heappop
        channels = self.channels
        try:
            while True:
                safe = self._safe
                while heap and heap[0] < safe:
                    lt, _o, cid, pt, seq, data = pop(heap)
                    yield channels[cid], RecordedMessage(lt, pt, seq, data)
                if self.done:
                    if not heap:
                        return
                else:
                    self.pump(math.inf)
        finally:
            self.close()

    # -- reading

    def pump(self, deadline: float) -> None:
        """Read until ``deadline`` (``time.perf_counter``) or the end of a chunk; at
        least one step, however late it is."""
        if self.done:
            return
        if self._cur is None:
            self._advance()
        else:
            self._parse(deadline)
        self._safe = self._bound_now()

    def _damaged(self, offset: int, why: str, done: str = "skipping the rest of it") -> None:
        """Skip the rest of a chunk that cannot be read; the next one is still found
        (through the index, or by the record's length)."""
        self.read_error = self.read_error or f"the chunk at byte {offset} {why}"
        self.truncated = True
        log.warning("%s: the chunk at byte %d %s; %s", self.path, offset, why, done)

    def _drop_chunk(self, head: _ChunkHead) -> None:
        """Take the messages of chunk ``head`` out of the heap. None of them has been
        released: while a chunk is parsed, the bound stays at its start."""
        heap = self.heap
        # in place: the replay holds this list
        heap[:] = [item for item in heap if item[1] >> 32 != head.offset]
        heapq.heapify(heap)

    def _advance(self) -> None:
        """Start the next chunk (reading the top-level records before it)."""
        if self._f is None:
            self.done = True
            return
        if self.info.indexed:
            self._advance_indexed(self._f)
            return
        walker = self._walker
        assert walker is not None
        head = self._walk(walker)
        if head is not None:
            self._walked_to = head.offset
            self._start(head)
        elif walker.done:
            self.truncated = self.truncated or walker.truncated
            self._reached_end()

    def _skippable(self, head: _ChunkHead) -> bool:
        """Whether the chunk can be left unread: only when the summary named every
        channel (otherwise it may hold channel records the later chunks need) and its
        messages are all before the cutoff or on channels not wanted."""
        if not self.info.channels_complete:
            return False
        if head.end_ns < self.cutoff_ns:
            return True
        return head.channels is not None and not any(
            self._want.get(cid, False) for cid in head.channels)

    def _advance_indexed(self, f: IO[bytes]) -> None:
        chunks = self.info.chunks
        while self._chunk_index < len(chunks):
            head = chunks[self._chunk_index]
            self._chunk_index += 1
            if self._skippable(head):
                continue
            f.seek(head.offset)
            header = f.read(_HEADER.size)
            op, length = _HEADER.unpack(header) if len(header) == _HEADER.size else (0, 0)
            full = (_read_chunk(f, head.offset, length, True, self._size)
                    if op == _CHUNK_OP else None)
            if full is None or full.torn:
                self._damaged(head.offset, "that the index names is missing or damaged")
                continue
            self._start(full)
            return
        self._reached_end()

    def _walk(self, walker: _Walker) -> _ChunkHead | None:
        """Walk to the next chunk, pushing top-level messages on the way (at most
        _WALK_BUDGET of them: then None with the walker not done)."""
        for _ in range(_WALK_BUDGET):
            item = walker.next()
            while walker.damaged:
                self._damaged(walker.damaged.pop(0), "is damaged")
            if item is None:
                return None
            if isinstance(item, _ChunkHead):
                return item
            lt, pt, seq, cid, data = item
            self._walk_ns = lt
            self._toplevel_left -= 1
            if self._want.get(cid) and lt >= self.cutoff_ns:
                heapq.heappush(self.heap, (lt, walker.offset << 32, cid, pt, seq, data))
        return None

    def _start(self, head: _ChunkHead) -> None:
        self._read = _pieces(self.path, head.compression, head.data)
        self._cur = head
        self._buf = b""
        self._pos = 0
        self._crc = 0
        self._order = head.offset << 32

    def _end_chunk(self, leftover: int) -> None:
        head = self._cur
        self._cur = None
        self._read = None
        self._buf = b""
        self._pos = 0
        if head is not None:
            if head.torn:
                self.truncated = True
            elif leftover:
                self._damaged(head.offset, "ends inside a record")
            elif head.crc and self._crc != head.crc:
                self._damaged(head.offset, "fails its CRC check", "leaving out its messages")
                self._drop_chunk(head)
        walker = self._walker
        if walker is not None and walker.done:
            self.truncated = self.truncated or walker.truncated
            self._reached_end()

    def _parse(self, deadline: float) -> None:
        read = self._read
        assert read is not None and self._cur is not None
        buf, pos = self._buf, self._pos
        want = self._want
        heap = self.heap
        cutoff = self.cutoff_ns
        push = heapq.heappush
        unpack_header = _HEADER.unpack_from
        unpack_message = _MESSAGE.unpack_from
        data_at = _HEADER.size + _MESSAGE.size
        usize = self._cur.usize
        crc = self._crc
        n = 0
        try:
            while True:
                avail = len(buf) - pos
                if avail >= _HEADER.size:
                    op, length = unpack_header(buf, pos)
                    if length > usize:
                        raise ValueError(f"a record of {length} bytes in a chunk of {usize}")
                    end = pos + _HEADER.size + length
                    if end <= len(buf):
                        if op == _MESSAGE_OP:
                            cid, seq, lt, pt = unpack_message(buf, pos + _HEADER.size)
                            if want.get(cid) and lt >= cutoff:
                                self._order += 1
                                push(heap, (lt, self._order, cid, pt, seq, buf[pos + data_at:end]))
                        elif op == _CHANNEL_OP:
                            self._register(_channel(buf[pos + _HEADER.size:end]))
                        elif op == _SCHEMA_OP:
                            self._add_schema(*_schema(buf[pos + _HEADER.size:end]))
                        pos = end
                        n += 1
                        if not n & 7 and time.perf_counter() > deadline:
                            return
                        continue
                    need = end - len(buf)
                else:
                    need = _HEADER.size - avail
                piece = read(max(PIECE, need))
                if not piece:
                    self._crc = crc
                    self._end_chunk(len(buf) - pos)
                    return
                crc = zlib.crc32(piece, crc)
                buf = buf[pos:] + piece
                pos = 0
                if time.perf_counter() > deadline:
                    return
        except _CHUNK_ERRORS as exc:
            head = self._cur
            if head is not None and not head.torn:  # a torn one just ends at the tear
                self._damaged(head.offset, f"cannot be read ({exc})")
            self._end_chunk(0)
        finally:
            if self._cur is not None:
                self._buf, self._pos, self._crc = buf, pos, crc


def summary_of(path: str | Path) -> tuple[dict[str, int], dict[str, dict[str, Any]]] | None:
    """A finished file's message count per topic and its metadata, read from the
    summary section without a pass over the data; None for a file without one (cut
    short, or not MCAP)."""
    try:
        with open(path, "rb") as f:
            got = _read_summary(Path(path), f)
    except OSError:
        return None
    if got is None or got[0].statistics is None:
        return None
    summary, metadata = got
    assert summary.statistics is not None
    counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
              for cid, ch in summary.channels.items()}
    return counts, {name: metadata_values(values) for name, values in metadata.items()}
