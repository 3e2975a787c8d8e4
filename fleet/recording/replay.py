"""``fleet replay``: a recording's wire bytes published again, with their timing.

A :class:`Replayer` reads the ``raw/K`` channels of a fleet recording
(:mod:`fleet.recording.mcap_layout`) and puts each message's exact bytes on Zenoh key ``K``, one
declared publisher per key, at ``start + (log_time - first - offset) / rate``:
``first`` is the first message of any raw channel, so keys left out by the filters
keep their place in time, and ``offset`` (``start_offset_s``) skips the beginning.

Why a reader of its own (:class:`RecordingReader`) rather than the ``mcap`` library's
``iter_messages``: the replay must put a message within a couple of milliseconds of
its time while reading the file in the same thread, and the library decompresses and
parses a whole chunk (a second of the fleet, 0.5 MB for 16 robots at 100 Hz) in one
call of several milliseconds, its stream reader parses every message index record on
the way, and, on a file without a summary (a recorder killed with SIGKILL), it sorts
the whole file in memory and then raises on the torn end, losing everything.
:class:`RecordingReader` walks the records itself (the MCAP layout is small: a 9-byte
opcode/length header per record), decompresses a chunk a slice at a time (the
streaming APIs of ``zstandard`` and ``lz4``, which ``mcap`` itself uses), and does
that work in the gaps between due messages (:meth:`RecordingReader.pump` with a
deadline). Messages come out in log-time order through a heap: a message is released
only once every chunk that may hold an earlier one has been read (the chunks' own
start times, from the summary when the file has one or from the chunk records as they
come). Memory stays at a few chunks, whatever the file's length. A torn file replays
every complete record before the tear and says so (``truncated``).

Timing. One thread does everything, in this order of preference: put what is due;
read the file ahead (up to :data:`LOOKAHEAD_NS` of the recording) in slices that end
:data:`WORK_MARGIN_S` before the next message is due; sleep until :data:`SPIN_S`
before it (a sleep here wakes 0.1-0.2 ms late); spin on ``time.perf_counter`` for the
rest. Reading comes before sleeping because at ten times the speed a 16-robot fleet's
messages are 60 us apart: there are no long gaps to read a chunk in, only many short
ones. For every message the put's lateness (put time minus due time) goes into a
histogram of 1 % bins (bounded memory for any length of replay): :class:`ReplayStats`
reports p50, p99 and the exact maximum. On this 2-core machine that is 0.05-0.3 ms
p99 for 4 robots at 50 Hz replayed ten times faster, 0.05-1.3 ms for 16 at 100 Hz
(tools/bench/bench_replay.py and its README).
Subscribers with Python callbacks in the replaying process compete for the GIL with
the replay thread, and a thread waiting for the GIL can wait a whole switch interval
(5 ms): at 16 robots x 100 Hz x 10 that made p99 11-14 ms. Subscribe from another
process where timing matters.

:meth:`Replayer.pause` stops the clock (no put happens after it returns) and
:meth:`Replayer.resume` restarts it where it was.

Errors::

    FleetError
     +-- ReplayError   a file that cannot be replayed (not MCAP, unreadable, nothing on
                       raw channels, no key matching the filters); one line naming the
                       file and what to do
    ConfigError        an impossible option (rate <= 0, a negative offset, a bad regex)
"""

from __future__ import annotations

import heapq
import io
import logging
import math
import os
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, NamedTuple

import zenoh
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Metadata

from fleet.errors import ConfigError, FleetError
from fleet.recording.mcap_layout import RAW_PREFIX

__all__ = [
    "ChannelInfo",
    "RecordedMessage",
    "RecordingInfo",
    "RecordingReader",
    "ReplayError",
    "ReplayStats",
    "Replayer",
    "inspect_recording",
]

log = logging.getLogger(__name__)

MAGIC: Final = b"\x89MCAP0\r\n"
SPIN_S: Final = 0.0002  # sleep until this long before a put, then spin
SLICE_S: Final = 0.0002  # longest piece of reading done between two due messages
WORK_MIN_S: Final = 0.00006  # a gap this long before a due message is used for reading
WORK_MARGIN_S: Final = 0.00003  # reading stops this long before the message is due
LOOKAHEAD_NS: Final = 2_000_000_000  # read ahead this much of the recording, no more
MAX_SLEEP_S: Final = 0.05  # stop, pause and progress are looked at this often at least
PROGRESS_S: Final = 0.25
MIN_PASS_S: Final = 0.05  # a looping replay of an instant-long file still breathes
# Between declaring the publishers and the first put. Measured here under CPU load: a
# put right after declare_publisher was lost by the subscriber 1 time in 5, although
# matching_status was already true; 0.2 s later, never.
DECLARE_SETTLE_S: Final = 0.2
PIECE: Final = 8 * 1024  # decompressed bytes taken at a time (about 10 us)
_INF: Final = 1 << 64  # later than any log time (uint64 ns)

_HEADER: Final = struct.Struct("<BQ")  # record opcode, content length
_MESSAGE: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK: Final = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_U64: Final = struct.Struct("<Q")
_MESSAGE_OP: Final = int(Opcode.MESSAGE)
_CHANNEL_OP: Final = int(Opcode.CHANNEL)
_CHUNK_OP: Final = int(Opcode.CHUNK)


class ReplayError(FleetError):
    """A recording that cannot be replayed; ``str()`` is one line naming the file."""


# -- what a file holds ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """One MCAP channel: its id, topic and message encoding."""

    id: int
    topic: str
    encoding: str

    @property
    def raw_key(self) -> str | None:
        """The Zenoh key of a ``raw/K`` channel (``K``), else ``None``."""
        return self.topic[len(RAW_PREFIX):] if self.topic.startswith(RAW_PREFIX) else None


class RecordedMessage(NamedTuple):
    """One message as :meth:`RecordingReader.messages` yields it."""

    log_time: int
    publish_time: int
    sequence: int
    channel: ChannelInfo
    data: bytes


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


@dataclass
class RecordingInfo:
    """What :func:`inspect_recording` learns about a file without reading its messages.

    ``indexed``: the file has a summary with chunk indexes (a finished recording), read
    in chunk order through them; otherwise the records are walked from the start.
    ``truncated``: the data section is cut short (a recorder that was killed, or a copy
    cut short): records may be missing. A file whose data is whole but whose summary is
    torn is not indexed and not truncated. ``start_ns``/``end_ns``: log times of its
    first and last message (any channel; ``None`` without messages). ``channels``: those
    known before reading the chunks (all of them for an indexed file). ``metadata``:
    name -> string map.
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

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def raw_keys(self) -> list[str]:
        """The keys of the raw channels known so far, sorted."""
        return sorted({k for c in self.channels.values() if (k := c.raw_key) is not None})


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
    return ChannelInfo(rec.id, rec.topic, rec.message_encoding)


def inspect_recording(path: str | os.PathLike[str]) -> RecordingInfo:
    """Look at ``path``: its summary if it has one, else its top-level records (chunk
    times, metadata) without decompressing anything. Raises :class:`ReplayError` if it
    cannot be read or is not MCAP."""
    p = Path(path)
    f = _open(p)
    try:
        info = _from_summary(p, f)
        if info is None:
            info = _from_walk(p, f)
        return info
    finally:
        f.close()


def _from_summary(path: Path, f: IO[bytes]) -> RecordingInfo | None:
    """The info from the summary section, or None when there is none to trust."""
    try:
        f.seek(0)
        reader = SeekingReader(f)
        summary = reader.get_summary()
        if summary is None or not summary.chunk_indexes:
            return None
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception:  # a torn or damaged end, however it fails: walk the records
        return None
    channels = {cid: ChannelInfo(cid, c.topic, c.message_encoding)
                for cid, c in summary.channels.items()}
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
    stats = summary.statistics
    counts = dict(stats.channel_message_counts) if stats is not None else None
    if stats is not None and stats.message_count:
        start, end = stats.message_start_time, stats.message_end_time
    else:
        start = min(h.start_ns for h in chunks)
        end = max(h.end_ns for h in chunks)
    empty = stats is not None and stats.message_count == 0
    return RecordingInfo(path, True, False, None if empty else start, None if empty else end,
                         channels, metadata, counts, chunks)


def _from_walk(path: Path, f: IO[bytes]) -> RecordingInfo:
    walker = _Walker(path, f, read_chunks=False)
    chunks: list[_ChunkHead] = []
    start: int | None = None
    end: int | None = None
    while (item := walker.next()) is not None:
        if isinstance(item, _ChunkHead):
            if item.start_ns or item.end_ns:  # an empty chunk has 0, 0
                chunks.append(item)
                start = item.start_ns if start is None else min(start, item.start_ns)
                end = item.end_ns if end is None else max(end, item.end_ns)
        else:
            lt = item[0]
            start = lt if start is None else min(start, lt)
            end = lt if end is None else max(end, lt)
    return RecordingInfo(path, False, walker.truncated, start, end, walker.channels,
                         walker.metadata, None, [])


class _Walker:
    """The top-level records of an MCAP file, in file order, from just after the magic.

    :meth:`next` returns the next chunk (a :class:`_ChunkHead`, with its compressed
    bytes when ``read_chunks``) or top-level message ``(log, publish, seq, cid, data)``;
    it hands channels to ``on_channel``, keeps metadata and skips everything else
    (message indexes are seeked over, never parsed). ``None`` at the end of the data
    section or of the file; a record cut short by the end of the file sets ``truncated``.
    """

    def __init__(self, path: Path, f: IO[bytes], *, read_chunks: bool,
                 on_channel: Callable[[ChannelInfo], None] | None = None) -> None:
        self.path = path
        self.f = f
        self.read_chunks = read_chunks
        self.on_channel = on_channel
        self.size = os.fstat(f.fileno()).st_size
        self.channels: dict[int, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.truncated = False
        self.damaged: list[int] = []  # offsets of chunk records that make no sense
        self.done = False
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
                body = f.read(length)
                if length < _MESSAGE.size:
                    continue
                cid, seq, lt, pt = _MESSAGE.unpack_from(body)
                return lt, pt, seq, cid, body[_MESSAGE.size:]
            if op == _CHANNEL_OP:
                try:
                    ch = _channel(f.read(length))
                except (McapError, struct.error, UnicodeDecodeError):
                    continue
                self.channels[ch.id] = ch
                if self.on_channel is not None:
                    self.on_channel(ch)
            elif op == Opcode.METADATA:
                try:
                    md = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
                except (McapError, struct.error, UnicodeDecodeError):
                    continue
                self.metadata[md.name] = dict(md.metadata)
            else:
                f.seek(length, io.SEEK_CUR)
        return None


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
    start, end, usize, _crc, clen = _CHUNK.unpack(fixed)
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
    return _ChunkHead(start, end, offset, usize, compression, data, torn)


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

_Item = tuple[int, int, int, int, int, bytes]  # log, order, channel id, publish, seq, data
_WALK_BUDGET: Final = 1024  # top-level messages read in one step (files without chunks)


class RecordingReader:
    """The messages of a recording in log-time order, read a slice at a time.

    ``want(channel)`` picks the channels whose messages are kept (decided once per
    channel; ``on_channel`` is told of each kept one as it is found). Either iterate
    :meth:`messages`, or, in a loop that has other things to do in time (the replay),
    call :meth:`pump` with a deadline and take :meth:`peek` / :meth:`pop` while
    :meth:`ready`. ``cutoff_ns``: messages logged before it are dropped when read (a
    start offset). :meth:`close` (or ``with``) closes the file. After the end,
    ``truncated`` says whether the file was torn or damaged and ``read_error`` why
    reading stopped early, if it did.
    """

    def __init__(
        self,
        info: RecordingInfo,
        want: Callable[[ChannelInfo], bool] | None = None,
        *,
        on_channel: Callable[[ChannelInfo], None] | None = None,
    ) -> None:
        self.info = info
        self.path = info.path
        self._want_fn = want
        self._on_channel = on_channel
        self.channels: dict[int, ChannelInfo] = {}
        self._want: dict[int, bool] = {}
        self.cutoff_ns = 0
        self.truncated = info.truncated
        self.read_error: str | None = None
        self.heap: list[_Item] = []
        self.done = False  # every record has been read (the heap may still hold some)
        self._order = 0
        self._f: IO[bytes] | None = _open(info.path)
        self._size = os.fstat(self._f.fileno()).st_size
        self._walker: _Walker | None = None
        self._chunk_index = 0
        self._next: _ChunkHead | None = None  # the next chunk to decompress (walk)
        self._walk_ns = 0  # log time of the last top-level message read (walk)
        self._cur: _ChunkHead | None = None  # the chunk being parsed
        self._read: Callable[[int], bytes] | None = None
        self._buf = b""
        self._pos = 0
        try:
            if info.indexed:
                for ch in info.channels.values():
                    self._register(ch)
            else:
                self._walker = _Walker(info.path, self._f, read_chunks=True,
                                       on_channel=self._register)
            self._advance()
        except BaseException:
            self.close()
            raise

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """The file's metadata records (those read so far, for a walked file)."""
        if self._walker is None:
            return dict(self.info.metadata)
        return {**self.info.metadata, **self._walker.metadata}

    # -- lifecycle

    def close(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            f.close()
        self._read = None
        self._cur = None
        self.done = True

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _register(self, ch: ChannelInfo) -> None:
        if ch.id in self.channels:
            return
        self.channels[ch.id] = ch
        keep = self._want_fn(ch) if self._want_fn is not None else True
        self._want[ch.id] = keep
        if keep and self._on_channel is not None:
            self._on_channel(ch)

    # -- order

    @property
    def safe_ns(self) -> int:
        """Every message not read yet is logged at or after this time."""
        if self._cur is not None:
            return self._cur.start_ns
        if self.done:
            return _INF
        if self.info.indexed:
            chunks = self.info.chunks
            return chunks[self._chunk_index].start_ns if self._chunk_index < len(chunks) else _INF
        if self._next is not None:
            return self._next.start_ns
        return self._walk_ns

    def ready(self) -> bool:
        """The heap's first message is the next one in log-time order."""
        heap = self.heap
        return bool(heap) and (self.done or heap[0][0] <= self.safe_ns)

    def finished(self) -> bool:
        return self.done and not self.heap

    def wants_more(self) -> bool:
        """Reading on would help: not at the end, and less than LOOKAHEAD_NS read ahead
        (which bounds the memory to a few chunks)."""
        if self.done:
            return False
        heap = self.heap
        return not heap or self.safe_ns < heap[0][0] + LOOKAHEAD_NS

    def peek(self) -> _Item:
        return self.heap[0]

    def pop(self) -> _Item:
        return heapq.heappop(self.heap)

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

    def _fail(self, why: str) -> None:
        """Stop reading: the file cannot be read on from here."""
        self.read_error = self.read_error or why
        self.truncated = True
        log.warning("%s: %s; using what was read before it", self.path, why)
        self._cur = None
        self._read = None
        self.done = True

    def _damaged(self, head: _ChunkHead, why: str) -> None:
        """Skip the rest of a chunk that cannot be read; the next one is still found
        (through the index, or by the record's length)."""
        self.read_error = self.read_error or f"the chunk at byte {head.offset} {why}"
        self.truncated = True
        log.warning("%s: the chunk at byte %d %s; skipping the rest of it", self.path,
                    head.offset, why)

    def _advance(self) -> None:
        """Start the next chunk (reading the top-level records before it)."""
        f = self._f
        if f is None:
            self.done = True
            return
        if self.info.indexed:
            chunks = self.info.chunks
            while self._chunk_index < len(chunks):
                head = chunks[self._chunk_index]
                self._chunk_index += 1
                if head.end_ns < self.cutoff_ns or not self._has_wanted(head):
                    continue
                f.seek(head.offset)
                header = f.read(_HEADER.size)
                op, length = _HEADER.unpack(header) if len(header) == _HEADER.size else (0, 0)
                full = (_read_chunk(f, head.offset, length, True, self._size)
                        if op == _CHUNK_OP else None)
                if full is None or full.torn:
                    self._damaged(head, "that the index names is missing or damaged")
                    continue
                self._start(full)
                return
            self.done = True
            return
        walker = self._walker
        assert walker is not None
        if self._next is None:
            self._next = self._walk(walker)
            if self._next is None:
                if walker.done:
                    self._walk_end(walker)
                return
        head, self._next = self._next, None
        self._start(head)
        self._next = self._walk(walker)  # read ahead, so that safe_ns knows its start

    def _walk_end(self, walker: _Walker) -> None:
        self.done = True
        self.truncated = self.truncated or walker.truncated

    def _has_wanted(self, head: _ChunkHead) -> bool:
        if head.channels is None:
            return True
        return any(self._want.get(cid, False) for cid in head.channels)

    def _walk(self, walker: _Walker) -> _ChunkHead | None:
        """Walk to the next chunk, pushing top-level messages on the way (at most
        _WALK_BUDGET of them: then None with the walker not done)."""
        for _ in range(_WALK_BUDGET):
            item = walker.next()
            while walker.damaged:
                self._damaged(_ChunkHead(0, 0, walker.damaged.pop(0)), "is damaged")
            if item is None:
                return None
            if isinstance(item, _ChunkHead):
                return item
            lt, pt, seq, cid, data = item
            self._walk_ns = lt
            if self._want.get(cid) and lt >= self.cutoff_ns:
                self._order += 1
                heapq.heappush(self.heap, (lt, self._order, cid, pt, seq, data))
        return None

    def _start(self, head: _ChunkHead) -> None:
        self._read = _pieces(self.path, head.compression, head.data)
        self._cur = head
        self._buf = b""
        self._pos = 0

    def _end_chunk(self, leftover: int) -> None:
        head = self._cur
        self._cur = None
        self._read = None
        self._buf = b""
        self._pos = 0
        if head is not None and (head.torn or leftover):
            self.truncated = True
            if not head.torn:
                self._damaged(head, "ends inside a record")
        walker = self._walker
        if walker is not None and self._next is None and walker.done:
            self._walk_end(walker)

    def _parse(self, deadline: float) -> None:
        read = self._read
        assert read is not None
        buf, pos = self._buf, self._pos
        want = self._want
        heap = self.heap
        cutoff = self.cutoff_ns
        push = heapq.heappush
        unpack_header = _HEADER.unpack_from
        unpack_message = _MESSAGE.unpack_from
        data_at = _HEADER.size + _MESSAGE.size
        usize = self._cur.usize if self._cur is not None else 0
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
                    self._end_chunk(len(buf) - pos)
                    return
                buf = buf[pos:] + piece
                pos = 0
                if time.perf_counter() > deadline:
                    return
        except (McapError, struct.error, UnicodeDecodeError, ValueError, zstandard.ZstdError,
                RuntimeError) as exc:  # lz4 raises RuntimeError on bad data
            head = self._cur
            if head is not None and not head.torn:  # a torn one just ends at the tear
                self._damaged(head, f"cannot be read ({exc})")
            self._end_chunk(0)
        finally:
            if self._cur is not None:
                self._buf, self._pos = buf, pos

    def messages(self) -> Iterator[RecordedMessage]:
        """Every wanted message in log-time order (reading as it goes)."""
        while True:
            if self.ready():
                lt, _o, cid, pt, seq, data = heapq.heappop(self.heap)
                yield RecordedMessage(lt, pt, seq, self.channels[cid], data)
            elif self.done:
                return
            else:
                self.pump(math.inf)


# -- the replay ----------------------------------------------------------------------------


_LOG_STEP: Final = math.log(1.01)
_BINS: Final = 2048  # 1 us to beyond 10 s in 1 % steps


class _Lateness:
    """A histogram of put lateness in 1 % bins from 1 us; exact max."""

    def __init__(self) -> None:
        self.bins = [0] * _BINS
        self.count = 0
        self.max_s = 0.0

    def add(self, late_s: float) -> None:
        self.count += 1
        if late_s > self.max_s:
            self.max_s = late_s
        us = late_s * 1e6
        i = 0 if us < 1.0 else min(int(math.log(us) / _LOG_STEP) + 1, _BINS - 1)
        self.bins[i] += 1

    def quantile_ms(self, q: float) -> float | None:
        if not self.count:
            return None
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen >= rank:
                upper_us = 1.0 if i == 0 else math.exp(i * _LOG_STEP)
                return min(upper_us / 1e3, self.max_s * 1e3)
        return self.max_s * 1e3


@dataclass
class ReplayStats:
    """What a replay did. ``error_*_ms``: how late the puts were against their due time
    (p50 and p99 to 1 %, max exact; None before any put); ``loops``: passes completed;
    ``duration_s``: wall time from the first due message to the end, pauses included."""

    messages: int = 0
    per_key: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    paused_s: float = 0.0
    loops: int = 0
    error_p50_ms: float | None = None
    error_p99_ms: float | None = None
    error_max_ms: float | None = None
    truncated: bool = False
    stopped: bool = False
    read_error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "messages": self.messages,
            "per_key": dict(sorted(self.per_key.items())),
            "duration_s": round(self.duration_s, 3),
            "paused_s": round(self.paused_s, 3),
            "loops": self.loops,
            "error_p50_ms": self.error_p50_ms,
            "error_p99_ms": self.error_p99_ms,
            "error_max_ms": self.error_max_ms,
            "truncated": self.truncated,
            "stopped": self.stopped,
            "read_error": self.read_error,
        }


Progress = Callable[[float, float], object]


class Replayer:
    """Publish the raw channels of the recording at ``path`` on a Zenoh session opened
    from ``zconf`` (see the module doc). The file is inspected here: a file that cannot
    be replayed raises :class:`ReplayError` now, not in :meth:`run`.

    ``rate``: time scale (10 = ten times faster). ``loop``: start again at the end until
    stopped. ``start_offset_s``: skip that much of the beginning. ``start_paused``: the
    clock waits for :meth:`resume`. ``topics`` (exact keys; ``raw/K`` is taken as ``K``),
    ``regex`` and ``exclude`` (``re.search`` on the key) pick the keys; with several,
    a key must pass all. ``wait_for_subscribers_s``: before starting the clock, wait up
    to that long until every publisher has a matching subscriber (Zenoh learns of remote
    subscriptions shortly after the session opens; without the wait the first messages
    may reach nobody). The clock starts :data:`DECLARE_SETTLE_S` after the publishers
    are declared in any case. ``info``: the file's :func:`inspect_recording`, if the
    caller has it already (it is not read again).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        zconf: zenoh.Config,
        *,
        rate: float = 1.0,
        loop: bool = False,
        start_offset_s: float = 0.0,
        start_paused: bool = False,
        topics: Sequence[str] = (),
        regex: str | None = None,
        exclude: str | None = None,
        wait_for_subscribers_s: float = 0.0,
        info: RecordingInfo | None = None,
    ) -> None:
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise ConfigError("rate", str(rate), "must be a positive number (10 = ten "
                              "times faster, 0.5 = half speed)")
        if not (math.isfinite(start_offset_s) and start_offset_s >= 0):
            raise ConfigError("start offset", str(start_offset_s),
                              "must be 0 or more seconds into the recording")
        self._regex = _compile("regex", regex)
        self._exclude = _compile("exclude regex", exclude)
        self.path = Path(path)
        self.zconf = zconf
        self.rate = float(rate)
        self.loop = loop
        self.start_offset_s = float(start_offset_s)
        self.topics = frozenset(t[len(RAW_PREFIX):] if t.startswith(RAW_PREFIX) else t
                                for t in topics)
        self.wait_for_subscribers_s = wait_for_subscribers_s
        self._lock = threading.Condition(threading.Lock())
        self._paused = start_paused
        self._pause_began: float | None = None  # perf_counter when the pause began
        self._paused_total = 0.0
        # ``info``: the caller's own inspect_recording(path), not read twice
        self.info = info if info is not None else inspect_recording(self.path)
        self._check_file()

    # -- what to replay

    def selects(self, key: str) -> bool:
        """Whether key ``key`` passes the filters."""
        if self.topics and key not in self.topics:
            return False
        if self._regex is not None and self._regex.search(key) is None:
            return False
        return self._exclude is None or self._exclude.search(key) is None

    def _filters(self) -> str:
        parts = []
        if self.topics:
            parts.append("topics " + ", ".join(sorted(self.topics)))
        if self._regex is not None:
            parts.append(f"regex {self._regex.pattern!r}")
        if self._exclude is not None:
            parts.append(f"exclude regex {self._exclude.pattern!r}")
        return " and ".join(parts)

    def _no_match(self, keys: Sequence[str]) -> ReplayError:
        shown = ", ".join(keys[:6]) + (f" (+{len(keys) - 6} more)" if len(keys) > 6 else "")
        return ReplayError(
            f"{self.path}: no recorded key passes the {self._filters()}; the recorded keys "
            f"are {shown}"
        )

    def _check_file(self) -> None:
        info = self.info
        if info.start_ns is None:
            raise ReplayError(f"{self.path}: holds no messages: nothing to replay")
        if info.indexed:
            raw = [c for c in info.channels.values() if c.raw_key is not None]
            if info.message_counts is not None:
                raw = [c for c in raw if info.message_counts.get(c.id, 0) > 0]
            if not raw:
                raise ReplayError(
                    f"{self.path}: has no messages on raw/ channels (the wire bytes replay "
                    "publishes); record it with fleet record, which writes them"
                )
            keys = sorted({k for c in raw if (k := c.raw_key) is not None})
            if not any(self.selects(k) for k in keys):
                raise self._no_match(keys)
            for t in sorted(self.topics - set(keys)):
                log.warning("%s: topic %s was not recorded", self.path, t)
        else:
            self._check_walked()
        if self.start_offset_s > 0 and self.start_offset_s >= info.duration_s:
            raise ReplayError(
                f"{self.path}: a start offset of {self.start_offset_s:g} s is past the end "
                f"of the {info.duration_s:.1f} s recording; give a smaller offset"
            )

    def _check_walked(self) -> None:
        """An unindexed file: read chunks until a raw channel turns up (the recorder
        defines its channels in the first chunk), so that a file without any fails now."""
        found: list[ChannelInfo] = []
        with RecordingReader(self.info, lambda ch: ch.raw_key is not None,
                             on_channel=found.append) as reader:
            while not found and not reader.done:
                reader.pump(math.inf)
            if not found:
                raise ReplayError(
                    f"{self.path}: has no raw/ channels (the wire bytes replay publishes) "
                    f"in what is readable{' of this truncated file' if reader.truncated else ''}"
                    "; record it with fleet record, which writes them"
                )

    # -- pause

    def pause(self) -> None:
        """Stop the clock; no message is published after this returns, until resume()."""
        with self._lock:
            self._set_paused(True)

    def resume(self) -> None:
        """Restart the clock where it stopped."""
        with self._lock:
            self._set_paused(False)

    def toggle_pause(self) -> bool:
        """Pause if running, resume if paused; returns whether it is paused now."""
        with self._lock:
            self._set_paused(not self._paused)
            return self._paused

    def _set_paused(self, paused: bool) -> None:  # with self._lock held
        if paused == self._paused:
            return
        now = time.perf_counter()
        self._paused = paused
        if paused:
            self._pause_began = now
        else:
            if self._pause_began is not None:
                self._paused_total += now - self._pause_began
            self._pause_began = None
            self._lock.notify_all()

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def _shift(self, now: float) -> float:
        """Seconds the clock has been stopped, up to ``now``."""
        with self._lock:
            total = self._paused_total
            if self._paused and self._pause_began is not None:
                total += now - self._pause_began
            return total

    # -- the run

    def run(self, stop: threading.Event, progress: Progress | None = None) -> ReplayStats:
        """Replay until the end (every loop, with ``loop``) or until ``stop`` is set.
        ``progress(position_s, total_s)`` is called about every 0.25 s on this thread, in
        a gap between messages when there is one (keep it short): the position in the
        recording and its length, both from its first raw message."""
        try:
            session = zenoh.open(self.zconf)
        except zenoh.ZError as exc:
            raise FleetError(f"cannot open the Zenoh session: {exc}") from None
        run = _Run(self, session, stop, progress)
        try:
            return run.go()
        finally:
            run.close()
            session.close()  # type: ignore[no-untyped-call]  # the stub leaves it unannotated


def _compile(what: str, pattern: str | None) -> re.Pattern[str] | None:
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise ConfigError(what, pattern, f"not a regular expression: {exc}") from None


class _Run:
    """One :meth:`Replayer.run`: the session's publishers, the readers, the schedule."""

    def __init__(self, rp: Replayer, session: zenoh.Session, stop: threading.Event,
                 progress: Progress | None) -> None:
        self.rp = rp
        self.session = session
        self.stop = stop
        self.progress = progress
        self.stats = ReplayStats()
        self.late = _Lateness()
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.by_channel: dict[int, zenoh.Publisher | None] = {}  # None: filtered out
        self.key_of: dict[int, str] = {}
        self.counts: dict[int, int] = {}
        self.readers: list[RecordingReader] = []
        self.upcoming: RecordingReader | None = None  # the next pass, read ahead
        self.zero_ns: int | None = None
        self.offset_ns = round(rp.start_offset_s * 1e9)
        self.total_s = 0.0
        self.next_progress = 0.0
        self.declared_at = 0.0  # monotonic time of the last declare_publisher

    def close(self) -> None:
        for r in self.readers:
            r.close()
        self.readers = []
        for pub in self.publishers.values():
            try:
                pub.undeclare()  # type: ignore[no-untyped-call]
            except Exception:  # the session may be gone already; close anyway
                log.debug("undeclare failed", exc_info=True)
        self.publishers = {}

    def _on_channel(self, ch: ChannelInfo) -> None:
        key = ch.raw_key
        if key is None:
            return
        self.key_of[ch.id] = key
        if not self.rp.selects(key):
            self.by_channel[ch.id] = None
            return
        pub = self.publishers.get(key)
        if pub is None:
            pub = self.publishers[key] = self.session.declare_publisher(key)
            self.declared_at = time.monotonic()
        self.by_channel[ch.id] = pub

    def _reader(self) -> RecordingReader:
        reader = RecordingReader(self.rp.info, lambda ch: ch.raw_key is not None,
                                 on_channel=self._on_channel)
        self.readers.append(reader)
        if self.zero_ns is not None:
            reader.cutoff_ns = self.zero_ns + self.offset_ns
        return reader

    def _drop(self, reader: RecordingReader) -> None:
        reader.close()
        if reader in self.readers:
            self.readers.remove(reader)

    def _prefill(self, reader: RecordingReader, *, ahead: bool) -> bool:
        """Read until the first message to publish is at hand; False if there is none.
        ``ahead``: then read ahead as far as the replay reads (before the clock starts;
        between two passes the gaps of the last one have done that)."""
        while not self.stop.is_set():
            if reader.ready():
                lt, _o, cid, *_ = reader.peek()
                if self.zero_ns is None:
                    self.zero_ns = lt
                    reader.cutoff_ns = lt + self.offset_ns
                if lt < reader.cutoff_ns or self.by_channel.get(cid) is None:
                    reader.pop()
                    continue
                while ahead and reader.wants_more() and not self.stop.is_set():
                    reader.pump(math.inf)
                return True
            if reader.finished():
                return False
            reader.pump(time.perf_counter() + 0.01)
        return False

    def _linked(self) -> bool:
        info = self.session.info
        return bool(list(info.peers_zid()) or list(info.routers_zid()))

    def _wait_for_subscribers(self) -> None:
        """Before the clock starts: at least DECLARE_SETTLE_S after the publishers were
        declared, and, with ``wait_for_subscribers_s``, until each has a subscriber."""
        limit = self.rp.wait_for_subscribers_s
        ready_at = self.declared_at
        if limit > 0 and self.publishers:
            deadline = time.monotonic() + limit
            waited = False
            # matching_status alone is true too early: measured, a peer that had not
            # even connected yet "matched", and the first 0.2-0.5 s of puts were lost;
            # so also wait for a connected session (a peer or a router) to send to
            while not (self._linked() and all(p.matching_status
                                              for p in self.publishers.values())):
                waited = True
                if time.monotonic() >= deadline or self.stop.is_set():
                    log.warning("%s: not every key had a subscriber after %g s; replaying "
                                "anyway", self.rp.path, limit)
                    break
                self.stop.wait(0.01)
            if waited:
                # a connection that has just come up: give its declarations the same
                # settling time as a new publisher's
                ready_at = time.monotonic()
        settle = ready_at + DECLARE_SETTLE_S - time.monotonic()
        if settle > 0:
            self.stop.wait(settle)

    def _nothing(self, reader: RecordingReader) -> ReplayError:
        rp = self.rp
        if self.zero_ns is None:
            return ReplayError(
                f"{rp.path}: has no messages on raw/ channels (the wire bytes replay "
                "publishes); record it with fleet record, which writes them"
            )
        keys = sorted(set(self.key_of.values()))
        if any(rp.selects(k) for k in keys) and self.offset_ns:
            return ReplayError(
                f"{rp.path}: no message of the keys chosen comes after the start offset "
                f"of {rp.start_offset_s:g} s; give a smaller offset"
            )
        return rp._no_match(keys)

    def go(self) -> ReplayStats:
        rp, stats = self.rp, self.stats
        reader = self._reader()
        if not self._prefill(reader, ahead=True):
            self._merge(reader)
            if self.stop.is_set():
                stats.stopped = True
                return self._finish(None, 0.0)
            raise self._nothing(reader)
        self._wait_for_subscribers()
        assert self.zero_ns is not None
        end_ns = rp.info.end_ns if rp.info.end_ns is not None else self.zero_ns
        self.total_s = max(0.0, (end_ns - self.zero_ns) / 1e9)
        inv = 1.0 / (rp.rate * 1e9)
        base = time.perf_counter()
        with rp._lock:
            rp._paused_total = 0.0
            if rp._paused:
                rp._pause_began = base  # a pause before the start stops nothing yet
        first = base
        while True:
            last_lt, completed = self._pass(reader, base, inv)
            self._merge(reader)
            if not completed:
                stats.stopped = True
                break
            stats.loops += 1
            if not rp.loop:
                break
            base += max((last_lt - reader.cutoff_ns) * inv, MIN_PASS_S)
            self._drop(reader)
            reader, self.upcoming = self.upcoming or self._reader(), None
            if not self._prefill(reader, ahead=False):
                stats.stopped = self.stop.is_set()
                break
        return self._finish(first, time.perf_counter())

    def _merge(self, reader: RecordingReader) -> None:
        self.stats.truncated = self.stats.truncated or reader.truncated
        self.stats.read_error = self.stats.read_error or reader.read_error

    def _finish(self, first: float | None, end: float) -> ReplayStats:
        stats, late = self.stats, self.late
        if first is not None:
            stats.duration_s = max(0.0, end - first)
            stats.paused_s = self.rp._shift(end)
        stats.messages = late.count
        per_key: dict[str, int] = {}
        for cid, n in self.counts.items():
            key = self.key_of[cid]
            per_key[key] = per_key.get(key, 0) + n
        stats.per_key = per_key
        stats.error_p50_ms = late.quantile_ms(0.50)
        stats.error_p99_ms = late.quantile_ms(0.99)
        stats.error_max_ms = late.max_s * 1e3 if late.count else None
        return stats

    def _call_progress(self, reader: RecordingReader, now: float, base: float) -> None:
        self.next_progress = now + PROGRESS_S
        if self.progress is None:
            return
        pos_s = (now - base - self.rp._shift(now)) * self.rp.rate + self.offset_ns / 1e9
        try:
            self.progress(min(max(pos_s, 0.0), self.total_s), self.total_s)
        except Exception:  # a display's bug must not end the replay
            log.exception("progress callback failed")

    def _read_ahead(self, reader: RecordingReader, deadline: float) -> bool:
        """Use a gap: read this pass ahead, or, looping, the next pass's start. Returns
        whether there was anything to do."""
        if reader.wants_more():
            reader.pump(deadline)
            return True
        if not (self.rp.loop and reader.done):
            return False
        up = self.upcoming
        if up is None:
            self.upcoming = self._reader()
            return True
        if up.wants_more():
            up.pump(deadline)
            return True
        return False

    def _pass(self, reader: RecordingReader, base: float, inv: float) -> tuple[int, bool]:
        """One pass over the file: (log time of its last message, whether it ran to the
        end rather than being stopped)."""
        rp = self.rp
        lock = rp._lock
        stop = self.stop
        by_channel = self.by_channel
        counts = self.counts
        late = self.late
        clock = time.perf_counter
        heappop = heapq.heappop
        heap = reader.heap
        cutoff = reader.cutoff_ns
        last_lt = cutoff
        self.next_progress = min(self.next_progress, base)  # the first gap reports
        while True:
            if stop.is_set():
                return last_lt, False
            if not reader.ready():
                if reader.finished():
                    return last_lt, True
                reader.pump(clock() + SLICE_S)
                continue
            lt, _o, cid, _pt, _seq, data = heap[0]
            pub = by_channel.get(cid)
            if pub is None or lt < cutoff:
                heappop(heap)
                continue
            now = clock()
            with lock:
                paused = rp._paused
                shift = rp._paused_total
            if paused:
                if now >= self.next_progress:
                    self._call_progress(reader, now, base)
                with lock:
                    if rp._paused:
                        lock.wait(MAX_SLEEP_S)
                continue
            due = base + shift + (lt - cutoff) * inv
            wait = due - now
            if wait > 0:
                # Reading comes before sleeping: at 10x a fleet's messages are tens of
                # microseconds apart, and the file must still be read between them.
                if wait > WORK_MIN_S and self._read_ahead(
                        reader, min(now + SLICE_S, due - WORK_MARGIN_S)):
                    continue
                if now >= self.next_progress and wait > SPIN_S + 0.001:
                    self._call_progress(reader, now, base)
                    continue
                if wait > SPIN_S:
                    stop.wait(min(wait - SPIN_S, MAX_SLEEP_S))
                    continue
                while clock() < due:
                    pass
            with lock:
                if rp._paused:
                    continue
                t_put = clock()
                pub.put(data)
            heappop(heap)
            late.add(t_put - due)
            counts[cid] = counts.get(cid, 0) + 1
            last_lt = lt
            if t_put >= self.next_progress + PROGRESS_S:  # overdue: no gap came
                self._call_progress(reader, t_put, base)
