"""``fleet replay``: a recording's wire bytes published again, with their timing.

A :class:`Replayer` reads the ``raw/K`` channels of a fleet recording
(:mod:`fleet.recording.mcap_layout`) and puts each message's exact bytes on Zenoh key ``K``, one
declared publisher per key, at ``start + (log_time - first - offset) / rate``:
``first`` is the first message of any raw channel, so keys left out by the filters
keep their place in time, and ``offset`` (``start_offset_s``) skips the beginning.

The file is read by :class:`fleet.recording.mcap_read.McapScan`, in log-time order,
in slices that fit between two due messages (:meth:`~fleet.recording.mcap_read.McapScan.pump`
with a deadline): a whole chunk (a second of the fleet, 0.5 MB for 16 robots at
100 Hz) takes several milliseconds to decompress and parse, and the replay must put a
message within a couple of milliseconds of its time while reading the file in the same
thread. A torn file replays every complete record before the tear and says so
(``truncated``).

Timing. One thread does everything, in this order of preference: put what is due;
read the file ahead (up to :data:`~fleet.recording.mcap_read.LOOKAHEAD_NS` of the
recording) in slices that end :data:`WORK_MARGIN_S` before the next message is due;
sleep until :data:`SPIN_S` before it (a sleep here wakes 0.1-0.2 ms late); spin on
``time.perf_counter`` for the rest. Reading comes before sleeping because at ten times
the speed a 16-robot fleet's messages are 60 us apart: there are no long gaps to read a
chunk in, only many short ones. For every message the put's lateness (put time minus
due time) goes into a histogram of 1 % bins (bounded memory for any length of replay):
:class:`ReplayStats` reports p50, p99 and the exact maximum. On this 2-core machine that
is 0.05-0.3 ms p99 for 4 robots at 50 Hz replayed ten times faster, 0.05-1.3 ms for 16
at 100 Hz (tools/bench/bench_replay.py and its README).
Subscribers with Python callbacks in the replaying process compete for the GIL with
the replay thread, and a thread waiting for the GIL can wait a whole switch interval
(5 ms): at 16 robots x 100 Hz x 10 that made p99 11-14 ms. Subscribe from another
process where timing matters.

:meth:`Replayer.pause` stops the clock (no put happens after it returns) and
:meth:`Replayer.resume` restarts it where it was.

Errors::

    FleetError
     +-- ReplayError   a file that cannot be replayed (not MCAP, unreadable, another
                       program's file, nothing on raw channels, no key matching the
                       filters); one line naming the file and what to do
    ConfigError        an impossible option (rate <= 0, a negative offset, a bad regex)
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import zenoh

from fleet.errors import ConfigError, FleetError
from fleet.recording.mcap_layout import RAW_PREFIX
from fleet.recording.mcap_read import (
    ChannelInfo,
    McapScan,
    RecordingInfo,
    ReplayError,
    inspect_recording,
)

# inspect_recording is named here too: ``fleet replay`` inspects the file (for its
# Zenoh settings) and hands the result to the Replayer
__all__ = ["ReplayStats", "Replayer", "inspect_recording"]

log = logging.getLogger(__name__)

SPIN_S: Final = 0.0002  # sleep until this long before a put, then spin
SLICE_S: Final = 0.0002  # longest piece of reading done between two due messages
WORK_MIN_S: Final = 0.00006  # a gap this long before a due message is used for reading
WORK_MARGIN_S: Final = 0.00003  # reading stops this long before the message is due
MAX_SLEEP_S: Final = 0.05  # stop, pause and progress are looked at this often at least
PROGRESS_S: Final = 0.25
MIN_PASS_S: Final = 0.05  # a looping replay of an instant-long file still breathes
# Between declaring the publishers and the first put. Measured here under CPU load: a
# put right after declare_publisher was lost by the subscriber 1 time in 5, although
# matching_status was already true; 0.2 s later, never.
DECLARE_SETTLE_S: Final = 0.2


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
        if info.channels_complete:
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
            self._find_raw_channel()
        if self.start_offset_s > 0 and self.start_offset_s >= info.duration_s:
            raise ReplayError(
                f"{self.path}: a start offset of {self.start_offset_s:g} s is past the end "
                f"of the {info.duration_s:.1f} s recording; give a smaller offset"
            )

    def _find_raw_channel(self) -> None:
        """A file whose channels are not all in its summary (no summary, or one that
        does not repeat them): read chunks until a raw channel turns up (the recorder
        defines its channels in the first chunk), so that a file without any fails now."""
        found: list[ChannelInfo] = []
        with McapScan(self.info, lambda ch: ch.raw_key is not None,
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
        self.readers: list[McapScan] = []
        self.upcoming: McapScan | None = None  # the next pass, read ahead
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

    def _reader(self) -> McapScan:
        reader = McapScan(self.rp.info, lambda ch: ch.raw_key is not None,
                          on_channel=self._on_channel)
        self.readers.append(reader)
        if self.zero_ns is not None:
            reader.cutoff_ns = self.zero_ns + self.offset_ns
        return reader

    def _drop(self, reader: McapScan) -> None:
        reader.close()
        if reader in self.readers:
            self.readers.remove(reader)

    def _prefill(self, reader: McapScan, *, ahead: bool) -> bool:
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

    def _nothing(self, reader: McapScan) -> ReplayError:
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

    def _merge(self, reader: McapScan) -> None:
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

    def _call_progress(self, reader: McapScan, now: float, base: float) -> None:
        self.next_progress = now + PROGRESS_S
        if self.progress is None:
            return
        pos_s = (now - base - self.rp._shift(now)) * self.rp.rate + self.offset_ns / 1e9
        try:
            self.progress(min(max(pos_s, 0.0), self.total_s), self.total_s)
        except Exception:  # a display's bug must not end the replay
            log.exception("progress callback failed")

    def _read_ahead(self, reader: McapScan, deadline: float) -> bool:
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

    def _pass(self, reader: McapScan, base: float, inv: float) -> tuple[int, bool]:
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
