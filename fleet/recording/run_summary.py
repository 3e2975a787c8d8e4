"""``fleet replay --summary`` / ``--plot``: what a recording holds and how the fleet did.

One pass over the file (:func:`scan_recording`, through
:class:`~fleet.recording.mcap_read.McapScan`, so a torn file is read up to its tear and
memory stays bounded) gathers:

* per channel (MCAP topic): message count, rate, the largest gap between consecutive
  messages and, on ``<prefix>/<id>/state`` channels, how many gaps exceed
  :data:`GAP_PERIODS` nominal periods (``1 / rate_hz`` of the fleet metadata): the
  fleet's own cadence, so a gap means lost or late States, not a slow channel;
* the recorder's own counts (metadata ``recorder``, written when it finishes, so
  absent from a torn file);
* every robot's last diag's ``safety`` (``holds``): whether it was driving at the end,
  and if not why, in words, whether it ever drove and how long it held by reason
  (:mod:`fleet.net.diag`), so that a run whose robots never moved says why;
* every robot's latest State (the robots' own estimates, from the exact wire bytes of
  ``raw/K`` where recorded, else the json channel) sampled on a common grid of
  :data:`GRID_HZ` over the recorder's receive time (``log_time``), each moved to the
  grid time by its own velocity. States arrive at different instants per robot; the
  grid is what makes them comparable, as the demo's truth log is. On that grid
  :func:`fleet.analysis.formation.summarize` judges the formation exactly as ``fleet demo``
  does (tolerances :data:`~fleet.analysis.formation.FORMATION_TOL_M` and
  :data:`~fleet.analysis.formation.VELOCITY_TOL_MPS`), with the offsets of the ``fleet`` metadata.

:func:`summarize_recording` returns it as one JSON-ready dict, :func:`render_summary`
as a short rich table, :func:`plot_recording` draws it like the demo's plot.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack
import numpy as np
from numpy.typing import NDArray
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from fleet.analysis.formation import FORMATION_TOL_M, VELOCITY_TOL_MPS, Trajectories, summarize
from fleet.config import parse_config
from fleet.control.holds import describe
from fleet.errors import ConfigError
from fleet.recording.mcap_layout import RAW_PREFIX
from fleet.recording.mcap_read import McapScan, RecordingInfo, ReplayError, inspect_recording

__all__ = [
    "GAP_PERIODS",
    "GRID_HZ",
    "RecordingScan",
    "plot_recording",
    "render_summary",
    "scan_recording",
    "summarize_recording",
]

FloatArray = NDArray[np.float64]

GRID_HZ: Final = 20.0
GAP_PERIODS: Final = 3.0
MAX_EXTRAPOLATION_S: Final = 0.1
_STATE_KEY: Final = re.compile(r"^(?P<prefix>.+)/(?P<id>[a-z0-9_-]{1,32})/state$")
_DIAG_KEY: Final = re.compile(r"^(?P<prefix>.+)/(?P<id>[a-z0-9_-]{1,32})/diag$")
_ROOM_MARGIN_M: Final = 0.3


@dataclass
class _Channel:
    messages: int = 0
    first_ns: int = 0
    last_ns: int = 0
    max_gap_ns: int = 0
    period_ns: int | None = None  # nominal, for state channels with a known rate
    long_gaps: int = 0

    def add(self, lt: int) -> None:
        if self.messages:
            gap = lt - self.last_ns
            if gap > self.max_gap_ns:
                self.max_gap_ns = gap
            if self.period_ns is not None and gap > GAP_PERIODS * self.period_ns:
                self.long_gaps += 1
        else:
            self.first_ns = lt
        self.last_ns = lt
        self.messages += 1


@dataclass
class _Track:
    """One robot's resampled States: rows from grid row ``first_row`` on."""

    first_row: int
    values: array[float] = field(default_factory=lambda: array("d"))


@dataclass
class RecordingScan:
    """Everything :func:`scan_recording` read; :meth:`summary` is the JSON-shaped dict."""

    path: Path
    info: RecordingInfo
    truncated: bool
    read_error: str | None
    metadata: dict[str, dict[str, str]]
    channels: dict[str, _Channel]
    first_ns: int | None
    last_ns: int | None
    robots: list[str]
    robots_from: str  # "metadata" or "keys"
    offsets: dict[str, tuple[float, float]] | None
    room: tuple[tuple[float, float], tuple[float, float]] | None
    traj: Trajectories | None  # robots that sent States, from the first row with all
    bad_states: int = 0
    grid_hz: float = GRID_HZ
    safety: dict[str, dict[str, Any]] = field(default_factory=dict)  # last diag's, per robot

    def summary(self) -> dict[str, Any]:
        return _summary(self)


def _json_field(md: dict[str, str], key: str) -> Any:
    value = md.get(key)
    if value is None:
        return None
    try:
        return json.loads(value)
    except ValueError:
        return value


def _decode_state(data: bytes, raw: bool) -> tuple[str, float, float, float, float] | None:
    """``(id, x, y, vx, vy)`` of a State payload, or None if it is not one. No pydantic:
    a recording holds tens of thousands of them."""
    try:
        obj = msgpack.unpackb(data, raw=False) if raw else json.loads(data)
    except Exception:  # msgpack and json raise several unrelated types
        return None
    if not isinstance(obj, dict):
        return None
    rid, pos, vel = obj.get("id"), obj.get("pos"), obj.get("vel")
    if not (isinstance(rid, str) and isinstance(pos, list | tuple) and len(pos) == 2
            and isinstance(vel, list | tuple) and len(vel) == 2):
        return None
    vals = (*pos, *vel)
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
               for v in vals):
        return None
    return rid, float(vals[0]), float(vals[1]), float(vals[2]), float(vals[3])


def _decode_safety(data: bytes, raw: bool, robot_id: str) -> dict[str, Any] | None:
    """The ``safety`` map of a diag payload from ``robot_id`` (plain values only), or
    None if it is not one."""
    try:
        obj = msgpack.unpackb(data, raw=False) if raw else json.loads(data)
    except Exception:  # msgpack and json raise several unrelated types
        return None
    if not isinstance(obj, dict) or obj.get("id") != robot_id:
        return None
    safety = obj.get("safety")
    return dict(safety) if isinstance(safety, dict) else None


def _holds(safety: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per robot with a diag: ``driving`` at its last diag, and if not, ``reason``,
    ``why`` (in words), ``drove``; ``held_s``."""
    out: dict[str, Any] = {}
    for rid in sorted(safety):
        s = safety[rid]
        driving = s.get("driving") is True
        reason = s.get("reason")
        reason = reason if isinstance(reason, str) else ""
        why = s.get("why")
        why = why if isinstance(why, str) and why else describe(reason)
        held = s.get("held_s")
        out[rid] = {
            "driving": driving,
            "reason": None if driving else reason,
            "why": None if driving else why,
            "drove": s.get("drove") if isinstance(s.get("drove"), bool) else None,
            "held_s": dict(held) if isinstance(held, dict) else None,
        }
    return out


class _Resampler:
    """Every robot's latest State at each tick of a grid over log time, moved to the
    tick by its own velocity (at most :data:`MAX_EXTRAPOLATION_S`). Without that, robots
    whose States arrive a few ms apart look out of formation by speed x phase (1 cm at
    0.5 m/s and 20 ms), a fifth of the tolerance, although they are not."""

    def __init__(self, step_ns: int) -> None:
        self.step_ns = step_ns
        self.latest: dict[str, tuple[int, float, float, float, float]] = {}
        self.tracks: dict[str, _Track] = {}
        self.t0: int | None = None
        self.rows = 0  # grid rows emitted

    def _emit_until(self, lt: int) -> None:
        """Emit the grid rows strictly before ``lt`` (they hold the States before it)."""
        assert self.t0 is not None
        while (g := self.t0 + self.rows * self.step_ns) < lt:
            for rid, (t, x, y, vx, vy) in self.latest.items():
                dt = min((g - t) / 1e9, MAX_EXTRAPOLATION_S)
                self.tracks[rid].values.extend((x + vx * dt, y + vy * dt, vx, vy))
            self.rows += 1

    def add(self, lt: int, rid: str, state: tuple[float, float, float, float]) -> None:
        if self.t0 is None:
            self.t0 = lt
        self._emit_until(lt)
        if rid not in self.tracks:
            self.tracks[rid] = _Track(self.rows)
        self.latest[rid] = (lt, *state)

    def finish(self, last_ns: int) -> None:
        if self.t0 is not None:
            self._emit_until(last_ns + 1)

    def trajectories(self, ids: list[str]) -> Trajectories | None:
        """The rows where every robot of ``ids`` has a State; None if there are none."""
        if self.t0 is None or not ids:
            return None
        first = max(self.tracks[r].first_row for r in ids)
        if first >= self.rows:
            return None
        data = np.empty((self.rows - first, len(ids), 4))
        for i, rid in enumerate(ids):
            tr = self.tracks[rid]
            vals = np.frombuffer(tr.values, dtype=np.float64).reshape(-1, 4)
            data[:, i, :] = vals[first - tr.first_row:]
        t = (self.t0 + self.step_ns * np.arange(first, self.rows, dtype=np.float64)) / 1e9
        return Trajectories(tuple(ids), t, data[..., 0:2].copy(), data[..., 2:4].copy())


def scan_recording(path: str | os.PathLike[str], *, grid_hz: float = GRID_HZ) -> RecordingScan:
    """Read the recording at ``path`` once (see the module doc). Raises
    :class:`~fleet.recording.mcap_read.ReplayError` for a file that is not MCAP, cannot be
    read or holds only channels of other software."""
    info = inspect_recording(path)
    channels: dict[str, _Channel] = {}
    by_id: dict[int, _Channel] = {}
    resampler = _Resampler(max(1, round(1e9 / grid_hz)))
    bad_states = 0
    first_ns: int | None = None
    last_ns: int | None = None
    period_ns: int | None = None
    period_known = False
    # A channel id -> (is raw, robot id) for the State channels whose States are used.
    state_src: dict[int, tuple[bool, str] | None] = {}
    diag_src: dict[int, tuple[bool, str] | None] = {}  # the same for the diag channels
    safety: dict[str, dict[str, Any]] = {}
    with McapScan(info) as reader:
        for ch, msg in reader.messages():
            lt = msg.log_time
            if first_ns is None:
                first_ns = lt
            last_ns = lt
            stats = by_id.get(ch.id)
            if stats is None:
                stats = channels.get(ch.topic)
                if stats is None:
                    if not period_known:
                        period_ns = _period_ns(reader.metadata_text)
                        period_known = True
                    stats = channels[ch.topic] = _Channel()
                    key = ch.raw_key or ch.topic
                    if _STATE_KEY.match(key):
                        stats.period_ns = period_ns
                by_id[ch.id] = stats
                state_src[ch.id] = _state_source(ch.topic, reader)
                diag_src[ch.id] = _state_source(ch.topic, reader, _DIAG_KEY)
            stats.add(lt)
            src = state_src[ch.id]
            if src is None:
                dsrc = diag_src[ch.id]
                if dsrc is not None:
                    got = _decode_safety(msg.data, *dsrc)
                    if got is not None:
                        safety[dsrc[1]] = got
                continue
            decoded = _decode_state(msg.data, src[0])
            if decoded is None or decoded[0] != src[1]:
                bad_states += 1
                continue
            resampler.add(lt, decoded[0], decoded[1:])
        truncated, read_error = reader.truncated, reader.read_error
        metadata = reader.metadata_text
    if last_ns is not None:
        resampler.finish(last_ns)
    fleet_md = metadata.get("fleet", {})
    robots_md = _json_field(fleet_md, "robots")
    if isinstance(robots_md, list) and all(isinstance(r, str) for r in robots_md):
        robots, robots_from = list(robots_md), "metadata"
    else:
        robots, robots_from = _robots_from_keys(channels), "keys"
    with_states = [r for r in robots if r in resampler.tracks]
    offsets, room = _offsets_and_room(fleet_md)
    return RecordingScan(
        Path(path), info, truncated, read_error, metadata, channels, first_ns, last_ns,
        robots, robots_from, offsets, room, resampler.trajectories(with_states), bad_states,
        grid_hz, safety,
    )


def _period_ns(metadata: dict[str, dict[str, str]]) -> int | None:
    rate = _json_field(metadata.get("fleet", {}), "rate_hz")
    if isinstance(rate, int | float) and not isinstance(rate, bool) and rate > 0:
        return round(1e9 / rate)
    return None


def _state_source(
    topic: str, reader: McapScan, pattern: re.Pattern[str] = _STATE_KEY
) -> tuple[bool, str] | None:
    """Whether messages of ``topic`` are the States (``pattern``: or the diags) to use:
    the raw channel of such a key, or its json channel when the key has no raw channel."""
    raw = topic.startswith(RAW_PREFIX)
    key = topic[len(RAW_PREFIX):] if raw else topic
    m = pattern.match(key)
    if m is None:
        return None
    if not raw and any(c.topic == RAW_PREFIX + key for c in reader.channels.values()):
        return None
    return raw, m.group("id")


def _robots_from_keys(channels: dict[str, _Channel]) -> list[str]:
    ids = set()
    for topic in channels:
        key = topic[len(RAW_PREFIX):] if topic.startswith(RAW_PREFIX) else topic
        m = _STATE_KEY.match(key)
        if m is not None:
            ids.add(m.group("id"))
    return sorted(ids)


def _offsets_and_room(
    fleet_md: dict[str, str],
) -> tuple[dict[str, tuple[float, float]] | None,
           tuple[tuple[float, float], tuple[float, float]] | None]:
    """The formation offsets (the ``offsets`` map, else the recorded fleet.toml's) and
    the room (the fleet.toml's geofence), from the ``fleet`` metadata."""
    cfg = None
    toml = fleet_md.get("config_toml")
    if toml:
        try:
            cfg = parse_config(toml, "the recording's fleet metadata")
        except ConfigError:
            cfg = None
    offsets: dict[str, tuple[float, float]] | None = None
    raw = _json_field(fleet_md, "offsets")
    if isinstance(raw, dict):
        offsets = {}
        for rid, off in raw.items():
            if (isinstance(off, list) and len(off) == 2
                    and all(isinstance(v, int | float) and not isinstance(v, bool)
                            for v in off)):
                offsets[str(rid)] = (float(off[0]), float(off[1]))
    elif cfg is not None:
        offsets = {r.id: (r.offset[0], r.offset[1]) for r in cfg.robots}
    return offsets, cfg.room if cfg is not None else None


def _iso(ns: int | None) -> str | None:
    if ns is None:
        return None
    return datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.UTC).isoformat(
        timespec="milliseconds")


def _round(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(x, nd)


def _formation(scan: RecordingScan) -> dict[str, Any] | None:
    traj = scan.traj
    if traj is None:
        return None
    missing = [r for r in traj.ids if scan.offsets is None or r not in scan.offsets]
    if missing:
        return {"robots": list(traj.ids), "samples": len(traj),
                "note": "no formation offsets in the metadata for " + ", ".join(missing)}
    assert scan.offsets is not None
    offsets = np.array([scan.offsets[r] for r in traj.ids], dtype=np.float64)
    s = summarize(traj, offsets)
    converged_at = None
    if s.time_to_converge_s is not None and s.started_at is not None and scan.first_ns:
        converged_at = s.started_at + s.time_to_converge_s - scan.first_ns / 1e9
    return {
        "robots": list(traj.ids),
        "samples": len(traj),
        "grid_hz": scan.grid_hz,
        "converged": s.converged,
        "time_to_converge_s": _round(s.time_to_converge_s, 3),
        "converged_at_s": _round(converged_at, 3),
        "started_at_s": _round(
            None if s.started_at is None or not scan.first_ns
            else s.started_at - scan.first_ns / 1e9, 3),
        "initial_formation_error_m": _round(s.initial_error_m),
        "final_formation_error_m": _round(s.formation_error_m),
        "final_velocity_spread_mps": _round(s.velocity_spread_mps),
        "centre_drift_mps": _round(s.centre_drift_mps),
        "centre_travel_m": _round(s.centre_travel_m),
        "tolerance": {"formation_m": FORMATION_TOL_M, "velocity_mps": VELOCITY_TOL_MPS},
    }


def _summary(scan: RecordingScan) -> dict[str, Any]:
    chans: dict[str, dict[str, Any]] = {}
    for topic in sorted(scan.channels):
        c = scan.channels[topic]
        span = (c.last_ns - c.first_ns) / 1e9
        chans[topic] = {
            "messages": c.messages,
            "rate_hz": round((c.messages - 1) / span, 3) if c.messages > 1 and span > 0 else None,
            "max_gap_ms": round(c.max_gap_ns / 1e6, 3) if c.messages > 1 else None,
            "gaps_over_3_periods": c.long_gaps if c.period_ns is not None else None,
            "nominal_period_ms": round(c.period_ns / 1e6, 3) if c.period_ns else None,
        }
    rec = scan.metadata.get("recorder")
    recorder = None if rec is None else {k: _json_field(rec, k) for k in rec}
    fleet_md = scan.metadata.get("fleet", {})
    duration = ((scan.last_ns - scan.first_ns) / 1e9
                if scan.first_ns is not None and scan.last_ns is not None else 0.0)
    formation = _formation(scan)
    return {
        "file": str(scan.path),
        "truncated": scan.truncated,
        "read_error": scan.read_error,
        "fleet": fleet_md.get("name"),
        "prefix": fleet_md.get("prefix"),
        "duration_s": round(duration, 3),
        "start_ns": scan.first_ns,
        "end_ns": scan.last_ns,
        "start_time": _iso(scan.first_ns),
        "end_time": _iso(scan.last_ns),
        "robots": scan.robots,
        "robots_from": scan.robots_from,
        "messages": sum(c.messages for c in scan.channels.values()),
        "channels": chans,
        "drops": None if recorder is None else recorder.get("drops"),
        "recorder": recorder,
        "bad_states": scan.bad_states,
        "formation": formation,
        "holds": _holds(scan.safety),
    }


def summarize_recording(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The summary of the recording at ``path`` (see the module doc) as one JSON-ready
    dict; a torn file is summarized as far as it reads, with ``"truncated": true``."""
    return scan_recording(path).summary()


# -- rendering -----------------------------------------------------------------------------


def _fmt(x: Any, fmt: str = ".4g", unit: str = "") -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int | float):
        return f"{x:{fmt}}{unit}"
    return str(x)


def render_summary(summary: dict[str, Any]) -> RenderableType:
    """A short report of :func:`summarize_recording`'s dict: the run, then one row per
    recorded key (its json and raw counts side by side)."""
    s = summary
    head = Table(show_header=False, box=None, pad_edge=False)
    head.add_column(style="bold")
    head.add_column()
    state = "[red]truncated[/] (a recorder that did not finish; read up to the tear)" \
        if s["truncated"] else "complete"
    head.add_row("file", f"{s['file']}  ({state})")
    head.add_row("time", f"{s['start_time']} .. {s['end_time']}  ({s['duration_s']:.1f} s)")
    head.add_row("robots", f"{', '.join(s['robots']) or '—'}  (from the {s['robots_from']})")
    drops = s["drops"]
    head.add_row("messages", f"{s['messages']}; recorder drops: "
                 + ("unknown (no recorder metadata)" if drops is None else str(drops)))
    f = s["formation"]
    if f is None:
        head.add_row("formation", "no robot States recorded")
    elif "note" in f:
        head.add_row("formation", f["note"])
    else:
        verdict = "[green]converged[/]" if f["converged"] else "[red]not converged[/]"
        when = (f"after {f['time_to_converge_s']:.2f} s from the first motion "
                f"({f['converged_at_s']:.2f} s into the recording)"
                if f["time_to_converge_s"] is not None else "")
        head.add_row("formation", f"{verdict} {when}".rstrip())
        head.add_row("final", f"formation error {_fmt(f['final_formation_error_m'], '.3f', ' m')}"
                     f", velocity spread {_fmt(f['final_velocity_spread_mps'], '.3f', ' m/s')}"
                     f" (tolerances {FORMATION_TOL_M:g} m, {VELOCITY_TOL_MPS:g} m/s)")
    chans: dict[str, dict[str, Any]] = s["channels"]
    # the fleet prefix is the same on most rows: say it once, so the key's end shows
    keys = [t for t in chans if not t.startswith(("/", RAW_PREFIX))]
    common = os.path.commonpath(keys) if len(keys) > 1 else ""
    prefix = common + "/" if common else ""
    table = Table(title=None, show_lines=False)
    table.add_column(f"topic ({prefix}...)" if prefix else "topic", overflow="fold")
    table.add_column("messages", justify="right")
    table.add_column("raw", justify="right")
    table.add_column("rate Hz", justify="right")
    table.add_column("max gap ms", justify="right")
    table.add_column("gaps > 3T", justify="right")
    for topic, c in chans.items():
        if topic.startswith(RAW_PREFIX) and topic[len(RAW_PREFIX):] in chans:
            continue  # shown in its key's row
        raw = chans.get(RAW_PREFIX + topic)
        gaps = c["gaps_over_3_periods"]
        table.add_row(
            topic[len(prefix):] if prefix and topic.startswith(prefix) else topic,
            str(c["messages"]),
            "—" if raw is None else str(raw["messages"]),
            _fmt(c["rate_hz"], ".1f"),
            _fmt(c["max_gap_ms"], ".1f"),
            "—" if gaps is None else (f"[red]{gaps}[/]" if gaps else "0"),
        )
    for rid, h in (s.get("holds") or {}).items():
        if not h["driving"]:
            never = "never drove: " if h["drove"] is False else "holding: "
            head.add_row(rid, f"[yellow]{never}{h['why'] or h['reason'] or '?'}[/]")
    parts: list[RenderableType] = [head, table]
    if s["read_error"]:
        parts.append(Text(f"read error: {s['read_error']}", style="red"))
    return Group(*parts)


# -- plotting ------------------------------------------------------------------------------


def plot_recording(
    source: str | os.PathLike[str] | RecordingScan, out_png: str | os.PathLike[str]
) -> None:
    """Draw the recorded States as ``fleet demo`` draws its run (paths in the room, x(t),
    y(t), v_x(t), v_y(t)) into the PNG ``out_png``. Raises
    :class:`~fleet.recording.mcap_read.ReplayError` when the recording has no States to draw."""
    from fleet.report.plotting import plot_demo

    scan = source if isinstance(source, RecordingScan) else scan_recording(source)
    traj = scan.traj
    if traj is None or len(traj) == 0:
        raise ReplayError(
            f"{scan.path}: has no robot States (<prefix>/<id>/state) to plot; record the "
            "fleet while its agents run"
        )
    offsets = np.array(
        [scan.offsets.get(r, (0.0, 0.0)) if scan.offsets else (0.0, 0.0) for r in traj.ids],
        dtype=np.float64,
    )
    room = scan.room
    if room is None:
        lo = np.nanmin(traj.pos, axis=(0, 1)) - _ROOM_MARGIN_M
        hi = np.nanmax(traj.pos, axis=(0, 1)) + _ROOM_MARGIN_M
        room = ((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))
    name = scan.metadata.get("fleet", {}).get("name")
    title = (f"fleet replay: {scan.path.name}" + (f" ({name})" if name else "")
             + f", {len(traj.ids)} robots" + (", truncated" if scan.truncated else ""))
    plot_demo(traj, offsets, room, out_png, title=title)
