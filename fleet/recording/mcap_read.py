"""Reading the fleet's MCAP files in one pass, finished or cut short.

A recorder or agent killed mid-run leaves a file without its summary and footer, which
the ``mcap`` library's seeking reader refuses. :class:`McapScan` reads any of them
front to back with the library's stream reader (CRCs checked): schemas, channels,
metadata and messages in file order, stopping cleanly at a cut-off record and saying
so (``truncated``). The fleet's writers close a chunk every second, so a cut-off file
loses at most that much.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from fleet.recording.mcap_sink import RecordError

__all__ = ["McapScan", "metadata_values"]


def metadata_values(meta: dict[str, str]) -> dict[str, Any]:
    """A metadata record's values with the JSON ones decoded (strings stay strings)."""
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


class McapScan:
    """One front-to-back pass over the MCAP file ``path``.

    Iterate :meth:`messages` once; :attr:`channels`, :attr:`schemas` and
    :attr:`metadata` fill in as the pass goes (all of them are known at the end; the
    fleet's writers put the first metadata before any message). Raises
    :class:`~fleet.recording.mcap_sink.RecordError` for a file that is missing or not MCAP.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.metadata: dict[str, dict[str, Any]] = {}
        self.truncated = False
        self.problem = ""  # why the pass ended early
        try:
            self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115  # closed after the pass
        except OSError as exc:
            raise RecordError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        if self._file.read(8) != b"\x89MCAP0\r\n":
            self._file.close()
            raise RecordError(f"{self.path}: not an MCAP file (no MCAP magic at the start)")
        self._file.seek(0)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[Channel, Message]]:
        """``(channel, message)`` in file order, of ``topics`` only if given."""
        wanted = None if topics is None else set(topics)
        keep: dict[int, bool] = {}
        try:
            for record in StreamReader(self._file, validate_crcs=True).records:
                if isinstance(record, Message):
                    ok = keep.get(record.channel_id)
                    if ok is None:
                        ch = self.channels.get(record.channel_id)
                        ok = ch is not None and (wanted is None or ch.topic in wanted)
                        keep[record.channel_id] = ok
                    if ok:
                        yield self.channels[record.channel_id], record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                    keep.pop(record.id, None)
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = metadata_values(dict(record.metadata))
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
            # a record cut off by a kill (EndOfFile, a short chunk, a bad CRC)
            self.truncated = True
            self.problem = f"{type(exc).__name__}: {exc}".strip()
        finally:
            self._file.close()

    def schema_name(self, channel: Channel) -> str | None:
        s = self.schemas.get(channel.schema_id)
        return None if s is None else s.name


def summary_of(path: str | Path) -> tuple[dict[str, int], dict[str, dict[str, Any]]] | None:
    """A finished file's message count per topic and its metadata, read from the
    summary section without a pass over the data; None for a file without one (cut
    short, or not MCAP)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            counts = {
                ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                for cid, ch in summary.channels.items()
            }
            meta = {m.name: metadata_values(dict(m.metadata)) for m in reader.iter_metadata()}
    except (McapError, OSError, ValueError, struct.error):
        return None
    return counts, meta
