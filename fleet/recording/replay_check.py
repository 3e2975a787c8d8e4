"""``fleet replay --check run-r1.mcap``: re-run a robot's controller on its logged inputs.

An agent log (:mod:`fleet.recording.agent_log`) holds every tick's inputs and outputs. The check
builds a new :class:`~fleet.control.control_step.ControlCore` from the log's ``agent``
metadata (the fleet.toml and the board's geometry, or another fleet.toml given with
``--config``: "what would these gains have commanded"), feeds it the inputs in log
order and compares each output with the logged one, exactly: with the same code the
floats are the same bits (JSON floats read back to the same float64), so any
difference is a change of behaviour. The report names the first divergent tick with
its fields side by side, and the largest deviation of every field over the run.

A log with dropped ticks (the agent's bounded queue) is checked up to the first gap,
since the controller's state after a gap is unknown; a log cut short by a kill is
checked up to its last complete tick. Both are reported (``complete``).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fleet.config import FleetConfig, parse_config
from fleet.control.control_step import ControlCore, TickInput
from fleet.errors import FleetError
from fleet.recording.mcap_layout import agent_topics
from fleet.recording.mcap_read import McapScan

__all__ = ["CheckReport", "check_log"]

_F = Annotated[float, Field(allow_inf_nan=False)]


class _InputWire(BaseModel):
    """A logged TickInput, checked at the file boundary."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    tick: int
    t: _F
    est: tuple[_F, _F, _F, _F] | None
    heading: _F
    neighbours: dict[str, tuple[_F, _F, _F, _F, _F]]
    others: tuple[tuple[_F, _F], ...]
    hold: str

    def to_input(self) -> TickInput:
        return TickInput(
            self.tick, self.t, self.est, self.heading, dict(self.neighbours), self.others,
            self.hold,
        )


@dataclass
class CheckReport:
    """What :func:`check_log` found. ``first`` is the first divergent tick:
    ``{"tick", "t_s" (since the first tick), "fields": {name: [logged, replayed]}}``."""

    path: str
    robot: str
    config: str  # "the log's" or the --config file
    ticks: int = 0  # ticks compared
    divergent: int = 0
    first: dict[str, Any] | None = None
    max_deviation: dict[str, float] = field(default_factory=dict)
    complete: bool = True
    note: str = ""  # why not complete

    @property
    def identical(self) -> bool:
        return self.divergent == 0 and self.ticks > 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": self.path,
            "robot": self.robot,
            "config": self.config,
            "ticks": self.ticks,
            "identical": self.identical,
            "divergent_ticks": self.divergent,
            "first_divergence": self.first,
            "max_deviation": self.max_deviation,
            "complete": self.complete,
            "note": self.note,
        }


def _deviation(a: Any, b: Any) -> float:
    """The largest absolute difference between two logged values (inf for a change of
    kind, such as null against a number, or of a string)."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str):
        return 0.0 if a == b else math.inf
    if isinstance(a, int | float) and isinstance(b, int | float):
        return abs(float(a) - float(b))
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return math.inf
        return max((_deviation(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    return 0.0 if a == b else math.inf


def _logged_config(text: str, name: str) -> FleetConfig:
    """The fleet file an agent stored in its log. A log written before ``[gains] k3``
    existed ran the paper's law, which is ``k3 = 0``, not today's default: its file
    (written with every key) has no k3, so it is read as 0."""
    cfg = parse_config(text, name)
    if "k3" not in tomllib.loads(text).get("gains", {}):
        cfg = cfg.model_copy(update={"gains": cfg.gains.model_copy(update={"k3": 0.0})})
    return cfg


def _core_for(scan_meta: dict[str, Any], path: Path, config: FleetConfig | None) -> ControlCore:
    try:
        robot = str(scan_meta["robot"])
        radius = float(scan_meta["wheel_radius_m"])
        base = float(scan_meta["base_radius_m"])
        cfg = config if config is not None else _logged_config(
            str(scan_meta["config_toml"]), f"{path} (agent metadata)"
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise FleetError(f"{path}: the agent metadata is incomplete ({exc}); is this a "
                         "log written by fleet agent --log?") from None
    return ControlCore.from_board(cfg, robot, radius, base)


def check_log(path: str | Path, config: FleetConfig | None = None,
              config_name: str = "") -> CheckReport:
    """Re-run and compare (module doc). Raises FleetError for a file that is not an
    agent log."""
    path = Path(path)
    scan = McapScan(path)
    stream = scan.messages()
    core: ControlCore | None = None
    report: CheckReport | None = None
    pending: dict[int, dict[str, Any]] = {}  # tick -> replayed output, awaiting the log's
    expected_tick: int | None = None
    t0: float | None = None
    topic_in = topic_out = ""
    stop_at_gap: int | None = None

    for channel, message in stream:
        if core is None:
            meta = scan.metadata.get("agent")
            if meta is None:
                continue  # before the metadata: not one of ours (checked after the loop)
            core = _core_for(meta, path, config)
            topic_in, topic_out = agent_topics(core.robot_id)
            report = CheckReport(str(path), core.robot_id, config_name or "the log's")
        assert report is not None
        if channel.topic == topic_in:
            if stop_at_gap is not None:
                continue
            try:
                inp = _InputWire.model_validate_json(message.data).to_input()
            except ValidationError as exc:
                raise FleetError(f"{path}: tick input {message.sequence} is malformed: "
                                 f"{exc.errors()[0]['msg']}") from None
            if expected_tick is not None and inp.tick != expected_tick:
                stop_at_gap = expected_tick
                report.complete = False
                report.note = (f"ticks {expected_tick}..{inp.tick - 1} are missing (dropped "
                               f"by the agent's log); checked up to tick {expected_tick - 1}")
                continue
            expected_tick = inp.tick + 1
            if t0 is None:
                t0 = inp.t
            pending[inp.tick] = {"t": inp.t, "out": core.tick(inp).to_json()}
        elif channel.topic == topic_out:
            logged = json.loads(message.data)
            tick = logged.get("tick") if isinstance(logged, dict) else None
            got = pending.pop(tick, None) if isinstance(tick, int) else None
            if got is None:
                continue
            report.ticks += 1
            replayed = got["out"]
            diffs = {k: [logged.get(k), v] for k, v in replayed.items() if logged.get(k) != v}
            for k, (a, b) in diffs.items():
                report.max_deviation[k] = max(report.max_deviation.get(k, 0.0), _deviation(a, b))
            if diffs:
                report.divergent += 1
                if report.first is None:
                    report.first = {"tick": tick, "t_s": round(got["t"] - (t0 or 0.0), 6),
                                    "fields": diffs}
    if report is None and "agent" in scan.metadata:
        meta = scan.metadata["agent"]
        report = CheckReport(str(path), str(meta.get("robot", "?")), config_name or "the log's")
    if report is None:
        raise FleetError(f"{path}: no agent log in it (no 'agent' metadata before the ticks); "
                         "record one with fleet agent --log FILE")
    if scan.truncated:
        report.complete = False
        why = f" ({scan.read_error})" if scan.read_error else ""
        report.note = (report.note + "; " if report.note else "") + (
            f"the file ends early{why}, as a killed agent leaves it: checked its complete "
            "ticks")
    return report
