"""``fleet record``: everything the fleet says, into MCAP files Foxglove opens.

A :class:`Recorder` subscribes to the fleet prefix (``<prefix>/**``, or the key
expressions given) and to the robots' liveliness, and writes the layout of
:mod:`fleet.recording.mcap_layout`: per key a json channel and a msgpack channel of the exact
wire bytes, plus ``/poses``, ``/tf`` and ``/alive``.

Threads. Zenoh's callback only stamps the receive time and appends ``(key, bytes,
time)`` to a list under a lock (about 2 us); a writer thread takes the list every
``BATCH_S``, decodes, converts and writes. The list is bounded (``max_queue``): a
message that finds it full is dropped and counted, never blocks Zenoh, and the drops
are reported at the end (:attr:`Recorder.stats`) and in the ``recorder`` metadata.

Without a fleet.toml (``cfg`` None: a recorder joins a fleet, it does not need its
file) the prefix is given, or unknown: then every key the session hears is recorded
(``**``), and a key is a robot's State, pose or diag when it ends in ``<id>/state``
(``pose``, ``diag``) for a robot of ``robots`` (the endpoints.json's). The ``fleet``
metadata then holds only the prefix and robots known; ``gains`` and ``laplacian`` need
the file and are left out.

Files. ``max_bytes`` / ``max_duration_s`` split the recording, as ``ros2 bag record``'s
``--max-bag-size`` / ``--max-bag-duration`` do: ``run.mcap``, ``run_1.mcap``,
``run_2.mcap``...; each file has its own schemas, channels and metadata. Chunks are
closed every second (:class:`~fleet.recording.mcap_sink.McapSink`), so a recorder killed with
SIGKILL loses at most the last second.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack
import zenoh

from firmware_iface.threads import ThreadRunner
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig, to_toml
from fleet.errors import FleetError
from fleet.net.clock_sync import wall_minus_monotonic_ns
from fleet.net.messages import MAX_MESSAGE_BYTES, robot_of_key
from fleet.recording.mcap_layout import (
    ALIVE_TOPIC,
    JSON,
    MSGPACK,
    POSE_FRESH_S,
    POSES_PERIOD_S,
    POSES_TOPIC,
    RAW_PREFIX,
    TF_TOPIC,
    frame_transforms,
    json_bytes,
    poses_in_frame,
    schema_for_key,
)
from fleet.recording.mcap_sink import (
    Compression,
    McapSink,
    RecordError,
    free_split,
    make_parent,
    split_path,
)

__all__ = [
    "Recorder", "RecorderStats", "fleet_metadata", "free_split", "partial_metadata", "split_path",
]

log = logging.getLogger(__name__)

BATCH_S: Final = 0.02
MAX_QUEUE: Final = 200_000  # messages waiting for the writer: ~10 s of 16 robots at 1 kHz
_UNDECODED: Final = "undecoded"


@dataclass
class RecorderStats:
    """What a recording did; ``drops`` are messages lost to a full queue."""

    received: int = 0
    written: int = 0
    drops: int = 0
    undecoded: int = 0  # payloads that are not msgpack: kept on their raw channel only
    oversized: int = 0  # payloads over MAX_MESSAGE_BYTES: raw channel only
    files: list[str] = field(default_factory=list)
    per_key: dict[str, int] = field(default_factory=dict)
    max_queue_seen: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "written": self.written,
            "drops": self.drops,
            "undecoded": self.undecoded,
            "oversized": self.oversized,
            "files": list(self.files),
            "max_queue_seen": self.max_queue_seen,
        }


def _fleet_clock() -> Callable[[], int]:
    base = wall_minus_monotonic_ns()
    return lambda: time.monotonic_ns() + base


def fleet_metadata(cfg: FleetConfig) -> dict[str, dict[str, Any]]:
    """The ``fleet``, ``gains`` and ``laplacian`` metadata records of a recording."""
    topo = Topology.from_config(cfg)
    return {
        "fleet": {
            "config_toml": to_toml(cfg),
            "name": cfg.fleet.name,
            "prefix": cfg.key_prefix,
            "robots": list(cfg.robot_ids),
            "rate_hz": cfg.fleet.rate_hz,
            "offsets": {r.id: list(r.offset) for r in cfg.robots},
        },
        "gains": {"k1": cfg.gains.k1, "k2": cfg.gains.k2,
                  "noise_floor": cfg.fleet.noise_floor, "noise_bound": cfg.fleet.noise_bound},
        "laplacian": {
            "ids": list(topo.ids),
            "laplacian": topo.laplacian.tolist(),
            "configured_delays_s": topo.delays.tolist(),
        },
    }


class _Delays:
    """The links' delays as the agents' diags report them (for the end metadata)."""

    def __init__(self) -> None:
        self.age_sum: dict[str, float] = {}
        self.age_n: dict[str, int] = {}
        self.tau_max: dict[str, float] = {}

    def add(self, diag: dict[str, Any]) -> None:
        rid, nbs = diag.get("id"), diag.get("neighbours")
        if not isinstance(rid, str) or not isinstance(nbs, dict):
            return
        for j, nb in nbs.items():
            if not isinstance(nb, dict):
                continue
            link = f"{j}->{rid}"
            age, tau = nb.get("age_ms"), nb.get("tau_ms")
            if isinstance(age, int | float) and age == age:
                self.age_sum[link] = self.age_sum.get(link, 0.0) + float(age)
                self.age_n[link] = self.age_n.get(link, 0) + 1
            if isinstance(tau, int | float) and tau == tau:
                self.tau_max[link] = max(self.tau_max.get(link, 0.0), float(tau))

    def as_metadata(self) -> dict[str, Any]:
        links = sorted(set(self.age_n) | set(self.tau_max))
        return {
            link: {
                "age_ms_mean": round(self.age_sum[link] / self.age_n[link], 3)
                if link in self.age_n else None,
                "tau_ms_max": self.tau_max.get(link),
                "diags": self.age_n.get(link, 0),
            }
            for link in links
        }


@dataclass
class _KeyInfo:
    keep: bool
    json_id: int = 0
    raw_id: int = 0
    kind: str = ""  # state, pose, diag or ""
    robot: str = ""


def partial_metadata(prefix: str | None, robots: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The ``fleet`` metadata of a recording without a fleet.toml: what is known of it."""
    fleet: dict[str, Any] = {}
    if prefix is not None:
        fleet["prefix"] = prefix
    if robots:
        fleet["robots"] = list(robots)
    return {"fleet": fleet} if fleet else {}


class Recorder:
    """Record the fleet of ``cfg`` heard on Zenoh session config ``zconf`` into
    ``output`` until :meth:`stop`. See the module doc; :meth:`start` raises
    :class:`~fleet.recording.mcap_sink.RecordError` when the file cannot be written.

    ``cfg`` None records without a fleet.toml: ``prefix`` (None: every key heard) and
    ``robots`` (the ids whose keys are States, poses and diags) stand in for it."""

    def __init__(
        self,
        cfg: FleetConfig | None,
        zconf: zenoh.Config,
        output: str | Path,
        *,
        prefix: str | None = None,
        robots: Sequence[str] = (),
        keys: Sequence[str] = (),
        regex: str | None = None,
        exclude: str | None = None,
        compression: Compression = "zstd",
        max_bytes: int | None = None,
        max_duration_s: float | None = None,
        max_queue: int = MAX_QUEUE,
        clock: Callable[[], int] | None = None,
    ) -> None:
        self.cfg = cfg
        if cfg is not None and prefix is not None and prefix != cfg.key_prefix:
            raise FleetError(f"prefix {prefix!r} is not the fleet's ({cfg.key_prefix!r})")
        self.prefix: str | None = cfg.key_prefix if cfg is not None else prefix
        self.robots = tuple(cfg.robot_ids) if cfg is not None else tuple(robots)
        self.zconf = zconf
        self.output = Path(output)
        self.keys = tuple(keys) or ((f"{self.prefix}/**",) if self.prefix is not None
                                    else ("**",))
        for k in self.keys:
            if self.prefix is not None and not (
                k == self.prefix or k.startswith(self.prefix + "/")
            ):
                raise FleetError(
                    f"key {k!r} is not under the fleet prefix {self.prefix!r}; give "
                    f"{self.prefix}/<id>/state or a pattern like {self.prefix}/*/diag"
                )
        try:
            self._regex = re.compile(regex) if regex else None
            self._exclude = re.compile(exclude) if exclude else None
        except re.error as exc:
            raise FleetError(f"bad regular expression: {exc}") from None
        self.compression: Compression = compression
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self.max_queue = max_queue
        # log_time: the wall clock at start moved on by the monotonic clock, so that a
        # wall-clock step during the recording is no jump in the replay's timing
        self.clock = clock if clock is not None else _fleet_clock()
        self.stats = RecorderStats()
        self.error: RecordError | None = None  # the writer thread's, if it failed
        self._lock = threading.Lock()
        self._pending: list[tuple[str, bytes, int]] = []
        self._alive_pending: list[tuple[str, bool, int]] = []
        # the writer sleeps on _wake between batches; a stop sets it to flush at once
        self._wake = threading.Event()
        self._runner = ThreadRunner(
            "recorder", self._run, wake=self._wake.set, what="recorder writer", logger=log
        )
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._sink: McapSink | None = None
        self._file_index = 0
        self._file_started = 0.0
        self._keys: dict[str, _KeyInfo] = {}
        self._latest: dict[str, tuple[float, float, float]] = {}  # robot -> x, y, rx mono
        self._last_state_ns: dict[str, int] = {}
        self._next_poses = 0.0
        self._delays = _Delays()
        self._meta = (fleet_metadata(cfg) if cfg is not None
                      else partial_metadata(self.prefix, self.robots))

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> Recorder:
        make_parent(self.output)
        self._open_file()
        try:
            self._session = zenoh.open(self.zconf)
        except zenoh.ZError as exc:
            self._close_file()
            raise FleetError(f"cannot open the Zenoh session: {exc}") from None
        for k in self.keys:
            self._declared.append(self._session.declare_subscriber(
                k, zenoh.handlers.Callback(self._on_sample, indirect=False)))
        self._declared.append(self._session.liveliness().declare_subscriber(
            f"{self.prefix}/*/alive" if self.prefix is not None else "**/alive",
            zenoh.handlers.Callback(self._on_alive, indirect=False),
            history=True,
        ))
        self._runner.start()
        return self

    def stop(self) -> RecorderStats:
        """Undeclare, write what is queued, finish the file; raises the writer's error."""
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._declared = []
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]
            self._session = None
        self._runner.stop(timeout=None)
        if self.error is not None:
            raise self.error
        return self.stats

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def failed(self) -> bool:
        return self.error is not None

    # -- Zenoh threads -----------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rx = self.clock()
        if sample.kind != zenoh.SampleKind.PUT:
            return
        item = (str(sample.key_expr), sample.payload.to_bytes(), rx)
        with self._lock:
            if len(self._pending) >= self.max_queue:
                self.stats.drops += 1
                return
            self._pending.append(item)

    def _robot_of(self, key: str) -> tuple[str, str] | None:
        """``(robot, suffix)`` of a robot's key: under the prefix, or, without one, any
        key ending in ``<id>/<suffix>`` for a robot of :attr:`robots`."""
        if self.prefix is not None:
            return robot_of_key(self.prefix, key)
        parts = key.rsplit("/", 2)
        found = robot_of_key(parts[0], key) if len(parts) == 3 else None
        return found if found is not None and found[0] in self.robots else None

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self._robot_of(str(sample.key_expr))
        if found is None:
            return
        with self._lock:
            self._alive_pending.append((found[0], sample.kind == zenoh.SampleKind.PUT,
                                        self.clock()))

    # -- the writer thread -------------------------------------------------------------

    def _run(self) -> None:
        try:
            while True:
                stopping = self._runner.stop_event.is_set()
                with self._lock:
                    batch, self._pending = self._pending, []
                    alive, self._alive_pending = self._alive_pending, []
                    self.stats.received += len(batch)
                self.stats.max_queue_seen = max(self.stats.max_queue_seen, len(batch))
                for rid, up, rx in alive:
                    self._write_alive(rid, up, rx)
                for key, payload, rx in batch:
                    self._write(key, payload, rx)
                self._poses_due()
                self._rotate_due()
                if self._sink is not None:
                    self._sink.maybe_flush()
                if stopping:
                    break
                self._wake.wait(BATCH_S)
            self._close_file()
        except RecordError as exc:
            self.error = exc
            log.error("%s", exc)

    def _write(self, key: str, payload: bytes, rx: int) -> None:
        sink = self._current()  # first: a new file has new channel ids
        info = self._keys.get(key)
        if info is None:
            info = self._key_info(key)
        if not info.keep:
            return
        self.stats.per_key[key] = self.stats.per_key.get(key, 0) + 1
        obj: Any = None
        if len(payload) > MAX_MESSAGE_BYTES:
            self.stats.oversized += 1
        else:
            try:
                obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
            except Exception:  # msgpack raises several unrelated types
                self.stats.undecoded += 1
                obj = _UNDECODED
        pub, seq = rx, 0
        if isinstance(obj, dict):
            t_ns, s = obj.get("t_ns"), obj.get("seq")
            if type(t_ns) is int and 0 <= t_ns < 1 << 64:
                pub = t_ns
            if type(s) is int and s >= 0:
                seq = s
        sink.write(info.raw_id, rx, pub, seq, payload)
        if obj is not _UNDECODED and obj is not None:
            # a JSON channel's message is an object, for Foxglove (omnifleet.Any)
            body = obj if isinstance(obj, dict) else {"value": obj}
            sink.write(info.json_id, rx, pub, seq, json_bytes(body))
            self.stats.written += 1
            if info.kind in ("state", "pose") and isinstance(obj, dict):
                self._note_position(info.robot, obj, pub)
            elif info.kind == "diag" and isinstance(obj, dict):
                self._delays.add(obj)
        self.stats.written += 1

    def _key_info(self, key: str) -> _KeyInfo:
        keep = (self._regex is None or self._regex.search(key) is not None) and (
            self._exclude is None or self._exclude.search(key) is None
        )
        info = _KeyInfo(keep)
        if keep:
            found = self._robot_of(key)
            if found is not None:
                info.robot, info.kind = found
            self._register(key, info)
        self._keys[key] = info
        return info

    def _register(self, key: str, info: _KeyInfo) -> None:
        sink = self._current()
        info.json_id = sink.channel(key, JSON, schema_for_key(key))
        info.raw_id = sink.channel(RAW_PREFIX + key, MSGPACK, None)

    def _note_position(self, robot: str, obj: dict[str, Any], pub: int) -> None:
        pos = obj.get("pos")
        if (
            isinstance(pos, list) and len(pos) == 2
            and all(isinstance(v, float) and v == v and abs(v) < 1e9 for v in pos)
            and obj.get("id") == robot
        ):
            self._latest[robot] = (pos[0], pos[1], time.monotonic())
            self._last_state_ns[robot] = pub

    def _poses_due(self) -> None:
        now = time.monotonic()
        if now < self._next_poses or not self._latest:
            return
        self._next_poses = max(self._next_poses + POSES_PERIOD_S, now)
        robots = sorted(r for r, p in self._latest.items() if now - p[2] <= POSE_FRESH_S)
        if not robots:
            return
        sink = self._current()
        t = self.clock()
        xy = {r: (self._latest[r][0], self._latest[r][1]) for r in robots}
        poses = poses_in_frame(t, list(xy.values()))
        tf = frame_transforms(t, xy)
        sink.write(sink.channel(POSES_TOPIC, JSON, "foxglove.PosesInFrame"), t, t, 0,
                   json_bytes(poses))
        sink.write(sink.channel(TF_TOPIC, JSON, "foxglove.FrameTransforms"), t, t, 0,
                   json_bytes(tf))
        self.stats.written += 2

    def _write_alive(self, rid: str, up: bool, rx: int) -> None:
        sink = self._current()
        cid = sink.channel(ALIVE_TOPIC, JSON, "omnifleet.Liveliness")
        sink.write(cid, rx, rx, 0, json_bytes({"id": rid, "alive": up}))
        self.stats.written += 1

    # -- files -------------------------------------------------------------------------

    def _open_file(self) -> None:
        path = split_path(self.output, self._file_index)
        self._sink = McapSink(path, compression=self.compression, metadata=self._meta)
        self._file_started = time.monotonic()
        self._keys = {}
        self.stats.files.append(str(path))

    def _close_file(self) -> None:
        sink, self._sink = self._sink, None
        if sink is None:
            return
        with self._lock:
            drops = self.stats.drops
        sink.close({
            "measured_delays": self._delays.as_metadata(),
            "recorder": {**self.stats.as_dict(), "drops": drops, "file_messages": sink.messages},
        })

    def _current(self) -> McapSink:
        """The file being written; after a split, the next one is opened only when
        there is something to put in it (no empty last file)."""
        if self._sink is None:
            self._file_index += 1
            self._open_file()
        assert self._sink is not None
        return self._sink

    def _rotate_due(self) -> None:
        sink = self._sink
        if sink is None:
            return
        too_big = self.max_bytes is not None and sink.size >= self.max_bytes
        too_long = (
            self.max_duration_s is not None
            and time.monotonic() - self._file_started >= self.max_duration_s
        )
        if too_big or too_long:
            self._close_file()
