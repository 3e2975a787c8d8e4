"""One MCAP file being written: channels made on first use, chunks closed every second.

:class:`McapSink` wraps the ``mcap`` library's writer for the recorder and the agent
log. What it adds:

* **A killed writer leaves a readable file.** The writer is flushed (its chunk closed
  and written, the stream flushed) at least every ``flush_s``, so after a SIGKILL every
  message older than that is in a complete chunk, which the ``mcap`` reader reads back
  from the start of the file (the file has no summary then, so it is read as a stream).
* **Schemas and channels on demand**, by topic; each file of a split recording
  registers its own, so every file stands alone.
* **One error type.** Any ``OSError`` on open, write or close (a full disk, a path
  that cannot be written) becomes :class:`RecordError` naming the file and the cause.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any, Final, Literal

from mcap.writer import CompressionType, Writer

from fleet.errors import FleetError
from fleet.recording.mcap_layout import JSONSCHEMA, schema_bytes

__all__ = [
    "COMPRESSIONS",
    "Compression",
    "McapSink",
    "RecordError",
    "free_split",
    "make_parent",
    "metadata_strings",
    "split_path",
]

Compression = Literal["zstd", "lz4", "none"]
COMPRESSIONS: Final[dict[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
PROFILE: Final = ""  # not a ROS profile: json and msgpack channels
LIBRARY: Final = "omnifleet"
FLUSH_S: Final = 1.0
CHUNK_BYTES: Final = 1 << 20
_MESSAGE_OVERHEAD: Final = 31  # a Message record's opcode, length, ids and times


class RecordError(FleetError):
    """An MCAP file that cannot be written (or read back); the message names it."""


def metadata_strings(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is string -> string: strings as they are, anything else as JSON."""
    return {
        str(k): v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
        for k, v in values.items()
    }


def split_path(base: Path, index: int) -> Path:
    """The ``index``-th file of a split recording: ``run.mcap``, ``run_1.mcap``, ..."""
    if index == 0:
        return base
    return base.with_name(f"{base.stem}_{index}{base.suffix or '.mcap'}")


def free_split(base: Path) -> Path:
    """The first split name of ``base`` with no file of its own (``run_1.mcap``, ...)."""
    index = 1
    while split_path(base, index).exists():
        index += 1
    return split_path(base, index)


def make_parent(path: Path) -> None:
    """Create ``path``'s directory if missing; :class:`RecordError` if it cannot be."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordError(f"{path}: cannot create its directory: {exc.strerror or exc}") from None


def _why(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "the disk is full (no space left on device); free space or record elsewhere"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{exc.strerror}; choose a path you can write"
    if exc.errno in (errno.ENOENT, errno.ENOTDIR):
        return f"{exc.strerror}; the directory must exist"
    if exc.errno == errno.EISDIR:
        return "is a directory; give a file name ending in .mcap"
    return exc.strerror or str(exc)


class McapSink:
    """An MCAP file at ``path``, open from construction to :meth:`close`. Not thread-safe:
    one writer thread owns it."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: Compression = "zstd",
        chunk_bytes: int = CHUNK_BYTES,
        flush_s: float = FLUSH_S,
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        self.path = Path(path)
        self.flush_s = flush_s
        self.messages = 0
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._dirty = False
        self._open_bytes = 0  # messages in the open chunk, uncompressed
        self._last_flush = time.monotonic()
        self._closed = False
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115  # closed in close()
        except OSError as exc:
            raise RecordError(f"{self.path}: cannot write: {_why(exc)}") from None
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_bytes, compression=COMPRESSIONS[compression]
            )
            self._writer.start(profile=PROFILE, library=LIBRARY)
            for name, values in (metadata or {}).items():
                self._writer.add_metadata(name, metadata_strings(values))
            self._file.flush()
        except OSError as exc:
            self._abandon()
            raise RecordError(f"{self.path}: cannot write: {_why(exc)}") from None

    def channel(self, topic: str, encoding: str, schema: str | None) -> int:
        """The channel id of ``topic`` (registered, with its schema, on first use)."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        schema_id = 0
        if schema is not None:
            schema_id = self._schemas.get(schema, 0)
            if not schema_id:
                schema_id = self._guard(
                    self._writer.register_schema, schema, JSONSCHEMA, schema_bytes(schema)
                )
                self._schemas[schema] = schema_id
        cid = int(self._guard(self._writer.register_channel, topic, encoding, schema_id))
        self._channels[topic] = cid
        return cid

    def write(self, channel_id: int, log_ns: int, publish_ns: int, sequence: int,
              data: bytes) -> None:
        self._guard(
            self._writer.add_message,
            channel_id,
            log_ns,
            data,
            publish_ns,
            sequence & 0xFFFFFFFF,  # MCAP's sequence is uint32
        )
        self.messages += 1
        self._dirty = True
        self._open_bytes += len(data) + _MESSAGE_OVERHEAD

    def metadata(self, name: str, values: Mapping[str, Any]) -> None:
        self._guard(self._writer.add_metadata, name, metadata_strings(values))

    def maybe_flush(self, now: float | None = None) -> bool:
        """Close the chunk and flush the file if ``flush_s`` has passed since the last
        time (and something was written); returns whether it did."""
        now = time.monotonic() if now is None else now
        if not self._dirty or now - self._last_flush < self.flush_s:
            return False
        self.flush(now)
        return True

    def flush(self, now: float | None = None) -> None:
        self._guard(self._writer.flush)
        self._dirty = False
        self._open_bytes = 0
        self._last_flush = time.monotonic() if now is None else now

    @property
    def size(self) -> int:
        """Bytes in the file so far, the open chunk counted uncompressed (so a split
        at a size limit comes early rather than late)."""
        try:
            return self._file.tell() + self._open_bytes
        except (OSError, ValueError):
            return self._open_bytes

    def close(self, metadata: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Write ``metadata``, the summary and the footer, and close the file."""
        if self._closed:
            return
        try:
            for name, values in (metadata or {}).items():
                self._writer.add_metadata(name, metadata_strings(values))
            self._writer.finish()  # type: ignore[no-untyped-call]
            self._file.close()
        except OSError as exc:
            self._abandon()
            raise RecordError(f"{self.path}: cannot finish: {_why(exc)}") from None
        self._closed = True

    def _abandon(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._file.close()

    def _guard(self, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except OSError as exc:
            self._abandon()
            raise RecordError(f"{self.path}: cannot write: {_why(exc)}") from None
